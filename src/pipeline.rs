//! The frame pipeline: source thread → bounded frame queue → registration
//! worker → bounded pose queue → session writer (this thread), and, when
//! recording, source thread → record queue → recorder thread.
//!
//! Queue policies (DESIGN.md):
//! - frame queue: `overflow = "block"` (replay: every frame is processed) or
//!   `"drop_oldest"` (live: the worker may fall behind; the oldest waiting
//!   frame is dropped and counted);
//! - record queue: lossless. The source waits for the recorder rather than
//!   lose a frame; a frame the recorder cannot write is an ERROR and counted;
//! - pose queue: lossless; the writer only appends a line per frame.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use serde::{Deserialize, Serialize};
use tracing::{error, info, warn};

use crate::calibration::Calibration;
use crate::frame::SharedFrame;
use crate::registration::{FrameRegistration, Method, Registrar, RegistrationConfig};
use crate::session::layout::OutputDir;
use crate::session::recorder::FakenectWriter;
use crate::session::report::{BadFrame, Drops, FrameReport, Totals};
use crate::source::{FrameSource, SourceError};
use crate::trajectory::{Stamped, TrajectoryError, TumWriter};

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
    pub overflow: Overflow,
    /// Seconds between status lines when stderr is not a terminal.
    pub status_interval_s: f64,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            frame_queue_capacity: 4,
            record_queue_capacity: 32,
            pose_queue_capacity: 64,
            overflow: Overflow::Block,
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
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
}

/// Everything the run produced, for the post-session stage and the report.
pub struct PipelineOutcome {
    pub registrations: Vec<FrameRegistration>,
    pub reports: Vec<FrameReport>,
    pub totals: Totals,
    pub bad_frames: Vec<BadFrame>,
    /// Frames the recorder wrote, when recording.
    pub recorded: Option<usize>,
}

#[derive(Default)]
struct Counters {
    registration_drops: AtomicU64,
    record_errors: AtomicU64,
    bad_frames: Mutex<Vec<BadFrame>>,
}

/// Runs `source` through registration, writing `odometry.tum` as poses come
/// and recording every frame with `recorder` when given. `stop` ends the run
/// early (the frames already read are still processed).
pub fn run(
    mut source: Box<dyn FrameSource>,
    calibration: &Calibration,
    registration: &RegistrationConfig,
    config: &PipelineConfig,
    recorder: Option<FakenectWriter>,
    out: &OutputDir,
    stop: Arc<AtomicBool>,
) -> Result<PipelineOutcome, PipelineError> {
    let info = source.info().clone();
    let counters = Arc::new(Counters::default());
    let (frame_tx, frame_rx) = bounded::<SharedFrame>(config.frame_queue_capacity);
    let (pose_tx, pose_rx) = bounded::<FrameRegistration>(config.pose_queue_capacity);
    let (record_tx, record_rx) = bounded::<SharedFrame>(config.record_queue_capacity);
    let mut odometry = TumWriter::create(
        &out.odometry(),
        "kinectd odometry: chained pairwise registrations, world_from_camera",
    )?;
    let started = Instant::now();

    let recorder_thread = recorder.map(|mut writer| {
        let counters = Arc::clone(&counters);
        std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                for frame in record_rx {
                    if let Err(e) = writer.write(&frame) {
                        counters.record_errors.fetch_add(1, Ordering::Relaxed);
                        error!("recorder lost frame {}: {e}", frame.index);
                    }
                }
                writer.finish().map_err(|e| {
                    error!("recorder could not finish: {e}");
                    e
                })
            })
            .map_err(|_| PipelineError::Panicked("recorder"))
    });
    let recorder_thread = recorder_thread.transpose()?;
    let recording = recorder_thread.is_some();

    let source_thread = {
        let counters = Arc::clone(&counters);
        let overflow = config.overflow;
        let drain = frame_rx.clone();
        std::thread::Builder::new()
            .name("source".into())
            .spawn(move || -> Result<(), SourceError> {
                let record_tx = recording.then_some(record_tx);
                while !stop.load(Ordering::Relaxed) {
                    match source.next_frame() {
                        Ok(Some(frame)) => {
                            let frame = Arc::new(frame);
                            if let Some(tx) = &record_tx {
                                // Lossless: wait for the recorder.
                                if tx.send(Arc::clone(&frame)).is_err() {
                                    error!(
                                        "recorder stopped; frame {} is not recorded",
                                        frame.index
                                    );
                                }
                            }
                            if !enqueue(&frame_tx, &drain, frame, overflow, &counters) {
                                break;
                            }
                        }
                        Ok(None) => break,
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
                                    })
                                })
                                .ok();
                        }
                        Err(e) => return Err(e),
                    }
                }
                Ok(())
            })
            .map_err(|_| PipelineError::Panicked("source"))?
    };

    let worker_thread = {
        let calibration = calibration.clone();
        let registration = registration.clone();
        std::thread::Builder::new()
            .name("registration".into())
            .spawn(move || {
                let mut registrar = Registrar::new(registration, calibration);
                for frame in frame_rx {
                    if pose_tx.send(registrar.process(&frame)).is_err() {
                        break;
                    }
                }
            })
            .map_err(|_| PipelineError::Panicked("registration"))?
    };

    let progress = Progress::new(info.frames, config.status_interval_s);
    let mut registrations = Vec::new();
    let mut reports = Vec::new();
    let mut write_error = None;
    for r in pose_rx {
        if write_error.is_none() {
            if let Err(e) = odometry.push(&Stamped {
                timestamp: r.timestamp,
                pose: r.world_from_camera,
            }) {
                error!("{e}");
                write_error = Some(e);
            }
        }
        if let Some(f) = &r.failure {
            warn!(frame = r.index, "registration failed: {f}");
        }
        reports.push(FrameReport::from_registration(&r));
        registrations.push(r);
        progress.update(
            registrations.len(),
            started.elapsed(),
            counters.registration_drops.load(Ordering::Relaxed),
        );
    }
    progress.finish();
    let wall_s = started.elapsed().as_secs_f64();
    worker_thread
        .join()
        .map_err(|_| PipelineError::Panicked("registration"))?;
    let source_result = source_thread
        .join()
        .map_err(|_| PipelineError::Panicked("source"))?;
    let recorded = match recorder_thread {
        Some(t) => t
            .join()
            .map_err(|_| PipelineError::Panicked("recorder"))?
            .ok(),
        None => None,
    };
    odometry.finish()?;
    if let Some(e) = write_error {
        return Err(e.into());
    }
    source_result?;

    let bad_frames = counters
        .bad_frames
        .lock()
        .map(|b| b.clone())
        .unwrap_or_default();
    let registered = registrations
        .iter()
        .filter(|r| r.method != Method::Failed)
        .count();
    let frames = registrations.len();
    let totals = Totals {
        frames,
        registered,
        failed: frames - registered,
        fps: if wall_s > 0.0 {
            frames as f64 / wall_s
        } else {
            0.0
        },
        wall_s,
        mean_registration_ms: if frames > 0 {
            registrations
                .iter()
                .map(|r| r.timings.total_ms)
                .sum::<f64>()
                / frames as f64
        } else {
            0.0
        },
        drops: Drops {
            registration_queue: counters.registration_drops.load(Ordering::Relaxed),
            record_queue: 0,
            record_errors: counters.record_errors.load(Ordering::Relaxed),
            bad_frames: bad_frames.len() as u64,
        },
        unpaired_rgb: info.unpaired_rgb,
        unpaired_depth: info.unpaired_depth,
    };
    Ok(PipelineOutcome {
        registrations,
        reports,
        totals,
        bad_frames,
        recorded,
    })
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

/// A progress bar on a terminal, plain log lines otherwise.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    interval: Duration,
    last_line: Mutex<Instant>,
}

impl Progress {
    fn new(frames: Option<usize>, interval_s: f64) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = match frames {
                Some(n) => indicatif::ProgressBar::new(n as u64),
                None => indicatif::ProgressBar::no_length(),
            };
            let style = indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} frames  {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
            bar.set_style(style);
            bar
        });
        Self {
            bar,
            interval: Duration::from_secs_f64(interval_s),
            last_line: Mutex::new(Instant::now()),
        }
    }

    fn update(&self, done: usize, elapsed: Duration, drops: u64) {
        let fps = done as f64 / elapsed.as_secs_f64().max(1e-9);
        if let Some(bar) = &self.bar {
            bar.set_position(done as u64);
            bar.set_message(format!("{fps:.1} fps  {drops} dropped"));
        } else if let Ok(mut last) = self.last_line.lock() {
            if last.elapsed() >= self.interval {
                *last = Instant::now();
                info!("{done} frames registered, {fps:.1} fps, {drops} dropped");
            }
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
                rgb: crate::frame::RgbImage {
                    width: 1,
                    height: 1,
                    data: vec![0; 3],
                },
                depth: crate::frame::DepthImage {
                    width: 1,
                    height: 1,
                    data: vec![0],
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
