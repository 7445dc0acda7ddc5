//! `kinectd merge SESSION... --out DIR [--calibration FILE] [--config FILE]`.

use std::path::{Path, PathBuf};

use super::print::{print_map_and_page, print_post_session};
use crate::error::AppError;
use crate::recording::layout::OutputDir;
use crate::session::merge::merge_sessions;

pub fn run(
    sessions: &[PathBuf],
    out_dir: &Path,
    calibration: Option<&Path>,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let config = super::load_config(config)?;
    let merged = merge_sessions(
        sessions,
        out_dir,
        calibration,
        &config,
        super::progress_mode(&config),
    )?;
    let out = OutputDir::new(out_dir);
    let post = &merged.post;
    let joined = merged.sessions.iter().filter(|s| s.joined).count();
    println!(
        "kinectd merge: {} sessions, {} frames; {joined} in the frame of {}",
        merged.sessions.len(),
        post.frames,
        merged.sessions[0].name
    );
    for s in &merged.sessions {
        let frames = s.frames.map_or(0, |[a, b]| b + 1 - a);
        match &s.map {
            None => println!("  {}: {frames} frames, joined  ({})", s.name, s.trajectory.display()),
            Some(map) => println!(
                "  {}: {frames} frames, apart: it shares no verified place with the others  ({}, {})",
                s.name,
                s.trajectory.display(),
                map.display()
            ),
        }
    }
    print_post_session(&out, post);
    print_map_and_page(&out, post);
    Ok(())
}
