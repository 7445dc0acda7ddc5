//! `kinectd demo` and `kinectd replay` of what it recorded.

use super::{kinectd, metric, poses, stderr, stdout};

#[test]
fn demo_100_frame_walk_is_within_1cm_ate_and_replays_identically() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = kinectd(&["demo", "--frames", "100", "--out", out.to_str().unwrap()]);
    assert!(
        o.status.success(),
        "demo failed: {}\n{}",
        stdout(&o),
        stderr(&o)
    );
    let text = stdout(&o);
    // The bar: within 1 cm ATE of the synthetic truth on a 100-frame walk.
    let ate = metric(&text, "ate_rmse_m").expect("demo prints the ATE");
    assert!(ate < 0.01, "demo ATE {ate} m:\n{text}");
    assert!(
        text.contains(out.to_str().unwrap()),
        "demo says where the outputs are"
    );

    // Outputs: one pose per frame, a map a PLY parser reads, a report.
    assert_eq!(poses(&out.join("odometry.tum")), 100);
    assert_eq!(poses(&out.join("trajectory.tum")), 100);
    let mut f = std::fs::File::open(out.join("map.ply")).unwrap();
    let ply = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new()
        .read_ply(&mut f)
        .unwrap();
    assert!(
        ply.payload["vertex"].len() > 100_000,
        "map has {} points",
        ply.payload["vertex"].len()
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["frames"].as_array().unwrap().len(), 100);
    assert_eq!(report["totals"]["frames"], 100);
    assert_eq!(report["post_session"]["adjusted"], true);
    assert_eq!(report["post_session"]["method"], "pose-graph");
    assert!(out.join("graph.g2o").is_file());
    // The bundle adjustment: kept, no worse than the pose graph against the
    // truth, each weighting recorded, its landmarks in landmarks.ply.
    let bundle = &report["post_session"]["bundle"];
    assert_eq!(bundle["applied"], true, "{bundle}");
    let pose_graph = bundle["pose_graph_ate_m"].as_f64().unwrap();
    let runs = bundle["runs"].as_array().unwrap();
    let names: Vec<&str> = runs
        .iter()
        .map(|r| r["weighting"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["xyz", "none", "z"]);
    assert!(
        (runs[0]["ate_m"].as_f64().unwrap() - ate).abs() < 1e-4,
        "trajectory.tum is the kept weighting's: {bundle}"
    );
    assert!(
        ate <= pose_graph * 1.02,
        "ATE {ate} against the pose graph's {pose_graph}"
    );
    let mut f = std::fs::File::open(out.join("landmarks.ply")).unwrap();
    let landmarks = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new()
        .read_ply(&mut f)
        .unwrap();
    assert_eq!(
        landmarks.payload["vertex"].len() as u64,
        runs[0]["landmarks"].as_u64().unwrap()
    );
    assert!(report["frames"][5]["icp"]["iterations"].as_u64().unwrap() > 0);
    assert!(
        report["frames"][5]["timings_ms"]["icp_ms"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    let manifest = std::fs::read_to_string(out.join("session.toml")).unwrap();
    assert!(
        manifest.contains("complete = true") && manifest.contains("frames = 100"),
        "{manifest}"
    );

    // The recording is a kinectd session: replaying it gives the same result.
    let again = dir.path().join("again");
    let o = kinectd(&[
        "replay",
        out.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
        "--pace",
        "fast",
    ]);
    assert!(o.status.success(), "replay failed: {}", stderr(&o));
    assert_eq!(poses(&again.join("trajectory.tum")), 100);
    // Where the time went: every phase, adding up to the total, and the
    // same line on the terminal.
    let replayed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(again.join("report.json")).unwrap()).unwrap();
    let phases = &replayed["totals"]["phases_s"];
    let phase = |name: &str| phases[name].as_f64().unwrap_or(-1.0);
    let parts: f64 = [
        "registration",
        "re_registration",
        "loop_closure",
        "adjustment",
        "map",
        "mesh",
        "writing",
    ]
    .iter()
    .map(|n| {
        assert!(phase(n) >= 0.0, "{n} in {phases}");
        phase(n)
    })
    .sum();
    assert!(
        phase("registration") > 0.0 && phase("map") > 0.0 && phase("mesh") > 0.0,
        "{phases}"
    );
    assert_eq!(
        phase("registration"),
        replayed["totals"]["wall_s"].as_f64().unwrap()
    );
    assert!(
        parts <= phase("total") + 1e-6 && parts > 0.9 * phase("total"),
        "{phases}"
    );
    assert!(stdout(&o).contains("time: registration "), "{}", stdout(&o));
    let replay_ate = metric(&stdout(&o), "ate_rmse_m")
        .expect("replay of a session with ground truth prints the ATE");
    // Same frames, same pipeline; the host times went through the 1 µs file names.
    assert!(
        (replay_ate - ate).abs() < 1e-3,
        "demo {ate} vs replay {replay_ate}"
    );

    // A second demo into the same directory replaces the first (it is synthetic) ...
    let o = kinectd(&["demo", "--frames", "3", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(poses(&out.join("trajectory.tum")), 3);
    // ... but it never writes over a recording that is not a demo.
    std::fs::write(
        out.join("session.toml"),
        std::fs::read_to_string(out.join("session.toml"))
            .unwrap()
            .replace("\"synthetic\"", "\"device\""),
    )
    .unwrap();
    let o = kinectd(&["demo", "--frames", "3", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(73), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("already holds a recording"),
        "{}",
        stderr(&o)
    );
}
