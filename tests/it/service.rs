//! `kinectd run` with libfreenect's `fakenect` standing in for the sensor:
//! the control socket, sessions on command, the end of the recording seen
//! as an unplug, SIGTERM in the middle of a session, and the systemd notify
//! protocol. Socket and storage live in a temporary directory.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixDatagram, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use serde_json::Value;

use super::{kinectd, poses, stderr};

/// Frames of the recording fakenect plays (30 Hz: 6 s).
const FRAMES: usize = 180;

fn recording() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| super::synthetic_recording(FRAMES, 5))
        .path()
}

/// The directory of fakenect's libfreenect, read from the `fakenect` script
/// (what it puts on LD_LIBRARY_PATH), so the service's own pid is the one
/// signalled.
fn fakenect_library() -> String {
    let script = ["/usr/bin/fakenect", "/usr/local/bin/fakenect"]
        .into_iter()
        .find_map(|p| std::fs::read_to_string(p).ok())
        .unwrap_or_else(|| {
            panic!("fakenect is not installed: sudo apt-get install libfreenect-bin (the README's first command does)")
        });
    script
        .lines()
        .filter(|l| l.contains("LD_LIBRARY_PATH=") && !l.contains("DYLD"))
        .find_map(|l| {
            let start = l.find('"')? + 1;
            let end = l[start..].find(':')? + start;
            Some(l[start..end].to_owned())
        })
        .expect("the fakenect script sets LD_LIBRARY_PATH")
}

struct Service {
    child: Child,
    socket: PathBuf,
    config: PathBuf,
    storage: PathBuf,
    log: PathBuf,
    notes: Arc<Mutex<Vec<String>>>,
    /// The socket, storage and config; taken by [`Service::kill_keeping_dir`].
    dir: Option<tempfile::TempDir>,
}

impl Service {
    /// The config file's text with these settings.
    fn config_text(socket: &Path, storage: &Path, auto_start: bool, min_free_mb: u64) -> String {
        format!(
            "[service]\nsocket = {:?}\nstop_grace_s = 120.0\nauto_start = {auto_start}\n\
             [storage]\ndir = {:?}\nmin_free_mb = {min_free_mb}\n",
            socket.display().to_string(),
            storage.display().to_string()
        )
    }

    /// Rewrites the config and sends SIGHUP.
    fn reload(&self, auto_start: bool, min_free_mb: u64) {
        let text = Self::config_text(&self.socket, &self.storage, auto_start, min_free_mb);
        std::fs::write(&self.config, text).unwrap();
        self.signal(nix::sys::signal::Signal::SIGHUP);
    }

    fn start(auto_start: bool) -> Self {
        Self::start_in(tempfile::tempdir().unwrap(), auto_start)
    }

    /// Starts the service on `dir`'s config and storage (written afresh).
    fn start_in(dir: tempfile::TempDir, auto_start: bool) -> Self {
        let socket = dir.path().join("control.sock");
        let storage = dir.path().join("sessions");
        let config = dir.path().join("kinectd.toml");
        std::fs::write(&config, Self::config_text(&socket, &storage, auto_start, 1)).unwrap();
        // The service manager's end of the notify protocol.
        let notify_path = dir.path().join("notify.sock");
        // A service started again on the same directory binds it afresh.
        let _ = std::fs::remove_file(&notify_path);
        let notify = UnixDatagram::bind(&notify_path).unwrap();
        let notes = Arc::new(Mutex::new(Vec::new()));
        {
            let notes = Arc::clone(&notes);
            std::thread::spawn(move || {
                let mut buf = vec![0u8; 4096];
                while let Ok(n) = notify.recv(&mut buf) {
                    let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                    notes
                        .lock()
                        .unwrap()
                        .extend(text.lines().map(str::to_owned));
                }
            });
        }
        let log = dir.path().join(format!(
            "service-{}.log",
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos()
        ));
        let child = Command::new(env!("CARGO_BIN_EXE_kinectd"))
            .args(["run", "--config", config.to_str().unwrap()])
            .env("FAKENECT_PATH", recording())
            .env("LD_LIBRARY_PATH", fakenect_library())
            .env("NOTIFY_SOCKET", &notify_path)
            .env("KINECTD_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("kinectd run starts");
        let service = Self {
            child,
            socket,
            config,
            storage,
            log,
            notes,
            dir: Some(dir),
        };
        service.wait_for("the service answers", Duration::from_secs(30), |s| {
            s.try_request("{\"cmd\":\"status\"}").is_some()
        });
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&service.socket)
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o660, "socket mode {mode:o}");
        unix_sockets_only(service.child.id());
        service
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn try_request(&self, line: &str) -> Option<Value> {
        let mut stream = UnixStream::connect(&self.socket).ok()?;
        stream
            .set_read_timeout(Some(Duration::from_secs(30)))
            .unwrap();
        // A write may fail after the service has answered: it refuses an
        // oversized request after reading its first 64 KiB and closes, and
        // the rest of the request then meets a closed socket (EPIPE). Its
        // reply is still there to read.
        let _ = stream
            .write_all(line.as_bytes())
            .and_then(|()| stream.write_all(b"\n"));
        let mut reply = String::new();
        BufReader::new(&stream).read_line(&mut reply).ok()?;
        serde_json::from_str(&reply).ok()
    }

    fn request(&self, line: &str) -> Value {
        self.try_request(line)
            .unwrap_or_else(|| panic!("no reply to {line}; log:\n{}", self.log()))
    }

    fn status(&self) -> Value {
        self.request("{\"cmd\":\"status\"}")
    }

    fn wait_for(&self, what: &str, timeout: Duration, mut done: impl FnMut(&Self) -> bool) {
        let t = Instant::now();
        while !done(self) {
            assert!(
                t.elapsed() < timeout,
                "timed out waiting for {what}; log:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn wait_for_state(&self, state: &str, timeout: Duration) {
        self.wait_for(&format!("state {state}"), timeout, |s| {
            s.status()["state"] == state
        });
    }

    fn sessions(&self) -> Vec<Value> {
        self.request("{\"cmd\":\"sessions\"}")["sessions"]
            .as_array()
            .cloned()
            .unwrap_or_default()
    }

    fn signal(&self, signal: nix::sys::signal::Signal) {
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.child.id() as i32), signal).unwrap();
    }

    /// SIGKILLs the service (a crash, or the power cut for what the
    /// process held) and gives back its directory.
    fn kill_keeping_dir(mut self) -> tempfile::TempDir {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
        self.dir.take().unwrap()
    }

    fn session_state(&self, path: &Path) -> Option<String> {
        self.sessions()
            .iter()
            .find(|e| e["path"].as_str() == path.to_str())
            .and_then(|e| e["state"].as_str().map(str::to_owned))
    }

    fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let t = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            assert!(
                t.elapsed() < timeout,
                "the service did not exit; log:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Every socket the process `pid` holds is a Unix socket (or libusb's
/// netlink one): none is in the kernel's TCP or UDP tables (no listener, no
/// connection). The fd list and the tables are read at different moments:
/// a socket closed in between (a client's connection just served) is in
/// the first and not the others, so a stray is looked at again.
fn unix_sockets_only(pid: u32) {
    let table = |name: &str, column: usize| -> Vec<String> {
        std::fs::read_to_string(format!("/proc/{pid}/net/{name}"))
            .unwrap_or_default()
            .lines()
            .skip(1)
            .filter_map(|l| l.split_whitespace().nth(column).map(str::to_owned))
            .collect()
    };
    let mut strays = Vec::new();
    for _ in 0..20 {
        let inodes: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
            .unwrap()
            .filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
            .filter_map(|l| {
                let l = l.to_string_lossy().into_owned();
                Some(l.strip_prefix("socket:[")?.strip_suffix(']')?.to_owned())
            })
            .collect();
        assert!(!inodes.is_empty(), "the service holds its control socket");
        for name in ["tcp", "tcp6", "udp", "udp6"] {
            let inet = table(name, 9);
            assert!(
                !inodes.iter().any(|i| inet.contains(i)),
                "the service holds a {name} socket"
            );
        }
        // libusb's hotplug monitor (under libfreenect) may hold a netlink
        // socket: a kernel channel, not a network one.
        let (unix, netlink) = (table("unix", 6), table("netlink", 9));
        strays = inodes
            .into_iter()
            .filter(|i| !unix.contains(i) && !netlink.contains(i))
            .collect();
        if strays.is_empty() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("sockets of the service in no Unix or netlink table: {strays:?}");
}

/// Frames listed in a session's INDEX.txt (each a depth or an RGB image).
fn listed_frames(session: &Path) -> usize {
    std::fs::read_to_string(session.join("INDEX.txt"))
        .unwrap()
        .lines()
        .filter(|l| l.starts_with("d-"))
        .count()
}

#[test]
fn sessions_on_command_bad_requests_refused_and_the_unplug_seen() {
    let service = Service::start(false);
    service.wait_for_state("idle", Duration::from_secs(30));

    // Bad requests get an error reply; the service keeps serving.
    for bad in [
        "hello",
        "{\"cmd\":\"reboot\"}",
        "{\"cmd\":\"start\",\"label\":\"../escape\"}",
        "{\"cmd\":\"start\",\"video\":\"both\"}",
        // Continue in a map: a session's name, and one that is there.
        "{\"cmd\":\"start\",\"continue\":\"../elsewhere\"}",
        "{\"cmd\":\"start\",\"continue\":\"no-such-session\"}",
        "{\"cmd\":\"stop\",\"now\":true}",
    ] {
        let reply = service.request(bad);
        assert_eq!(reply["ok"], false, "{bad}: {reply}");
        assert!(reply["error"].as_str().is_some_and(|e| !e.is_empty()));
    }
    let oversized = "x".repeat(70 * 1024);
    let reply = service.request(&oversized);
    assert_eq!(reply["ok"], false);
    assert!(
        reply["error"].as_str().unwrap().contains("longer than"),
        "{reply}"
    );
    // Many clients at once.
    let replies: Vec<Value> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..8).map(|_| scope.spawn(|| service.status())).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(replies
        .iter()
        .all(|r| r["ok"] == true && r["state"] == "idle"));
    assert!(!service.storage.join("escape").exists());

    // The first session: start, status while recording, stop.
    let started = service.request("{\"cmd\":\"start\",\"label\":\"first\"}");
    assert_eq!(started["ok"], true, "{started}");
    let first = PathBuf::from(started["session"].as_str().unwrap());
    assert!(first.starts_with(&service.storage), "{first:?}");
    assert!(first
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .ends_with("-first"));
    let again = service.request("{\"cmd\":\"start\"}");
    assert_eq!(again["ok"], false, "one session at a time: {again}");
    service.wait_for("frames recorded", Duration::from_secs(30), |s| {
        let st = s.status();
        st["state"] == "recording" && st["frames_recorded"].as_u64().unwrap_or(0) >= 10
    });
    let st = service.status();
    assert_eq!(st["session"], first.display().to_string());
    assert!(st["fps_in"].as_f64().unwrap() > 0.0, "{st}");
    assert!(st["disk_free_mb"].as_u64().is_some(), "{st}");
    let stopped = service.request("{\"cmd\":\"stop\"}");
    assert_eq!(stopped["ok"], true, "{stopped}");
    service.wait_for_state("idle", Duration::from_secs(30));

    // The second session runs to the end of the recording: an unplug.
    let started = service.request("{\"cmd\":\"start\"}");
    assert_eq!(started["ok"], true, "{started}");
    let second = PathBuf::from(started["session"].as_str().unwrap());
    service.wait_for_state("waiting_for_device", Duration::from_secs(60));
    let st = service.status();
    assert!(
        st["last_error"].as_str().unwrap().contains("was lost"),
        "{st}"
    );

    // Both sessions are adjusted in the background, and complete.
    service.wait_for("both sessions done", Duration::from_secs(240), |s| {
        let list = s.sessions();
        list.len() == 2 && list.iter().all(|e| e["state"] == "done")
    });
    // Listed by folder name, which for two sessions started within the same
    // second is not their order: find each by its path.
    let listed = service.sessions();
    for session in [&first, &second] {
        let entry = listed
            .iter()
            .find(|e| e["path"] == session.display().to_string())
            .unwrap_or_else(|| panic!("{session:?} not in {listed:?}"));
        let frames = entry["frames"].as_u64().unwrap() as usize;
        assert!(frames > 0);
        assert_eq!(listed_frames(session), frames, "{session:?}");
        assert_eq!(
            poses(&session.join("trajectory.tum")),
            frames,
            "{session:?}"
        );
        for output in [
            "trajectory.tum",
            "odometry.tum",
            "map.ply",
            "graph.g2o",
            "report.json",
        ] {
            assert!(
                entry["outputs"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|o| o == output),
                "{entry}"
            );
        }
    }
    // The clients read the same socket.
    let socket = service.socket.to_str().unwrap();
    let out = kinectd(&["sessions", "--socket", socket]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains(first.to_str().unwrap()) && text.contains("Done"),
        "{text}"
    );
    let out = kinectd(&["status", "--socket", socket, "--json"]);
    let reply: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(reply["ok"], true);
    let out = kinectd(&["stop", "--socket", socket]);
    assert_eq!(out.status.code(), Some(1), "no session to stop");
    assert!(
        stderr(&out).contains("no session is recording"),
        "{}",
        stderr(&out)
    );
    // The journal sink: status lines with the session and counts as fields.
    let log = service.log();
    assert!(
        log.contains("frames_recorded=") && log.contains(&format!("session={}", second.display())),
        "{log}"
    );
    // The log carries no colour codes into a file.
    assert!(!service.log().contains('\u{1b}'), "ANSI codes in the log");
}

#[test]
fn auto_start_low_disk_reload_and_sigterm_each_end_a_session_cleanly() {
    let mut service = Service::start(true);
    // auto_start: a session begins as soon as the Kinect is seen.
    service.wait_for(
        "a session started by itself",
        Duration::from_secs(30),
        |s| {
            let st = s.status();
            st["state"] == "recording" && st["frames_recorded"].as_u64().unwrap_or(0) >= 15
        },
    );
    let first = PathBuf::from(service.status()["session"].as_str().unwrap());

    // Free space under storage.min_free_mb (raised by SIGHUP) stops it,
    // naming the folder, and no session starts.
    service.reload(true, 1_000_000_000_000);
    service.wait_for_state("idle", Duration::from_secs(30));
    let st = service.status();
    let error = st["last_error"].as_str().unwrap_or_default();
    let storage = service.storage.display().to_string();
    assert!(
        error.contains(&storage) && error.contains("min_free_mb"),
        "{st}"
    );
    let refused = service.request("{\"cmd\":\"start\"}");
    assert_eq!(refused["ok"], false, "{refused}");
    assert!(
        refused["error"].as_str().unwrap().contains(&storage),
        "{refused}"
    );
    let manifest = std::fs::read_to_string(first.join("session.toml")).unwrap();
    assert!(manifest.contains("complete = true"), "{manifest}");

    // Back to normal; SIGTERM in the middle of the next session.
    service.reload(true, 1);
    std::thread::sleep(Duration::from_millis(500));
    let started = service.request("{\"cmd\":\"start\",\"label\":\"term\"}");
    assert_eq!(started["ok"], true, "{started}");
    let session = PathBuf::from(started["session"].as_str().unwrap());
    service.wait_for("frames recorded", Duration::from_secs(30), |s| {
        let st = s.status();
        st["session"].as_str() == session.to_str()
            && st["frames_recorded"].as_u64().unwrap_or(0) >= 20
    });
    service.signal(nix::sys::signal::Signal::SIGTERM);
    let status = service.wait_exit(Duration::from_secs(180));
    assert!(status.success(), "{status:?}; log:\n{}", service.log());
    assert!(!service.socket.exists(), "the socket is removed");

    // Both sessions are complete: manifest, every listed frame, the outputs.
    for dir in [&first, &session] {
        let manifest = std::fs::read_to_string(dir.join("session.toml")).unwrap();
        assert!(manifest.contains("complete = true"), "{manifest}");
        let frames = listed_frames(dir);
        assert!(frames >= 15, "{frames}");
        assert_eq!(poses(&dir.join("trajectory.tum")), frames, "{dir:?}");
        assert!(dir.join("report.json").is_file(), "{dir:?}");
    }
    // And the one SIGTERM ended replays.
    let frames = listed_frames(&session);
    let out_dir = tempfile::tempdir().unwrap();
    let out = kinectd(&[
        "replay",
        session.to_str().unwrap(),
        "--out",
        out_dir.path().to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(poses(&out_dir.path().join("odometry.tum")), frames);

    let notes = service.notes.lock().unwrap().clone();
    let position = |prefix: &str| notes.iter().position(|n| n.starts_with(prefix));
    let ready = position("READY=1").unwrap_or_else(|| panic!("no READY=1 in {notes:?}"));
    let stopping = position("STOPPING=1").unwrap_or_else(|| panic!("no STOPPING=1 in {notes:?}"));
    assert!(ready < stopping, "{notes:?}");
    assert!(
        notes.iter().any(|n| n.starts_with("STATUS=recording")),
        "{notes:?}"
    );
}

#[test]
fn the_systemd_unit_verifies() {
    let analyze = ["/usr/bin/systemd-analyze", "/bin/systemd-analyze"]
        .into_iter()
        .find(|p| Path::new(p).is_file())
        .unwrap_or_else(|| {
            panic!("systemd-analyze is not installed: sudo apt-get install systemd (the README's first command does)")
        });
    let unit = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/kinectd.service"),
    )
    .unwrap();
    for key in [
        "Type=notify",
        "WatchdogSec=",
        "User=kinectd",
        "SupplementaryGroups=kinect",
        "StateDirectory=kinectd",
        "RuntimeDirectory=kinectd",
        "ProtectSystem=strict",
        "NoNewPrivileges=yes",
        "PrivateTmp=yes",
        "DeviceAllow=char-usb_device rw",
    ] {
        assert!(unit.contains(key), "the unit lacks {key}");
    }
    // verify checks that ExecStart exists: point it at the binary under test.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("kinectd.service");
    std::fs::write(
        &path,
        unit.replace("/usr/local/bin/kinectd", env!("CARGO_BIN_EXE_kinectd")),
    )
    .unwrap();
    let out = Command::new(analyze)
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && !text.contains("kinectd.service"),
        "{text}"
    );
}

#[test]
fn the_sessions_an_earlier_run_left_unfinished_are_finished_at_the_next_start() {
    let service = Service::start(false);
    service.wait_for_state("idle", Duration::from_secs(30));
    let start = |label: &str| {
        let r = service.request(&format!("{{\"cmd\":\"start\",\"label\":\"{label}\"}}"));
        assert_eq!(r["ok"], true, "{r}");
        PathBuf::from(r["session"].as_str().unwrap())
    };
    let recording = |path: &Path, frames: u64| {
        service.wait_for("frames recorded", Duration::from_secs(30), |s| {
            let st = s.status();
            st["session"].as_str() == path.to_str()
                && st["frames_recorded"].as_u64().unwrap_or(0) >= frames
        });
    };
    // One session recorded whole; the crash then takes its post-session
    // outputs (as if it came while they were being written).
    let whole = start("whole");
    recording(&whole, 20);
    assert_eq!(service.request("{\"cmd\":\"stop\"}")["ok"], true);
    service.wait_for("the first session done", Duration::from_secs(120), |s| {
        s.session_state(&whole).as_deref() == Some("done")
    });
    // One killed while it records.
    let killed = start("killed");
    recording(&killed, 40);
    let dir = service.kill_keeping_dir();
    for f in ["trajectory.tum", "map.ply", "report.json", "report.html"] {
        std::fs::remove_file(whole.join(f)).unwrap();
    }
    let manifest = std::fs::read_to_string(killed.join("session.toml")).unwrap();
    assert!(manifest.contains("complete = false"), "{manifest}");
    assert!(killed.join("report.frames.jsonl").is_file());
    let live_poses = poses(&killed.join("odometry.tum"));
    assert!(live_poses > 0);

    // The next start finishes both by itself, and lists them as it goes.
    let service = Service::start_in(dir, false);
    let states = |s: &Service| (s.session_state(&whole), s.session_state(&killed));
    let (a, b) = states(&service);
    assert!(
        [&a, &b]
            .iter()
            .all(|s| matches!(s.as_deref(), Some("adjusting" | "done" | "recovered"))),
        "{a:?} {b:?}"
    );
    service.wait_for("both sessions finished", Duration::from_secs(240), |s| {
        states(s) == (Some("done".into()), Some("recovered".into()))
    });
    assert!(
        service.log().contains("left unfinished"),
        "{}",
        service.log()
    );
    for dir in [&whole, &killed] {
        let frames = listed_frames(dir);
        assert!(frames >= 20, "{dir:?}: {frames}");
        assert_eq!(poses(&dir.join("trajectory.tum")), frames, "{dir:?}");
        assert!(dir.join("map.ply").is_file() && dir.join("report.html").is_file());
        assert!(!dir.join("report.frames.jsonl").exists(), "{dir:?}");
    }
    let manifest: toml::Value =
        toml::from_str(&std::fs::read_to_string(killed.join("session.toml")).unwrap()).unwrap();
    assert_eq!(manifest["complete"].as_bool(), Some(false), "{manifest}");
    assert_eq!(
        manifest["recovered"]["frames"].as_integer(),
        Some(listed_frames(&killed) as i64),
        "{manifest}"
    );
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(killed.join("report.json")).unwrap())
            .unwrap();
    assert_eq!(
        report["ending"]["kind"], "interrupted",
        "{}",
        report["ending"]
    );
    // The per-frame lines the killed process had logged are in its report.
    // (one per live pose; the kill may fall between a pose and its line).
    let lines = report["frames"].as_array().map_or(0, Vec::len);
    assert!(
        lines <= live_poses && lines + 1 >= live_poses,
        "{lines} lines for {live_poses} live poses"
    );
    let whole_manifest = std::fs::read_to_string(whole.join("session.toml")).unwrap();
    assert!(
        whole_manifest.contains("complete = true") && !whole_manifest.contains("[recovered]"),
        "{whole_manifest}"
    );
}

/// `kinectd view` serves the service's sessions, read through the control
/// socket's `watch`: the service's status with its device, a session's
/// frames from its start, its adjusted poses and its end; the service
/// itself still holds only Unix sockets; and when the service goes away
/// and comes back, the view says so and follows it again.
#[test]
fn kinectd_view_follows_the_service_s_sessions_through_watch_and_across_a_restart() {
    use super::view::{EventStream, Serving};
    let service = Service::start(false);
    service.wait_for_state("idle", Duration::from_secs(30));
    let mut view = Command::new(env!("CARGO_BIN_EXE_kinectd"));
    view.arg("view")
        .arg("--socket")
        .arg(&service.socket)
        .args(["--listen", "127.0.0.1:0"]);
    let serving = Serving::start(view);
    let mut events = EventStream::open(serving.port, "");
    let mut until = |what: &str, done: &mut dyn FnMut(&super::view::Sse) -> bool| {
        let t = Instant::now();
        loop {
            let e = events
                .next_event()
                .unwrap_or_else(|| panic!("the stream ended before {what}"));
            if done(&e) {
                return e;
            }
            assert!(t.elapsed() < Duration::from_secs(120), "no {what}");
        }
    };
    let idle = until("the idle status", &mut |e| {
        e.kind == "status" && e.data["state"] == "idle"
    });
    assert!(idle.data["disk_free_mb"].is_u64(), "{:?}", idle.data);
    let started = service.request("{\"cmd\":\"start\",\"label\":\"watched\"}");
    assert_eq!(started["ok"], true, "{started}");
    let begin = until("the session's begin", &mut |e| e.kind == "begin");
    assert!(
        begin.data["session"]
            .as_str()
            .unwrap()
            .ends_with("-watched"),
        "{:?}",
        begin.data
    );
    assert_eq!(begin.data["live"], true);
    let recording = until("the recording status", &mut |e| {
        e.kind == "status" && e.data["state"] == "recording"
    });
    assert!(recording.data["device"].is_string(), "{:?}", recording.data);
    assert!(recording.data["session"]
        .as_str()
        .is_some_and(|s| s.ends_with("-watched")));
    let mut frames = Vec::new();
    until("20 frames", &mut |e| {
        if e.kind == "frame" {
            frames.push(e.data["index"].as_u64().unwrap());
        }
        frames.len() >= 20
    });
    assert!(frames.windows(2).all(|w| w[0] < w[1]), "{frames:?}");
    unix_sockets_only(service.child.id());
    let stopped = service.request("{\"cmd\":\"stop\"}");
    assert_eq!(stopped["ok"], true, "{stopped}");
    let mut adjusted = false;
    let end = until("the end", &mut |e| {
        adjusted |= e.kind == "adjusted";
        e.kind == "end"
    });
    assert!(adjusted, "the adjusted poses before the end");
    assert_eq!(end.data["error"], Value::Null, "{:?}", end.data);
    // The service goes away: the view says so; it comes back: followed again.
    let dir = service.kill_keeping_dir();
    until("unreachable", &mut |e| {
        e.kind == "status" && e.data["state"] == "unreachable"
    });
    let service = Service::start_in(dir, false);
    until("the idle status again", &mut |e| {
        e.kind == "status" && e.data["state"] == "idle"
    });
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(serving.child.id() as i32),
        nix::sys::signal::Signal::SIGINT,
    )
    .unwrap();
    assert_eq!(serving.wait(Duration::from_secs(30)), 0);
    drop(service);
}
