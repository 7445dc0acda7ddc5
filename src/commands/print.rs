//! What the commands that run a session print at the end.

use crate::adjust::PostSession;
use crate::recording::layout::OutputDir;
use crate::session::run::RunSummary;

/// The summary a command prints at the end.
pub fn print_summary(command: &str, out: &OutputDir, s: &RunSummary) {
    let Some(post) = &s.post else {
        println!(
            "kinectd {command}: {} frames recorded in {} (not registered)",
            s.totals.frames_in,
            out.root.display()
        );
        return;
    };
    let t = &s.totals;
    println!(
        "kinectd {command}: {} frames ({} registered, {} failed) at {:.1} fps; {} dropped, {} unreadable",
        t.frames, t.registered, t.failed, t.fps, t.drops.registration_queue, t.drops.bad_frames
    );
    if t.caught_up > 0 {
        println!(
            "  {} frames caught up with SIFT on the image halved ([pipeline] catch_up)",
            t.caught_up
        );
    }
    println!("outputs in {}:", out.root.display());
    println!("  {}", out.odometry().display());
    print_post_session(out, post);
    println!(
        "  {}  ({} points, {} m voxels)",
        out.map().display(),
        post.map_points,
        post.map_voxel_m
    );
    println!("  {}", out.report().display());
    println!(
        "  {}  (the figures: open it in a browser)",
        out.report_html().display()
    );
    let p = &t.phases_s;
    let end_to_end = if p.total > 0.0 {
        t.frames as f64 / p.total
    } else {
        0.0
    };
    println!("time: {} ({end_to_end:.1} fps end to end)", p.line());
}

/// What the post-session stage did, for the terminal.
/// The map and the page a post-session job (adjust, merge) wrote.
pub fn print_map_and_page(out: &OutputDir, post: &PostSession) {
    println!(
        "  {}  ({} points from {} frames)",
        out.map().display(),
        post.map_points,
        post.map.frames
    );
    if out.report_html().is_file() {
        println!("  {}", out.report_html().display());
    }
}

pub fn print_post_session(out: &OutputDir, post: &PostSession) {
    println!("  {}  ({})", out.trajectory().display(), post.note);
    if post.recovery.missing > 0 {
        println!(
            "  {} frames the live registration dropped: {} registered from the recording, {} interpolated",
            post.recovery.missing,
            post.recovery.registered,
            post.interpolated_frames
        );
    }
    if post.recovery.retried > 0 {
        println!(
            "  {} frames whose live registration failed: {} registered after the session",
            post.recovery.retried, post.recovery.retried_registered
        );
    }
    if post.keyframes > 0 {
        let verified = post.loop_candidates.iter().filter(|c| c.verified).count();
        println!(
            "  loop closure: {} keyframes, {} candidates, {} verified, {} kept; largest correction {:.3} m / {:.2}°",
            post.keyframes,
            post.loop_candidates.len(),
            verified,
            post.loop_edges_kept,
            post.largest_correction_m,
            post.largest_correction_deg
        );
    }
    println!("  {}", out.graph().display());
}

/// A session whose recording stopped for disk space is finalized, and
/// its command fails so that the operator hears of it.
pub fn disk_full(
    ending: &crate::pipeline::Ending,
    out: &std::path::Path,
) -> Result<(), crate::error::AppError> {
    match ending {
        crate::pipeline::Ending::DiskFull { reason, .. } => Err(crate::error::AppError::DiskFull {
            reason: reason.clone(),
            out: out.to_owned(),
        }),
        _ => Ok(()),
    }
}
