//! The real libfreenect code path, under libfreenect's own `fakenect`
//! (Debian package libfreenect-bin), which replays a recording behind the
//! real API. The recording is made by kinectd's synthetic source.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
use kinectd::source::FrameSource;

use super::{kinectd, poses, stderr, stdout};

/// Frames in the synthetic recording (fakenect replays at 30 Hz: 1.5 s).
const FRAMES: usize = 45;

fn recording() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| super::synthetic_recording(FRAMES, 3))
        .path()
}

/// `fakenect REC kinectd ARGS`.
fn under_fakenect(rec: &Path, args: &[&str]) -> Output {
    let fakenect = ["/usr/bin/fakenect", "/usr/local/bin/fakenect"].into_iter().find(|p| Path::new(p).is_file()).unwrap_or_else(|| {
        panic!("fakenect is not installed: sudo apt-get install libfreenect-bin (the README's first command does)")
    });
    Command::new(fakenect)
        .arg(rec)
        .arg(env!("CARGO_BIN_EXE_kinectd"))
        .args(args)
        .env("KINECTD_LOG", "info")
        .output()
        .expect("fakenect runs")
}

/// `kinectd capture --out OUT --config CONFIG EXTRA...` under fakenect replaying `rec`.
fn capture(rec: &Path, out: &Path, config: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "capture",
        "--out",
        out.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    under_fakenect(rec, &args)
}

fn config(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("kinectd.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Frames the live registration took and those it dropped.
fn registered_and_dropped(dir: &Path) -> (usize, usize) {
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    let dropped = report["totals"]["drops"]["registration_queue"]
        .as_u64()
        .unwrap() as usize;
    (
        report["totals"]["frames"].as_u64().unwrap() as usize,
        dropped,
    )
}

/// The sample bytes of every `kind` ('d' or 'r') image, in INDEX order.
fn images(dir: &Path, kind: char) -> Vec<Vec<u8>> {
    std::fs::read_to_string(dir.join("INDEX.txt"))
        .unwrap()
        .lines()
        .filter(|l| l.starts_with(kind))
        .map(|l| {
            let b = std::fs::read(dir.join(l.trim())).unwrap();
            let header = b.iter().position(|&c| c == b'\n').unwrap();
            b[header + 1..].to_vec()
        })
        .collect()
}

#[test]
fn capture_records_every_frame_and_ends_as_a_lost_device() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(work.path(), "[acquisition]\ntarget_fps = 30.0\n");
    let a = work.path().join("a");
    let o = capture(recording(), &a, &cfg, &[]);
    // The end of a fakenect recording is the lost-device path: distinct code, clear message.
    assert_eq!(o.status.code(), Some(75), "{}\n{}", stdout(&o), stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("was lost") && e.contains("finalized"), "{e}");
    // Every frame arrived, byte for byte.
    assert_eq!(images(&a, 'd').len(), FRAMES);
    assert_eq!(images(&a, 'd'), images(recording(), 'd'));
    assert_eq!(images(&a, 'r'), images(recording(), 'r'));
    // The session is finalized and has its outputs.
    let manifest = std::fs::read_to_string(a.join("session.toml")).unwrap();
    assert!(
        manifest.contains("complete = true") && manifest.contains(&format!("frames = {FRAMES}")),
        "{manifest}"
    );
    assert!(a.join("map.ply").is_file());
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("report.json")).unwrap()).unwrap();
    // Live registration drops the oldest waiting frame when it falls behind
    // the sensor (on a loaded test machine it may); every frame is either
    // registered live or counted as dropped, all are recorded, and after the
    // session every one has a pose.
    let (registered, dropped) = registered_and_dropped(&a);
    assert_eq!(registered + dropped, FRAMES, "{}", report["totals"]);
    // How many register live depends on the machine's load, not on kinectd:
    // only that some did.
    assert!(registered > 0, "{}", report["totals"]);
    assert_eq!(poses(&a.join("trajectory.tum")), FRAMES);
    assert_eq!(poses(&a.join("odometry.tum")), FRAMES);
    assert_eq!(report["ending"]["kind"], "device_lost");
    assert_eq!(report["acquisition"]["driver"]["queue_drops"], 0);
    assert_eq!(report["totals"]["drops"]["record_queue"], 0);

    // What kinectd recorded replays again under fakenect, identically ...
    let b = work.path().join("b");
    let o = capture(&a, &b, &cfg, &["--no-register"]);
    assert_eq!(o.status.code(), Some(75), "{}", stderr(&o));
    assert_eq!(images(&b, 'd'), images(&a, 'd'));
    assert_eq!(images(&b, 'r'), images(&a, 'r'));
    assert!(
        !b.join("trajectory.tum").exists(),
        "--no-register only records"
    );
    // ... and through kinectd's replay source, which pairs the same frames ...
    let mut original = kinectd::source::replay::open(recording(), &Default::default()).unwrap();
    let mut captured = kinectd::source::replay::open(&a, &Default::default()).unwrap();
    let mut n = 0;
    while let Some(f) = captured.next_frame().unwrap() {
        let g = original
            .next_frame()
            .unwrap()
            .expect("as many frames as the original");
        assert!(
            f.depth.data == g.depth.data && f.rgb == g.rgb && f.depth_ticks == g.depth_ticks,
            "frame {n}"
        );
        n += 1;
    }
    assert_eq!(n, FRAMES);
    // ... and `kinectd replay` registers them all.
    let c = work.path().join("c");
    let o = kinectd(&["replay", a.to_str().unwrap(), "--out", c.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(poses(&c.join("trajectory.tum")), FRAMES);
}

#[test]
fn frames_the_live_queue_dropped_get_a_pose_after_the_session() {
    // A registration slower than the sensor: a one-frame queue at 30 Hz,
    // SIFT on a doubled first octave (about 2.5 times the work) and no
    // catching up.
    let work = tempfile::tempdir().unwrap();
    let cfg = config(
        work.path(),
        "[acquisition]\ntarget_fps = 30.0\n[pipeline]\nframe_queue_capacity = 1\ncatch_up = false\n\
         [registration.coarse.sift]\nfirst_octave = -1\n",
    );
    let a = work.path().join("a");
    let o = capture(recording(), &a, &cfg, &[]);
    assert_eq!(o.status.code(), Some(75), "{}\n{}", stdout(&o), stderr(&o));
    let (registered, dropped) = registered_and_dropped(&a);
    assert_eq!(registered + dropped, FRAMES);
    assert!(
        dropped > 0,
        "the setup must make the live queue drop frames"
    );
    // Every recorded frame has a pose, in both trajectories, and the report
    // says how many were registered after the session.
    assert_eq!(poses(&a.join("trajectory.tum")), FRAMES);
    assert_eq!(poses(&a.join("odometry.tum")), FRAMES);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("report.json")).unwrap()).unwrap();
    let recovery = &report["post_session"]["recovery"];
    assert_eq!(recovery["missing"], dropped as u64, "{recovery}");
    assert_eq!(recovery["registered"], dropped as u64, "{recovery}");
    // A frame whose live registration failed (registered against a reference
    // several drops behind) is retried with both neighbours known.
    let retried = recovery["retried"].as_u64().unwrap() as usize;
    assert_eq!(recovery["retried_registered"], retried as u64, "{recovery}");
    assert!(recovery["failed"].as_array().unwrap().is_empty());
    // The recovered frames are stations of the graph with their own edges.
    let graph = std::fs::read_to_string(a.join("graph.g2o")).unwrap();
    assert_eq!(
        graph.matches("# kinectd edge recovered").count(),
        dropped + retried
    );
    let vertices = graph
        .lines()
        .filter(|l| l.starts_with("VERTEX_SE3:QUAT "))
        .count();
    assert_eq!(vertices, FRAMES);
    // Against the synthetic truth the recovered poses are as good as the
    // live ones: the whole trajectory within the demo's 1 cm.
    let truth = work.path().join("truth.tum");
    let source = SyntheticSource::new(&SyntheticConfig {
        frames: FRAMES,
        seed: 3,
        ..SyntheticConfig::default()
    })
    .unwrap();
    // The capture's times are fakenect's delivery times: pair by frame order.
    let est = kinectd::trajectory::read_tum(&a.join("trajectory.tum")).unwrap();
    let gt: Vec<kinectd::trajectory::Stamped> = source
        .groundtruth()
        .into_iter()
        .zip(&est)
        .map(|(g, e)| kinectd::trajectory::Stamped {
            timestamp: e.timestamp,
            ..g
        })
        .collect();
    kinectd::trajectory::write_tum(&truth, "truth", &gt).unwrap();
    let o = kinectd(&[
        "eval",
        "--gt",
        truth.to_str().unwrap(),
        "--est",
        a.join("trajectory.tum").to_str().unwrap(),
    ]);
    let ate = super::metric(&stdout(&o), "ate_rmse_m").expect("eval prints the ATE");
    assert!(ate < 0.01, "ATE {ate}: {}", stdout(&o));
}

#[test]
fn a_registration_that_falls_behind_catches_up_with_sift_one_octave_up() {
    // A replay as fast as frames can be read, with the live queue policy
    // and room for every frame in the queue: frames always wait, so the
    // preparer hurries, and none is dropped.
    let work = tempfile::tempdir().unwrap();
    let cfg = config(
        work.path(),
        "[pipeline]\noverflow = \"drop_oldest\"\nframe_queue_capacity = 64\n",
    );
    let out = work.path().join("o");
    let o = super::kinectd(&[
        "replay",
        recording().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--pace",
        "fast",
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let caught_up = report["totals"]["caught_up"].as_u64().unwrap();
    assert!(caught_up > 0, "{}", report["totals"]);
    assert!(stdout(&o).contains(&format!("{caught_up} frames caught up")));
    // Each hurried frame says so; the rest (and the frames registered after
    // the session) used the configured first octave.
    let octaves: Vec<i64> = report["frames"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|f| f["coarse"]["sift_first_octave"].as_i64())
        .collect();
    let hurried = octaves.iter().filter(|&&o| o == 1).count() as u64;
    assert!(
        hurried > 0 && hurried <= caught_up,
        "{hurried} of {caught_up}"
    );
    assert!(octaves.iter().all(|&o| o == 0 || o == 1), "{octaves:?}");
    assert_eq!(poses(&out.join("trajectory.tum")), FRAMES);
}

#[test]
fn default_rate_keeps_25_of_every_30_frames_and_limits_stop_cleanly() {
    let work = tempfile::tempdir().unwrap();
    let a = work.path().join("a");
    let o = under_fakenect(recording(), &["capture", "--out", a.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(75), "{}", stderr(&o));
    let kept = images(&a, 'd').len();
    // 45 frames at 30 Hz decimated to 25 Hz: 37 or 38.
    assert!((37..=38).contains(&kept), "{kept} frames kept");
    let b = work.path().join("b");
    let o = under_fakenect(
        recording(),
        &["capture", "--out", b.to_str().unwrap(), "--frames", "10"],
    );
    assert!(
        o.status.success(),
        "a frame limit is a normal end: {}",
        stderr(&o)
    );
    assert_eq!(images(&b, 'd').len(), 10);
    let (registered, dropped) = registered_and_dropped(&b);
    assert_eq!(registered + dropped, 10);
    assert_eq!(poses(&b.join("trajectory.tum")), 10);
    // A session directory is never written over.
    let o = under_fakenect(
        recording(),
        &["capture", "--out", b.to_str().unwrap(), "--frames", "3"],
    );
    assert_eq!(o.status.code(), Some(73), "{}", stderr(&o));
    assert_eq!(images(&b, 'd').len(), 10);
}

#[test]
fn live_pairing_makes_the_depth_only_frames_replay_makes() {
    // The hostile test's recording: a second of colour images removed.
    let rec = super::synthetic_recording(70, 7);
    super::hostile::remove_rgb(rec.path(), super::hostile::NO_RGB);
    let work = tempfile::tempdir().unwrap();
    let cfg = config(work.path(), "[acquisition]\ntarget_fps = 30.0\n");
    let a = work.path().join("a");
    let o = capture(rec.path(), &a, &cfg, &["--no-register"]);
    assert_eq!(o.status.code(), Some(75), "{}", stderr(&o));
    // Live, the depth images far from every colour image became frames:
    // recorded alone, the same ones replay makes of the original.
    let depth_only = super::hostile::DEPTH_ONLY.count();
    let paired = 70 - super::hostile::NO_RGB.len();
    assert_eq!(images(&a, 'r').len(), paired);
    assert_eq!(images(&a, 'd').len(), paired + depth_only);
    let original = kinectd::source::replay::open(rec.path(), &Default::default()).unwrap();
    assert_eq!(original.info().depth_only, depth_only);
    let captured = kinectd::source::replay::open(&a, &Default::default()).unwrap();
    assert_eq!(captured.info().depth_only, depth_only);
    assert_eq!(captured.info().unpaired_depth, 0);
    let frames = |mut s: Box<dyn FrameSource>| {
        std::iter::from_fn(move || s.next_frame().unwrap())
            .map(|f| (f.depth.data.to_vec(), f.rgb.map(|r| r.data.to_vec())))
            .collect::<Vec<_>>()
    };
    assert!(frames(captured) == frames(original), "the same frames");
}

#[test]
fn devices_lists_one_device_under_fakenect() {
    let o = under_fakenect(recording(), &["devices"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let lines: Vec<&str> = out.lines().filter(|l| l.starts_with('#')).collect();
    assert_eq!(lines.len(), 1, "{out}");
    assert!(lines[0].starts_with("#0  serial "), "{out}");
}

#[test]
fn factory_calibration_under_fakenect_says_there_is_none() {
    // fakenect's library has no registration block: say so, write nothing.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("factory.toml");
    let o = under_fakenect(
        recording(),
        &["devices", "--calibration", out.to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(69), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("freenect_copy_registration"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

#[test]
fn ir_under_fakenect_is_refused_not_an_abort() {
    // fakenect asserts on any video mode but RGB; kinectd says so first.
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), "[acquisition]\nvideo = \"ir\"\n");
    let out = dir.path().join("s");
    let o = capture(recording(), &out, &cfg, &["--no-register"]);
    assert_eq!(o.status.code(), Some(69), "{}", stderr(&o));
    assert!(stderr(&o).contains("RGB video only"), "{}", stderr(&o));
    // Calibration views: the recording has no board, so none is kept
    // before it ends, and the command says the sensor ended.
    let views = dir.path().join("views");
    let o = under_fakenect(
        recording(),
        &[
            "capture",
            "--calibration-views",
            views.to_str().unwrap(),
            "--board",
            "9x6",
        ],
    );
    assert_eq!(o.status.code(), Some(75), "{}", stderr(&o));
    assert!(stdout(&o).contains("0 views in"), "{}", stdout(&o));
    assert!(views.join("color").is_dir() && views.join("ir").is_dir());
}

#[test]
fn without_a_kinect_devices_and_capture_say_so() {
    // No fakenect: the real libfreenect, and no sensor on this machine.
    let o = kinectd(&["devices"]);
    assert_eq!(o.status.code(), Some(69), "{}\n{}", stdout(&o), stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("Kinect") || e.contains("libfreenect"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s");
    let o = kinectd(&["capture", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(69), "{}", stderr(&o));
    assert!(
        !out.join("INDEX.txt").exists(),
        "no empty session is left behind"
    );
}

#[test]
fn ctrl_c_ends_a_capture_with_everything_saved() {
    use std::os::unix::process::CommandExt;
    let work = tempfile::tempdir().unwrap();
    let a = work.path().join("a");
    let child = Command::new("/usr/bin/fakenect")
        .arg(recording())
        .arg(env!("CARGO_BIN_EXE_kinectd"))
        .args(["capture", "--out", a.to_str().unwrap()])
        .env("KINECTD_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .process_group(0)
        .spawn()
        .expect("fakenect runs");
    // Wait until frames are being recorded, then press Ctrl-C (the whole group, as a terminal does).
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while images_so_far(&a) < 5 && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let pgid = child.id().to_string();
    Command::new("kill")
        .args(["-INT", "--", &format!("-{pgid}")])
        .status()
        .unwrap();
    let o = child.wait_with_output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "Ctrl-C is a normal end: {}",
        stderr(&o)
    );
    let recorded = images(&a, 'd').len();
    assert!((5..FRAMES).contains(&recorded), "{recorded} frames");
    let manifest = std::fs::read_to_string(a.join("session.toml")).unwrap();
    assert!(
        manifest.contains("complete = true") && manifest.contains(&format!("frames = {recorded}")),
        "{manifest}"
    );
    assert_eq!(poses(&a.join("trajectory.tum")), recorded);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["ending"]["kind"], "stopped");
}

fn images_so_far(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("INDEX.txt"))
        .map(|t| t.lines().filter(|l| l.starts_with('d')).count())
        .unwrap_or(0)
}
