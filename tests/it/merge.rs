//! `kinectd merge SESSION... --out DIR` (#29): sessions joined into one map.

use std::path::Path;

use kinectd::geometry::Pose;
use kinectd::trajectory::{read_tum, Stamped};

use super::{kinectd, replay_into as replay, report_json as report, stderr, stdout};

fn merge(sessions: &[&Path], out: &Path) -> std::process::Output {
    let mut args = vec!["merge"];
    args.extend(sessions.iter().map(|p| p.to_str().unwrap()));
    args.extend(["--out", out.to_str().unwrap()]);
    kinectd(&args)
}

/// ATE (m) of `est` against `truth` (times and poses).
fn ate(est: &[Stamped], truth: &[(f64, Pose)]) -> f64 {
    let gt: Vec<Stamped> = truth
        .iter()
        .map(|&(timestamp, pose)| Stamped { timestamp, pose })
        .collect();
    kinectd::eval::evaluate(est, &gt, 0.005).unwrap().ate_m.rmse
}

/// One walk in two sessions, the second recorded after the first, where
/// the first had been 3 s in: merged, both are in the first's frame, the
/// whole as accurate as the walk replayed uncut.
#[test]
fn two_sessions_that_share_places_merge_into_the_first_one_s_frame() {
    let walk = |from: usize, to: usize, first: usize| {
        super::revisiting_recording_from(8, &(from..=to).map(Some).collect::<Vec<_>>(), first)
    };
    let (a, truth_a) = walk(0, 119, 0);
    let (b, truth_b) = walk(90, 209, 130);
    let outs = tempfile::tempdir().unwrap();
    let (oa, ob, merged) = (
        outs.path().join("morning"),
        outs.path().join("afternoon"),
        outs.path().join("merged"),
    );
    replay(a.path(), &oa, &[]);
    replay(b.path(), &ob, &[]);
    let o = merge(&[&oa, &ob], &merged);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("2 in the frame of morning"),
        "{}",
        stdout(&o)
    );
    let r = report(&merged);
    let sessions = r["input"]["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), 2);
    assert!(sessions.iter().all(|s| s["joined"] == true), "{sessions:?}");
    assert_eq!(sessions[1]["frames"], serde_json::json!([120, 239]));
    assert_eq!(r["input"]["kind"], "merged");
    // Loops between the sessions: a place of one verified in the other.
    let across = r["post_session"]["loop_candidates"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["verified"] == true)
        .filter(|c| (c["from"].as_u64().unwrap() < 120) != (c["to"].as_u64().unwrap() < 120))
        .count();
    assert!(across >= 3, "{across} verified loops between the sessions");
    // Every frame, in time order, in the first session's frame: each pose
    // within 2 cm of the truth without any alignment.
    let trajectory = read_tum(&merged.join("trajectory.tum")).unwrap();
    let truth: Vec<(f64, Pose)> = truth_a.iter().chain(&truth_b).copied().collect();
    assert_eq!(trajectory.len(), truth.len());
    for (p, (t, true_pose)) in trajectory.iter().zip(&truth) {
        assert!((p.timestamp - t).abs() < 1e-3);
        let e = (p.pose.translation.vector - true_pose.translation.vector).norm();
        assert!(e < 0.02, "frame at {t}: {e:.3} m from the truth");
    }
    // Each session's own trajectory, in the merged frame.
    let own_b = read_tum(&merged.join("sessions/afternoon/trajectory.tum")).unwrap();
    assert_eq!(own_b.len(), 120);
    assert_eq!(own_b[0].pose, trajectory[120].pose);
    assert!(!merged.join("sessions/afternoon/map.ply").exists());
    // As accurate as the walk in one session (its frames 0..=209, the
    // same views): within 15 % of its ATE.
    let (whole, truth_whole) = walk(0, 209, 0);
    let ow = outs.path().join("whole");
    replay(whole.path(), &ow, &[]);
    let (merged_ate, whole_ate) = (
        ate(&trajectory, &truth),
        ate(&read_tum(&ow.join("trajectory.tum")).unwrap(), &truth_whole),
    );
    assert!(
        merged_ate <= 1.15 * whole_ate.max(0.002),
        "merged ATE {merged_ate:.4} m, one session {whole_ate:.4} m"
    );
    // The merged report reads back, and its frames are the sessions' lines.
    assert_eq!(r["frames"].as_array().unwrap().len(), 240);
    assert_eq!(r["frames"][130]["index"], 130);
    let o = kinectd(&["report", merged.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(std::fs::metadata(merged.join("map.ply")).unwrap().len() > 1000);
}

/// A session somewhere the others never were is not forced in: it is
/// written apart, in its own frame, with its own map, and said so. (The
/// second is a recording with its outputs beside its frames, as a session
/// directory holds them; the first a replay's output directory.)
#[test]
fn a_session_that_shares_no_place_is_written_apart() {
    let (a, _) = super::revisiting_recording(8, &(0..=59).map(Some).collect::<Vec<_>>());
    let (b, _) =
        super::revisiting_recording_from(8, &(180..=239).map(Some).collect::<Vec<_>>(), 70);
    let outs = tempfile::tempdir().unwrap();
    let (oa, ob, merged) = (
        outs.path().join("hall"),
        outs.path().join("garden"),
        outs.path().join("merged"),
    );
    replay(a.path(), &oa, &[]);
    std::fs::create_dir(&ob).unwrap();
    for f in std::fs::read_dir(b.path()).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, ob.join(f.file_name().unwrap())).unwrap();
    }
    replay(&ob, &ob, &[]);
    let o = merge(&[&oa, &ob], &merged);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("garden: 60 frames, apart"),
        "{}",
        stdout(&o)
    );
    let r = report(&merged);
    let sessions = r["input"]["sessions"].as_array().unwrap();
    assert_eq!(sessions[0]["joined"], true);
    assert_eq!(sessions[1]["joined"], false);
    // The merged trajectory and map are the first session's alone.
    assert_eq!(super::poses(&merged.join("trajectory.tum")), 60);
    let own = read_tum(&merged.join("sessions/garden/trajectory.tum")).unwrap();
    assert_eq!(own.len(), 60);
    assert!(
        own[0].pose.translation.vector.norm() < 1e-9,
        "its own origin"
    );
    let map = merged.join("sessions/garden/map.ply");
    assert_eq!(sessions[1]["map"], map.to_str().unwrap());
    assert!(std::fs::metadata(&map).unwrap().len() > 1000);
}

/// What merge cannot do is refused before anything is written, naming why.
#[test]
fn merge_refuses_what_it_cannot_join() {
    let (a, _) = super::revisiting_recording(8, &(0..=29).map(Some).collect::<Vec<_>>());
    let (b, _) = super::revisiting_recording(8, &(20..=49).map(Some).collect::<Vec<_>>());
    let outs = tempfile::tempdir().unwrap();
    let (oa, ob) = (outs.path().join("one"), outs.path().join("two"));
    replay(a.path(), &oa, &[]);
    replay(b.path(), &ob, &[]);
    let out = outs.path().join("merged");
    let refused = |sessions: &[&Path], out: &Path, code: i32, words: &[&str]| {
        let o = merge(sessions, out);
        assert_eq!(o.status.code(), Some(code), "{}", stderr(&o));
        let e = stderr(&o);
        assert!(words.iter().all(|w| e.contains(w)), "{e}");
    };
    // Recorded at the same time: not one sensor, one session after another.
    refused(&[&oa, &ob], &out, 66, &["one", "two", "overlap in time"]);
    // One session named twice.
    refused(&[&oa, &oa], &out, 64, &["both named one"]);
    // Into one of the sessions.
    refused(&[&oa, &ob], &ob, 64, &["is one of the sessions"]);
    // A directory that was never registered.
    let empty = outs.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    refused(&[&oa, &empty], &out, 66, &["empty", "odometry.tum"]);
    assert!(!out.exists(), "nothing is written");
    // One session is for `kinectd adjust`.
    let o = merge(&[&oa], &out);
    assert_ne!(o.status.code(), Some(0));
}
