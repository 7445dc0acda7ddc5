//! `kinectd adjust DIR`, and the service at start-up for the sessions a
//! crash left unfinished: the post-session stage run again on a session or
//! output directory, from its files alone. A session that did not end
//! (killed, or the power cut) is repaired to its last whole frame first,
//! finished with a report of its own, and marked recovered.

use std::path::{Path, PathBuf};

use tracing::warn;

use super::report::{replace_post_session, write_recovered_report};
use crate::adjust::odometry::SessionOdometry;
use crate::adjust::{PostSession, PostSessionError, PostSessionInput};
use crate::config::Config;
use crate::error::AppError;
use crate::progress::ProgressMode;
use crate::recording::layout::OutputDir;
use crate::recording::manifest::Manifest;
use crate::recording::recovery;
use crate::source::replay;

/// What [`adjust_session`] did.
pub struct Adjusted {
    pub post: PostSession,
    /// The recording the session's outputs were made from.
    pub recording: PathBuf,
    /// The frames an unfinished session was finished from, when it was one
    /// (its `session.toml` now has `[recovered]`).
    pub recovered: Option<usize>,
}

/// Runs the post-session stage again on `dir`, with `closures` (`--close
/// A:B`) added; see the module docs.
pub fn adjust_session(
    dir: &Path,
    calibration: Option<&Path>,
    config: &Config,
    closures: &[(usize, usize)],
    progress: ProgressMode,
) -> Result<Adjusted, AppError> {
    let out = OutputDir::new(dir);
    let unfinished = match out.manifest().is_file() {
        true => Some(Manifest::load(&out.manifest())?).filter(|m| !m.complete),
        false => None,
    };
    let repairs = match &unfinished {
        Some(_) => recovery::repair(&out),
        // A finished session can still hold an output a kill interrupted.
        None if out.holds_recording() => recovery::remove_parts(&out),
        None => Ok(Vec::new()),
    }
    .map_err(|e| AppError::Output {
        path: e.path,
        source: e.source,
    })?;
    for n in &repairs {
        warn!("{}: {n}", dir.display());
    }
    if !out.odometry().is_file() {
        return Err(AppError::NoInput(match unfinished {
            Some(_) => format!(
                "{} is an unfinished recording that was not being registered (no odometry.tum): \
                 register it with `kinectd replay {} --out OTHER_DIR`",
                dir.display(),
                dir.display()
            ),
            None => format!(
                "{} has no odometry.tum: run `kinectd replay` or `kinectd capture` into it first",
                dir.display()
            ),
        }));
    }
    let recording = recording_of(dir)?;
    let kind = replay::detect(&recording)?;
    let calibration = super::calibration::resolve(calibration, Some(&recording), kind)?;
    let reader = replay::open_reader(&recording, &config.replay)?;
    let odometry = SessionOdometry::read(&out).map_err(PostSessionError::from)?;
    let post = super::run::post_session(
        &PostSessionInput {
            reader: reader.as_ref(),
            calibration: &calibration,
            registration: &config.registration,
            adjust: &config.adjust,
            map: &config.map,
            mesh: &config.mesh,
            closures,
            out: &out,
            sessions: &[],
            progress,
        },
        odometry,
    )?;
    if !replace_post_session(&out, &post)? {
        // The command that made the session died before its report.
        write_recovered_report(&out, reader.info(), &calibration, config, &post)?;
    }
    crate::report::write(dir, progress)?;
    let mut recovered = None;
    if let Some(manifest) = &unfinished {
        // Last: a session killed again while being finished is still unfinished.
        manifest.save_recovered(reader.len(), repairs.join("; "), &out.manifest())?;
        recovered = Some(reader.len());
    }
    Ok(Adjusted {
        post,
        recording,
        recovered,
    })
}

/// The recording whose outputs are in `dir`: `dir` itself when it is one,
/// else the input named in its report.json (a replay written elsewhere).
pub(super) fn recording_of(dir: &Path) -> Result<PathBuf, AppError> {
    if replay::detect(dir).is_ok() {
        return Ok(dir.to_owned());
    }
    let report = OutputDir::new(dir).report();
    let input = match crate::report::json::read(&report) {
        Ok(r) => r.input["path"].as_str().map(PathBuf::from),
        Err(e) if e.is_missing() => None,
        Err(e) => return Err(e.into()),
    };
    match input {
        Some(p) if replay::detect(&p).is_ok() => Ok(p),
        _ => Err(AppError::NoInput(format!(
            "{} holds no recording, and its {} names none that can be read",
            dir.display(),
            report.display()
        ))),
    }
}
