//! `kinectd status|start|stop|sessions`: one request to the service's
//! control socket and its reply, printed exactly (`--json`) or as a short
//! summary for a person.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use std::sync::atomic::{AtomicBool, Ordering};

use super::protocol::{Request, SessionsReply, StatusReply};
use crate::error::AppError;
use crate::events::Event;

/// The socket a client uses: `--socket`, else `KINECTD_SOCKET`, else the config's.
pub fn socket_path(explicit: Option<&Path>, configured: &Path) -> PathBuf {
    explicit
        .map(Path::to_owned)
        .or_else(|| {
            std::env::var_os("KINECTD_SOCKET")
                .filter(|s| !s.is_empty())
                .map(PathBuf::from)
        })
        .unwrap_or_else(|| configured.to_owned())
}

/// Connects to `socket` and sends `request` as one line; reads on the
/// stream time out after `timeout`.
fn send(socket: &Path, request: &Request, timeout: Duration) -> Result<UnixStream, AppError> {
    let mut stream = UnixStream::connect(socket).map_err(|e| unavailable(socket, e))?;
    stream
        .set_read_timeout(Some(timeout))
        .map_err(|e| unavailable(socket, e))?;
    // A request is an enum of strings and options: it always encodes.
    let mut line = serde_json::to_string(request).expect("a request encodes as JSON");
    line.push('\n');
    stream
        .write_all(line.as_bytes())
        .map_err(|e| unavailable(socket, e))?;
    Ok(stream)
}

fn unavailable(socket: &Path, e: std::io::Error) -> AppError {
    AppError::ServiceUnavailable {
        socket: socket.to_owned(),
        reason: e.to_string(),
    }
}

/// A reply line, parsed.
fn parse_reply(socket: &Path, reply: &str) -> Result<serde_json::Value, AppError> {
    serde_json::from_str(reply.trim()).map_err(|e| AppError::ServiceUnavailable {
        socket: socket.to_owned(),
        reason: format!("the reply is not JSON ({e}): {:?}", reply.trim()),
    })
}

/// Sends `request` and returns the reply line, parsed.
pub fn request(socket: &Path, request: &Request) -> Result<serde_json::Value, AppError> {
    // `start` opens the device, which takes a few seconds on real hardware.
    let stream = send(socket, request, Duration::from_secs(30))?;
    let mut reply = String::new();
    BufReader::new(&stream)
        .read_line(&mut reply)
        .map_err(|e| unavailable(socket, e))?;
    parse_reply(socket, &reply)
}

/// `watch`: every event the service streams goes to `on_event`, until
/// `stop` is set (checked every second) or the service hangs up. An error
/// when the service cannot be reached or refuses; `Ok` when it hung up.
pub fn watch(
    socket: &Path,
    stop: &AtomicBool,
    on_event: &mut dyn FnMut(Event),
) -> Result<(), AppError> {
    // Reads time out each second, to look at `stop`.
    let stream = send(socket, &Request::Watch {}, Duration::from_secs(1))?;
    let mut reader = BufReader::new(&stream);
    let mut first = true;
    let mut buf = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        // A timeout leaves the part of a line read so far in `buf`.
        match reader.read_until(b'\n', &mut buf) {
            Ok(0) => return Ok(()),
            Ok(_) if buf.last() != Some(&b'\n') => return Ok(()),
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(e) => return Err(unavailable(socket, e)),
        }
        let text = String::from_utf8_lossy(&buf).into_owned();
        buf.clear();
        if first {
            first = false;
            let reply = parse_reply(socket, &text)?;
            if reply["ok"].as_bool() != Some(true) {
                return Err(AppError::Refused(
                    reply["error"]
                        .as_str()
                        .unwrap_or("the service refused to stream its events (an older kinectd?)")
                        .to_owned(),
                ));
            }
            continue;
        }
        match serde_json::from_str::<Event>(text.trim()) {
            Ok(event) => on_event(event),
            Err(e) => tracing::warn!("an event from the service that does not read ({e}): skipped"),
        }
    }
    Ok(())
}

/// Runs one client command: prints the reply, and fails when the service
/// refused the request.
pub fn run(socket: &Path, req: &Request, json: bool) -> Result<(), AppError> {
    let reply = request(socket, req)?;
    let ok = reply["ok"].as_bool().unwrap_or(false);
    if json {
        println!("{reply}");
    } else if ok {
        println!("{}", summary(req, &reply));
    }
    if !ok {
        return Err(AppError::Refused(
            reply["error"]
                .as_str()
                .unwrap_or("the service refused the request")
                .to_owned(),
        ));
    }
    Ok(())
}

fn summary(req: &Request, reply: &serde_json::Value) -> String {
    match req {
        Request::Status {} => match serde_json::from_value::<StatusReply>(reply.clone()) {
            Ok(s) => {
                let mut out = format!("state: {}", s.state.name());
                if let Some(serial) = &s.device_serial {
                    out += &format!("\ndevice: {serial}");
                }
                if let Some(session) = &s.session {
                    out += &format!(
                        "\nsession: {session}\n  {} frames recorded ({:.1} fps), {} registered ({:.1} fps), {} dropped, {}",
                        s.frames_recorded, s.fps_in, s.frames_registered, s.fps_registered, s.drops,
                        s.tracking.name()
                    );
                    if s.relocalised > 0 {
                        out += &format!(" (relocalised {}×)", s.relocalised);
                    }
                }
                if let Some(free) = s.disk_free_mb {
                    out += &format!("\ndisk free: {free} MB");
                }
                if let Some(e) = &s.last_error {
                    out += &format!("\nlast error: {e}");
                }
                out
            }
            Err(_) => reply.to_string(),
        },
        Request::Sessions {} => match serde_json::from_value::<SessionsReply>(reply.clone()) {
            Ok(s) if s.sessions.is_empty() => "no sessions".into(),
            Ok(s) => s
                .sessions
                .iter()
                .map(|e| {
                    let frames = e.frames.map_or(String::new(), |n| format!(", {n} frames"));
                    let error = e
                        .error
                        .as_ref()
                        .map_or(String::new(), |m| format!("\n  error: {m}"));
                    format!(
                        "{}  {:?}{frames}  [{}]{error}",
                        e.path,
                        e.state,
                        e.outputs.join(" ")
                    )
                })
                .collect::<Vec<_>>()
                .join("\n"),
            Err(_) => reply.to_string(),
        },
        Request::Start { .. } => format!(
            "recording into {}",
            reply["session"].as_str().unwrap_or("?")
        ),
        Request::Watch {} => "watching".into(),
        Request::Stop {} => format!(
            "stopping {}; it is adjusted next (kinectd sessions shows when it is done)",
            reply["session"].as_str().unwrap_or("?")
        ),
    }
}
