//! The session lifecycle that `capture`, `replay`, `demo` and the service
//! share: run the frames through the pipeline (recording them when asked),
//! mark the manifest finished, then the post-session stage and the report.
//!
//! The two halves are apart ([`record`], then [`finish`]) so that the
//! service can hand the second to its own thread and open the next session
//! while the last one is adjusted; [`run`] does both for a command.
//!
//! Stopping: every session has its own stop flag. Commands pass
//! [`shutdown_flag`], the process's one flag set by SIGINT or SIGTERM; the
//! service sets a session's flag on `stop`, on unplug or low disk space.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, OnceLock};

use serde_json::json;
use tracing::warn;

use crate::adjust::{self, PostSession, PostSessionInput};
use crate::calibration::Calibration;
use crate::config::Config;
use crate::error::AppError;
use crate::pipeline::frame_log::LoggedFrames;
use crate::pipeline::totals::{Phases, Totals};
use crate::pipeline::Ending;
use crate::pipeline::{self, PipelineOutcome};
use crate::progress::{ProgressMode, StatusSink};
use crate::recording::layout::{OutputDir, CALIBRATION_FILE};
use crate::recording::manifest::Manifest;
use crate::recording::recorder::FrameRecorder;
use crate::report::json::Report;
use crate::source::acquisition::AcquisitionConfig;
use crate::source::freenect::driver::{DeviceInfo, DriverStats};
use crate::source::{FrameReader, FrameSource, SourceError};

/// The process's shutdown flag, set by SIGINT (Ctrl-C) or SIGTERM: a
/// command's session stops, keeps what it has and writes its outputs.
/// Registered once per process.
pub fn shutdown_flag() -> Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    Arc::clone(FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&flag)) {
                warn!("cannot watch for signal {signal}: {e}; Ctrl-C will kill kinectd without saving outputs");
            }
        }
        flag
    }))
}

/// One session's frames: where they come from and where they go.
pub struct Session<'a> {
    pub source: Box<dyn FrameSource>,
    pub calibration: &'a Calibration,
    pub config: &'a Config,
    /// False: record only (no registration, no post-session stage).
    pub register: bool,
    pub recorder: Option<Box<dyn FrameRecorder>>,
    /// The recording's `session.toml`, marked finished with the frame count
    /// once the recorder is done.
    pub manifest: Option<&'a Manifest>,
    pub out: &'a OutputDir,
    pub stop: Arc<AtomicBool>,
    pub status: &'a dyn StatusSink,
}

/// A recording's first files: the calibration it is recorded with
/// (`calibration.toml`) and its manifest, not yet finished.
pub fn begin_recording(
    out: &OutputDir,
    calibration: &Calibration,
    manifest: &Manifest,
) -> Result<(), AppError> {
    crate::io::write_atomically(&out.calibration(), calibration.to_toml().as_bytes())?;
    Ok(manifest.save(&out.manifest())?)
}

/// The manifest of a recording from the live Kinect `device`.
pub fn device_manifest(device: &DeviceInfo) -> Manifest {
    Manifest::started(
        "device",
        &device.serial,
        &String::from(device.video),
        device.video_width,
        device.video_height,
        CALIBRATION_FILE,
    )
}

/// The report's `acquisition`: the device, its driver's counters and the settings.
pub fn acquisition_json(
    device: &DeviceInfo,
    driver: &Mutex<DriverStats>,
    config: &AcquisitionConfig,
) -> serde_json::Value {
    let driver = driver.lock().map(|s| s.clone()).unwrap_or_default();
    json!({ "device": device, "driver": driver, "config": config })
}

/// What the frames gave, before the post-session stage.
pub struct Recorded {
    pub outcome: PipelineOutcome,
    /// The source's description, for the report.
    pub input: serde_json::Value,
    pub register: bool,
}

impl Recorded {
    pub fn ending(&self) -> &Ending {
        &self.outcome.ending
    }
}

/// Runs the session's frames through the pipeline; the recording is
/// complete on disk (and its manifest finished) when this returns.
pub fn record(session: Session<'_>) -> Result<Recorded, AppError> {
    let mut input = report_value(session.out, "input", session.source.info())?;
    // Absolute paths, so `kinectd adjust` and `kinectd report` find the
    // input and its ground truth from any working directory.
    for key in ["path", "groundtruth"] {
        if let Some(abs) = input[key]
            .as_str()
            .and_then(|p| std::fs::canonicalize(p).ok())
        {
            input[key] = abs.display().to_string().into();
        }
    }
    let config = session.config;
    let outcome = pipeline::run(pipeline::PipelineInput {
        source: session.source,
        calibration: session.calibration,
        registration: session.register.then_some(&config.registration),
        loop_closure: &config.adjust.loop_closure,
        map: &config.map,
        config: &config.pipeline,
        recorder: session.recorder,
        out: session.out,
        stop: session.stop,
        status: session.status,
    })?;
    if let (Some(n), Some(manifest)) = (outcome.recorded, session.manifest) {
        manifest.save_finished(n, &session.out.manifest())?;
    }
    Ok(Recorded {
        outcome,
        input,
        register: session.register,
    })
}

/// What a whole session did.
pub struct RunSummary {
    pub totals: Totals,
    pub post: Option<PostSession>,
    pub ending: Ending,
}

/// What the post-session stage needs besides the frames' outcome.
pub struct Finish<'a> {
    /// Opens the recorded frames again.
    pub reopen: &'a dyn Fn() -> Result<Box<dyn FrameReader>, SourceError>,
    pub calibration: &'a Calibration,
    pub config: &'a Config,
    pub out: &'a OutputDir,
    /// Device and driver figures for the report.
    pub acquisition: Option<serde_json::Value>,
    /// How the post-session stage shows its progress.
    pub progress: ProgressMode,
}

/// The post-session stage (when the session registered) and `report.json`.
pub fn finish(recorded: Recorded, with: &Finish<'_>) -> Result<RunSummary, AppError> {
    let Recorded {
        outcome,
        input,
        register,
    } = recorded;
    let config = with.config;
    let post = match outcome.odometry {
        Some(odometry) if register => {
            let reader = (with.reopen)()?;
            Some(adjust::run(
                &PostSessionInput {
                    reader: reader.as_ref(),
                    calibration: with.calibration,
                    registration: &config.registration,
                    adjust: &config.adjust,
                    map: &config.map,
                    closures: &[],
                    out: with.out,
                    progress: with.progress,
                },
                odometry,
            )?)
        }
        _ => None,
    };
    let mut totals = outcome.totals;
    totals.phases_s = Phases::new(totals.wall_s, post.as_ref().map(|p| &p.timings_ms));
    let report = Report {
        software: format!("kinectd {}", env!("CARGO_PKG_VERSION")),
        input,
        calibration: calibration_json(with.out, with.calibration)?,
        config: report_value(with.out, "config", config)?,
        ending: outcome.ending.clone(),
        acquisition: with.acquisition.clone(),
        totals: totals.clone(),
        post_session: post.clone(),
        bad_frames: outcome.bad_frames,
        weighting_comparison: outcome.weighting_comparison,
        frames: outcome.frames,
    };
    write_report(with.out, &report)?;
    // The page is drawn from the files just written, as `kinectd report` does.
    crate::report::write(&with.out.root, with.progress)?;
    Ok(RunSummary {
        totals,
        post,
        ending: outcome.ending,
    })
}

/// `report.json` of an unfinished session that `kinectd adjust` finished:
/// what the files on disk still tell. The per-frame lines are those the
/// process had logged ([`crate::pipeline::frame_log`]); the live timings and
/// the drop counters were the process's and died with it; the totals are
/// counted from the odometry and the post-session stage.
pub fn write_recovered_report(
    out: &OutputDir,
    input: &crate::source::SourceInfo,
    calibration: &Calibration,
    config: &Config,
    post: &PostSession,
) -> Result<(), AppError> {
    let frames = post.frames - post.recovery.missing;
    let totals = Totals {
        frames,
        frames_in: post.frames,
        registered: frames - post.recovery.retried,
        failed: post.recovery.retried,
        phases_s: Phases::new(0.0, Some(&post.timings_ms)),
        ..Totals::default()
    };
    let report = Report {
        software: format!("kinectd {}", env!("CARGO_PKG_VERSION")),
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

/// Writes `report.json`, then removes the frame log it took its lines from.
fn write_report(out: &OutputDir, report: &Report) -> Result<(), AppError> {
    write_json(&out.report(), report)?;
    report.frames.remove().map_err(|source| AppError::Output {
        path: out.frame_log(),
        source,
    })
}

/// [`record`], then [`finish`]: a command's whole session. `acquisition` is
/// read after the frames have stopped.
pub fn run(
    session: Session<'_>,
    reopen: &dyn Fn() -> Result<Box<dyn FrameReader>, SourceError>,
    acquisition: &dyn Fn() -> Option<serde_json::Value>,
) -> Result<RunSummary, AppError> {
    let (calibration, config, out) = (session.calibration, session.config, session.out);
    let recorded = record(session)?;
    finish(
        recorded,
        &Finish {
            reopen,
            calibration,
            config,
            out,
            acquisition: acquisition(),
            progress: ProgressMode::Terminal {
                interval_s: config.pipeline.status_interval_s,
            },
        },
    )
}

fn calibration_json(out: &OutputDir, c: &Calibration) -> Result<serde_json::Value, AppError> {
    let values = toml::from_str::<toml::Value>(&c.to_toml()).map_err(|e| AppError::Output {
        path: out.report(),
        source: std::io::Error::other(format!("calibration: its own TOML does not read back: {e}")),
    })?;
    Ok(json!({ "origin": c.origin, "values": report_value(out, "calibration", &values)? }))
}

/// `value` as JSON for `report.json`, or an error naming the part and the
/// reason: a number JSON cannot hold (NaN, ±∞: serde_json would write
/// `null`), or a value serde_json refuses.
fn report_value(
    out: &OutputDir,
    part: &str,
    value: &impl serde::Serialize,
) -> Result<serde_json::Value, AppError> {
    let bad = |problem: String| AppError::Output {
        path: out.report(),
        source: std::io::Error::other(format!("{part}: {problem}")),
    };
    crate::io::json::check(value).map_err(|e| bad(e.to_string()))?;
    serde_json::to_value(value).map_err(|e| bad(e.to_string()))
}

/// Writes `value` as pretty JSON to `path` ([`crate::io::json::write_json`]).
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), AppError> {
    Ok(crate::io::json::write_json(path, value)?)
}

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
