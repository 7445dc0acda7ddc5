//! Registration (§2.2) in two stages on two threads: the preparer (SIFT,
//! the keypoints' 3D points) readies frame n + 1 while the registrar
//! (nearest-neighbour index, matching, RANSAC, WLS, ICP) works on frame n.
//!
//! The cloud and its cells go to whichever stage would otherwise wait: the
//! preparer makes them when the registrar is busy, and hands them over when
//! the registrar is waiting for work. Which stage is the heavier depends on
//! the scene (keypoints against overlap and ICP iterations).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, Receiver, Sender};

use super::intake::{spawn, Counters};
use super::tracking::{Tracker, TrackingSettings};
use super::PipelineError;
use crate::calibration::Calibration;
use crate::frame::SharedFrame;
use crate::panicked::Panicked;
use crate::registration::{
    FrameRegistration, HalfPrepared, PreparedFrame, Preparer, RegistrationConfig,
};

/// A frame as the preparer hands it on: whole, or with its features only
/// (the registrar then makes its cloud and cells).
enum Readied {
    Whole(PreparedFrame),
    Half(HalfPrepared),
}

/// The two registration threads.
pub(super) struct Workers {
    prepare: JoinHandle<()>,
    register: JoinHandle<()>,
}

impl Workers {
    /// Waits for both; a panic in either is an error naming it.
    pub fn join(self) -> Result<(), PipelineError> {
        let prepared = self.prepare.join();
        let registered = self.register.join();
        prepared.map_err(|p| {
            Panicked::new(
                "the prepare thread (SIFT, the keypoints' 3D points)",
                p.as_ref(),
            )
        })?;
        registered.map_err(|p| {
            Panicked::new(
                "the registration thread (matching, RANSAC, WLS, ICP)",
                p.as_ref(),
            )
        })?;
        Ok(())
    }
}

/// Starts the threads: frames from `frames`, each frame with its
/// registration to `poses`, in order (by the [`Tracker`]: the odometry and
/// its relocalisation). With `catch_up`, a frame taken while others wait
/// behind it gets SIFT one octave up (counted).
pub(super) fn spawn_workers(
    registration: &RegistrationConfig,
    calibration: &Calibration,
    tracking: TrackingSettings<'_>,
    frames: Receiver<SharedFrame>,
    poses: Sender<(SharedFrame, FrameRegistration)>,
    catch_up: bool,
    counters: &Arc<Counters>,
) -> Result<Workers, PipelineError> {
    let (prepared_tx, prepared_rx) = bounded::<(SharedFrame, Readied)>(1);
    let registrar_waiting = Arc::new(AtomicBool::new(true));
    let mut preparer = Preparer::new(registration.clone(), calibration.clone());
    let prepare = {
        let registrar_waiting = Arc::clone(&registrar_waiting);
        let counters = Arc::clone(counters);
        spawn("prepare", move || {
            while let Ok(frame) = frames.recv() {
                let hurry = catch_up && !frames.is_empty();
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
        })?
    };
    let mut registrar = Tracker::new(registration, calibration, tracking);
    let register = spawn("registration", move || loop {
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
        if poses.send((frame, r)).is_err() {
            break;
        }
    })?;
    Ok(Workers { prepare, register })
}
