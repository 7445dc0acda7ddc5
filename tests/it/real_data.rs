//! Real Kinect data from `../shared/data` (not committed; licences differ).
//! Where the data is absent (a CI machine without it), the test says so and
//! checks nothing.

use super::{kinectd, metric, poses, shared_data, stderr, stdout};

#[test]
fn redkitchen_replay_is_within_2cm_ate() {
    let Some(input) = shared_data("7scenes-redkitchen-150-199") else {
        eprintln!("SKIPPED: ../shared/data/7scenes-redkitchen-150-199 is not on this machine");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = kinectd(&[
        "replay",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--pace",
        "fast",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(poses(&out.join("trajectory.tum")), 50);
    let e = kinectd(&[
        "eval",
        "--gt",
        input.join("groundtruth.txt").to_str().unwrap(),
        "--est",
        out.join("trajectory.tum").to_str().unwrap(),
    ]);
    let ate = metric(&stdout(&e), "ate_rmse_m").unwrap();
    // Measured 9.5 mm with ICP alone (issue #2 note); 2 cm catches a regression
    // without tracking noise in the last millimetre.
    assert!(ate < 0.02, "ATE {ate} m\n{}", stdout(&e));
}
