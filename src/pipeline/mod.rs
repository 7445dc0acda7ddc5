//! The live stage (§2.2), frame by frame: source thread (`intake.rs`) →
//! bounded frame queue → registration threads (`register.rs`) → bounded pose
//! queue → the writer (this thread: the odometry log handed to the
//! post-session stage, the frame log of report.json, the status); and,
//! when recording, source thread → record queue → recorder thread.
//!
//! Queue policies (ARCHITECTURE.md):
//! - frame queue: `overflow = "block"` (replay: every frame is processed) or
//!   `"drop_oldest"` (live: the worker may fall behind; the oldest waiting
//!   frame is dropped and counted). With `drop_oldest` and `catch_up`, a
//!   frame taken while others wait gets SIFT one octave up, about a third
//!   of the work, so that the worker catches up rather than drops;
//! - record queue: lossless. The source waits for the recorder rather than
//!   lose a frame; a frame the recorder cannot write is an ERROR and counted;
//! - pose queue: lossless; the writer only appends a line per frame.

pub mod frame_log;
pub mod frame_report;
mod intake;
pub mod live;
mod register;
pub mod totals;
mod tracking;
pub mod weighting;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver};
use serde::{Deserialize, Serialize};
use tracing::{error, warn};

use self::frame_log::{FrameLog, LoggedFrames};
use self::frame_report::FrameReport;
use self::intake::{Counters, Outlets, RecorderEnd};
use self::live::{LiveEvents, TrackingThresholds};
use self::totals::{BadFrame, Drops, Totals};
use self::weighting::{WeightingTable, WeightingTableBuilder};
use crate::adjust::loop_closure::LoopClosureConfig;
use crate::adjust::map::MapConfig;
use crate::adjust::odometry::{OdometryError, OdometryLog, Pushed, SessionOdometry};
use crate::adjust::relocalise::{PriorPlaces, RelocaliseConfig};
use crate::calibration::Calibration;
use crate::events::TrackingState;
use crate::frame::SharedFrame;
use crate::panicked::Panicked;
use crate::progress::{Status, StatusSink};
use crate::recording::layout::OutputDir;
use crate::recording::recorder::{FrameRecorder, RecorderError};
use crate::registration::{FrameRegistration, Method, RegistrationConfig};
use crate::source::{FrameSource, SourceError, SourceInfo};

/// Why the frames stopped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Ending {
    /// The recording or walk had no more frames.
    EndOfInput,
    /// `stop` was set (Ctrl-C, a frame or time limit).
    Stopped,
    /// The live device stopped delivering frames.
    DeviceLost { serial: String, reason: String },
    /// The recording stopped: its disk was full, or a frame would have left
    /// less than `storage.min_free_mb`. The frames written are kept.
    DiskFull {
        dir: std::path::PathBuf,
        reason: String,
    },
    /// The process was killed or the power cut before the session ended;
    /// `kinectd adjust` finished it from what was on disk.
    Interrupted,
}

impl Ending {
    /// The name report.json gives it (`kind`).
    pub fn kind(&self) -> &'static str {
        match self {
            Ending::EndOfInput => "end_of_input",
            Ending::Stopped => "stopped",
            Ending::DeviceLost { .. } => "device_lost",
            Ending::DiskFull { .. } => "disk_full",
            Ending::Interrupted => "interrupted",
        }
    }
}

/// What the source does when the frame queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Overflow {
    /// Wait for the worker (replay: never lose a frame).
    Block,
    /// Drop the oldest queued frame and count it (live sensor).
    DropOldest,
}

/// Pipeline settings (`[pipeline]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    pub frame_queue_capacity: usize,
    pub record_queue_capacity: usize,
    pub pose_queue_capacity: usize,
    /// When the frame queue is full. Unset: `block` for a recording (every
    /// frame is processed), `drop_oldest` for a live sensor, which cannot
    /// wait; `block` with a live sensor is refused when the config loads
    /// ([`crate::config::Config::validate_live`]).
    pub overflow: Option<Overflow>,
    /// With `drop_oldest` (live): a frame taken while others wait behind it
    /// gets its SIFT features one octave up (the image halved: about a third
    /// of the work), so the registration catches up instead of dropping
    /// frames. Those frames register a little less precisely (on 7-Scenes
    /// frame-to-frame error up to 12 % larger; the demo recording captured
    /// at 30 Hz under fakenect: 0 drops and an adjusted ATE of 5.2 mm,
    /// against 90 drops registered after the session and 4.9 mm without);
    /// report.json counts them (`totals.caught_up`) and marks each
    /// (`coarse.sift_first_octave`).
    pub catch_up: bool,
    /// Seconds between status lines when stderr is not a terminal.
    pub status_interval_s: f64,
    /// The live view's tracking state: a registered frame with fewer RANSAC
    /// inliers than this, or an ICP RMSE above `weak_icp_rmse_mm`, or
    /// registered by ICP alone, is `weak` (amber); a failed one `lost`
    /// (red). On the development recordings a frame that tracks well has
    /// 100–200 inliers and 3–6 mm.
    pub weak_inliers: usize,
    pub weak_icp_rmse_mm: f64,
    /// The live view's keyframe points: every n-th depth pixel in both
    /// directions (8: 80 × 60 at most per keyframe).
    pub view_points_stride_px: usize,
    /// Seconds between the live view's small colour and depth pictures.
    pub view_image_interval_s: f64,
    /// Live relocalisation: where lost tracking looks for its place.
    pub relocalise: RelocaliseConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            frame_queue_capacity: 4,
            record_queue_capacity: 32,
            pose_queue_capacity: 64,
            overflow: None,
            catch_up: true,
            status_interval_s: 2.0,
            weak_inliers: 30,
            weak_icp_rmse_mm: 15.0,
            view_points_stride_px: 8,
            view_image_interval_s: 0.5,
            relocalise: RelocaliseConfig::default(),
        }
    }
}

impl PipelineConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("frame_queue_capacity", self.frame_queue_capacity),
            ("record_queue_capacity", self.record_queue_capacity),
            ("pose_queue_capacity", self.pose_queue_capacity),
        ] {
            if v == 0 || v > 4096 {
                return Err(format!("pipeline.{name} = {v} must be 1..=4096"));
            }
        }
        if !(self.status_interval_s.is_finite() && self.status_interval_s > 0.0) {
            return Err(format!(
                "pipeline.status_interval_s = {} must be positive",
                self.status_interval_s
            ));
        }
        if !(self.weak_icp_rmse_mm.is_finite() && self.weak_icp_rmse_mm > 0.0) {
            return Err(format!(
                "pipeline.weak_icp_rmse_mm = {} must be positive",
                self.weak_icp_rmse_mm
            ));
        }
        if !(1..=64).contains(&self.view_points_stride_px) {
            return Err(format!(
                "pipeline.view_points_stride_px = {} must be 1..=64",
                self.view_points_stride_px
            ));
        }
        if !(self.view_image_interval_s.is_finite() && self.view_image_interval_s >= 0.05) {
            return Err(format!(
                "pipeline.view_image_interval_s = {} must be at least 0.05",
                self.view_image_interval_s
            ));
        }
        self.relocalise.validate()
    }

    /// The live view's tracking thresholds.
    pub fn tracking(&self) -> TrackingThresholds {
        TrackingThresholds {
            weak_inliers: self.weak_inliers,
            weak_icp_rmse_mm: self.weak_icp_rmse_mm,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error(transparent)]
    Odometry(#[from] OdometryError),
    #[error("cannot write {}: {source}", path.display())]
    FrameLog {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("cannot start the {thread} thread: {source}")]
    Spawn {
        thread: &'static str,
        source: std::io::Error,
    },
    #[error(transparent)]
    Panicked(#[from] Panicked),
    #[error("the recording could not be finished: {0}. The frames INDEX.txt lists are on disk; the session is left unfinished")]
    Recorder(#[from] RecorderError),
}

/// Everything the run produced, for the post-session stage and the report.
pub struct PipelineOutcome {
    /// The frames' lines of the report, streamed to disk as they came.
    pub frames: LoggedFrames,
    /// The weightings compared on the same pairs, when `compare_weightings` is on.
    pub weighting_comparison: Option<WeightingTable>,
    pub totals: Totals,
    pub bad_frames: Vec<BadFrame>,
    /// Frames the recorder wrote, when recording.
    pub recorded: Option<usize>,
    /// The odometry and what the session kept, for the post-session stage;
    /// `None` when only recording.
    pub odometry: Option<SessionOdometry>,
    pub ending: Ending,
}

/// What one session's frames go through.
pub struct PipelineInput<'a> {
    pub source: Box<dyn FrameSource>,
    pub calibration: &'a Calibration,
    /// `None`: record only.
    pub registration: Option<&'a RegistrationConfig>,
    /// The post-session stage's rules for what the session keeps for it.
    pub loop_closure: &'a LoopClosureConfig,
    pub map: &'a MapConfig,
    pub config: &'a PipelineConfig,
    /// Records every frame, when given.
    pub recorder: Option<Box<dyn FrameRecorder>>,
    pub out: &'a OutputDir,
    /// Ends the run early; the frames already read are still processed and recorded.
    pub stop: Arc<AtomicBool>,
    pub status: &'a dyn StatusSink,
    /// An earlier session's keyframes, to continue in its map (`--continue`).
    pub prior: Option<PriorPlaces>,
}

/// Runs the session's frames through the recorder and registration (§2.2):
/// `odometry.tum` and `graph.g2o` are written as poses come, with the
/// keyframes and map samples the post-session stage would otherwise read
/// again ([`OdometryLog`]).
pub fn run(input: PipelineInput<'_>) -> Result<PipelineOutcome, PipelineError> {
    let PipelineInput {
        source,
        calibration,
        registration,
        loop_closure,
        map,
        config,
        recorder,
        out,
        stop,
        status,
        prior,
    } = input;
    let info = source.info().clone();
    let counters = Arc::new(Counters::default());
    let (frame_tx, frame_rx) = bounded::<SharedFrame>(config.frame_queue_capacity);
    let (pose_tx, pose_rx) = bounded(config.pose_queue_capacity);
    let (record_tx, record_rx) = bounded::<SharedFrame>(config.record_queue_capacity);
    let continuing = prior.is_some();
    let continued_from = prior.as_ref().map(|p| p.session.clone());
    let log = registration
        .map(|r| {
            OdometryLog::create(
                out,
                &r.uncertainty,
                loop_closure,
                map,
                calibration,
                continuing,
            )
        })
        .transpose()?;
    let frame_log = registration
        .map(|_| {
            FrameLog::create(&out.frame_log()).map_err(|source| PipelineError::FrameLog {
                path: out.frame_log(),
                source,
            })
        })
        .transpose()?;
    let started = Instant::now();
    // Frames in: recorded, and queued for registration.
    let recorder = recorder
        .map(|w| intake::spawn_recorder(w, record_rx, &counters, &stop))
        .transpose()?;
    let overflow = overflow_policy(info.live, config.overflow);
    let outlets = Outlets {
        record: recorder.is_some().then_some(record_tx),
        register: registration.map(|_| (frame_tx, frame_rx.clone())),
        overflow,
    };
    let source = intake::spawn_source(source, outlets, &counters, stop)?;
    // Registration, frame against previous frame.
    let workers = match registration {
        Some(r) => Some(register::spawn_workers(
            r,
            calibration,
            tracking::TrackingSettings {
                relocalise: &config.relocalise,
                loop_closure,
                thresholds: config.tracking(),
                prior,
            },
            frame_rx,
            pose_tx,
            catch_up(config, overflow, r),
            &counters,
        )?),
        None => {
            drop(pose_tx);
            None
        }
    };
    // Each registration to the odometry log, the frame log and the status.
    status.begin(info.frames, info.live);
    let written = match (log, frame_log) {
        (Some(log), Some(frame_log)) => Some(write_registrations(
            pose_rx,
            log,
            frame_log,
            &counters,
            started,
            status,
            (
                config.tracking(),
                status
                    .watching()
                    .then(|| LiveEvents::new(config, calibration, map)),
            ),
        )),
        _ => {
            show_recording(&source, &counters, started, status);
            None
        }
    };
    status.finish();
    let wall_s = started.elapsed().as_secs_f64();
    if let Some(w) = workers {
        w.join()?;
    }
    let ending = source
        .join()
        .map_err(|p| Panicked::new("the source thread", p.as_ref()))?;
    let recorded = recorder
        .map(|t| {
            t.join()
                .map_err(|p| Panicked::new("the recorder thread", p.as_ref()))
        })
        .transpose()?;
    let joined_at = written.as_ref().and_then(|w| w.joined_at);
    let mut outcome = finish(out, &info, &counters, wall_s, written, ending, recorded)?;
    outcome.totals.continued =
        continued_from.map(|session| totals::Continued { session, joined_at });
    if let Some(c) = &outcome.totals.continued {
        match c.joined_at {
            Some(k) => tracing::info!("joined {}'s map at frame {k}", c.session),
            None => warn!(
                "never saw a place of {}: the session keeps its own frame (its first frame is the origin)",
                c.session
            ),
        }
    }
    Ok(outcome)
}

/// With the live policy: a frame taken while others wait behind it gets
/// SIFT one octave up, where that changes something (a coarse step whose
/// SIFT can start higher).
fn catch_up(config: &PipelineConfig, overflow: Overflow, r: &RegistrationConfig) -> bool {
    config.catch_up
        && overflow == Overflow::DropOldest
        && r.coarse.enabled
        && r.coarse.sift.first_octave < 1
}

/// The frame queue's policy: the config's for a recording (`block` when
/// unset); `drop_oldest` for a live source, which cannot wait (`block` was
/// refused for live commands when the config loaded).
fn overflow_policy(live: bool, configured: Option<Overflow>) -> Overflow {
    match (live, configured) {
        (false, Some(o)) => o,
        (false, None) => Overflow::Block,
        (true, _) => Overflow::DropOldest,
    }
}

/// What the writer took from the registrations.
struct Written {
    frames: usize,
    registered: usize,
    depth_only: usize,
    registration_ms: f64,
    /// The odometry log's end: the hand-over, or the first write error.
    odometry: Result<SessionOdometry, PipelineError>,
    substituted_information: usize,
    frame_log: LoggedFrames,
    weighting: Option<WeightingTable>,
    /// The first frame that relocalised into an earlier session's map.
    joined_at: Option<usize>,
}

/// The writer: takes every registration in order. After a write error it
/// still takes them (so that the threads finish) but writes no more.
fn write_registrations(
    poses: Receiver<(SharedFrame, FrameRegistration)>,
    mut log: OdometryLog,
    mut frame_log: FrameLog,
    counters: &Counters,
    started: Instant,
    status: &dyn StatusSink,
    (thresholds, mut live): (TrackingThresholds, Option<LiveEvents>),
) -> Written {
    let mut weighting = WeightingTableBuilder::default();
    let (mut frames, mut registered, mut depth_only, mut registration_ms) = (0, 0, 0, 0.0);
    let mut write_error: Option<PipelineError> = None;
    let mut failed_in_a_row = 0;
    let mut relocalised = 0;
    let mut joined_at = None;
    for (frame, mut r) in poses {
        let mut pushed = Pushed::default();
        if write_error.is_none() {
            match log.push(&frame, &mut r) {
                Ok(p) => pushed = p,
                Err(e) => {
                    error!("{e}");
                    write_error = Some(e.into());
                }
            }
        }
        if let Some(f) = &r.failure {
            warn!(frame = r.index, "registration failed: {f}");
            failed_in_a_row += 1;
        } else {
            failed_in_a_row = 0;
        }
        frame_log.push(&FrameReport::from_registration(&r));
        weighting.offer(&r);
        frames += 1;
        registered += usize::from(r.method != Method::Failed);
        depth_only += usize::from(r.depth_only);
        registration_ms += r.timings.total_ms;
        let tracking = thresholds.state(&r);
        if let Some(crate::registration::Relocalisation::Relocalised {
            session: Some(_), ..
        }) = &r.relocalisation
        {
            joined_at.get_or_insert(r.index);
        }
        relocalised += usize::from(tracking == TrackingState::Relocalised);
        let now = Status {
            frames_in: Counters::get(&counters.frames_in),
            registered: frames,
            elapsed: started.elapsed(),
            drops: Counters::get(&counters.registration_drops)
                + Counters::get(&counters.record_drops),
            failed_in_a_row,
            tracking,
            relocalised,
        };
        if let Some(live) = live.as_mut() {
            live.send(&frame, &r, &pushed, &now, status);
        }
        status.update(&now);
    }
    let substituted_information = log.substituted_information();
    Written {
        frames,
        registered,
        depth_only,
        registration_ms,
        odometry: match write_error {
            Some(e) => Err(e),
            None => log.finish().map_err(PipelineError::from),
        },
        substituted_information,
        frame_log: frame_log.finish(),
        weighting: weighting.finish(),
        joined_at,
    }
}

/// Only recording: reports progress until the source ends.
fn show_recording<T>(
    source: &std::thread::JoinHandle<T>,
    counters: &Counters,
    started: Instant,
    status: &dyn StatusSink,
) {
    while !source.is_finished() {
        status.update(&Status {
            frames_in: Counters::get(&counters.frames_in),
            registered: 0,
            elapsed: started.elapsed(),
            drops: Counters::get(&counters.record_drops),
            ..Status::default()
        });
        std::thread::park_timeout(Duration::from_millis(200));
    }
}

/// The outcome, once every thread has ended: the odometry's and the
/// recording's errors first (the trajectory and the graph are kept either
/// way), then the totals.
fn finish(
    out: &OutputDir,
    info: &SourceInfo,
    counters: &Counters,
    wall_s: f64,
    written: Option<Written>,
    ending: Result<Ending, SourceError>,
    recorded: Option<RecorderEnd>,
) -> Result<PipelineOutcome, PipelineError> {
    let (odometry, written) = match written {
        Some(mut w) => {
            let odometry = std::mem::replace(&mut w.odometry, Ok(SessionOdometry::default()));
            (Some(odometry?), Some(w))
        }
        None => (None, None),
    };
    let mut ending = ending?;
    // Written after the trajectory and the graph, so those are kept too.
    let recorded = match recorded {
        Some(RecorderEnd {
            finished,
            stopped_by,
        }) => {
            let n = finished?;
            if let Some(e) = stopped_by {
                ending = Ending::DiskFull {
                    dir: out.root.clone(),
                    reason: e.to_string(),
                };
            }
            Some(n)
        }
        None => None,
    };
    let bad_frames = counters.bad_frames();
    let (frames, registered, depth_only, registration_ms, substituted) =
        written.as_ref().map_or((0, 0, 0, 0.0, 0), |w| {
            (
                w.frames,
                w.registered,
                w.depth_only,
                w.registration_ms,
                w.substituted_information,
            )
        });
    let totals = Totals {
        frames,
        registered,
        failed: frames - registered,
        frames_in: Counters::get(&counters.frames_in) as usize,
        fps: if wall_s > 0.0 {
            frames as f64 / wall_s
        } else {
            0.0
        },
        wall_s,
        mean_registration_ms: if frames > 0 {
            registration_ms / frames as f64
        } else {
            0.0
        },
        caught_up: Counters::get(&counters.caught_up),
        drops: Drops {
            registration_queue: Counters::get(&counters.registration_drops),
            record_queue: Counters::get(&counters.record_drops),
            record_errors: Counters::get(&counters.record_errors),
            disk_full: Counters::get(&counters.disk_full),
            bad_frames: bad_frames.len() as u64,
        },
        unpaired_rgb: info.unpaired_rgb,
        unpaired_depth: info.unpaired_depth,
        depth_only,
        fallback_information_edges: substituted,
        // Filled in by the session, which knows the post-session stage.
        phases_s: Default::default(),
        continued: None,
    };
    let (frame_log, weighting) = match written {
        Some(w) => (w.frame_log, w.weighting),
        None => (LoggedFrames::none(), None),
    };
    Ok(PipelineOutcome {
        frames: frame_log,
        weighting_comparison: weighting,
        totals,
        bad_frames,
        recorded,
        odometry,
        ending,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::Ordering;

    /// Counts the frames it is given; its finish fails when told to.
    struct Recorder {
        written: Arc<std::sync::atomic::AtomicUsize>,
        fail_finish: bool,
    }

    impl FrameRecorder for Recorder {
        fn write(&mut self, _: &crate::frame::Frame) -> Result<(), RecorderError> {
            self.written.fetch_add(1, Ordering::Relaxed);
            Ok(())
        }

        fn finish(self: Box<Self>) -> Result<usize, RecorderError> {
            if self.fail_finish {
                return Err(RecorderError::Io {
                    path: "INDEX.txt".into(),
                    source: std::io::Error::other("sync failed"),
                });
            }
            Ok(self.written.load(Ordering::Relaxed))
        }
    }

    fn record_only(fail_finish: bool) -> (Result<PipelineOutcome, PipelineError>, usize) {
        let source = crate::source::synthetic::SyntheticSource::new(
            &crate::source::synthetic::SyntheticConfig {
                frames: 4,
                width: 64,
                height: 48,
                ..Default::default()
            },
        )
        .unwrap();
        let calibration = source.calibration().clone();
        let dir = tempfile::tempdir().unwrap();
        let written = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let result = run(PipelineInput {
            source: Box::new(source),
            calibration: &calibration,
            registration: None,
            loop_closure: &LoopClosureConfig::default(),
            map: &MapConfig::default(),
            config: &PipelineConfig::default(),
            recorder: Some(Box::new(Recorder {
                written: Arc::clone(&written),
                fail_finish,
            })),
            out: &OutputDir::new(dir.path()),
            stop: Arc::new(AtomicBool::new(false)),
            status: &crate::progress::NoStatus,
            prior: None,
        });
        (result, written.load(Ordering::Relaxed))
    }

    #[test]
    fn a_recording_that_cannot_be_finished_fails_the_run() {
        let (ok, written) = record_only(false);
        assert_eq!(ok.unwrap().recorded, Some(4));
        assert_eq!(written, 4);
        let (failed, written) = record_only(true);
        assert_eq!(written, 4, "every frame reached the recorder");
        match failed {
            Err(e @ PipelineError::Recorder(_)) => {
                let text = e.to_string();
                assert!(
                    text.contains("INDEX.txt") && text.contains("sync failed"),
                    "{text}"
                );
            }
            Err(e) => panic!("another error: {e}"),
            Ok(_) => panic!("a recording that could not be finished was taken as done"),
        }
    }
}
