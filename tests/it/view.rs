//! The live view: `replay --view` and `capture --view` serve the page and
//! the event stream; read here as an EventSource reads them, and in
//! headless Chromium.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;

/// One Server-Sent Event: its type and its data.
#[derive(Debug, Clone)]
pub struct Sse {
    pub kind: String,
    pub data: serde_json::Value,
}

/// A client of `GET /events`, reading events as EventSource does.
pub struct EventStream {
    reader: BufReader<TcpStream>,
}

impl EventStream {
    /// Connects to `port` on loopback with `query` (e.g. `?token=...`).
    pub fn open(port: u16, query: &str) -> Self {
        let mut s = TcpStream::connect(("127.0.0.1", port)).expect("the view listens");
        s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        write!(
            s,
            "GET /events{query} HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n"
        )
        .unwrap();
        let mut reader = BufReader::new(s);
        let mut status = String::new();
        reader.read_line(&mut status).unwrap();
        assert!(status.starts_with("HTTP/1.1 200"), "{status}");
        let mut content_type = String::new();
        loop {
            let mut line = String::new();
            reader.read_line(&mut line).unwrap();
            if line == "\r\n" || line.is_empty() {
                break;
            }
            if line.to_ascii_lowercase().starts_with("content-type:") {
                content_type = line;
            }
        }
        assert!(content_type.contains("text/event-stream"), "{content_type}");
        Self { reader }
    }

    /// The next event; `None` when the server closed the stream.
    pub fn next_event(&mut self) -> Option<Sse> {
        let (mut kind, mut data) = (None, String::new());
        loop {
            let mut line = String::new();
            if self.reader.read_line(&mut line).ok()? == 0 {
                return None;
            }
            let line = line.trim_end_matches(['\r', '\n']);
            if line.is_empty() {
                if let Some(kind) = kind.take() {
                    let data = serde_json::from_str(&data)
                        .unwrap_or_else(|e| panic!("{kind}: data is not JSON ({e}): {data}"));
                    return Some(Sse { kind, data });
                }
                continue;
            }
            if let Some(k) = line.strip_prefix("event: ") {
                kind = Some(k.to_owned());
            } else if let Some(d) = line.strip_prefix("data: ") {
                data.push_str(d);
            }
            // `retry:` and `: comment` lines need nothing.
        }
    }
}

/// A kinectd command serving the view, with the port its URL names.
pub struct Serving {
    pub child: Child,
    pub url: String,
    pub port: u16,
}

impl Serving {
    /// Starts `command` (which prints the view's URL on a line of stdout
    /// that contains `http://`) and waits for the URL.
    pub fn start(mut command: Command) -> Self {
        let mut child = command
            .env("KINECTD_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("kinectd starts");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(at) = line.find("http://") {
                    let url = line[at..].split_whitespace().next().unwrap().to_owned();
                    let _ = tx.send(url);
                }
            }
        });
        let url = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the URL is printed at start");
        let port = url
            .trim_start_matches("http://")
            .split('/')
            .next()
            .unwrap()
            .rsplit(':')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        Self { child, url, port }
    }

    /// Waits for the command to end, at most `limit`; its exit code.
    pub fn wait(mut self, limit: Duration) -> i32 {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.code().unwrap_or(-1);
            }
            if start.elapsed() > limit {
                panic!("the command did not end within {limit:?}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Serving {
    /// A test that failed leaves no server behind.
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `kinectd replay REC --out OUT --pace recorded --view ADDR [--config C]`.
fn replay_with_view(rec: &Path, out: &Path, addr: &str, config: Option<&Path>) -> Serving {
    let mut c = Command::new(env!("CARGO_BIN_EXE_kinectd"));
    c.arg("replay")
        .arg(rec)
        .arg("--out")
        .arg(out)
        .args(["--pace", "recorded", "--view", addr]);
    if let Some(config) = config {
        c.arg("--config").arg(config);
    }
    Serving::start(c)
}

fn valid_pose(data: &serde_json::Value) -> bool {
    let t: Vec<f64> = serde_json::from_value(data["t"].clone()).unwrap();
    let q: Vec<f64> = serde_json::from_value(data["q"].clone()).unwrap();
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    t.len() == 3 && q.len() == 4 && t.iter().all(|v| v.is_finite()) && (norm - 1.0).abs() < 1e-3
}

/// Each frame's tracking state as an event stream gave it (the snapshot's
/// path included).
fn frame_states(events: &[Sse]) -> std::collections::BTreeMap<usize, String> {
    let mut out = std::collections::BTreeMap::new();
    for e in events {
        let frames = match e.kind.as_str() {
            "path" => e.data["frames"].as_array().unwrap().clone(),
            "frame" => vec![e.data.clone()],
            _ => continue,
        };
        for f in frames {
            out.insert(
                f["index"].as_u64().unwrap() as usize,
                f["state"].as_str().unwrap().to_owned(),
            );
        }
    }
    out
}

/// Back at an earlier place after a cover (#29): the frame that
/// relocalised is `relocalised` in the event stream, the covered ones
/// `lost`, as report.json has them.
#[test]
fn the_frame_that_relocalised_says_so_in_the_event_stream() {
    let (rec, _) = super::revisiting_recording(8, &super::hostile::back_at_an_earlier_place());
    let out = tempfile::tempdir().unwrap();
    let serving = replay_with_view(rec.path(), &out.path().join("out"), "127.0.0.1:0", None);
    let mut stream = EventStream::open(serving.port, "");
    let mut events = Vec::new();
    while let Some(e) = stream.next_event() {
        let close = e.kind == "close";
        events.push(e);
        if close {
            break;
        }
    }
    assert_eq!(serving.wait(Duration::from_secs(120)), 0);
    let report = super::report_json(&out.path().join("out"));
    let relocalised: Vec<usize> = report["frames"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["relocalisation"]["kind"] == "relocalised")
        .map(|f| f["index"].as_u64().unwrap() as usize)
        .collect();
    assert!(!relocalised.is_empty());
    let states = frame_states(&events);
    let shown: Vec<usize> = states
        .iter()
        .filter(|(_, s)| *s == "relocalised")
        .map(|(k, _)| *k)
        .collect();
    assert_eq!(shown, relocalised);
    assert!((120..=164).all(|k| states.get(&k).map(String::as_str) == Some("lost")));
}

/// The frames an event stream gave, the snapshot's path included, in order.
fn frame_indices(events: &[Sse]) -> Vec<usize> {
    let mut out = Vec::new();
    for e in events {
        match e.kind.as_str() {
            "path" => out.extend(
                e.data["frames"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|f| f["index"].as_u64().unwrap() as usize),
            ),
            "frame" => out.push(e.data["index"].as_u64().unwrap() as usize),
            _ => {}
        }
    }
    out
}

const COVERED: std::ops::RangeInclusive<usize> = 24..=33;

/// The stream from the first frames to `close`: every registered frame in
/// order with a valid pose, keyframe points, pictures, the state turning
/// `lost` on the covered stretch and back, the adjusted poses, the end; and
/// a late joiner's snapshot.
#[test]
fn a_replay_s_event_stream_has_every_frame_in_order_and_a_late_joiner_gets_the_snapshot() {
    let rec = super::synthetic_recording(60, 8);
    super::cover(rec.path(), COVERED);
    let out = tempfile::tempdir().unwrap();
    let serving = replay_with_view(rec.path(), &out.path().join("out"), "127.0.0.1:0", None);
    assert!(
        serving.url.starts_with("http://127.0.0.1:"),
        "{}",
        serving.url
    );
    assert!(!serving.url.contains("token"), "loopback needs no token");
    let mut first = EventStream::open(serving.port, "");
    let mut events = Vec::new();
    let mut late: Option<Vec<Sse>> = None;
    while let Some(e) = first.next_event() {
        let kind = e.kind.clone();
        events.push(e);
        // A second client joins once 40 frames have gone by.
        if late.is_none() && frame_indices(&events).len() >= 40 {
            let mut joiner = EventStream::open(serving.port, "");
            let mut got = Vec::new();
            // Up to the first whole frame event after the path.
            while let Some(e) = joiner.next_event() {
                let k = e.kind.clone();
                got.push(e);
                if k == "frame" {
                    break;
                }
            }
            late = Some(got);
        }
        if kind == "close" {
            break;
        }
    }
    let out = out.path().join("out");
    assert_eq!(serving.wait(Duration::from_secs(120)), 0);
    let report = super::report_json(&out);
    let registered = report["totals"]["frames"].as_u64().unwrap() as usize;
    assert_eq!(report["totals"]["drops"]["registration_queue"], 0);
    // Every registered frame, in order, once.
    let indices = frame_indices(&events);
    assert_eq!(indices.len(), registered, "{indices:?}");
    assert!(indices.windows(2).all(|w| w[0] < w[1]), "{indices:?}");
    let frames: Vec<&Sse> = events.iter().filter(|e| e.kind == "frame").collect();
    assert!(frames.iter().all(|f| valid_pose(&f.data)));
    // Lost on the covered stretch, tracking again after it.
    let state = |k: usize| {
        frames
            .iter()
            .find(|f| f.data["index"] == k)
            .map(|f| f.data["state"].as_str().unwrap().to_owned())
    };
    let covered_states: Vec<Option<String>> = COVERED.map(state).collect();
    assert!(
        covered_states.iter().all(|s| s.as_deref() == Some("lost")),
        "{covered_states:?}"
    );
    let after: Vec<Option<String>> = (COVERED.end() + 3..60).map(state).collect();
    assert!(
        after
            .iter()
            .all(|s| matches!(s.as_deref(), Some("tracking" | "weak"))),
        "{after:?}"
    );
    assert_eq!(state(1).as_deref(), Some("tracking"));
    // Keyframe points: in front of the camera, within the map's range, coloured.
    let points: Vec<&Sse> = events.iter().filter(|e| e.kind == "points").collect();
    assert!(points.len() >= 2, "{} keyframes", points.len());
    for p in &points {
        assert!(valid_pose(&p.data));
        let xyz = p.data["xyz_mm"].as_array().unwrap();
        let rgb = p.data["rgb"].as_array().unwrap();
        assert!(xyz.len() >= 300 && xyz.len() == rgb.len(), "{}", xyz.len());
        assert!(xyz
            .chunks(3)
            .all(|c| (400..=4500).contains(&c[2].as_i64().unwrap())));
    }
    // Both small pictures, as PNGs.
    for kind in ["colour", "depth"] {
        let picture = events
            .iter()
            .find(|e| e.kind == "image" && e.data["kind"] == kind)
            .unwrap_or_else(|| panic!("no {kind} picture"));
        let png = base64::engine::general_purpose::STANDARD
            .decode(picture.data["png"].as_str().unwrap())
            .unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
    // The adjusted poses of every frame trajectory.tum holds, then the end.
    let adjusted = events
        .iter()
        .find(|e| e.kind == "adjusted")
        .expect("adjusted");
    assert_eq!(
        adjusted.data["poses"].as_array().unwrap().len(),
        super::poses(&out.join("trajectory.tum"))
    );
    let end = events.iter().find(|e| e.kind == "end").expect("end");
    assert_eq!(end.data["frames"].as_u64().unwrap() as usize, registered);
    assert_eq!(end.data["ending"], "end_of_input");
    assert_eq!(end.data["error"], serde_json::Value::Null);
    let first = events.iter().find(|e| e.kind != "status").unwrap();
    assert_eq!(first.kind, "begin", "the session's first event");
    assert!(events
        .iter()
        .any(|e| e.kind == "status" && e.data["session"] == "out"));
    assert_eq!(events.last().unwrap().kind, "close");
    // The late joiner: the session's begin, its keyframes' points, then the
    // path so far; nothing of the frames missing.
    let late = late.expect("a late joiner");
    assert_eq!(late[0].kind, "begin");
    let at_path = late
        .iter()
        .position(|e| e.kind == "path")
        .expect("the path");
    assert!(at_path >= 2, "points in the snapshot");
    assert!(late[1..at_path].iter().all(|e| e.kind == "points"));
    let seen = frame_indices(&late);
    assert!(seen.len() >= 40, "{}", seen.len());
    assert_eq!(seen[..], indices[..seen.len()], "each frame once, in order");
}

/// A raw request and the status line of its answer.
fn status_of(port: u16, request: &[u8]) -> String {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request).unwrap();
    let mut answer = Vec::new();
    let _ = s.read_to_end(&mut answer);
    String::from_utf8_lossy(&answer)
        .lines()
        .next()
        .unwrap_or("")
        .to_owned()
}

/// An address that is not loopback needs the printed token (401 without,
/// 403 wrong); malformed requests are refused; slow clients that never read
/// and idle connections that never send hold nothing back: the replay
/// drops no frame and a reading client still gets every frame.
#[test]
fn the_token_guards_other_addresses_and_slow_or_malformed_clients_never_stall_the_session() {
    let rec = super::synthetic_recording(45, 3);
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("kinectd.toml");
    std::fs::write(
        &config,
        "[view]\nmax_clients = 8\nwrite_timeout_s = 0.5\n[pipeline]\nview_image_interval_s = 0.05\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    // Listens on every address; reached here through loopback only.
    let serving = replay_with_view(rec.path(), &out, "0.0.0.0:0", Some(&config));
    let token = serving
        .url
        .split("token=")
        .nth(1)
        .expect("a token in the URL")
        .to_owned();
    assert_eq!(token.len(), 32);
    let port = serving.port;
    let get = |target: &str| {
        status_of(
            port,
            format!("GET {target} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes(),
        )
    };
    // Clients that never read: their socket buffers fill, they are dropped.
    let slow: Vec<TcpStream> = (0..2)
        .map(|_| {
            let s = TcpStream::connect(("127.0.0.1", port)).unwrap();
            nix::sys::socket::setsockopt(&s, nix::sys::socket::sockopt::RcvBuf, &4096).unwrap();
            (&s).write_all(format!("GET /events?token={token} HTTP/1.1\r\n\r\n").as_bytes())
                .unwrap();
            s
        })
        .collect();
    let mut reading = EventStream::open(port, &format!("?token={token}"));
    assert!(get("/").starts_with("HTTP/1.1 401"), "{}", get("/"));
    assert!(get("/events").starts_with("HTTP/1.1 401"));
    assert!(get("/?token=0123456789abcdef0123456789abcdef").starts_with("HTTP/1.1 403"));
    assert!(get(&format!("/?token={token}")).starts_with("HTTP/1.1 200"));
    assert!(get(&format!("/nothing?token={token}")).starts_with("HTTP/1.1 404"));
    for (bad, code) in [
        (&b"BREW / HTTP/1.1\r\n\r\n"[..], "405"),
        (b"GET /\r\n\r\n", "400"),
        (
            b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03\r\n\r\n",
            "400",
        ),
        (&[b'A'; 10_000][..], "431"),
    ] {
        let answer = status_of(port, bad);
        assert!(
            answer.contains(code),
            "{:?}: {answer}",
            String::from_utf8_lossy(&bad[..12.min(bad.len())])
        );
    }
    // Connections that send nothing: past max_clients, the next is refused.
    let idle: Vec<TcpStream> = (0..8)
        .map(|_| TcpStream::connect(("127.0.0.1", port)).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    assert!(get(&format!("/?token={token}")).starts_with("HTTP/1.1 503"));
    drop(idle);
    let mut frames = 0;
    while let Some(e) = reading.next_event() {
        if e.kind == "close" {
            break;
        }
        frames += frame_indices(std::slice::from_ref(&e)).len();
    }
    assert_eq!(serving.wait(Duration::from_secs(120)), 0);
    let report = super::report_json(&out);
    assert_eq!(report["totals"]["drops"]["registration_queue"], 0);
    assert_eq!(
        report["totals"]["frames"].as_u64().unwrap() as usize,
        frames
    );
    assert_eq!(frames, 45);
    drop(slow);
}

/// What the page shows once its session has ended.
fn watch_in_browser(
    browser: &super::browser::Browser,
    serving: Serving,
    shot: &str,
) -> (serde_json::Value, i32) {
    browser.open(&serving.url);
    let origin = serving.url.split('/').take(3).collect::<Vec<_>>().join("/");
    let start = Instant::now();
    let mut mid_shot = false;
    let state = loop {
        let v = browser
            .eval("return window.kinectdView ? Object.assign({}, window.kinectdView) : null;");
        if !mid_shot && v["frames"].as_u64().unwrap_or(0) >= 25 {
            // Mid-session: the map growing, the banner, the sparklines.
            let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{shot}-live.png"));
            std::fs::write(&path, browser.screenshot()).unwrap();
            mid_shot = true;
        }
        if v["closed"] == true {
            break v;
        }
        assert!(
            start.elapsed() < Duration::from_secs(180),
            "the page never saw the session end: {v}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let code = serving.wait(Duration::from_secs(60));
    // Drawn: pixels other than the background, after the last frame.
    std::thread::sleep(Duration::from_millis(300));
    let drawn = browser.eval("return window.kinectdView.drawnPixels();");
    let resources = browser.eval(
        "return performance.getEntriesByType('resource').map(e => e.name).concat([location.href]);",
    );
    for r in resources.as_array().unwrap() {
        assert!(
            r.as_str().unwrap().starts_with(&origin),
            "fetched outside the server: {r}"
        );
    }
    let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{shot}-end.png"));
    std::fs::write(&path, browser.screenshot()).unwrap();
    let severe = browser.severe_console_entries();
    assert!(severe.is_empty(), "console errors: {severe:?}");
    let mut state = state;
    state["drawn_pixels"] = drawn;
    (state, code)
}

fn assert_page_saw(state: &serde_json::Value, out: &Path) {
    let report = super::report_json(out);
    assert_eq!(state["webgl"], true, "{state}");
    assert_eq!(state["frames"], report["totals"]["frames"], "{state}");
    assert!(state["keyframes"].as_u64().unwrap() >= 2, "{state}");
    assert!(state["draws"].as_u64().unwrap() > 0, "{state}");
    assert_eq!(state["adjusted"], true, "{state}");
    assert!(state["drawn_pixels"].as_u64().unwrap() > 5_000, "{state}");
}

/// The page in headless Chromium (software WebGL) against `replay --view`
/// and a fakenect `capture --view`: no SEVERE console entry, nothing
/// fetched outside the server, the canvas drawn, and the frame count
/// reaching the registered frames. Screenshots in `$CARGO_TARGET_TMPDIR`
/// (`view-replay-live.png` is README's).
#[test]
fn the_page_draws_a_replay_and_a_fakenect_capture_in_headless_chromium() {
    let browser = super::browser::Browser::start(1280, 800);
    let rec = super::synthetic_recording(60, 8);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("replay");
    let serving = replay_with_view(rec.path(), &out, "127.0.0.1:0", None);
    let (state, code) = watch_in_browser(&browser, serving, "view-replay");
    assert_eq!(code, 0);
    assert_page_saw(&state, &out);
    // The same page against the live driver, under fakenect.
    let fakenect = ["/usr/bin/fakenect", "/usr/local/bin/fakenect"]
        .into_iter()
        .find(|p| Path::new(p).is_file())
        .expect("fakenect is installed (libfreenect-bin)");
    let config = dir.path().join("kinectd.toml");
    std::fs::write(&config, "[acquisition]\ntarget_fps = 30.0\n").unwrap();
    let captured: PathBuf = dir.path().join("capture");
    let mut c = Command::new(fakenect);
    c.arg(rec.path())
        .arg(env!("CARGO_BIN_EXE_kinectd"))
        .arg("capture")
        .arg("--out")
        .arg(&captured)
        .arg("--config")
        .arg(&config)
        .args(["--view", "127.0.0.1:0"]);
    let serving = Serving::start(c);
    let (state, code) = watch_in_browser(&browser, serving, "view-capture");
    // fakenect's end of the recording reads as a lost device: exit 75.
    assert_eq!(code, 75, "{state}");
    // Every frame the live registration took, drops or not: whether a
    // browser on the same cores costs drops is measured on a quiet machine
    // (benches/live_view_cpu.py), not asserted beside the other tests.
    assert_page_saw(&state, &captured);
}

/// A `--view` or `--listen` address that is not one is a usage error; one
/// that is taken is unavailable; either way nothing is written.
#[test]
fn a_bad_or_taken_view_address_is_refused_before_anything_runs() {
    let rec = super::synthetic_recording(5, 3);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let replay = |addr: &str| {
        super::kinectd(&[
            "replay",
            rec.path().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--view",
            addr,
        ])
    };
    let o = replay("kitchen:80");
    assert_eq!(o.status.code(), Some(64), "{}", super::stderr(&o));
    assert!(
        super::stderr(&o).contains("IP:PORT"),
        "{}",
        super::stderr(&o)
    );
    let o = super::kinectd(&["view", "--listen", "8077"]);
    assert_eq!(o.status.code(), Some(64), "{}", super::stderr(&o));
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let o = replay(&addr);
    assert_eq!(o.status.code(), Some(69), "{}", super::stderr(&o));
    assert!(super::stderr(&o).contains(&addr), "{}", super::stderr(&o));
    assert!(!out.exists(), "nothing written");
}
