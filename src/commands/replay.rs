//! `kinectd replay INPUT --out DIR [--pace recorded|fast] [--calibration FILE] [--weights none|z|xyz] [--config FILE] [--view [ADDR]] [--continue DIR]`.

use std::path::Path;

use tracing::warn;

use super::print::print_summary;
use crate::error::AppError;
use crate::eval;
use crate::recording::layout::OutputDir;
use crate::registration::weights::Weighting;
use crate::session::replay::{replay, Replay};
use crate::source::replay::Pace;
use crate::trajectory::BENCHMARK_MAX_DT_S;

pub fn run(
    input: &Path,
    out_dir: &Path,
    (pace, continue_from): (Pace, Option<&Path>),
    calibration: Option<&Path>,
    weights: Option<Weighting>,
    config: Option<&Path>,
    view: Option<&str>,
) -> Result<(), AppError> {
    let mut config = super::load_config(config)?;
    if let Some(weights) = weights {
        config.registration.coarse.weights = weights;
    }
    let terminal = super::terminal_status(&config);
    let view = super::view::InProcess::start(view, &config, out_dir)?;
    let mut tee = None;
    let status = super::view::with_view(&terminal, &view, &mut tee);
    let done = replay(Replay {
        input,
        out: out_dir,
        pace,
        calibration,
        config: &config,
        stop: super::shutdown_flag(),
        status,
        continue_from,
    })?;
    // Every client gets the session's last events before the page's server stops.
    drop(view);
    let out = OutputDir::new(out_dir);
    print_summary("replay", &out, &done.summary);
    if let Some(gt) = done.groundtruth {
        match eval::evaluate_files(&gt, &out.trajectory(), BENCHMARK_MAX_DT_S) {
            Ok(ev) => println!("against {}: {}", gt.display(), ev.summary_line()),
            Err(e) => warn!("could not evaluate against {}: {e}", gt.display()),
        }
    }
    Ok(())
}
