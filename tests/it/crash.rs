//! Nothing recorded is lost: a capture killed with SIGKILL at random
//! instants, and a capture whose disk fills, under libfreenect's fakenect.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use super::{kinectd, poses, stderr, stdout};

/// Frames in the recording fakenect replays (30 Hz: one second).
const FRAMES: usize = 30;

fn fakenect() -> &'static str {
    ["/usr/bin/fakenect", "/usr/local/bin/fakenect"]
        .into_iter()
        .find(|p| Path::new(p).is_file())
        .expect("fakenect is not installed: the README's first command installs libfreenect-bin")
}

fn recording() -> &'static Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| super::synthetic_recording(FRAMES, 5))
        .path()
}

/// Every frame at the sensor's rate, a light post-session stage (the
/// point here is what is on disk, not the map's detail).
const CONFIG: &str = "[acquisition]\ntarget_fps = 30.0\nlost_after_s = 0.5\n\
                      [adjust.loop_closure]\nenabled = false\n[map]\nstride_px = 8\n";

fn config(dir: &Path, extra: &str) -> PathBuf {
    let p = dir.join("kinectd.toml");
    std::fs::write(&p, format!("{CONFIG}{extra}")).unwrap();
    p
}

/// INDEX.txt's lines, each checked to be whole (ends in a newline).
fn index_lines(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("INDEX.txt")).unwrap_or_default();
    assert!(
        text.is_empty() || text.ends_with('\n'),
        "{}: INDEX.txt ends in a torn line: {:?}",
        dir.display(),
        text.lines().last()
    );
    text.lines().map(str::to_owned).collect()
}

/// Checks that every image INDEX.txt lists is whole (its header's size and
/// exactly that many samples); the depth frames listed, in order.
fn listed_frames_are_whole(dir: &Path) -> Vec<String> {
    let lines = index_lines(dir);
    for l in &lines {
        let path = dir.join(l);
        if l.starts_with("d-") {
            let (img, _) = kinectd::frame::pnm::read_disparity_pgm(&path)
                .unwrap_or_else(|e| panic!("listed {l} is not whole: {e}"));
            assert_eq!((img.width, img.height), (640, 480), "{l}");
        } else if l.starts_with("r-") {
            let img = kinectd::frame::pnm::read_ppm(&path)
                .unwrap_or_else(|e| panic!("listed {l} is not whole: {e}"));
            assert_eq!((img.width, img.height), (640, 480), "{l}");
        }
    }
    lines.into_iter().filter(|l| l.starts_with("d-")).collect()
}

/// The sample bytes of every `kind` ('d' or 'r') image, in INDEX order.
fn images(dir: &Path, kind: char) -> Vec<Vec<u8>> {
    index_lines(dir)
        .iter()
        .filter(|l| l.starts_with(kind))
        .map(|l| {
            let b = std::fs::read(dir.join(l)).unwrap();
            let header = b.iter().position(|&c| c == b'\n').unwrap();
            b[header + 1..].to_vec()
        })
        .collect()
}

fn manifest(dir: &Path) -> toml::Value {
    toml::from_str(&std::fs::read_to_string(dir.join("session.toml")).unwrap()).unwrap()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The processes whose parent is `parent` (from /proc: no procps needed).
fn children_of(parent: u32) -> Vec<i32> {
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| {
            let pid: i32 = e.ok()?.file_name().to_str()?.parse().ok()?;
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
            // pid (comm) state ppid ...: the command may hold spaces.
            let ppid: u32 = stat[stat.rfind(')')? + 1..]
                .split_whitespace()
                .nth(1)?
                .parse()
                .ok()?;
            (ppid == parent).then_some(pid)
        })
        .collect()
}

/// `fakenect recording() kinectd capture --out SESSION`, running.
fn start_capture(session: &Path, cfg: &Path) -> Child {
    Command::new(fakenect())
        .arg(recording())
        .arg(env!("CARGO_BIN_EXE_kinectd"))
        .args(["capture", "--out", session.to_str().unwrap()])
        .arg("--config")
        .arg(cfg)
        .env("KINECTD_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("fakenect runs")
}

/// SIGKILLs the capture: fakenect's script runs kinectd as its child, so
/// kinectd itself, then the script.
fn kill_capture(mut child: Child) {
    for pid in children_of(child.id()) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid),
            nix::sys::signal::Signal::SIGKILL,
        );
    }
    let _ = child.kill();
    child.wait().unwrap();
}

/// fakenect replaying SESSION's first `frames` frames into a recording-only
/// capture in AGAIN.
fn replay_under_fakenect(session: &Path, frames: usize, again: &Path, cfg: &Path) -> Output {
    Command::new(fakenect())
        .arg(session)
        .arg(env!("CARGO_BIN_EXE_kinectd"))
        .args([
            "capture",
            "--no-register",
            "--frames",
            &frames.to_string(),
            "--out",
        ])
        .arg(again)
        .arg("--config")
        .arg(cfg)
        .env("KINECTD_LOG", "warn")
        .output()
        .unwrap()
}

/// A small xorshift: the instants are random, and the same on every run.
struct Rng(u64);

impl Rng {
    fn next_unit(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[test]
fn kill_9_at_20_instants_loses_no_listed_frame_and_adjust_finishes_each_session() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(work.path(), "");
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    // From the first recorded frame to a little past the recording's end:
    // the kill lands while frames are written, registered, or the session
    // is being adjusted and mapped.
    let waits: Vec<Duration> = (0..20)
        .map(|_| Duration::from_secs_f64(0.05 + 1.4 * rng.next_unit()))
        .collect();
    // Two trials at a time: most of a trial is waiting for fakenect's
    // real-time playback, and the trials share nothing but the config.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<(bool, usize)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..2)
            .map(|_| {
                scope.spawn(|| {
                    let mut out = Vec::new();
                    loop {
                        let trial = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(&wait) = waits.get(trial) else {
                            return out;
                        };
                        out.push(kill_and_finish(work.path(), &cfg, trial, wait));
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    let killed_while_recording = results.iter().filter(|(complete, _)| !complete).count();
    let logged_lines: usize = results.iter().map(|(_, lines)| lines).sum();
    eprintln!(
        "{killed_while_recording} of 20 kills landed while recording; \
         their reports kept {logged_lines} per-frame lines"
    );
    assert!(logged_lines > 0, "no killed session kept a report line");
    // The instants are spread over the whole session; most land while it records.
    assert!(
        killed_while_recording >= 10,
        "only {killed_while_recording} of 20 kills landed while recording"
    );
}

/// One trial of the kill test: a capture killed `wait` after its first
/// recorded frame, then checked, replayed under fakenect and finished by
/// `kinectd adjust`. Whether the recording was complete, and the report
/// lines a killed session kept.
fn kill_and_finish(work: &Path, cfg: &Path, trial: usize, wait: Duration) -> (bool, usize) {
    let mut logged_lines = 0;
    let session = work.join(format!("s{trial}"));
    let child = start_capture(&session, cfg);
    // From the first recorded frame to a little past the recording's
    // end: the kill lands while frames are written, registered, or the
    // session is being adjusted and mapped.
    let deadline = Instant::now() + Duration::from_secs(30);
    while index_lines(&session).is_empty() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(wait);
    kill_capture(child);

    let listed = listed_frames_are_whole(&session);
    assert!(
        !listed.is_empty(),
        "trial {trial}: a frame was listed before the kill"
    );
    let complete = manifest(&session)["complete"].as_bool().unwrap();
    let parts = |dir: &Path| -> Vec<String> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".part"))
            .collect()
    };
    // A finished recording left no image half-written (an output being
    // replaced by the post-session stage may be).
    assert!(
        !complete
            || !parts(&session)
                .iter()
                .any(|n| n.starts_with("d-") || n.starts_with("r-")),
        "trial {trial}: {:?}",
        parts(&session)
    );

    // fakenect reads it to its last listed frame, byte for byte.
    let again = work.join(format!("again{trial}"));
    let o = replay_under_fakenect(&session, listed.len(), &again, cfg);
    assert!(o.status.success(), "trial {trial}: {}", stderr(&o));
    assert_eq!(images(&again, 'd'), images(&session, 'd'), "trial {trial}");
    assert_eq!(images(&again, 'r'), images(&session, 'r'), "trial {trial}");

    // The live registration's poses, each written with its report line.
    let live_poses = match session.join("odometry.tum").is_file() {
        true => poses(&session.join("odometry.tum")),
        false => 0,
    };

    // `kinectd adjust` finishes it: trajectory, map, report, and marks
    // an unfinished one recovered.
    let o = kinectd(&[
        "adjust",
        session.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(
        o.status.success(),
        "trial {trial} (killed {wait:?} after the first frame, {} listed): {}\n{}",
        listed.len(),
        stdout(&o),
        stderr(&o)
    );
    assert_eq!(
        poses(&session.join("trajectory.tum")),
        listed.len(),
        "trial {trial}: a pose for every listed frame"
    );
    assert!(session.join("map.ply").is_file() && session.join("report.html").is_file());
    assert!(
        parts(&session).is_empty(),
        "trial {trial}: {:?}",
        parts(&session)
    );
    assert!(
        !session.join("report.frames.jsonl").exists(),
        "trial {trial}: report.json took the frame log's lines"
    );
    let m = manifest(&session);
    if complete {
        assert!(m.get("recovered").is_none(), "trial {trial}: {m}");
    } else {
        let recovered = &m["recovered"];
        assert_eq!(
            recovered["frames"].as_integer(),
            Some(listed.len() as i64),
            "trial {trial}: {m}"
        );
        // SIGKILL leaves nothing torn: the only repair is removing the
        // image that was being written, never listed.
        let repairs = recovered["repairs"].as_str().unwrap();
        assert!(
            repairs.is_empty()
                || repairs.split("; ").all(|r| r.starts_with("removed ")
                    && r.contains(".part, an ")
                    && r.ends_with(" never listed")),
            "trial {trial}: {repairs}"
        );
        let report = json(&session.join("report.json"));
        assert_eq!(report["ending"]["kind"], "interrupted", "trial {trial}");
        assert_eq!(
            report["post_session"]["frames"].as_u64(),
            Some(listed.len() as u64)
        );
        // The per-frame lines the process logged survive it: one per
        // live pose (the kill may fall between a pose and its line).
        let frames = report["frames"].as_array().unwrap();
        assert!(
            frames.len() <= live_poses && frames.len() + 1 >= live_poses,
            "trial {trial}: {} report lines for {live_poses} live poses",
            frames.len()
        );
        let indices: Vec<u64> = frames
            .iter()
            .map(|f| f["index"].as_u64().unwrap())
            .collect();
        assert!(
            indices.windows(2).all(|w| w[0] < w[1]),
            "trial {trial}: {indices:?}"
        );
        logged_lines = frames.len();
    }
    std::fs::remove_dir_all(&again).unwrap();
    (complete, logged_lines)
}

/// Runs `script` (sh) in a new mount namespace with a `size`-limited tmpfs
/// mounted on `mnt`: as an unprivileged user through a user namespace, or
/// as root where user namespaces are not allowed.
fn with_small_disk(mnt: &Path, size: &str, script: &str) -> Output {
    let mount = format!(
        "mount -t tmpfs -o size={size} kinectd-test {} && {script}",
        mnt.display()
    );
    for flags in [&["-r", "-m"][..], &["-m"][..]] {
        let o = Command::new("unshare")
            .args(flags)
            .args(["sh", "-c", &mount])
            .output()
            .expect("unshare runs (util-linux)");
        let e = stderr(&o);
        if !(e.contains("unshare failed") || e.contains("mount: ") && e.contains("permission")) {
            return o;
        }
    }
    panic!("cannot make a small file system here: neither a user namespace nor root's own mount namespace can mount a tmpfs");
}

#[test]
fn a_full_disk_stops_the_recording_before_it_fills_and_finalizes_the_session() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(work.path(), "[storage]\nmin_free_mb = 20\n");
    let mnt = work.path().join("mnt");
    std::fs::create_dir(&mnt).unwrap();
    let kept = work.path().join("kept");
    // 48 MB with 20 MB kept free: room for about 18 of the 30 frames
    // (1.5 MB each). The session is copied out before the tmpfs goes.
    let script = format!(
        "'{fakenect}' '{rec}' '{bin}' capture --out '{mnt}/s' --config '{cfg}'; echo \"exit=$?\"; \
         df -B1 --output=avail '{mnt}' | tail -1; cp -a '{mnt}/s' '{kept}'",
        fakenect = fakenect(),
        rec = recording().display(),
        bin = env!("CARGO_BIN_EXE_kinectd"),
        mnt = mnt.display(),
        cfg = cfg.display(),
        kept = kept.display(),
    );
    let o = with_small_disk(&mnt, "48m", &script);
    let out = stdout(&o);
    let e = stderr(&o);
    assert!(
        out.contains("exit=74"),
        "a stopped recording fails the command: {out}\n{e}"
    );
    assert!(
        e.contains(&format!("{}/s", mnt.display())) && e.contains("storage.min_free_mb = 20"),
        "the error names the directory and the reserve: {e}"
    );
    assert!(e.contains("finalized"), "{e}");
    let avail: u64 = out
        .lines()
        .rev()
        .find_map(|l| l.trim().parse().ok())
        .expect("df printed the free space");
    assert!(
        avail > 0,
        "the disk never filled: {avail} bytes free at the end"
    );

    let listed = listed_frames_are_whole(&kept);
    assert!(
        (5..FRAMES).contains(&listed.len()),
        "{} frames recorded before the reserve",
        listed.len()
    );
    let m = manifest(&kept);
    assert_eq!(m["complete"].as_bool(), Some(true), "{m}");
    assert_eq!(m["frames"].as_integer(), Some(listed.len() as i64), "{m}");
    assert_eq!(poses(&kept.join("trajectory.tum")), listed.len());
    assert!(kept.join("map.ply").is_file() && kept.join("report.html").is_file());
    let report = json(&kept.join("report.json"));
    assert_eq!(
        report["ending"]["kind"], "disk_full",
        "{}",
        report["ending"]
    );
    assert!(report["totals"]["drops"]["disk_full"].as_u64().unwrap() >= 1);
    assert!(!std::fs::read_dir(&kept).unwrap().any(|e| e
        .unwrap()
        .path()
        .extension()
        .is_some_and(|x| x == "part")));
}

#[test]
fn lost_frames_and_a_session_killed_before_its_first_pose_are_still_finished() {
    // A live session whose recorder fell behind lost frames from the
    // recording (counted in report.json) that the live registration still
    // posed: the post-session stage leaves those out instead of refusing
    // the session (found by the 30-minute soak).
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("s");
    std::fs::create_dir(&dir).unwrap();
    for e in std::fs::read_dir(recording()).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
    }
    let cfg = config(work.path(), "");
    let o = kinectd(&[
        "replay",
        dir.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Frames 10, 11 and 12 never reached the disk: the recorder writes a
    // frame's two lines together, so they are lines 20 to 25.
    let lines = index_lines(&dir);
    assert_eq!(lines.len(), 2 * FRAMES);
    let text: String = lines
        .iter()
        .enumerate()
        .filter(|(i, _)| !(20..26).contains(i))
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    std::fs::write(dir.join("INDEX.txt"), text).unwrap();
    let adjust = || {
        kinectd(&[
            "adjust",
            dir.to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
        ])
    };
    let o = adjust();
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert!(
        stderr(&o).contains("lost by the record queue"),
        "{}",
        stderr(&o)
    );
    assert_eq!(poses(&dir.join("trajectory.tum")), FRAMES - 3);

    // Killed before the live registration wrote its first pose: the first
    // recorded frame is the origin and the rest are registered from it.
    for file in ["odometry.tum", "graph.g2o"] {
        let path = dir.join(file);
        let header: String = std::fs::read_to_string(&path)
            .unwrap()
            .lines()
            .filter(|l| l.starts_with('#'))
            .map(|l| format!("{l}\n"))
            .collect();
        std::fs::write(&path, header).unwrap();
    }
    let o = adjust();
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert_eq!(poses(&dir.join("trajectory.tum")), FRAMES - 3);
}

#[test]
fn a_simulated_power_cut_is_repaired_and_the_session_read_to_its_last_whole_frame() {
    // A session killed while recording, then given what a power cut under
    // `storage.fsync = "interval"` can leave on top: the last frames'
    // images gone (their renames were not yet synced) while INDEX.txt still
    // lists them, a torn line at the end of INDEX.txt, odometry.tum and
    // graph.g2o, and an image still in its `.part` file.
    let work = tempfile::tempdir().unwrap();
    let cfg = config(work.path(), "");
    let session = work.path().join("s");
    let child = start_capture(&session, &cfg);
    let deadline = Instant::now() + Duration::from_secs(30);
    while index_lines(&session).len() < 24 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    kill_capture(child);
    assert_eq!(manifest(&session)["complete"].as_bool(), Some(false));
    let lines = index_lines(&session);
    let frames = lines.iter().filter(|l| l.starts_with("d-")).count();
    assert!(frames >= 12, "{frames} frames listed");

    // The power cut.
    let whole = lines.len() - 4; // the last two frames lose their images
    for l in &lines[whole..] {
        std::fs::remove_file(session.join(l)).unwrap();
    }
    let append = |file: &str, text: &str| {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(session.join(file))
            .unwrap();
        f.write_all(text.as_bytes()).unwrap();
    };
    append("INDEX.txt", "d-1700000001.23");
    append("odometry.tum", "1700000001.2 0.01 0.0");
    append("graph.g2o", "VERTEX_SE3:QUAT 40 0.1");
    std::fs::write(
        session.join("d-1700000001.300000-0.pgm.part"),
        b"P5\n640 480\n",
    )
    .unwrap();
    let damaged = std::fs::read(session.join("INDEX.txt")).unwrap();

    let o = kinectd(&[
        "adjust",
        session.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    // Cut back to the last whole frame, the original kept beside it.
    assert_eq!(index_lines(&session), lines[..whole].to_vec());
    assert_eq!(
        std::fs::read(session.join("INDEX.txt.interrupted")).unwrap(),
        damaged
    );
    let kept = frames - 2;
    let m = manifest(&session);
    assert_eq!(
        m["recovered"]["frames"].as_integer(),
        Some(kept as i64),
        "{m}"
    );
    let repairs = m["recovered"]["repairs"].as_str().unwrap();
    for said in [
        "removed d-1700000001.300000-0.pgm.part, an image never listed",
        "INDEX.txt: cut 5 line(s) after its last whole frame",
        "odometry.tum: cut a torn last line",
        "graph.g2o: cut a torn last line",
    ] {
        assert!(repairs.contains(said), "{said:?} not in {repairs:?}");
    }
    assert_eq!(poses(&session.join("trajectory.tum")), kept);
    assert!(session.join("map.ply").is_file() && session.join("report.html").is_file());
    // fakenect and kinectd's replay both read it to its last whole frame.
    let again = work.path().join("again");
    let o = replay_under_fakenect(&session, kept, &again, &cfg);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(images(&again, 'd'), images(&session, 'd'));
    assert_eq!(images(&again, 'r'), images(&session, 'r'));
    let replayed = work.path().join("replayed");
    let o = kinectd(&[
        "replay",
        session.to_str().unwrap(),
        "--out",
        replayed.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(poses(&replayed.join("trajectory.tum")), kept);
}
