//! `--continue DIR` (#29): a session continued in an earlier session's map.

use super::{replay_into as replay, report_json as report};

/// Two sessions of one walk: the first shows its frames 0..=119, the second
/// 90..=209, starting where the first was 3 s in. The second, continued
/// in the first's map, relocalises into it at once, and its whole
/// trajectory (the frames before the join too) is in the first's frame.
#[test]
fn a_session_continued_where_an_earlier_one_was_is_in_the_earlier_one_s_frame() {
    let (a, _) = super::revisiting_recording(8, &(0..=119).map(Some).collect::<Vec<_>>());
    let (b, truth) = super::revisiting_recording(8, &(90..=209).map(Some).collect::<Vec<_>>());
    let outs = tempfile::tempdir().unwrap();
    let (oa, ob) = (outs.path().join("kitchen"), outs.path().join("again"));
    replay(a.path(), &oa, &[]);
    replay(b.path(), &ob, &["--continue", oa.to_str().unwrap()]);
    let r = report(&ob);
    let joined = r["totals"]["continued"]["joined_at"].as_u64();
    assert_eq!(r["totals"]["continued"]["session"], "kitchen");
    assert!(joined.is_some_and(|k| k <= 10), "joined at {joined:?}");
    let first = r["frames"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["relocalisation"]["session"] == "kitchen")
        .expect("a frame relocalised into the earlier map");
    assert_eq!(first["index"].as_u64(), joined);
    // Its frame holds the earlier session's (the gauge).
    let g2o = std::fs::read_to_string(ob.join("graph.g2o")).unwrap();
    assert!(g2o.contains(&format!("FIX {}\n", joined.unwrap())));
    // In the first session's frame (the walk's first frame), every pose
    // within 2 cm of the truth, without any alignment.
    let trajectory = kinectd::trajectory::read_tum(&ob.join("trajectory.tum")).unwrap();
    assert_eq!(trajectory.len(), truth.len());
    for (p, (t, true_pose)) in trajectory.iter().zip(&truth) {
        assert!((p.timestamp - t).abs() < 1e-3);
        let e = (p.pose.translation.vector - true_pose.translation.vector).norm();
        assert!(
            e < 0.02,
            "frame at {t}: {e:.3} m from the truth in the earlier frame"
        );
    }
    // `kinectd adjust` finds the same from the files.
    let before = std::fs::read(ob.join("trajectory.tum")).unwrap();
    let o = super::kinectd(&["adjust", ob.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", super::stderr(&o));
    assert_eq!(std::fs::read(ob.join("trajectory.tum")).unwrap(), before);
}

/// A second session somewhere the first never was keeps its own frame and
/// says so; a directory with no map to continue in is refused.
#[test]
fn a_session_that_never_sees_the_earlier_map_keeps_its_own_frame() {
    let (a, _) = super::revisiting_recording(8, &(0..=59).map(Some).collect::<Vec<_>>());
    let (b, _) = super::revisiting_recording(8, &(180..=239).map(Some).collect::<Vec<_>>());
    let outs = tempfile::tempdir().unwrap();
    let (oa, ob) = (outs.path().join("first"), outs.path().join("elsewhere"));
    replay(a.path(), &oa, &[]);
    let o = replay(b.path(), &ob, &["--continue", oa.to_str().unwrap()]);
    assert!(
        super::stderr(&o).contains("never saw a place of first"),
        "{}",
        super::stderr(&o)
    );
    let r = report(&ob);
    assert_eq!(
        r["totals"]["continued"],
        serde_json::json!({"session": "first", "joined_at": null})
    );
    let trajectory = kinectd::trajectory::read_tum(&ob.join("trajectory.tum")).unwrap();
    assert_eq!(trajectory.len(), 60);
    assert!(
        trajectory[0].pose.translation.vector.norm() < 1e-9,
        "its own origin"
    );
    // Nothing to continue in: refused before anything runs, naming it.
    let nothing = outs.path().join("nothing");
    std::fs::create_dir(&nothing).unwrap();
    let refused = outs.path().join("refused");
    let o = super::kinectd(&[
        "replay",
        b.path().to_str().unwrap(),
        "--out",
        refused.to_str().unwrap(),
        "--continue",
        nothing.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(66), "{}", super::stderr(&o));
    let e = super::stderr(&o);
    assert!(e.contains("nothing") && e.contains("trajectory.tum"), "{e}");
    assert!(!refused.exists(), "nothing is written");
}
