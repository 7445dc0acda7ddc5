//! `kinectd eval` through the command line.

use super::{kinectd, metric, stdout};

#[test]
fn eval_prints_the_hand_computed_case_on_its_last_line() {
    // A unit square walked corner to corner; the estimate is the square
    // scaled by 1.2 about its centre and moved rigidly: ATE = 0.1·√2 m,
    // RPE = 200 mm per 1 m step (see eval.rs for the derivation).
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    let est = dir.path().join("est.tum");
    std::fs::write(
        &gt,
        "# truth\n1.0 0 0 0 0 0 0 1\n1.5 1 0 0 0 0 0 1\n2.0 1 1 0 0 0 0 1\n2.5 0 1 0 0 0 0 1\n",
    )
    .unwrap();
    // Estimate moved by (5, −2, 1), no rotation; corners at 0.5 ± 0.6.
    std::fs::write(&est, "1.004 4.9 -2.1 1 0 0 0 1\n1.504 6.1 -2.1 1 0 0 0 1\n2.004 6.1 -0.9 1 0 0 0 1\n2.504 4.9 -0.9 1 0 0 0 1\n").unwrap();
    let o = kinectd(&[
        "eval",
        "--gt",
        gt.to_str().unwrap(),
        "--est",
        est.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let text = stdout(&o);
    let last = text.lines().last().unwrap();
    assert!(
        last.starts_with("ate_rmse_m=")
            && last.contains(" rpe_trans_mm=")
            && last.contains(" rpe_rot_deg="),
        "{last}"
    );
    assert!(
        (metric(&text, "ate_rmse_m").unwrap() - 0.141421).abs() < 1e-6,
        "{text}"
    );
    assert!(
        (metric(&text, "rpe_trans_mm").unwrap() - 200.0).abs() < 1e-3,
        "{text}"
    );
    assert!(metric(&text, "rpe_rot_deg").unwrap().abs() < 1e-4, "{text}");
}
