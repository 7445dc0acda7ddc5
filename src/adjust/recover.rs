//! Frames the live registration dropped (its queue drops the oldest frame
//! when the machine is slower than the sensor) are in the recording but not
//! in the odometry. The post-session stage registers each of them from the
//! recording with [`register_pair`], against the nearest earlier station
//! from a guess interpolated between its neighbours, or against the next
//! station when that fails, so that every recorded frame gets a pose.
//!
//! Frames whose live registration failed get the same second chance: live,
//! after a run of drops, a frame may have been registered against a
//! reference far behind it from a constant-velocity guess; here its
//! neighbours on both sides are known.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use super::graph::{chain_edge, Edge, EdgeKind};
use super::Station;
use crate::calibration::Calibration;
use crate::geometry::Pose;
use crate::registration::{
    register_pair, PairOptions, Preparer, RegistrationConfig, RegistrationFrame, StageTimings,
};
use crate::source::FrameReader;

/// What the recovery did.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RecoveryStats {
    /// Recorded frames the odometry had no pose for (the live queue dropped them).
    pub missing: usize,
    /// Of those, registered after the session.
    pub registered: usize,
    /// Frames whose live registration failed, registered again after the session.
    pub retried: usize,
    /// Of those, registered this time.
    pub retried_registered: usize,
    /// The frames of either kind that did not register, with why: neither
    /// gets a pose (they are lost, and trajectory.tum leaves them out).
    pub failed: Vec<RecoveryFailure>,
    /// Recovered edges whose covariance had to be replaced (see `graph::fallback_information`).
    pub substituted_information: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RecoveryFailure {
    pub frame: usize,
    pub reason: String,
}

/// The pose at time `t` between `a` (at `ta`) and `b` (at `tb`): linear in
/// translation, spherical-linear in rotation.
pub fn interpolate(a: &Pose, ta: f64, b: &Pose, tb: f64, t: f64) -> Pose {
    let s = if tb > ta {
        ((t - ta) / (tb - ta)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    Pose::from_parts(
        nalgebra::Translation3::from(a.translation.vector * (1.0 - s) + b.translation.vector * s),
        a.rotation.slerp(&b.rotation, s),
    )
}

/// Registers the `missing` frames and the `retry` frames (indices into
/// `reader`, neither a station) against the `stations` (by frame), adding a
/// station and a recovered edge for each that registers; returns the new
/// stations and edges.
///
/// Each frame is registered against the station before it, which may be
/// the frame recovered just before (a run of drops is a chain), so the
/// registrations run one after another. Reading and preparing the frames
/// (SIFT, the cloud, its index: most of the work) does not depend on the
/// chain: `threads` workers prepare them ahead, in the order the
/// registrations will ask for them, while this thread registers (a
/// registration takes a fifth of the time of the two preparations a
/// dropped frame needs, so this thread mostly waits for them).
/// A frame asked for out of that order (the station after, when the one
/// before fails) is prepared here. The result is the same as preparing
/// each when it is needed.
pub fn recover(
    reader: &dyn FrameReader,
    missing: &[usize],
    retry: &[usize],
    stations: &BTreeMap<usize, Station>,
    registration: &RegistrationConfig,
    calibration: &Calibration,
    workers: crate::parallel::Workers,
) -> (Vec<Station>, Vec<Edge>, RecoveryStats) {
    let crate::parallel::Workers { threads, progress } = workers;
    let mut frames: Vec<usize> = missing.iter().chain(retry).copied().collect();
    frames.sort_unstable();
    // The order registrations will ask for frames, if each registers
    // against the station before it: that station unless it is the frame
    // just recovered (kept from the last registration), then the frame.
    let mut plan = Vec::with_capacity(2 * frames.len());
    for (i, &k) in frames.iter().enumerate() {
        let previous = i.checked_sub(1).map(|j| frames[j]);
        let before = stations
            .range(..k)
            .next_back()
            .map(|(&f, _)| f)
            .max(previous);
        if let Some(b) = before.filter(|&b| Some(b) != previous && plan.last() != Some(&b)) {
            plan.push(b);
        }
        plan.push(k);
    }
    let workers = threads.clamp(1, 4).min(plan.len().max(1));
    let bar = progress.start("re-registration", frames.len(), "frames");
    std::thread::scope(|scope| {
        let receivers: Vec<_> = (0..workers)
            .map(|w| {
                // Two prepared frames waiting per worker bound the memory.
                let (tx, rx) = crossbeam_channel::bounded(2);
                let plan = &plan;
                scope.spawn(move || {
                    let mut preparer = Preparer::new(registration.clone(), calibration.clone());
                    for &k in plan.iter().skip(w).step_by(workers) {
                        let prepared = reader.read(k).map_err(|e| e.to_string()).map(|frame| {
                            preparer.registration_frame(&frame, None, &mut StageTimings::default())
                        });
                        if tx.send(prepared).is_err() {
                            break;
                        }
                    }
                });
                rx
            })
            .collect();
        let mut ahead = Prefetched {
            plan: &plan,
            next: 0,
            receivers: &receivers,
        };
        let result = register_all(
            reader,
            &frames,
            retry,
            missing.len(),
            stations,
            registration,
            calibration,
            &mut ahead,
            &bar,
        );
        bar.finish();
        // Workers still preparing see their channel closed and stop.
        drop(receivers);
        result
    })
}

/// Frames prepared ahead by [`recover`]'s workers: plan item i comes from
/// worker i mod n, each worker's in plan order.
struct Prefetched<'a> {
    plan: &'a [usize],
    /// The next plan item not yet taken from its worker.
    next: usize,
    receivers: &'a [crossbeam_channel::Receiver<Result<RegistrationFrame, String>>],
}

impl Prefetched<'_> {
    /// Frame `k` if it is next in the plan (items before it were not asked
    /// for and are dropped); `None` when the plan does not have it ahead.
    fn take(&mut self, k: usize) -> Option<Result<RegistrationFrame, String>> {
        let position = self.plan[self.next..].iter().position(|&f| f == k)?;
        for _ in 0..position {
            let _skipped = self.receive()?;
        }
        self.receive()
    }

    fn receive(&mut self) -> Option<Result<RegistrationFrame, String>> {
        let rx = &self.receivers[self.next % self.receivers.len()];
        self.next += 1;
        // A worker that stopped early panicked; its frames are prepared here.
        rx.recv().ok()
    }
}

/// The registrations of [`recover`], one after another.
#[allow(clippy::too_many_arguments)]
fn register_all(
    reader: &dyn FrameReader,
    frames: &[usize],
    retry: &[usize],
    missing: usize,
    stations: &BTreeMap<usize, Station>,
    registration: &RegistrationConfig,
    calibration: &Calibration,
    ahead: &mut Prefetched<'_>,
    progress: &crate::progress::Progress,
) -> (Vec<Station>, Vec<Edge>, RecoveryStats) {
    let mut stats = RecoveryStats {
        missing,
        retried: retry.len(),
        ..RecoveryStats::default()
    };
    let mut all = stations.clone();
    let mut new_stations = Vec::new();
    let mut edges = Vec::new();
    let mut preparer = Preparer::new(registration.clone(), calibration.clone());
    // The last frame made ready, kept for a run of consecutive drops.
    let mut cached: Option<RegistrationFrame> = None;
    let mut ready = |k: usize, preparer: &mut Preparer, cached: &mut Option<RegistrationFrame>| {
        if let Some(f) = cached.take_if(|f| f.index == k) {
            return Ok(f);
        }
        if let Some(prepared) = ahead.take(k) {
            return prepared;
        }
        let frame = reader.read(k).map_err(|e| e.to_string())?;
        Ok(preparer.registration_frame(&frame, None, &mut StageTimings::default()))
    };
    // The stream's frame interval, for the motion limits across a gap.
    let interval = crate::registration::pair::median_interval(
        stations
            .values()
            .zip(stations.values().skip(1))
            .filter(|(a, b)| b.frame == a.frame + 1)
            .map(|(a, b)| b.timestamp - a.timestamp),
    );
    for &k in frames {
        progress.inc(1);
        let t = reader.timestamp(k);
        let before = all.range(..k).next_back().map(|(_, s)| *s);
        let after = all.range(k + 1..).next().map(|(_, s)| *s);
        let guess_world = match (before, after) {
            (Some(a), Some(b)) => interpolate(
                &a.world_from_camera,
                a.timestamp,
                &b.world_from_camera,
                b.timestamp,
                t,
            ),
            (Some(a), None) => a.world_from_camera,
            (None, Some(b)) => b.world_from_camera,
            (None, None) => {
                stats.failed.push(RecoveryFailure {
                    frame: k,
                    reason: "no registered frame to register against".into(),
                });
                continue;
            }
        };
        let current = match ready(k, &mut preparer, &mut cached) {
            Ok(f) if !f.has_usable_data(registration) => {
                stats.failed.push(RecoveryFailure {
                    frame: k,
                    reason: "no usable data (no depth and no keypoints: the sensor covered?)"
                        .into(),
                });
                cached = Some(f);
                continue;
            }
            Ok(f) => f,
            Err(reason) => {
                stats.failed.push(RecoveryFailure { frame: k, reason });
                continue;
            }
        };
        let mut reasons = Vec::new();
        let mut registered = None;
        for anchor in [before, after].into_iter().flatten() {
            let reference = match ready(anchor.frame, &mut preparer, &mut cached) {
                Ok(f) => f,
                Err(reason) => {
                    reasons.push(format!("frame {}: {reason}", anchor.frame));
                    continue;
                }
            };
            let guess = anchor.world_from_camera.inverse() * guess_world;
            let options = PairOptions {
                frames_apart: crate::registration::pair::frames_apart(
                    k.abs_diff(anchor.frame),
                    (t - anchor.timestamp).abs(),
                    interval,
                ),
                min_coarse_correspondences: registration.required_coarse(t - anchor.timestamp),
                coarse: None,
            };
            let pair = register_pair(
                &reference,
                &current,
                &guess,
                options,
                registration,
                calibration,
                &mut StageTimings::default(),
            );
            match pair.outcome {
                Ok(rel) => {
                    registered = Some((anchor, rel));
                    break;
                }
                Err(f) => reasons.push(format!("against frame {}: {f}", anchor.frame)),
            }
        }
        match registered {
            Some((anchor, rel)) => {
                let station = Station {
                    frame: k,
                    timestamp: t,
                    world_from_camera: crate::geometry::se3::renormalized(
                        &(anchor.world_from_camera * rel.ref_from_cur),
                    ),
                };
                let (edge, substituted) = chain_edge(
                    anchor.frame,
                    k,
                    &rel.ref_from_cur,
                    &rel.covariance,
                    &registration.uncertainty,
                    EdgeKind::Recovered,
                );
                if let Some(why) = substituted {
                    warn!("recovered frame {k}: {why}; its edge gets the fallback information");
                    stats.substituted_information += 1;
                }
                edges.push(edge);
                all.insert(k, station);
                new_stations.push(station);
                if retry.contains(&k) {
                    stats.retried_registered += 1;
                } else {
                    stats.registered += 1;
                }
                cached = Some(current);
            }
            None => {
                let live = if retry.contains(&k) {
                    "failed"
                } else {
                    "dropped"
                };
                warn!(
                    "frame {k}, {live} live, does not register: {}",
                    reasons.join("; ")
                );
                stats.failed.push(RecoveryFailure {
                    frame: k,
                    reason: reasons.join("; "),
                });
            }
        }
    }
    if stats.missing > 0 {
        info!(
            "registered {} of the {} frames the live registration dropped",
            stats.registered, stats.missing
        );
    }
    if stats.retried > 0 {
        info!(
            "registered {} of the {} frames whose live registration failed",
            stats.retried_registered, stats.retried
        );
    }
    (new_stations, edges, stats)
}
