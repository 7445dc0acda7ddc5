//! `kinectd adjust DIR [--close A:B]... [--calibration FILE] [--config FILE]`.

use std::path::Path;

use super::print::{print_map_and_page, print_post_session};
use crate::error::AppError;
use crate::recording::layout::OutputDir;
use crate::session::adjust::adjust_session;

pub fn run(
    dir: &Path,
    calibration: Option<&Path>,
    config: Option<&Path>,
    close: &[String],
) -> Result<(), AppError> {
    let config = super::load_config(config)?;
    let closures = close
        .iter()
        .map(|c| parse_closure(c))
        .collect::<Result<Vec<_>, _>>()?;
    let done = adjust_session(
        dir,
        calibration,
        &config,
        &closures,
        super::progress_mode(&config),
    )?;
    let out = OutputDir::new(dir);
    if let Some(frames) = done.recovered {
        println!(
            "kinectd adjust: {} did not end cleanly; finished from its {frames} recorded frames and marked recovered in {}",
            dir.display(),
            out.manifest().display()
        );
    }
    let post = &done.post;
    println!(
        "kinectd adjust: {} frames of {}",
        post.frames,
        done.recording.display()
    );
    print_post_session(&out, post);
    print_map_and_page(&out, post);
    Ok(())
}

/// `A:B` of `--close`.
fn parse_closure(text: &str) -> Result<(usize, usize), AppError> {
    let bad = || {
        AppError::Usage(format!(
            "--close {text}: expected two frame indices A:B (e.g. --close 0:74, the last frame to the first)"
        ))
    };
    let (a, b) = text.split_once(':').ok_or_else(bad)?;
    let (a, b): (usize, usize) = (
        a.trim().parse().map_err(|_| bad())?,
        b.trim().parse().map_err(|_| bad())?,
    );
    if a == b {
        return Err(bad());
    }
    Ok((a.min(b), a.max(b)))
}
