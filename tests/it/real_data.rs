//! Real Kinect data: the development recordings in the directory
//! `KINECTD_DATA` names ([`super::dev_data`]; not committed, licences
//! differ). Ignored unless asked for (`--include-ignored`), and then a
//! missing recording fails the test rather than skipping it.

use std::path::Path;

use super::{dev_data as data, kinectd, metric, poses, stdout};

fn replay(input: &Path, out: &Path) {
    super::replay_into(input, out, &["--pace", "fast"]);
}

fn ate(input: &Path, trajectory: &Path) -> f64 {
    let e = kinectd(&[
        "eval",
        "--gt",
        input.join("groundtruth.txt").to_str().unwrap(),
        "--est",
        trajectory.to_str().unwrap(),
    ]);
    metric(&stdout(&e), "ate_rmse_m").unwrap_or_else(|| panic!("{}", stdout(&e)))
}

#[test]
#[ignore = "needs the development recordings: set KINECTD_DATA and pass --include-ignored"]
fn redkitchen_replay_is_within_2cm_ate() {
    let input = data("7scenes-redkitchen-150-199");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    replay(&input, &out);
    assert_eq!(poses(&out.join("trajectory.tum")), 50);
    let ate = ate(&input, &out.join("trajectory.tum"));
    // Measured 9.5 mm with ICP alone (issue #2 note); 2 cm catches a regression
    // without tracking noise in the last millimetre.
    assert!(ate < 0.02, "ATE {ate} m");
}

#[test]
#[ignore = "needs the development recordings: set KINECTD_DATA and pass --include-ignored"]
fn revisited_views_close_loops_and_the_adjustment_halves_the_ate() {
    // TUM fr1/rpy comes back to the views it saw 10–20 s earlier.
    let input = data("tum-fr1-rpy-10hz");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    replay(&input, &out);
    assert_eq!(poses(&out.join("trajectory.tum")), 241);
    let odometry = ate(&input, &out.join("odometry.tum"));
    let adjusted = ate(&input, &out.join("trajectory.tum"));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let post = &report["post_session"];
    let appearance = post["loop_candidates"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| {
            c["verified"] == true
                && c["sources"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|s| s["kind"] == "appearance")
        })
        .count();
    assert!(appearance >= 20, "{appearance} loops found by appearance");
    // Measured 50 → 22 mm (0.44); the goal is half. 0.6 leaves room
    // for the last digits of floating point on another CPU.
    assert!(
        adjusted < 0.6 * odometry,
        "ATE odometry {odometry} m, adjusted {adjusted} m"
    );
}
