//! The view's HTTP server: `GET /` (the page) and `GET /events` (the
//! hub's events as Server-Sent Events), on a thread of its own with a
//! one-thread tokio runtime, so that nothing it does can hold a frame back.
//!
//! HTTP/1.1, GET and HEAD only, one request per connection. A request head
//! must arrive whole within [`HEAD_TIMEOUT`] and [`MAX_HEAD_BYTES`]; a
//! client that does not take an event within `write_timeout_s`, or falls a
//! whole queue behind, is dropped (its browser reconnects and gets a fresh
//! snapshot). Connections beyond `max_clients` are refused with 503.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, watch, Semaphore};
use tracing::{debug, warn};

use super::hub::{Hub, Message};
use super::page;
use super::{Access, ViewConfig, ViewError};

/// The longest request head read.
pub const MAX_HEAD_BYTES: usize = 8 * 1024;
/// How long a client may take to send its request head.
pub const HEAD_TIMEOUT: Duration = Duration::from_secs(5);
/// The last message of a stream whose server stops (SSE only, not an
/// [`crate::events::Event`]).
pub const CLOSE: &str = "event: close\ndata: {}\n\n";
/// A comment line this often keeps idle connections (and proxies) open.
const KEEPALIVE: Duration = Duration::from_secs(15);

/// The running server; stops when dropped, after sending every client the
/// events already published.
pub struct ViewServer {
    addr: SocketAddr,
    access: Access,
    stop: watch::Sender<bool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ViewServer {
    /// Binds `listen` and serves `hub` from a new thread.
    pub fn start(
        listen: SocketAddr,
        hub: Arc<Hub>,
        config: &ViewConfig,
    ) -> Result<Self, ViewError> {
        let access = Access::for_address(listen);
        let listener = std::net::TcpListener::bind(listen).map_err(|source| ViewError::Bind {
            addr: listen,
            source,
        })?;
        let addr = listener.local_addr().map_err(|source| ViewError::Bind {
            addr: listen,
            source,
        })?;
        listener
            .set_nonblocking(true)
            .map_err(|source| ViewError::Bind { addr, source })?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_io()
            .enable_time()
            .build()
            .map_err(ViewError::Runtime)?;
        let (stop, stopped) = watch::channel(false);
        let server = Server {
            hub,
            page: Arc::from(page::html(config.page_points)),
            access: access.clone(),
            clients: Arc::new(Semaphore::new(config.max_clients)),
            write_timeout: Duration::from_secs_f64(config.write_timeout_s),
            stop: stopped,
        };
        let thread = std::thread::Builder::new()
            .name("kinectd-view".into())
            .spawn(move || runtime.block_on(server.run(listener)))
            .map_err(ViewError::Runtime)?;
        Ok(Self {
            addr,
            access,
            stop,
            thread: Some(thread),
        })
    }

    /// The address it listens on (the port chosen, when 0 was asked for).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The page's URL, with the token when one is needed.
    pub fn url(&self) -> String {
        self.access.url(self.addr)
    }
}

impl Drop for ViewServer {
    fn drop(&mut self) {
        let _ = self.stop.send(true);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[derive(Clone)]
struct Server {
    hub: Arc<Hub>,
    page: Arc<str>,
    access: Access,
    clients: Arc<Semaphore>,
    write_timeout: Duration,
    stop: watch::Receiver<bool>,
}

impl Server {
    async fn run(self, listener: std::net::TcpListener) {
        let listener = match TcpListener::from_std(listener) {
            Ok(l) => l,
            Err(e) => {
                warn!("the live view cannot listen: {e}");
                return;
            }
        };
        let mut tasks = tokio::task::JoinSet::new();
        let mut stop = self.stop.clone();
        loop {
            tokio::select! {
                accepted = listener.accept() => match accepted {
                    Ok((stream, peer)) => {
                        let server = self.clone();
                        tasks.spawn(async move {
                            if let Err(e) = server.connection(stream).await {
                                debug!(%peer, "live view connection: {e}");
                            }
                        });
                    }
                    Err(e) => {
                        warn!("live view accept: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                },
                _ = stopped(&mut stop) => break,
                Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
            }
        }
        drop(listener);
        // Each event stream sends what is queued, then closes; a client
        // that takes too long is cut off by its write timeout.
        let _ = tokio::time::timeout(self.write_timeout + Duration::from_secs(1), async {
            while tasks.join_next().await.is_some() {}
        })
        .await;
    }

    async fn connection(&self, mut stream: TcpStream) -> std::io::Result<()> {
        let _ = stream.set_nodelay(true);
        // Held for the connection's life.
        let Ok(_permit) = Arc::clone(&self.clients).try_acquire_owned() else {
            return respond(&mut stream, Response::error(503, "too many viewers")).await;
        };
        let head = match tokio::time::timeout(HEAD_TIMEOUT, read_head(&mut stream)).await {
            Ok(Ok(Some(head))) => head,
            Ok(Ok(None)) => {
                return respond(&mut stream, Response::error(431, "request head too long")).await
            }
            Ok(Err(e)) => return Err(e),
            Err(_) => return respond(&mut stream, Response::error(408, "request timeout")).await,
        };
        let request = match Request::parse(&head) {
            Ok(r) => r,
            Err(why) => return respond(&mut stream, Response::error(400, why)).await,
        };
        if request.method != "GET" && request.method != "HEAD" {
            return respond(&mut stream, Response::error(405, "only GET")).await;
        }
        if let Err(code) = self.access.check(request.query("token")) {
            let why = if code == 401 {
                "this view needs the token printed with its URL"
            } else {
                "wrong token"
            };
            return respond(&mut stream, Response::error(code, why)).await;
        }
        let head_only = request.method == "HEAD";
        match request.path.as_str() {
            "/" | "/index.html" => {
                let mut r = Response::page(&self.page);
                r.head_only = head_only;
                respond(&mut stream, r).await
            }
            "/events" if !head_only => self.events(stream).await,
            _ => respond(&mut stream, Response::error(404, "not found")).await,
        }
    }

    /// The event stream: the snapshot, then every event as it comes.
    async fn events(&self, mut stream: TcpStream) -> std::io::Result<()> {
        let (snapshot, mut later) = self.hub.subscribe();
        let mut out = String::from(
            "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\n\
             X-Accel-Buffering: no\r\nConnection: close\r\n\r\nretry: 2000\n\n",
        );
        for m in &snapshot {
            out.push_str(&m.sse());
        }
        self.send(&mut stream, out.as_bytes()).await?;
        let mut keepalive = tokio::time::interval(KEEPALIVE);
        keepalive.tick().await;
        let mut stop = self.stop.clone();
        loop {
            let next = tokio::select! {
                m = later.recv() => m,
                _ = keepalive.tick() => {
                    self.send(&mut stream, b": keepalive\n\n").await?;
                    continue;
                }
                _ = stopped(&mut stop) => {
                    // What was published before the stop, then `close`:
                    // the page stops reconnecting to a server that is gone.
                    let mut rest = String::new();
                    while let Ok(m) = later.try_recv() {
                        rest.push_str(&m.sse());
                    }
                    rest.push_str(CLOSE);
                    self.send(&mut stream, rest.as_bytes()).await?;
                    return stream.shutdown().await;
                }
            };
            match next {
                Ok(m) => {
                    // Whatever else is queued goes in the same write.
                    let mut batch = m.sse();
                    while let Ok(m) = later.try_recv() {
                        batch.push_str(&Message::sse(&m));
                    }
                    self.send(&mut stream, batch.as_bytes()).await?;
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    // Missed events would leave holes in its map: dropped,
                    // it reconnects and gets a whole snapshot.
                    debug!("a live view client fell {n} events behind: dropped");
                    return Ok(());
                }
                Err(broadcast::error::RecvError::Closed) => return Ok(()),
            }
        }
    }

    /// Writes `bytes`, or drops the client when it takes longer than the write timeout.
    async fn send(&self, stream: &mut TcpStream, bytes: &[u8]) -> std::io::Result<()> {
        match tokio::time::timeout(self.write_timeout, stream.write_all(bytes)).await {
            Ok(r) => r,
            Err(_) => Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "a live view client did not take its events: dropped",
            )),
        }
    }
}

/// Returns once the server is told to stop (or its handle is gone).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    loop {
        if *stop.borrow_and_update() {
            return;
        }
        if stop.changed().await.is_err() {
            return;
        }
    }
}

/// Reads up to the blank line that ends a request head; `None` when it is
/// longer than [`MAX_HEAD_BYTES`].
async fn read_head(stream: &mut TcpStream) -> std::io::Result<Option<Vec<u8>>> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 1024];
    loop {
        let n = stream.read(&mut buf).await?;
        if n == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "the client closed before its request ended",
            ));
        }
        head.extend_from_slice(&buf[..n]);
        if let Some(end) = find(&head, b"\r\n\r\n").or_else(|| find(&head, b"\n\n")) {
            head.truncate(end);
            return Ok(Some(head));
        }
        if head.len() > MAX_HEAD_BYTES {
            return Ok(None);
        }
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// A request's first line, parsed.
#[derive(Debug, PartialEq)]
pub(super) struct Request {
    pub method: String,
    pub path: String,
    /// `key=value` pairs of the query, undecoded but for `%XX`.
    pub query: Vec<(String, String)>,
}

impl Request {
    /// Parses `METHOD TARGET HTTP/1.x`; the headers are not needed.
    pub fn parse(head: &[u8]) -> Result<Self, &'static str> {
        let head = std::str::from_utf8(head).map_err(|_| "request head is not UTF-8")?;
        let line = head.lines().next().ok_or("empty request")?;
        let mut parts = line.split(' ');
        let (Some(method), Some(target), Some(version), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err("request line is not METHOD TARGET VERSION");
        };
        if !(version == "HTTP/1.1" || version == "HTTP/1.0") {
            return Err("only HTTP/1.0 and 1.1");
        }
        if method.is_empty() || !method.bytes().all(|b| b.is_ascii_uppercase()) {
            return Err("bad method");
        }
        if !target.starts_with('/') {
            return Err("target is not a path");
        }
        let (path, query) = target.split_once('?').unwrap_or((target, ""));
        let query = query
            .split('&')
            .filter(|kv| !kv.is_empty())
            .map(|kv| {
                let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
                (percent_decode(k), percent_decode(v))
            })
            .collect();
        Ok(Self {
            method: method.to_owned(),
            path: path.to_owned(),
            query,
        })
    }

    pub fn query(&self, key: &str) -> Option<&str> {
        self.query
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

fn percent_decode(s: &str) -> String {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let hex = |b: u8| (b as char).to_digit(16);
        match (bytes[i], bytes.get(i + 1), bytes.get(i + 2)) {
            (b'%', Some(&a), Some(&b)) if hex(a).is_some() && hex(b).is_some() => {
                out.push((hex(a).unwrap_or(0) * 16 + hex(b).unwrap_or(0)) as u8);
                i += 3;
            }
            (b'+', _, _) => {
                out.push(b' ');
                i += 1;
            }
            (b, _, _) => {
                out.push(b);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

struct Response {
    status: u16,
    content_type: &'static str,
    body: Vec<u8>,
    head_only: bool,
}

impl Response {
    fn page(html: &str) -> Self {
        Self {
            status: 200,
            content_type: "text/html; charset=utf-8",
            body: html.as_bytes().to_vec(),
            head_only: false,
        }
    }

    fn error(status: u16, why: &str) -> Self {
        Self {
            status,
            content_type: "text/plain; charset=utf-8",
            body: format!("{status} {why}\n").into_bytes(),
            head_only: false,
        }
    }
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        431 => "Request Header Fields Too Large",
        _ => "Service Unavailable",
    }
}

async fn respond(stream: &mut TcpStream, r: Response) -> std::io::Result<()> {
    // The page may run only its own inline script and style, show only
    // inline pictures, and connect only to this server: a page that tried
    // to fetch anything else would be stopped by the browser.
    let head = format!(
        "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\n\
         Content-Security-Policy: default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src data:; connect-src 'self'\r\n\
         X-Content-Type-Options: nosniff\r\nReferrer-Policy: no-referrer\r\nConnection: close\r\n\r\n",
        r.status,
        reason(r.status),
        r.content_type,
        r.body.len()
    );
    let write = async {
        stream.write_all(head.as_bytes()).await?;
        if !r.head_only {
            stream.write_all(&r.body).await?;
        }
        stream.shutdown().await
    };
    tokio::time::timeout(HEAD_TIMEOUT, write)
        .await
        .unwrap_or_else(|_| {
            Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "response not taken",
            ))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_lines_parse_and_malformed_ones_do_not() {
        let r = Request::parse(b"GET /events?token=ab%20c&x HTTP/1.1\r\nHost: a").unwrap();
        assert_eq!(r.method, "GET");
        assert_eq!(r.path, "/events");
        assert_eq!(r.query("token"), Some("ab c"));
        assert_eq!(r.query("x"), Some(""));
        assert_eq!(r.query("y"), None);
        for bad in [
            &b""[..],
            b"GET",
            b"GET /",
            b"GET / HTTP/2",
            b"GET / HTTP/1.1 extra",
            b"get / HTTP/1.1",
            b"GET http://elsewhere/ HTTP/1.1",
            b"\xff\xfe / HTTP/1.1",
        ] {
            assert!(
                Request::parse(bad).is_err(),
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
    }
}
