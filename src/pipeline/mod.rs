//! The frame pipeline: source thread → bounded frame queue → registration
//! worker → bounded pose queue → session writer (this thread), and, when
//! recording, source thread → record queue → recorder thread.
//!
//! Queue policies (DESIGN.md):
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
pub mod totals;
pub mod weighting;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use self::frame_log::{FrameLog, LoggedFrames};
use self::frame_report::FrameReport;
use self::totals::{BadFrame, Drops, Totals};
use self::weighting::{WeightingTable, WeightingTableBuilder};
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use serde::{Deserialize, Serialize};
use tracing::{error, warn};

use crate::adjust::graph::{chain_edge, EdgeKind, G2oWriter, GraphError, Vertex};
use crate::adjust::loop_closure::{KeyframeCache, LoopClosureConfig};
use crate::adjust::map::{FrameSamples, MapConfig, SessionSamples};
use crate::calibration::Calibration;
use crate::frame::SharedFrame;
use crate::geometry::se3::MotionSelector;
use crate::progress::{Status, StatusSink};
use crate::recording::layout::OutputDir;
use crate::recording::recorder::{FrameRecorder, RecorderError};
use crate::registration::{
    EdgeUncertainty, FrameRegistration, HalfPrepared, Method, PreparedFrame, Preparer, Registrar,
    RegistrationConfig,
};
use crate::source::{FrameSource, SourceError};
use crate::trajectory::{Stamped, TrajectoryError, TumWriter};

/// Why the frames stopped.
#[derive(Debug, Clone, PartialEq, Serialize)]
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

/// A frame as the preparer hands it on: whole, or with its features only
/// (the registrar then makes its cloud and cells).
enum Readied {
    Whole(PreparedFrame),
    Half(HalfPrepared),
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
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error(transparent)]
    Output(#[from] TrajectoryError),
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error("cannot write {}: {source}", path.display())]
    FrameLog {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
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
    /// The keyframes made ready for registration, for the post-session loop
    /// closure (the other frames' are dropped as they go).
    pub keyframes: KeyframeCache,
    /// Samples of the map's frames, by frame index, for the post-session map.
    pub map_samples: rustc_hash::FxHashMap<usize, Arc<FrameSamples>>,
    pub ending: Ending,
}

#[derive(Default)]
struct Counters {
    /// Frames the source delivered.
    frames_in: AtomicU64,
    registration_drops: AtomicU64,
    /// Frames whose SIFT ran one octave up to catch up (`catch_up`).
    caught_up: AtomicU64,
    record_drops: AtomicU64,
    record_errors: AtomicU64,
    /// Frames not recorded because the recording had stopped for disk space.
    disk_full: AtomicU64,
    bad_frames: Mutex<Vec<BadFrame>>,
}

/// How the recorder thread ended.
struct RecorderEnd {
    /// The frames written, once made durable.
    finished: Result<usize, RecorderError>,
    /// The error that stopped the recording early (the disk).
    stopped_by: Option<RecorderError>,
}

/// Runs `source` through registration (unless `registration` is `None`),
/// writing `odometry.tum` and `graph.g2o` as poses come, and records every
/// frame with `recorder` when given; keeps the keyframes that
/// `loop_closure`'s rule picks for the post-session stage (see
/// [`KeyframeCache`]), and the samples of the frames the map will fuse
/// ([`SessionSamples`]). `stop` ends the run early; the frames already read
/// are still processed and recorded.
#[allow(clippy::too_many_arguments)]
pub fn run(
    mut source: Box<dyn FrameSource>,
    calibration: &Calibration,
    registration: Option<&RegistrationConfig>,
    loop_closure: &LoopClosureConfig,
    map: &MapConfig,
    config: &PipelineConfig,
    recorder: Option<Box<dyn FrameRecorder>>,
    out: &OutputDir,
    stop: Arc<AtomicBool>,
    status: &dyn StatusSink,
) -> Result<PipelineOutcome, PipelineError> {
    let info = source.info().clone();
    let counters = Arc::new(Counters::default());
    let (frame_tx, frame_rx) = bounded::<SharedFrame>(config.frame_queue_capacity);
    let (pose_tx, pose_rx) = bounded::<FrameRegistration>(config.pose_queue_capacity);
    let (record_tx, record_rx) = bounded::<SharedFrame>(config.record_queue_capacity);
    let mut odometry = match registration {
        Some(_) => Some(TumWriter::create(
            &out.odometry(),
            "kinectd odometry: chained pairwise registrations, world_from_camera",
        )?),
        None => None,
    };
    let mut graph = match registration {
        Some(_) => Some(G2oWriter::create(&out.graph())?),
        None => None,
    };
    let mut substituted_information = 0;
    let uncertainty = registration
        .map(|r| r.uncertainty.clone())
        .unwrap_or_default();
    let started = Instant::now();

    let recorder_thread = recorder.map(|mut writer| {
        let counters = Arc::clone(&counters);
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || -> RecorderEnd {
                let mut stopped_by = None;
                for frame in record_rx {
                    if stopped_by.is_some() {
                        // Drained, so that the source never waits on a
                        // recorder that has stopped.
                        counters.disk_full.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    match writer.write(&frame) {
                        Ok(()) => {}
                        Err(e) if e.is_fatal() => {
                            error!("{e}");
                            stop.store(true, Ordering::Relaxed);
                            counters.disk_full.fetch_add(1, Ordering::Relaxed);
                            stopped_by = Some(e);
                        }
                        Err(e) => {
                            counters.record_errors.fetch_add(1, Ordering::Relaxed);
                            error!("recorder lost frame {}: {e}", frame.index);
                        }
                    }
                }
                let finished = writer.finish().map_err(|e| {
                    error!("recorder could not finish: {e}");
                    e
                });
                RecorderEnd {
                    finished,
                    stopped_by,
                }
            })
            .map_err(|_| PipelineError::Panicked("recorder"))
    });
    let recorder_thread = recorder_thread.transpose()?;
    let recording = recorder_thread.is_some();
    let registering = registration.is_some();

    let overflow = match (info.live, config.overflow) {
        (false, Some(o)) => o,
        (false, None) => Overflow::Block,
        // `block` was refused for live commands at load; a source that is
        // live under a replay command (none is) could not wait either.
        (true, _) => Overflow::DropOldest,
    };
    // Only where it changes something: a coarse step whose SIFT can start higher.
    let catch_up = config.catch_up
        && overflow == Overflow::DropOldest
        && registration
            .as_ref()
            .is_some_and(|r| r.coarse.enabled && r.coarse.sift.first_octave < 1);
    let source_thread = {
        let counters = Arc::clone(&counters);
        let drain = frame_rx.clone();
        std::thread::Builder::new()
            .name("source".into())
            .spawn(move || -> Result<Ending, SourceError> {
                let record_tx = recording.then_some(record_tx);
                let frame_tx = registering.then_some(frame_tx);
                loop {
                    if stop.load(Ordering::Relaxed) {
                        return Ok(Ending::Stopped);
                    }
                    match source.next_frame() {
                        Ok(Some(frame)) => {
                            counters.frames_in.fetch_add(1, Ordering::Relaxed);
                            let frame = Arc::new(frame);
                            if let Some(tx) = &record_tx {
                                record(tx, Arc::clone(&frame), info.live, &counters);
                            }
                            if let Some(tx) = &frame_tx {
                                if !enqueue(tx, &drain, frame, overflow, &counters) {
                                    return Ok(Ending::Stopped);
                                }
                            }
                        }
                        Ok(None) => {
                            return Ok(if stop.load(Ordering::Relaxed) {
                                Ending::Stopped
                            } else {
                                Ending::EndOfInput
                            });
                        }
                        Err(SourceError::DeviceLost { serial, reason }) => {
                            return Ok(Ending::DeviceLost { serial, reason })
                        }
                        Err(e) if e.is_recoverable() => {
                            let index = match &e {
                                SourceError::BadFrame { index, .. } => *index,
                                _ => 0,
                            };
                            warn!("{e}");
                            counters
                                .bad_frames
                                .lock()
                                .map(|mut b| {
                                    b.push(BadFrame {
                                        index,
                                        error: e.to_string(),
                                    });
                                })
                                .ok();
                        }
                        Err(e) => return Err(e),
                    }
                }
            })
            .map_err(|_| PipelineError::Panicked("source"))?
    };

    // Registration in two stages on two threads: the preparer (SIFT, the
    // keypoints' 3D points) readies frame n + 1 while the registrar
    // (nearest-neighbour index, matching, RANSAC, WLS, ICP) works on frame
    // n. The cloud and its cells go to whichever stage would otherwise
    // wait: the preparer makes them when the registrar is busy, and hands
    // them over when the registrar is waiting for work. Which stage is the
    // heavier depends on the scene (keypoints against overlap and ICP
    // iterations): on textured synthetic frames SIFT was 53 ms against
    // 25 ms for the registrar's part, on tum-fr1-rpy 47 against 43.
    let worker_threads = match registration {
        Some(registration) => {
            let (prepared_tx, prepared_rx) = bounded::<(SharedFrame, Readied)>(1);
            let registrar_waiting = Arc::new(AtomicBool::new(true));
            let mut preparer = Preparer::new(registration.clone(), calibration.clone());
            let prepare = {
                let registrar_waiting = Arc::clone(&registrar_waiting);
                let counters = Arc::clone(&counters);
                std::thread::Builder::new()
                    .name("prepare".into())
                    .spawn(move || {
                        while let Ok(frame) = frame_rx.recv() {
                            let hurry = catch_up && !frame_rx.is_empty();
                            if hurry {
                                counters.caught_up.fetch_add(1, Ordering::Relaxed);
                            }
                            let half = preparer.features_of_with(&frame, hurry);
                            let readied = if registrar_waiting.load(Ordering::Acquire) {
                                Readied::Half(half)
                            } else {
                                Readied::Whole(preparer.complete(&frame, half))
                            };
                            if prepared_tx.send((frame, readied)).is_err() {
                                break;
                            }
                        }
                    })
                    .map_err(|_| PipelineError::Panicked("prepare"))?
            };
            let mut registrar = Registrar::new(registration.clone(), calibration.clone());
            // The map's samples are taken here: this stage has the lighter load.
            let mut samples = SessionSamples::new(map, calibration);
            let register = std::thread::Builder::new()
                .name("registration".into())
                .spawn(move || {
                    loop {
                        registrar_waiting.store(true, Ordering::Release);
                        let Ok((frame, readied)) = prepared_rx.recv() else {
                            break;
                        };
                        registrar_waiting.store(false, Ordering::Release);
                        let prepared = match readied {
                            Readied::Whole(p) => p,
                            Readied::Half(half) => registrar.complete(&frame, half),
                        };
                        let r = registrar.register(&frame, prepared);
                        if r.method != Method::Failed {
                            samples.offer(&frame, &r.world_from_camera);
                        }
                        if pose_tx.send(r).is_err() {
                            break;
                        }
                    }
                    samples.samples
                })
                .map_err(|_| PipelineError::Panicked("registration"))?;
            Some((prepare, register))
        }
        None => {
            drop(pose_tx);
            None
        }
    };

    status.begin(info.frames, info.live);
    // Nothing per frame is kept in memory: a frame's report line goes to
    // disk and only the counts stay (issue #13: memory bounded by the
    // volume explored, not by the session's length).
    let mut frame_log =
        match registration {
            Some(_) => Some(FrameLog::create(&out.frame_log()).map_err(|source| {
                PipelineError::FrameLog {
                    path: out.frame_log(),
                    source,
                }
            })?),
            None => None,
        };
    let mut weighting = WeightingTableBuilder::default();
    let (mut frames, mut registered, mut registration_ms) = (0usize, 0usize, 0.0f64);
    let mut depth_only = 0usize;
    let mut write_error: Option<PipelineError> = None;
    let mut failed_in_a_row = 0;
    let mut keyframes = MotionSelector::new(loop_closure.keyframe_gate());
    let mut kept = KeyframeCache::new(loop_closure.session_cache_mb);
    for mut r in pose_rx {
        let frame = r.frame.take();
        if r.method != Method::Failed && keyframes.offer(&r.world_from_camera) {
            if let Some(f) = frame {
                kept.insert(r.index, f);
            }
        }
        if let (None, Some(w)) = (&write_error, odometry.as_mut()) {
            if let Err(e) = w.push(&Stamped {
                timestamp: r.timestamp,
                pose: r.world_from_camera,
            }) {
                error!("{e}");
                write_error = Some(e.into());
            }
        }
        if let (None, Some(g)) = (&write_error, graph.as_mut()) {
            match graph_lines(g, &r, &uncertainty) {
                Ok(substituted) => substituted_information += usize::from(substituted),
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
        if let Some(log) = frame_log.as_mut() {
            log.push(&FrameReport::from_registration(&r));
        }
        weighting.offer(&r);
        frames += 1;
        registered += usize::from(r.method != Method::Failed);
        depth_only += usize::from(r.depth_only);
        registration_ms += r.timings.total_ms;
        status.update(&Status {
            frames_in: counters.frames_in.load(Ordering::Relaxed),
            registered: frames,
            elapsed: started.elapsed(),
            drops: counters.registration_drops.load(Ordering::Relaxed)
                + counters.record_drops.load(Ordering::Relaxed),
            failed_in_a_row,
        });
    }
    if !registering {
        // Only recording: report progress until the source ends.
        while !source_thread.is_finished() {
            status.update(&Status {
                frames_in: counters.frames_in.load(Ordering::Relaxed),
                registered: 0,
                elapsed: started.elapsed(),
                drops: counters.record_drops.load(Ordering::Relaxed),
                failed_in_a_row: 0,
            });
            std::thread::park_timeout(Duration::from_millis(200));
        }
    }
    status.finish();
    let wall_s = started.elapsed().as_secs_f64();
    let mut map_samples = rustc_hash::FxHashMap::default();
    if let Some((prepare, register)) = worker_threads {
        prepare
            .join()
            .map_err(|_| PipelineError::Panicked("prepare"))?;
        map_samples = register
            .join()
            .map_err(|_| PipelineError::Panicked("registration"))?;
    }
    let source_result = source_thread
        .join()
        .map_err(|_| PipelineError::Panicked("source"))?;
    let recorded = match recorder_thread {
        Some(t) => Some(t.join().map_err(|_| PipelineError::Panicked("recorder"))?),
        None => None,
    };
    if let Some(w) = odometry {
        w.finish()?;
    }
    if let Some(g) = graph {
        g.finish()?;
    }
    if let Some(e) = write_error {
        return Err(e);
    }
    let mut ending = source_result?;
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

    let bad_frames = counters
        .bad_frames
        .lock()
        .map(|b| b.clone())
        .unwrap_or_default();
    let totals = Totals {
        frames,
        registered,
        failed: frames - registered,
        frames_in: counters.frames_in.load(Ordering::Relaxed) as usize,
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
        caught_up: counters.caught_up.load(Ordering::Relaxed),
        drops: Drops {
            registration_queue: counters.registration_drops.load(Ordering::Relaxed),
            record_queue: counters.record_drops.load(Ordering::Relaxed),
            record_errors: counters.record_errors.load(Ordering::Relaxed),
            disk_full: counters.disk_full.load(Ordering::Relaxed),
            bad_frames: bad_frames.len() as u64,
        },
        unpaired_rgb: info.unpaired_rgb,
        unpaired_depth: info.unpaired_depth,
        depth_only,
        fallback_information_edges: substituted_information,
        // Filled in by `session::runner::finish`, which knows the post-session stage.
        phases_s: Default::default(),
    };
    Ok(PipelineOutcome {
        frames: frame_log.map_or_else(LoggedFrames::none, FrameLog::finish),
        weighting_comparison: weighting.finish(),
        totals,
        bad_frames,
        recorded,
        keyframes: kept,
        map_samples,
        ending,
    })
}

/// The frame's station and odometry edge in `graph.g2o`: the first frame
/// and every registered one are stations; a failed frame (its pose only a
/// prediction) is not. True when the edge got the fallback information.
fn graph_lines(
    graph: &mut G2oWriter,
    r: &FrameRegistration,
    uncertainty: &EdgeUncertainty,
) -> Result<bool, GraphError> {
    if r.method == Method::Failed {
        return Ok(false);
    }
    let vertex = Vertex {
        id: r.index,
        timestamp: r.timestamp,
        world_from_camera: r.world_from_camera,
    };
    let (Some(reference), Some(rel), Some(cov)) = (r.reference, r.ref_from_camera, r.covariance)
    else {
        graph.push_station(&vertex, None)?;
        return Ok(false);
    };
    let (edge, substituted) = chain_edge(
        reference,
        r.index,
        &rel,
        &cov,
        uncertainty,
        EdgeKind::Odometry,
    );
    if let Some(why) = &substituted {
        warn!(
            frame = r.index,
            "odometry covariance: {why}; its edge in graph.g2o gets the fallback information"
        );
    }
    graph.push_station(&vertex, Some(&edge))?;
    Ok(substituted.is_some())
}

/// Hands a frame to the recorder. A replay waits for it (nothing is lost);
/// a live source cannot wait, so a full record queue loses the frame — an
/// ERROR, counted, since the recorder is meant never to fall behind.
fn record(tx: &Sender<SharedFrame>, frame: SharedFrame, live: bool, counters: &Counters) {
    let index = frame.index;
    let sent = if live {
        match tx.try_send(frame) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                counters.record_drops.fetch_add(1, Ordering::Relaxed);
                error!("record queue full: frame {index} is NOT recorded (the disk is too slow)");
                return;
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    } else {
        tx.send(frame).is_ok()
    };
    if !sent {
        error!("recorder stopped; frame {index} is not recorded");
    }
}

/// Puts a frame on the frame queue by the overflow policy; false when the
/// worker has gone.
fn enqueue(
    tx: &Sender<SharedFrame>,
    drain: &Receiver<SharedFrame>,
    frame: SharedFrame,
    overflow: Overflow,
    counters: &Counters,
) -> bool {
    match overflow {
        Overflow::Block => tx.send(frame).is_ok(),
        Overflow::DropOldest => {
            let mut frame = frame;
            loop {
                match tx.try_send(frame) {
                    Ok(()) => return true,
                    Err(TrySendError::Disconnected(_)) => return false,
                    Err(TrySendError::Full(f)) => {
                        if let Ok(old) = drain.try_recv() {
                            counters.registration_drops.fetch_add(1, Ordering::Relaxed);
                            tracing::trace!(
                                frame = old.index,
                                "registration queue full: dropped the oldest frame"
                            );
                        }
                        frame = f;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let result = run(
            Box::new(source),
            &calibration,
            None,
            &LoopClosureConfig::default(),
            &MapConfig::default(),
            &PipelineConfig::default(),
            Some(Box::new(Recorder {
                written: Arc::clone(&written),
                fail_finish,
            })),
            &OutputDir::new(dir.path()),
            Arc::new(AtomicBool::new(false)),
            &crate::progress::NoStatus,
        );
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

    #[test]
    fn drop_oldest_keeps_the_newest_and_counts() {
        let (tx, rx) = bounded::<SharedFrame>(2);
        let counters = Counters::default();
        let frame = |i| {
            Arc::new(crate::frame::Frame {
                index: i,
                timestamp: crate::frame::Timestamp(i as f64),
                depth_ticks: None,
                rgb_ticks: None,
                rgb_timestamp: crate::frame::Timestamp(i as f64),
                rgb: Some(crate::frame::RgbImage {
                    width: 1,
                    height: 1,
                    data: vec![0; 3].into(),
                }),
                depth: crate::frame::DepthImage {
                    width: 1,
                    height: 1,
                    data: vec![0].into(),
                    units: crate::frame::DepthUnits::RawDisparity,
                },
            })
        };
        for i in 0..5 {
            assert!(enqueue(&tx, &rx, frame(i), Overflow::DropOldest, &counters));
        }
        assert_eq!(counters.registration_drops.load(Ordering::Relaxed), 3);
        assert_eq!(rx.try_recv().unwrap().index, 3);
        assert_eq!(rx.try_recv().unwrap().index, 4);
    }
}
