//! `kinectd demo [--out DIR] [--frames N] [--seed S] [--config FILE]`.

use std::path::Path;

use super::print::{disk_full, print_summary};
use crate::error::AppError;
use crate::eval;
use crate::recording::layout::OutputDir;
use crate::trajectory::BENCHMARK_MAX_DT_S;

pub fn run(
    out_dir: &Path,
    frames: Option<usize>,
    seed: Option<u64>,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let mut config = super::load_config(config)?;
    if let Some(n) = frames {
        config.synthetic.frames = n;
    }
    if let Some(s) = seed {
        config.synthetic.seed = s;
    }
    // The file was valid: what fails now came from --frames or --seed.
    config.validate().map_err(AppError::Usage)?;
    let out = OutputDir::new(out_dir);
    let summary = crate::session::demo::demo(
        out_dir,
        &config,
        super::shutdown_flag(),
        &super::terminal_status(&config),
        &|| {
            println!(
                "kinectd demo: rendering a {}-frame walk through a synthetic room (seed {}) into {}",
                config.synthetic.frames,
                config.synthetic.seed,
                out_dir.display()
            );
        },
    )?;
    print_summary("demo", &out, &summary);
    disk_full(&summary.ending, out_dir)?;
    let ev = eval::evaluate_files(&out.groundtruth(), &out.trajectory(), BENCHMARK_MAX_DT_S)?;
    println!(
        "against the synthetic ground truth ({}): {}",
        out.groundtruth().display(),
        ev.summary_line()
    );
    println!(
        "the recording in {} replays with `kinectd replay {} --out OTHER_DIR` or `fakenect {} PROGRAM`",
        out_dir.display(),
        out_dir.display(),
        out_dir.display()
    );
    Ok(())
}
