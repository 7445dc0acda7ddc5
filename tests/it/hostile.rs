//! Hostile frame streams: a sensor that sends nothing useful for a while,
//! or sends it wrong, must not crash kinectd or lose the trajectory. The
//! seeded synthetic walk (320×240) is played through the whole session,
//! recording included, with stretches of:
//! - all-invalid depth;
//! - black, then saturated, colour (no texture: the coarse step has
//!   nothing, ICP alone carries on);
//! - the same frame repeated with the same timestamp;
//! - a timestamp going backwards, then one jumping 5 s ahead;
//! - the sensor covered for ten seconds (no depth, black colour) while it
//!   does not move.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use kinectd::config::Config;
use kinectd::frame::RAW_DISPARITY_NO_DATA;
use kinectd::frame::{Frame, Timestamp};
use kinectd::geometry::Pose;
use kinectd::progress::NoStatus;
use kinectd::recording::layout::OutputDir;
use kinectd::recording::recorder::FakenectWriter;
use kinectd::session::run::{self as runner, Session};
use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
use kinectd::source::{FrameSource, SourceError, SourceInfo, SourceKind};

/// What a delivered frame is, for the checks.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Normal,
    NoDepth,
    Black,
    Saturated,
    Repeated,
    Backwards,
    Jump,
    Covered,
}

struct Stream {
    frames: Vec<(Frame, Kind, usize)>,
    next: usize,
    info: SourceInfo,
}

impl FrameSource for Stream {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let f = self.frames.get(self.next).map(|(f, _, _)| f.clone());
        self.next += 1;
        Ok(f)
    }
}

/// The stream: (frame, its kind, the walk frame whose true pose it has).
fn stream(walk: &SyntheticSource) -> Vec<(Frame, Kind, usize)> {
    let mut out: Vec<(Frame, Kind, usize)> = Vec::new();
    let mut t = 1_700_000_000.0;
    let push = |out: &mut Vec<(Frame, Kind, usize)>, k: usize, kind: Kind, t: f64| {
        let mut f = walk.render(k);
        let rgb = f.rgb.as_mut().expect("the synthetic room has colour");
        match kind {
            Kind::NoDepth => f
                .depth
                .data
                .iter_mut()
                .for_each(|d| *d = RAW_DISPARITY_NO_DATA),
            Kind::Black => rgb.data.iter_mut().for_each(|c| *c = 0),
            Kind::Saturated => rgb.data.iter_mut().for_each(|c| *c = 255),
            Kind::Covered => {
                f.depth
                    .data
                    .iter_mut()
                    .for_each(|d| *d = RAW_DISPARITY_NO_DATA);
                rgb.data.iter_mut().for_each(|c| *c = 0);
            }
            _ => {}
        }
        f.index = out.len();
        f.timestamp = Timestamp(t);
        f.rgb_timestamp = Timestamp(t + 0.001);
        f.depth_ticks = None;
        f.rgb_ticks = None;
        out.push((f, kind, k));
    };
    let dt = 1.0 / 30.0;
    let mut walk_k = 0;
    let run = |out: &mut Vec<_>, n: usize, kind: Kind, t: &mut f64, walk_k: &mut usize| {
        for _ in 0..n {
            push(out, *walk_k, kind, *t);
            *t += dt;
            *walk_k += 1;
        }
    };
    run(&mut out, 20, Kind::Normal, &mut t, &mut walk_k);
    run(&mut out, 5, Kind::NoDepth, &mut t, &mut walk_k);
    run(&mut out, 5, Kind::Normal, &mut t, &mut walk_k);
    run(&mut out, 5, Kind::Black, &mut t, &mut walk_k);
    run(&mut out, 5, Kind::Saturated, &mut t, &mut walk_k);
    run(&mut out, 5, Kind::Normal, &mut t, &mut walk_k);
    // The last frame again, twice, with its own timestamp.
    let (last_t, last_k) = (t - dt, walk_k - 1);
    push(&mut out, last_k, Kind::Repeated, last_t);
    push(&mut out, last_k, Kind::Repeated, last_t);
    // Half a second back (between two earlier frames' times, so that each
    // timestamp names one pose), then five seconds ahead.
    push(&mut out, walk_k, Kind::Backwards, t - 0.5 + dt / 2.0);
    walk_k += 1;
    t += 5.0;
    push(&mut out, walk_k, Kind::Jump, t);
    walk_k += 1;
    t += dt;
    run(&mut out, 8, Kind::Normal, &mut t, &mut walk_k);
    // Covered for ten seconds; the sensor holds still meanwhile.
    let held = walk_k - 1;
    for _ in 0..300 {
        push(&mut out, held, Kind::Covered, t);
        t += dt;
    }
    run(&mut out, 20, Kind::Normal, &mut t, &mut walk_k);
    out
}

fn distance(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

#[test]
fn hostile_streams_are_flagged_and_the_trajectory_survives_them() {
    let synthetic = SyntheticConfig {
        width: 320,
        height: 240,
        frames: 120,
        seed: 3,
        ..SyntheticConfig::default()
    };
    let walk = SyntheticSource::new(&synthetic).unwrap();
    let calibration = walk.calibration().clone();
    let truth = walk.groundtruth();
    let first = truth[0].pose.inverse();
    let true_pose = |k: usize| first * truth[k].pose;
    let frames = stream(&walk);
    let kinds: Vec<(Kind, usize)> = frames.iter().map(|(_, k, w)| (*k, *w)).collect();
    let n = frames.len();

    let dir = tempfile::tempdir().unwrap();
    let out = OutputDir::new(dir.path());
    let config = Config {
        storage: kinectd::recording::recorder::StorageConfig {
            min_free_mb: 0,
            ..Default::default()
        },
        ..Config::default()
    };
    let recorder =
        FakenectWriter::create_with(dir.path(), config.storage.recording_policy()).unwrap();
    let manifest = kinectd::recording::manifest::Manifest::started(
        "synthetic",
        "hostile",
        "rgb",
        320,
        240,
        "calibration.toml",
    );
    runner::begin_recording(&out, &calibration, &manifest).unwrap();
    let source = Stream {
        frames,
        next: 0,
        info: SourceInfo {
            kind: SourceKind::Synthetic,
            path: None,
            frames: Some(n),
            unpaired_rgb: 0,
            unpaired_depth: 0,
            depth_only: 0,
            groundtruth: None,
            live: false,
            device_serial: None,
        },
    };
    let reopen = || kinectd::source::replay::open_reader(dir.path(), &config.replay);
    let summary = runner::run(
        Session {
            source: Box::new(source),
            calibration: &calibration,
            config: &config,
            register: true,
            recorder: Some(Box::new(recorder)),
            manifest: Some(&manifest),
            out: &out,
            stop: Arc::new(AtomicBool::new(false)),
            status: &NoStatus,
            prior: None,
        },
        &reopen,
        &|| None,
    )
    .expect("a hostile stream is not an error of the session");
    assert_eq!(summary.totals.frames, n, "every frame got a pose");

    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.report()).unwrap()).unwrap();
    let frames = report["frames"].as_array().unwrap();
    assert_eq!(frames.len(), n);
    // The frames without depth (no depth, covered) are lost: no pose in
    // odometry.tum or trajectory.tum; every other frame has one.
    let lost = kinds
        .iter()
        .filter(|(k, _)| matches!(k, Kind::NoDepth | Kind::Covered))
        .count();
    let poses = kinectd::trajectory::read_tum(&out.odometry()).unwrap();
    assert_eq!(
        poses.len(),
        n - lost,
        "odometry.tum has every frame with data"
    );
    assert_eq!(
        report["post_session"]["lost_frames"].as_u64(),
        Some(lost as u64)
    );
    let find_pose = |i: usize| {
        let t = frames[i]["timestamp"].as_f64().unwrap();
        poses
            .iter()
            .find(|p| (p.timestamp - t).abs() < 1e-6)
            .map(|p| p.pose)
    };
    let pose_of = |i: usize| find_pose(i).unwrap();
    let method = |i: usize| frames[i]["method"].as_str().unwrap().to_owned();
    let failure = |i: usize| frames[i]["failure"].clone();

    if std::env::var_os("KINECTD_HOSTILE_TABLE").is_some() {
        for (i, (kind, walk_k)) in kinds.iter().enumerate() {
            eprintln!(
                "{i:4} {kind:?} walk {walk_k} {} err {:?} ref {} {} icp {}",
                method(i),
                find_pose(i).map(|p| distance(&p, &true_pose(*walk_k))),
                frames[i]["reference"],
                failure(i)["message"],
                frames[i]["icp"]
            );
        }
    }
    for (i, (kind, _)) in kinds.iter().enumerate() {
        match kind {
            // No depth: flagged, with a typed reason (not just a message).
            Kind::NoDepth | Kind::Covered => {
                assert_eq!(method(i), "failed", "frame {i} ({kind:?})");
                let f = failure(i);
                assert!(
                    f["reason"].is_string() && f["message"].is_string(),
                    "frame {i}: {f}"
                );
            }
            // No texture: the coarse step has no keypoints, ICP alone
            // carries the track (its drift is bounded below).
            Kind::Black | Kind::Saturated => {
                assert_eq!(method(i), "icp", "frame {i} ({kind:?}): {}", failure(i));
                let coarse = &frames[i]["coarse"];
                assert!(
                    coarse.is_null()
                        || coarse["failure"].is_object()
                        || coarse["failure"].is_string(),
                    "frame {i}: {coarse}"
                );
            }
            _ => {}
        }
    }
    // Over the ten textureless frames ICP alone observes only some
    // directions of motion (a wall seen face-on); the others keep the
    // constant-velocity prediction, which is why it is the motion over
    // `velocity_window_s`, not over one noisy interval. Measured: 12.5 cm
    // off over the stretch's 11 intervals (the sensor moves about 1 cm an
    // interval); 24.2 cm with the last interval's velocity.
    let textureless: Vec<usize> = (0..n)
        .filter(|&i| matches!(kinds[i].0, Kind::Black | Kind::Saturated))
        .collect();
    let (from, to) = (textureless[0] - 1, textureless.last().unwrap() + 1);
    let seen = pose_of(from).inverse() * pose_of(to);
    let truth_motion = true_pose(kinds[from].1).inverse() * true_pose(kinds[to].1);
    let drift = distance(&seen, &truth_motion);
    assert!(
        drift < 0.15,
        "ICP alone drifted {drift:.3} m over the textureless frames {from}–{to}"
    );
    // While covered, no frame has a pose (the live view shows the last one
    // held: the registrar's own test).
    let covered: Vec<usize> = (0..n).filter(|&i| kinds[i].0 == Kind::Covered).collect();
    let before = covered[0] - 1;
    assert!(covered.iter().all(|&i| find_pose(i).is_none()));
    // When the view comes back the track is found again against what was
    // seen before, within two frames, and stays within 3 cm of the truth.
    let back = covered.last().unwrap() + 1;
    assert!(
        (back..back + 2).any(|i| method(i) != "failed"),
        "not re-localised: {:?}",
        (back..back + 3).map(method).collect::<Vec<_>>()
    );
    // Registered against the last view before the cover, the frames after
    // it sit where that view says, not where the prediction drifted to:
    // their motion from the last frame before the cover is the true one,
    // within 2 cm.
    let relative = |i: usize| {
        let seen = pose_of(before).inverse() * pose_of(i);
        let truth = true_pose(kinds[before].1).inverse() * true_pose(kinds[i].1);
        distance(&seen, &truth)
    };
    for i in back + 1..n {
        let e = relative(i);
        assert!(
            e < 0.02,
            "frame {i} after the cover: its motion since frame {before} is off by {e:.3} m"
        );
    }
    // Every frame with any depth has a pose after the session too.
    assert_eq!(
        kinectd::trajectory::read_tum(&out.trajectory())
            .unwrap()
            .len(),
        kinectd::source::replay::open_reader(dir.path(), &config.replay)
            .unwrap()
            .len()
            - lost
    );
    // The report shows the lost stretches: the covered ten seconds is one.
    let html = std::fs::read_to_string(out.report_html()).unwrap();
    assert!(
        html.contains(&format!(
            "frames {}–{}",
            covered[0],
            covered.last().unwrap()
        )),
        "the covered stretch is shaded in report.html"
    );
}

/// A second of a recording with depth but no RGB (the colour stream
/// stalled): those depth images are unpaired, counted, not frames; the
/// report shows the gap; the frame after it registers against the last one
/// before, with the motion between them right.
/// Removes the colour images `missing` (by position) from the synthetic
/// recording in `dir`: their files and their INDEX.txt lines.
pub(super) fn remove_rgb(dir: &Path, missing: std::ops::Range<usize>) {
    let index_path = dir.join("INDEX.txt");
    let index = std::fs::read_to_string(&index_path).unwrap();
    let rgb: Vec<&str> = index.lines().filter(|l| l.starts_with("r-")).collect();
    let missing: Vec<&str> = rgb[missing].to_vec();
    for name in &missing {
        std::fs::remove_file(dir.join(name)).unwrap();
    }
    let kept: String = index
        .lines()
        .filter(|l| !missing.contains(l))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&index_path, kept).unwrap();
}

/// The synthetic walk's frames (30 Hz) whose colour images
/// [`a_second_without_rgb_becomes_depth_only_frames_tracked_by_icp`] removes,
/// and, of their depth images, those more than 90 ms from every colour
/// image left: frames of their own.
pub(super) const NO_RGB: std::ops::Range<usize> = 25..55;
pub(super) const DEPTH_ONLY: std::ops::RangeInclusive<usize> = 27..=52;

#[test]
fn a_second_without_rgb_becomes_depth_only_frames_tracked_by_icp() {
    const FRAMES: usize = 70;
    const SEED: u64 = 7;
    let recording = super::synthetic_recording(FRAMES, SEED);
    remove_rgb(recording.path(), NO_RGB);
    let depth_only = DEPTH_ONLY.count();
    let frames_n = FRAMES - NO_RGB.len() + depth_only;

    let out = tempfile::tempdir().unwrap();
    let o = super::kinectd(&[
        "replay",
        recording.path().to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", super::stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("report.json")).unwrap())
            .unwrap();
    let totals = &report["totals"];
    // The two depth images at either end of the run are within 90 ms of a
    // colour image: dropped, as before.
    assert_eq!(
        totals["unpaired_depth"],
        NO_RGB.len() - depth_only,
        "{totals}"
    );
    assert_eq!(totals["unpaired_rgb"], 0, "{totals}");
    assert_eq!(totals["depth_only"], depth_only, "{totals}");
    let frames = report["frames"].as_array().unwrap();
    assert_eq!(frames.len(), frames_n);
    assert_eq!(super::poses(&out.path().join("trajectory.tum")), frames_n);
    // Frames 25..=50 are the depth images 27..=52: flagged, registered by
    // ICP alone, none failed.
    let first = NO_RGB.start;
    let last = first + depth_only - 1;
    for (k, f) in frames.iter().enumerate() {
        let alone = (first..=last).contains(&k);
        assert_eq!(f["depth_only"].as_bool().unwrap_or(false), alone, "{f}");
        if alone {
            assert_eq!(f["method"], "icp", "{f}");
            assert!(f["coarse"].is_null(), "{f}");
        }
    }
    assert_ne!(frames[last + 1]["method"], "failed", "{}", frames[last + 1]);
    let html = std::fs::read_to_string(out.path().join("report.html")).unwrap();
    assert!(
        html.contains(&format!("frames {first}–{last}: depth only")),
        "the depth-only stretch is shown in report.html"
    );
    // Each pose through the run and past it, relative to the last frame
    // before it, is the true motion, to within what ICP alone drifts.
    let walk = kinectd::source::synthetic::SyntheticSource::new(
        &kinectd::source::synthetic::SyntheticConfig {
            frames: FRAMES,
            seed: SEED,
            ..Default::default()
        },
    )
    .unwrap();
    let truth = walk.groundtruth();
    let odometry = kinectd::trajectory::read_tum(&out.path().join("odometry.tum")).unwrap();
    let at = |poses: &[kinectd::trajectory::Stamped], t: f64| {
        poses
            .iter()
            .min_by(|a, b| (a.timestamp - t).abs().total_cmp(&(b.timestamp - t).abs()))
            .map(|p| p.pose)
            .unwrap()
    };
    let t = |k: usize| frames[k]["timestamp"].as_f64().unwrap();
    let before_t = t(first - 1);
    let mut worst = (0.0f64, 0);
    for k in first..=last + 1 {
        let seen = at(&odometry, before_t).inverse() * at(&odometry, t(k));
        let true_motion = at(&truth, before_t).inverse() * at(&truth, t(k));
        let e = distance(&seen, &true_motion);
        if e > worst.0 {
            worst = (e, k);
        }
    }
    let across = at(&truth, before_t).inverse() * at(&truth, t(last + 1));
    eprintln!(
        "depth-only run: worst error {:.4} m at frame {} (true motion across {:.3} m)",
        worst.0,
        worst.1,
        across.translation.vector.norm()
    );
    assert!(
        across.translation.vector.norm() > 0.1 && worst.0 < 0.02,
        "the motion through the run is off by {:.3} m at frame {} (true {:.3} m across)",
        worst.0,
        worst.1,
        across.translation.vector.norm()
    );
}

/// The sensor covered (no depth, black colour) for five seconds while the
/// camera moves, as on the kitchen recording of #29: the session still
/// ends with exit 0, a report.json that reads back with every frame, and
/// report.html. The camera is somewhere the session has not seen: a second
/// after the cover the odometry restarts in its own frame, and that
/// stretch, never joined, stays out of the map.
#[test]
fn five_seconds_covered_while_moving_still_end_with_a_whole_report() {
    let rec = super::synthetic_recording(240, 8);
    super::cover(rec.path(), 30..=179);
    let out = tempfile::tempdir().unwrap();
    super::replay_into(rec.path(), out.path(), &[]);
    let report = super::report_json(out.path());
    assert_eq!(report["totals"]["frames"], 240);
    let frames = report["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 240);
    // Restarted a second (30 frames) after the view came back, at frame 180.
    let restarts: Vec<u64> = frames
        .iter()
        .filter(|f| f["relocalisation"]["kind"] == "restarted")
        .map(|f| f["index"].as_u64().unwrap())
        .collect();
    assert_eq!(restarts, [210], "{restarts:?}");
    assert_eq!(frames[210]["method"], "first");
    let post = &report["post_session"];
    assert_eq!(post["lost"], serde_json::json!([[30, 179]]));
    // The frames after the cover, registered after the session against the
    // restarted stretch, are in its frame too: none is in the map.
    assert_eq!(post["unjoined"], serde_json::json!([[180, 239]]));
    let failed = frames.iter().filter(|f| f["method"] == "failed").count();
    assert!(
        failed >= 150,
        "the covered frames cannot register: {failed}"
    );
    let html = std::fs::read_to_string(out.path().join("report.html")).unwrap();
    assert!(html.contains("</html>"));
    // kinectd reads its own report back (as `kinectd report` does).
    let again = super::kinectd(&["report", out.path().to_str().unwrap()]);
    assert_eq!(again.status.code(), Some(0), "{}", super::stderr(&again));
}

/// The walk's frames 0..=119, the sensor covered for 45 frames (1.5 s)
/// while the camera goes back, then frames 30..=149: after the cover the
/// camera is where it was 3 s before, which the last reference does not
/// see.
pub fn back_at_an_earlier_place() -> Vec<Option<usize>> {
    (0..=119)
        .map(Some)
        .chain(std::iter::repeat_n(None, 45))
        .chain((30..=149).map(Some))
        .collect()
}

#[test]
fn back_at_an_earlier_place_after_a_cover_the_live_pose_relocalises_against_that_keyframe() {
    let order = back_at_an_earlier_place();
    let (rec, truth) = super::revisiting_recording(8, &order);
    let out = tempfile::tempdir().unwrap();
    super::replay_into(rec.path(), out.path(), &[]);
    let report = super::report_json(out.path());
    let frames = report["frames"].as_array().unwrap();
    let back: Vec<&serde_json::Value> = frames
        .iter()
        .filter(|f| f["relocalisation"]["kind"] == "relocalised")
        .collect();
    assert!(!back.is_empty(), "no frame relocalised");
    let first = back[0];
    let at = first["index"].as_u64().unwrap() as usize;
    assert!(
        (165..=170).contains(&at),
        "relocalised at frame {at}, not within the first frames after the cover (165)"
    );
    // Against the place it is back at, not the last keyframe before the cover.
    let keyframe = first["relocalisation"]["keyframe"].as_u64().unwrap() as usize;
    assert!(
        (15..=60).contains(&keyframe),
        "relocalised against keyframe {keyframe}"
    );
    assert_eq!(first["reference"].as_u64(), Some(keyframe as u64));
    let lost_s = first["relocalisation"]["lost_s"].as_f64().unwrap();
    assert!((lost_s - 1.5).abs() < 0.1, "lost for {lost_s} s");
    // The live odometry goes on in the session's world frame: each pose
    // after the cover within 2 cm of the truth.
    let odometry = kinectd::trajectory::read_tum(&out.path().join("odometry.tum")).unwrap();
    let near = |t: f64| {
        truth
            .iter()
            .find(|(s, _)| (s - t).abs() < 1e-3)
            .map(|p| p.1)
    };
    let worst = odometry
        .iter()
        .filter(|p| p.timestamp >= truth[120].0)
        .map(|p| {
            let true_pose = near(p.timestamp).expect("a frame with data");
            (p.pose.translation.vector - true_pose.translation.vector).norm()
        })
        .fold(0.0, f64::max);
    assert!(
        worst < 0.02,
        "live pose {worst:.3} m from the truth after the cover"
    );
    // The covered frames are lost: no pose, listed in report.json.
    let trajectory = kinectd::trajectory::read_tum(&out.path().join("trajectory.tum")).unwrap();
    assert_eq!(trajectory.len(), truth.len());
    assert_eq!(odometry.len(), truth.len());
    assert_eq!(
        report["post_session"]["lost"],
        serde_json::json!([[120, 164]])
    );
    // kinectd reads it back, and report.html marks the frame.
    let again = super::kinectd(&["report", out.path().to_str().unwrap()]);
    assert_eq!(again.status.code(), Some(0), "{}", super::stderr(&again));
    let html = std::fs::read_to_string(out.path().join("report.html")).unwrap();
    assert!(
        html.contains(&format!(
            "frame {at}: relocalised against keyframe {keyframe}"
        )),
        "report.html does not mark the relocalised frame"
    );
}
