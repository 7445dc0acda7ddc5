//! A session's `report.json` ([`crate::report::json`]): built from what its
//! frames and its post-session stage gave, or, for a session a kill left
//! unfinished, from what the files on disk still tell; and its
//! `post_session` section replaced when the session is adjusted again.

use std::collections::BTreeMap;

use serde_json::json;
use serde_json::value::RawValue;

use crate::adjust::PostSession;
use crate::calibration::Calibration;
use crate::config::Config;
use crate::error::AppError;
use crate::io::json::{check, write_json, JsonError, NotFinite};
use crate::pipeline::frame_log::{remove_log, LoggedFrames};
use crate::pipeline::totals::{Phases, Totals};
use crate::pipeline::{Ending, PipelineOutcome};
use crate::recording::layout::OutputDir;
use crate::report::json::Report;
use crate::source::SourceInfo;

fn software() -> String {
    format!("kinectd {}", env!("CARGO_PKG_VERSION"))
}

/// `value` as JSON for the `part` of `report.json`, or an error naming the
/// part and the reason: a number JSON cannot hold (NaN, ±∞: serde_json
/// would write `null`), or a value serde_json refuses.
fn report_value(
    out: &OutputDir,
    part: &str,
    value: &impl serde::Serialize,
) -> Result<serde_json::Value, JsonError> {
    let refused = |problem: NotFinite| JsonError::NotFinite {
        path: out.report(),
        problem: problem.within(part),
    };
    check(value).map_err(refused)?;
    serde_json::to_value(value).map_err(|e| refused(NotFinite::Other(e.to_string())))
}

/// The source's description: its paths made absolute, so that `kinectd
/// adjust` and `kinectd report` find the input and its ground truth from
/// any working directory.
pub fn input_json(out: &OutputDir, info: &SourceInfo) -> Result<serde_json::Value, JsonError> {
    let mut input = report_value(out, "input", info)?;
    for key in ["path", "groundtruth"] {
        if let Some(abs) = input[key]
            .as_str()
            .and_then(|p| std::fs::canonicalize(p).ok())
        {
            input[key] = abs.display().to_string().into();
        }
    }
    Ok(input)
}

/// The calibration as its file's keys, with where it came from.
fn calibration_json(out: &OutputDir, c: &Calibration) -> Result<serde_json::Value, JsonError> {
    Ok(json!({ "origin": c.origin, "values": report_value(out, "calibration", &c.sections())? }))
}

/// What [`write_session_report`] takes besides the frames' outcome.
pub struct ReportParts<'a> {
    pub input: serde_json::Value,
    pub calibration: &'a Calibration,
    pub config: &'a Config,
    pub acquisition: Option<serde_json::Value>,
    pub totals: Totals,
    pub post: Option<PostSession>,
}

/// Writes `report.json` of a session whose frames gave `outcome`, then
/// removes the frame log it took the frames' lines from.
pub fn write_session_report(
    out: &OutputDir,
    outcome: PipelineOutcome,
    parts: ReportParts<'_>,
) -> Result<(), AppError> {
    let report = Report {
        software: software(),
        input: parts.input,
        calibration: calibration_json(out, parts.calibration)?,
        config: report_value(out, "config", parts.config)?,
        ending: outcome.ending,
        acquisition: parts.acquisition,
        totals: parts.totals,
        post_session: parts.post,
        bad_frames: outcome.bad_frames,
        weighting_comparison: outcome.weighting_comparison,
        frames: outcome.frames,
    };
    write_report(out, &report)
}

/// `report.json` of an unfinished session that `kinectd adjust` finished:
/// what the files on disk still tell. The per-frame lines are those the
/// process had logged ([`crate::pipeline::frame_log`]); the live timings and
/// the drop counters were the process's and died with it; the totals are
/// counted from the odometry and the post-session stage.
pub fn write_recovered_report(
    out: &OutputDir,
    input: &SourceInfo,
    calibration: &Calibration,
    config: &Config,
    post: &PostSession,
) -> Result<(), AppError> {
    let totals = counted_totals(post);
    let report = Report {
        software: software(),
        input: report_value(out, "input", input)?,
        calibration: calibration_json(out, calibration)?,
        config: report_value(out, "config", config)?,
        ending: Ending::Interrupted,
        acquisition: None,
        totals,
        post_session: Some(post.clone()),
        bad_frames: Vec::new(),
        weighting_comparison: None,
        // The lines the killed process had logged, when it got that far.
        frames: LoggedFrames::recovered(&out.frame_log()).unwrap_or_else(LoggedFrames::none),
    };
    write_report(out, &report)
}

/// The totals of frames that were registered before this command: counted
/// from the odometry and the post-session stage (the live timings and drop
/// counters were another process's).
fn counted_totals(post: &PostSession) -> Totals {
    let frames = post.frames - post.recovery.missing;
    Totals {
        frames,
        frames_in: post.frames,
        registered: frames - post.recovery.retried,
        failed: post.recovery.retried,
        phases_s: Phases::new(0.0, Some(&post.timings_ms)),
        ..Totals::default()
    }
}

/// `report.json` of `kinectd merge`: `input` lists the sessions, `frames`
/// are their frame lines renumbered to the merge's frames, the totals are
/// counted as for a recovered session.
pub fn write_merged_report(
    out: &OutputDir,
    input: serde_json::Value,
    calibration: &Calibration,
    config: &Config,
    post: &PostSession,
    frames: Vec<crate::pipeline::frame_report::FrameReport>,
) -> Result<(), AppError> {
    let report: crate::report::json::ReadReport = Report {
        software: software(),
        input,
        calibration: calibration_json(out, calibration)?,
        config: report_value(out, "config", config)?,
        ending: Ending::EndOfInput,
        acquisition: None,
        totals: counted_totals(post),
        post_session: Some(post.clone()),
        bad_frames: Vec::new(),
        weighting_comparison: None,
        frames,
    };
    check(&report).map_err(|problem| JsonError::NotFinite {
        path: out.report(),
        problem,
    })?;
    Ok(write_json(&out.report(), &report)?)
}

/// Writes `report.json`, then removes the frame log it took its lines from.
fn write_report(out: &OutputDir, report: &Report) -> Result<(), AppError> {
    write_json(&out.report(), report)?;
    report.frames.remove().map_err(|source| AppError::Output {
        path: out.frame_log(),
        source,
    })
}

/// Replaces the `post_session` section of the session's `report.json`
/// with `post`, keeping every other section as the text it is on disk (a
/// 30-minute session's report.json is 228 MB; as a `serde_json::Value` it
/// took 0.9 GB more). Returns false, and writes nothing, when there is no
/// report.json: the command that made the session died before writing it.
pub fn replace_post_session(out: &OutputDir, post: &PostSession) -> Result<bool, AppError> {
    let path = out.report();
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(source) => {
            return Err(crate::report::json::ReadError::Io { path, source }.into());
        }
    };
    let mut sections: BTreeMap<String, &RawValue> =
        serde_json::from_str(&text).map_err(|e| crate::report::json::ReadError::Json {
            path: path.clone(),
            line: e.line(),
            column: e.column(),
            problem: e.to_string(),
        })?;
    let post_json = serde_json::value::to_raw_value(post).map_err(|e| JsonError::NotFinite {
        path: path.clone(),
        problem: NotFinite::Other(e.to_string()).within("post_session"),
    })?;
    sections.insert("post_session".into(), &post_json);
    write_json(&path, &sections)?;
    // The frame log of a process killed after it wrote report.json, which
    // holds its lines.
    remove_log(&out.frame_log()).map_err(|source| AppError::Output {
        path: out.frame_log(),
        source,
    })?;
    Ok(true)
}
