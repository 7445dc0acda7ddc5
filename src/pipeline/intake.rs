//! Frames in: the source thread, which reads the source and hands each
//! frame to the recorder and to registration by the queues' policies, and
//! the recorder thread, which writes every frame it is given.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use tracing::{error, warn};

use super::totals::BadFrame;
use super::{Ending, Overflow, PipelineError};
use crate::frame::SharedFrame;
use crate::recording::recorder::{FrameRecorder, RecorderError};
use crate::source::{FrameSource, SourceError};

/// What the threads count as frames pass.
#[derive(Default)]
pub(super) struct Counters {
    /// Frames the source delivered.
    pub frames_in: AtomicU64,
    pub registration_drops: AtomicU64,
    /// Frames whose SIFT ran one octave up to catch up (`catch_up`).
    pub caught_up: AtomicU64,
    pub record_drops: AtomicU64,
    pub record_errors: AtomicU64,
    /// Frames not recorded because the recording had stopped for disk space.
    pub disk_full: AtomicU64,
    pub bad_frames: Mutex<Vec<BadFrame>>,
}

impl Counters {
    pub fn get(counter: &AtomicU64) -> u64 {
        counter.load(Ordering::Relaxed)
    }

    /// The frames the source could not read, in order.
    pub fn bad_frames(&self) -> Vec<BadFrame> {
        self.bad_frames
            .lock()
            .map(|b| b.clone())
            .unwrap_or_else(|poisoned| poisoned.into_inner().clone())
    }
}

/// How the recorder thread ended.
pub(super) struct RecorderEnd {
    /// The frames written, once made durable.
    pub finished: Result<usize, RecorderError>,
    /// The error that stopped the recording early (the disk).
    pub stopped_by: Option<RecorderError>,
}

/// Spawns `name` running `body`.
pub(super) fn spawn<T: Send + 'static>(
    name: &'static str,
    body: impl FnOnce() -> T + Send + 'static,
) -> Result<std::thread::JoinHandle<T>, PipelineError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(body)
        .map_err(|source| PipelineError::Spawn {
            thread: name,
            source,
        })
}

/// The recorder thread: writes every frame of `frames`. A disk that is
/// full (or would be) stops the recording and sets `stop`; the frames
/// still coming are drained and counted, so that the source never waits
/// on a recorder that has stopped.
pub(super) fn spawn_recorder(
    mut writer: Box<dyn FrameRecorder>,
    frames: Receiver<SharedFrame>,
    counters: &Arc<Counters>,
    stop: &Arc<AtomicBool>,
) -> Result<std::thread::JoinHandle<RecorderEnd>, PipelineError> {
    let counters = Arc::clone(counters);
    let stop = Arc::clone(stop);
    spawn("recorder", move || {
        let mut stopped_by = None;
        for frame in frames {
            if stopped_by.is_some() {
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
        let finished = writer.finish().inspect_err(|e| {
            error!("recorder could not finish: {e}");
        });
        RecorderEnd {
            finished,
            stopped_by,
        }
    })
}

/// Where the source thread sends each frame.
pub(super) struct Outlets {
    /// To the recorder, when recording.
    pub record: Option<Sender<SharedFrame>>,
    /// To registration, when registering; `drain` takes the oldest frame
    /// off the same queue when it is full and the policy drops.
    pub register: Option<(Sender<SharedFrame>, Receiver<SharedFrame>)>,
    pub overflow: Overflow,
}

/// The source thread: reads frames until the source ends, `stop` is set or
/// registration has gone. A frame the source cannot read is counted and
/// the source goes on; a lost device ends the run.
pub(super) fn spawn_source(
    mut source: Box<dyn FrameSource>,
    outlets: Outlets,
    counters: &Arc<Counters>,
    stop: Arc<AtomicBool>,
) -> Result<std::thread::JoinHandle<Result<Ending, SourceError>>, PipelineError> {
    let counters = Arc::clone(counters);
    let live = source.info().live;
    spawn("source", move || loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(Ending::Stopped);
        }
        match source.next_frame() {
            Ok(Some(frame)) => {
                counters.frames_in.fetch_add(1, Ordering::Relaxed);
                let frame = Arc::new(frame);
                if let Some(tx) = &outlets.record {
                    record(tx, Arc::clone(&frame), live, &counters);
                }
                if let Some((tx, drain)) = &outlets.register {
                    if !enqueue(tx, drain, frame, outlets.overflow, &counters) {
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
                let bad = BadFrame {
                    index,
                    error: e.to_string(),
                };
                match counters.bad_frames.lock() {
                    Ok(mut b) => b.push(bad),
                    Err(poisoned) => poisoned.into_inner().push(bad),
                }
            }
            Err(e) => return Err(e),
        }
    })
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
pub(super) fn enqueue(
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
    use crossbeam_channel::bounded;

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
