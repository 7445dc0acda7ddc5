//! The post-session stage on a synthetic walk that closes on itself: loop
//! closure without being told, the paper's adjustment and the pose graph
//! against a drifting odometry, a wrong loop edge, and `graph.g2o`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use kinectd::adjust::graph::{self, Edge, EdgeKind, PoseGraph};
use kinectd::adjust::optimize::{optimize, PoseGraphConfig};
use kinectd::geometry::se3::pose_from_params;
use kinectd::geometry::Pose;
use kinectd::recording::recorder::FakenectWriter;
use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
use kinectd::source::FrameSource;
use kinectd::trajectory::{read_tum, write_tum};

use super::report_json as report;
use super::{kinectd, metric, stderr, stdout};

/// The demo room walked once around at 10 Hz: 15 s, 387°, back past the start.
const FRAMES: usize = 150;

struct Walk {
    _dir: tempfile::TempDir,
    /// `kinectd replay` of the recording.
    replay: PathBuf,
    truth: PathBuf,
}

fn walk() -> &'static Walk {
    static WALK: OnceLock<Walk> = OnceLock::new();
    WALK.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let recording = dir.path().join("rec");
        let config = SyntheticConfig {
            frames: FRAMES,
            fps: 10.0,
            ..SyntheticConfig::default()
        };
        let mut source = SyntheticSource::new(&config).unwrap();
        let mut writer = FakenectWriter::create(&recording).unwrap();
        while let Some(f) = source.next_frame().unwrap() {
            writer.write(&f).unwrap();
        }
        writer.finish().unwrap();
        std::fs::write(
            recording.join("calibration.toml"),
            source.calibration().to_toml(),
        )
        .unwrap();
        let truth = dir.path().join("truth.tum");
        write_tum(&truth, "synthetic truth", &source.groundtruth()).unwrap();
        let replay = dir.path().join("replay");
        let o = kinectd(&[
            "replay",
            recording.to_str().unwrap(),
            "--out",
            replay.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        // report.json took every frame's line from the log, which is gone.
        assert_eq!(report(&replay)["frames"].as_array().unwrap().len(), FRAMES);
        assert!(!replay.join("report.frames.jsonl").exists());
        Walk {
            _dir: dir,
            replay,
            truth,
        }
    })
}

fn ate(truth: &Path, estimate: &Path) -> f64 {
    let o = kinectd(&[
        "eval",
        "--gt",
        truth.to_str().unwrap(),
        "--est",
        estimate.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    metric(&stdout(&o), "ate_rmse_m").unwrap()
}

/// A copy of the replay's outputs to adjust again.
fn copy_outputs(to: &Path) {
    copy_outputs_from(&walk().replay, to);
}

/// The outputs `kinectd adjust` reads, from one output directory to another.
fn copy_outputs_from(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for f in ["odometry.tum", "trajectory.tum", "graph.g2o", "report.json"] {
        std::fs::copy(from.join(f), to.join(f)).unwrap();
    }
}

/// Gives the odometry a drift: `bias` applied to every odometry edge
/// (`from_from_to · bias`); writes the chained poses to odometry.tum.
fn inject_drift(dir: &Path, bias: &Pose) {
    let mut g = graph::read_g2o(&dir.join("graph.g2o")).unwrap();
    for e in g.edges.iter_mut().filter(|e| e.kind == EdgeKind::Odometry) {
        e.from_from_to *= *bias;
    }
    g.edges.retain(|e| !e.kind.is_loop());
    assert!(g.vertices.iter().enumerate().all(|(k, v)| v.id == k));
    let times: Vec<f64> = g.vertices.iter().map(|v| v.timestamp).collect();
    let g = PoseGraph::chained(Pose::identity(), g.edges, |k| times[k]);
    graph::write_g2o(&g, &dir.join("graph.g2o")).unwrap();
    write_tum(
        &dir.join("odometry.tum"),
        "drifted odometry",
        &g.trajectory(),
    )
    .unwrap();
}

/// A copy of the replay's outputs with `bias` on every odometry edge (see
/// [`inject_drift`]), and the drifted odometry's ATE (at least 3 cm).
fn drifted(bias: &Pose) -> (tempfile::TempDir, PathBuf, f64) {
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("drifted");
    copy_outputs(&dir);
    inject_drift(&dir, bias);
    let odometry = ate(&walk().truth, &dir.join("odometry.tum"));
    assert!(odometry > 0.03, "drifted odometry ATE {odometry}");
    (work, dir, odometry)
}

/// Loop edges verified between frames more than 6 s apart.
fn long_loops(dir: &Path) -> usize {
    report(dir)["post_session"]["loop_candidates"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| {
            c["verified"] == true && c["to"].as_u64().unwrap() > c["from"].as_u64().unwrap() + 60
        })
        .count()
}

fn adjust(dir: &Path, method: &str) {
    adjust_with(dir, method, &format!("[adjust]\nmethod = \"{method}\"\n"));
}

/// `kinectd adjust DIR` with the config `toml` (written to DIR/NAME.toml); it must succeed.
fn adjust_with(dir: &Path, name: &str, toml: &str) {
    let config = dir.join(format!("{name}.toml"));
    std::fs::write(&config, toml).unwrap();
    let o = kinectd(&[
        "adjust",
        dir.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
}

#[test]
fn loops_are_found_untold_and_both_adjustments_cut_a_drifting_odometry_5x() {
    // A translation creep of 1.5 mm per frame sideways and down and 1 mm forward
    // (the kind a time offset between the colour and depth images leaves):
    // both adjustments must take it out.
    let w = walk();
    let (_work, dir, odometry) =
        drifted(&pose_from_params(&[0.0, 0.0, 0.0, 0.0015, 0.0015, 0.001]));
    for method in ["pose-graph", "translation-lum"] {
        adjust(&dir, method);
        let adjusted = ate(&w.truth, &dir.join("trajectory.tum"));
        assert_eq!(report(&dir)["post_session"]["method"], method);
        // Loop closures across the walk, found from the images and the
        // drifting poses alone.
        let loops = long_loops(&dir);
        assert!(loops >= 3, "{method}: {loops} loops across the walk");
        // The bar: each adjustment cuts the ATE by at least 5×.
        assert!(
            adjusted * 5.0 <= odometry,
            "{method}: ATE {odometry} → {adjusted}"
        );
        eprintln!("creep, {method}: ATE {odometry:.4} → {adjusted:.4} m with {loops} long loops");
    }
}

#[test]
fn the_pose_graph_also_takes_out_a_rotation_drift() {
    // Depth-based odometry under-turns (5–14 % on the real sequences); here
    // 0.1° per frame about the camera's vertical axis, 15° over the walk.
    // The paper's adjustment keeps the rotations from the registration, so
    // it can only spread the positions' misclosure; the pose graph corrects
    // the rotations themselves.
    let w = walk();
    let (_work, dir, odometry) = drifted(&pose_from_params(&[
        0.0,
        0.1f64.to_radians(),
        0.0,
        0.0,
        0.0,
        0.0,
    ]));
    adjust(&dir, "pose-graph");
    let graph = ate(&w.truth, &dir.join("trajectory.tum"));
    assert!(long_loops(&dir) >= 3);
    assert!(
        graph * 5.0 <= odometry,
        "pose graph: ATE {odometry} → {graph}"
    );
    adjust(&dir, "translation-lum");
    let lum = ate(&w.truth, &dir.join("trajectory.tum"));
    // Measured 59 → 17 mm; the drifted rotations stay.
    assert!(
        lum * 2.0 <= odometry,
        "translation-lum: ATE {odometry} → {lum}"
    );
    eprintln!("turn: ATE {odometry:.4} → pose graph {graph:.4}, translation-lum {lum:.4} m");
}

#[test]
fn one_wrong_loop_edge_raises_the_ate_by_at_most_10_percent() {
    let w = walk();
    // The graph the post-session stage solved, started again from the odometry.
    let solved = graph::read_g2o(&w.replay.join("graph.g2o")).unwrap();
    let odometry = read_tum(&w.replay.join("odometry.tum")).unwrap();
    let from_odometry = |g: &PoseGraph| {
        let mut g = g.clone();
        for (v, o) in g.vertices.iter_mut().zip(&odometry) {
            assert!((v.timestamp - o.timestamp).abs() < 1e-6);
            v.world_from_camera = o.pose;
        }
        g
    };
    let loops = solved.edges.iter().filter(|e| e.kind.is_loop()).count();
    assert!(loops >= 5, "{loops} loop edges");
    let positions = |g: &PoseGraph, path: &Path| {
        write_tum(path, "test", &g.trajectory()).unwrap();
        ate(&walk().truth, path)
    };
    let work = tempfile::tempdir().unwrap();
    let mut clean = from_odometry(&solved);
    optimize(&mut clean, 0, &PoseGraphConfig::default()).unwrap();
    let reference = positions(&clean, &work.path().join("clean.tum"));
    // A "loop" between the start and the far side of the room, claiming
    // they are 30 cm apart and turned 40° the wrong way.
    let mut wrong = from_odometry(&solved);
    let information = wrong
        .edges
        .iter()
        .find(|e| e.kind.is_loop())
        .unwrap()
        .information;
    wrong.edges.push(Edge {
        from: 10,
        to: 80,
        from_from_to: pose_from_params(&[0.0, -0.7, 0.0, 0.3, 0.0, 0.1]),
        information,
        kind: EdgeKind::Loop,
    });
    let r = optimize(&mut wrong, 0, &PoseGraphConfig::default()).unwrap();
    let with_wrong = positions(&wrong, &work.path().join("wrong.tum"));
    assert!(
        r.edge_scale.last().unwrap().unwrap() < 0.1,
        "the kernel switches the wrong edge off: {:?}",
        r.edge_scale.last()
    );
    assert!(
        with_wrong <= reference * 1.1,
        "ATE {reference} → {with_wrong} with one wrong loop edge"
    );
}

/// Takes `frames` out of the session graph in `dir` as the session leaves
/// a frame it has no station for: its loop edges gone, and the chain edges
/// into and out of it joined into one edge across it.
fn remove_stations(dir: &Path, frames: &[usize]) {
    let mut g = graph::read_g2o(&dir.join("graph.g2o")).unwrap();
    g.edges.retain(|e| !e.kind.is_loop());
    for &k in frames {
        let into = *g.edges.iter().find(|e| e.to == k).unwrap();
        let out_of = *g.edges.iter().find(|e| e.from == k).unwrap();
        g.edges.retain(|e| e.from != k && e.to != k);
        g.edges.push(Edge {
            from: into.from,
            to: out_of.to,
            from_from_to: into.from_from_to * out_of.from_from_to,
            ..into
        });
        g.vertices.retain(|v| v.id != k);
    }
    graph::write_g2o(&g, &dir.join("graph.g2o")).unwrap();
}

#[test]
fn a_frame_whose_live_registration_failed_is_registered_after_the_session() {
    // What the session leaves for a frame whose live registration failed: a
    // pose in odometry.tum (held from the frame before) but no station, and
    // the next frame registered across it.
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("failed");
    copy_outputs(&dir);
    let failed = 70;
    remove_stations(&dir, &[failed]);
    let mut odometry = read_tum(&dir.join("odometry.tum")).unwrap();
    let live = odometry[failed].pose;
    odometry[failed].pose = odometry[failed - 1].pose;
    write_tum(
        &dir.join("odometry.tum"),
        "odometry with a failed frame",
        &odometry,
    )
    .unwrap();
    adjust(&dir, "pose-graph");
    let recovery = &report(&dir)["post_session"]["recovery"];
    assert_eq!(recovery["missing"], 0, "{recovery}");
    assert_eq!(recovery["retried"], 1, "{recovery}");
    assert_eq!(recovery["retried_registered"], 1, "{recovery}");
    // It is a station again, and its odometry pose is a registration's.
    let g = graph::read_g2o(&dir.join("graph.g2o")).unwrap();
    assert_eq!(g.vertices.len(), FRAMES);
    let odometry = read_tum(&dir.join("odometry.tum")).unwrap();
    assert_eq!(odometry.len(), FRAMES);
    let d = live.inverse() * odometry[failed].pose;
    assert!(
        d.translation.vector.norm() < 0.005 && d.rotation.angle() < 0.5f64.to_radians(),
        "frame {failed} registered again {:.4} m / {:.3}° from its live pose",
        d.translation.vector.norm(),
        d.rotation.angle().to_degrees()
    );
}

#[test]
fn the_session_graph_round_trips_and_close_names_a_pair() {
    let w = walk();
    let path = w.replay.join("graph.g2o");
    let g = graph::read_g2o(&path).unwrap();
    assert_eq!(g.vertices.len(), FRAMES);
    let text = graph::to_g2o(&g);
    assert_eq!(graph::from_g2o(&text, &path).unwrap(), g);
    // The paper's experiments close the last station to the first by hand.
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("close");
    copy_outputs(&dir);
    let config = dir.join("lum.toml");
    std::fs::write(
        &config,
        "[adjust]\nmethod = \"translation-lum\"\n[adjust.loop_closure]\nenabled = false\n",
    )
    .unwrap();
    // The walk passes its start again around frame 140 (387° in 150 frames).
    let o = kinectd(&[
        "adjust",
        dir.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--close",
        "0:140",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let r = report(&dir);
    let closures = r["post_session"]["closures"].as_array().unwrap();
    assert_eq!(closures.len(), 1);
    assert_eq!(closures[0]["from"], 0);
    assert_eq!(closures[0]["to"], 140);
    assert_eq!(closures[0]["kept"], true);
    let g = graph::read_g2o(&dir.join("graph.g2o")).unwrap();
    assert_eq!(
        g.edges
            .iter()
            .filter(|e| e.kind == EdgeKind::Closure)
            .count(),
        1
    );
    // A pair that is not in the recording is a clear error.
    let o = kinectd(&["adjust", dir.to_str().unwrap(), "--close", "0:999"]);
    assert_eq!(o.status.code(), Some(66), "{}", stderr(&o));
    assert!(stderr(&o).contains("frames 0 to 149"), "{}", stderr(&o));
    let o = kinectd(&["adjust", dir.to_str().unwrap(), "--close", "7"]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
}

#[test]
fn what_the_session_kept_gives_the_same_result_as_reading_the_recording_again() {
    // The replay's post-session stage verified loops on the keyframes the
    // session kept ready and fused the map from the samples it kept;
    // `kinectd adjust` has neither and reads every frame again.
    let w = walk();
    let live = report(&w.replay);
    let post = &live["post_session"];
    let kept_frames = post["keyframes_from_session"]["frames"].as_u64().unwrap();
    assert!(
        kept_frames >= 10,
        "{kept_frames} keyframes kept by the session"
    );
    let fused = post["map"]["frames"].as_u64().unwrap();
    assert_eq!(post["map"]["frames_from_session"].as_u64().unwrap(), fused);
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("again");
    copy_outputs(&dir);
    adjust(&dir, "pose-graph");
    let again = report(&dir);
    let post_again = &again["post_session"];
    assert_eq!(post_again["keyframes_from_session"]["frames"], 0);
    assert_eq!(post_again["map"]["frames_from_session"], 0);
    // The same loops, the same trajectory, the same map.
    let verified = |r: &serde_json::Value| -> Vec<(u64, u64)> {
        r["post_session"]["loop_candidates"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["verified"] == true)
            .map(|c| (c["from"].as_u64().unwrap(), c["to"].as_u64().unwrap()))
            .collect()
    };
    assert_eq!(verified(&live), verified(&again));
    let a = read_tum(&w.replay.join("trajectory.tum")).unwrap();
    let b = read_tum(&dir.join("trajectory.tum")).unwrap();
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        let d = x.pose.inverse() * y.pose;
        assert!(
            d.translation.vector.norm() < 1e-6 && d.rotation.angle() < 1e-6,
            "at {}: {:?}",
            x.timestamp,
            d
        );
    }
    assert_eq!(post_again["map"]["frames"], post["map"]["frames"]);
    assert_eq!(post_again["map_points"], post["map_points"]);
}

#[test]
fn dropped_frames_are_registered_the_same_by_one_thread_and_by_several() {
    // What a session leaves for frames its live queue dropped: no pose in
    // odometry.tum and no station, the frames around them registered across
    // the gap. A run of three drops (a chain) and two single ones.
    let dropped = [20usize, 21, 22, 40, 60];
    let work = tempfile::tempdir().unwrap();
    let base = work.path().join("dropped");
    copy_outputs(&base);
    remove_stations(&base, &dropped);
    let mut odometry = read_tum(&base.join("odometry.tum")).unwrap();
    let kept: Vec<_> = (0..odometry.len())
        .filter(|k| !dropped.contains(k))
        .collect();
    odometry = kept.iter().map(|&k| odometry[k]).collect();
    write_tum(&base.join("odometry.tum"), "odometry with drops", &odometry).unwrap();
    let mut trajectories = Vec::new();
    for threads in [1, 2] {
        let dir = work.path().join(format!("threads-{threads}"));
        copy_outputs_from(&base, &dir);
        adjust_with(&dir, "threads", &format!("[adjust]\nthreads = {threads}\n"));
        let recovery = &report(&dir)["post_session"]["recovery"];
        assert_eq!(recovery["missing"], dropped.len() as u64, "{recovery}");
        assert_eq!(recovery["registered"], dropped.len() as u64, "{recovery}");
        assert_eq!(read_tum(&dir.join("odometry.tum")).unwrap().len(), FRAMES);
        trajectories.push(std::fs::read(dir.join("trajectory.tum")).unwrap());
    }
    // Prepared ahead on workers or one by one, the same registrations.
    assert!(trajectories[0] == trajectories[1]);
}
