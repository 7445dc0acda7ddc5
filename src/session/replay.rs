//! `kinectd replay`: a recording (fakenect folder, TUM folder or kinectd
//! session) through the whole method, into an output directory.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use tracing::info;

use super::run::{self, RunSummary, Session};
use crate::config::Config;
use crate::error::AppError;
use crate::progress::StatusSink;
use crate::recording::layout::OutputDir;
use crate::recording::recorder::RecorderError;
use crate::source::replay::{self, Pace, Paced};
use crate::source::FrameSource;

/// One replay.
pub struct Replay<'a> {
    pub input: &'a Path,
    pub out: &'a Path,
    pub pace: Pace,
    /// `--calibration FILE`; else the input's own, else the defaults.
    pub calibration: Option<&'a Path>,
    pub config: &'a Config,
    pub stop: Arc<AtomicBool>,
    pub status: &'a dyn StatusSink,
    /// `--continue DIR`: continue in that session's map.
    pub continue_from: Option<&'a Path>,
}

/// What a replay did.
pub struct Replayed {
    pub summary: RunSummary,
    /// The input's ground truth, when it has one.
    pub groundtruth: Option<PathBuf>,
}

/// Replays `r.input` into `r.out`. An output directory that holds another
/// recording is refused; replaying a session into itself rewrites its
/// outputs and never its frames.
pub fn replay(r: Replay<'_>) -> Result<Replayed, AppError> {
    let kind = replay::detect(r.input)?;
    let calibration = super::calibration::resolve(r.calibration, Some(r.input), kind)?;
    let out = OutputDir::new(r.out);
    let same_dir = std::fs::canonicalize(r.input)
        .ok()
        .zip(std::fs::canonicalize(r.out).ok())
        .is_some_and(|(a, b)| a == b);
    if out.holds_recording() && !same_dir {
        return Err(RecorderError::Exists {
            dir: r.out.to_owned(),
        }
        .into());
    }
    // Before anything is written: a map that cannot be read is refused first.
    let prior = r
        .continue_from
        .map(|dir| super::continuation::places(dir, &calibration, r.config))
        .transpose()?;
    std::fs::create_dir_all(r.out).map_err(|source| crate::io::WriteError {
        path: r.out.to_owned(),
        source,
    })?;
    let source = replay::open(r.input, &r.config.replay)?;
    info!(
        "replaying {} ({}), {} frames, calibration {}",
        r.input.display(),
        kind.name(),
        source.info().frames.unwrap_or(0),
        calibration.origin
    );
    let groundtruth = source.info().groundtruth.clone();
    let source: Box<dyn FrameSource> = match r.pace {
        Pace::Fast => source,
        Pace::Recorded => Box::new(Paced::new(source)),
    };
    let reopen = || replay::open_reader(r.input, &r.config.replay);
    let summary = run::run(
        Session {
            source,
            calibration: &calibration,
            config: r.config,
            register: true,
            recorder: None,
            manifest: None,
            out: &out,
            stop: r.stop,
            status: r.status,
            prior,
        },
        &reopen,
        &|| None,
    )?;
    Ok(Replayed {
        summary,
        groundtruth,
    })
}
