//! The session lifecycle that `capture`, `replay`, `demo` and the service
//! share: run the frames through the pipeline (recording them when asked),
//! mark the manifest finished, then the post-session stage and the report.
//!
//! The two halves are apart ([`record`], then [`finish`]) so that the
//! service can hand the second to its own thread and open the next session
//! while the last one is adjusted; [`run`] does both for a command.
//!
//! Stopping: every session has its own stop flag. Commands pass the
//! process's one flag, set by SIGINT or SIGTERM; the service sets a
//! session's flag on `stop`, on unplug or low disk space.

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};

use serde_json::json;

use super::report::{input_json, write_session_report, ReportParts};
use crate::adjust::odometry::SessionOdometry;
use crate::adjust::relocalise::PriorPlaces;
use crate::adjust::{self, PostSession, PostSessionInput};
use crate::calibration::Calibration;
use crate::config::Config;
use crate::error::AppError;
use crate::events::{AdjustedEvent, AdjustedPose, Begin, EndEvent, Event, Placed};
use crate::panicked::Panicked;
use crate::pipeline::totals::{Phases, Totals};
use crate::pipeline::Ending;
use crate::pipeline::{self, PipelineOutcome};
use crate::progress::{ProgressMode, StatusSink};
use crate::recording::layout::{OutputDir, CALIBRATION_FILE};
use crate::recording::manifest::Manifest;
use crate::recording::recorder::FrameRecorder;
use crate::source::acquisition::AcquisitionConfig;
use crate::source::freenect::driver::{DeviceInfo, DriverStats};
use crate::source::{FrameReader, FrameSource, SourceError};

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
    /// An earlier session's keyframes, to continue in its map (`--continue`).
    pub prior: Option<PriorPlaces>,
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
    let input = input_json(session.out, session.source.info())?;
    let config = session.config;
    if session.status.watching() {
        let info = session.source.info();
        session.status.event(&Event::Begin(Begin {
            session: session.out.name(),
            live: info.live,
            frames: info.frames,
        }));
    }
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
        prior: session.prior,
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
    /// Where the live view's `adjusted` and `end` go.
    pub status: &'a dyn StatusSink,
}

/// The post-session stage (when the session registered) and `report.json`;
/// the live view is told the adjusted poses and the end, or the failure.
pub fn finish(recorded: Recorded, with: &Finish<'_>) -> Result<RunSummary, AppError> {
    let frames = recorded.outcome.totals.frames;
    let finished = finish_session(recorded, with);
    if with.status.watching() {
        let (ending, error) = match &finished {
            Ok(s) => (s.ending.kind().to_owned(), None),
            Err(e) => ("failed".to_owned(), Some(e.to_string())),
        };
        with.status.event(&Event::End(EndEvent {
            session: with.out.name(),
            frames,
            ending,
            error,
        }));
    }
    finished
}

/// The live view's `adjusted`: every frame's pose, and the loop edges kept.
fn adjusted_event(out: &OutputDir, post: &PostSession) -> Event {
    let loops = post
        .loop_candidates
        .iter()
        .chain(&post.closures)
        .filter(|c| c.kept == Some(true))
        .map(|c| [c.from, c.to])
        .collect();
    Event::Adjusted(AdjustedEvent {
        session: out.name(),
        poses: post
            .trajectory
            .iter()
            .map(|(index, time, pose)| AdjustedPose {
                index: *index,
                time: *time,
                pose: Placed::of(pose),
            })
            .collect(),
        loops,
    })
}

fn finish_session(recorded: Recorded, with: &Finish<'_>) -> Result<RunSummary, AppError> {
    let Recorded {
        mut outcome,
        input,
        register,
    } = recorded;
    let config = with.config;
    let post = match outcome.odometry.take() {
        Some(odometry) if register => {
            let reader = (with.reopen)()?;
            Some(post_session(
                &PostSessionInput {
                    reader: reader.as_ref(),
                    calibration: with.calibration,
                    registration: &config.registration,
                    adjust: &config.adjust,
                    map: &config.map,
                    mesh: &config.mesh,
                    closures: &[],
                    out: with.out,
                    sessions: &[],
                    progress: with.progress,
                },
                odometry,
            )?)
        }
        _ => None,
    };
    if let Some(post) = post.as_ref().filter(|_| with.status.watching()) {
        with.status.event(&adjusted_event(with.out, post));
    }
    let mut totals = outcome.totals.clone();
    totals.phases_s = Phases::new(totals.wall_s, post.as_ref().map(|p| &p.timings_ms));
    let ending = outcome.ending.clone();
    write_session_report(
        with.out,
        outcome,
        ReportParts {
            input,
            calibration: with.calibration,
            config,
            acquisition: with.acquisition.clone(),
            totals: totals.clone(),
            post: post.clone(),
        },
    )?;
    // The page is drawn from the files just written, as `kinectd report` does.
    crate::report::write(&with.out.root, with.progress)?;
    Ok(RunSummary {
        totals,
        post,
        ending,
    })
}

/// The post-session stage (§2.3) on `odometry`; a panic in it is an
/// error naming the stage, with the panic's message.
pub(super) fn post_session(
    input: &PostSessionInput<'_>,
    odometry: SessionOdometry,
) -> Result<PostSession, AppError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        adjust::run(input, odometry)
    }))
    .map_err(|p| Panicked::new("the post-session stage", p.as_ref()))?
    .map_err(AppError::from)
}

/// [`record`], then [`finish`]: a command's whole session. `acquisition` is
/// read after the frames have stopped.
pub fn run(
    session: Session<'_>,
    reopen: &dyn Fn() -> Result<Box<dyn FrameReader>, SourceError>,
    acquisition: &dyn Fn() -> Option<serde_json::Value>,
) -> Result<RunSummary, AppError> {
    let (calibration, config, out, status) = (
        session.calibration,
        session.config,
        session.out,
        session.status,
    );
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
            status,
        },
    )
}
