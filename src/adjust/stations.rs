//! The session's odometry on the recording's frames: its poses and the
//! graph's stations and edges renumbered from the session's frame indices
//! to the recording's, by time ([`on_recording`]); the frames the live
//! registration dropped or failed registered from the recording
//! ([`recover_dropped`]); and, after the adjustment, a pose for every
//! recorded frame ([`every_frame`]).

use std::collections::BTreeMap;
use std::sync::Arc;

use rustc_hash::FxHashMap;
use tracing::warn;

use super::graph::{Edge, PoseGraph};
use super::keyframes::KeyframeCache;
use super::map::FrameSamples;
use super::odometry::SessionOdometry;
use super::recover::{self, RecoveryStats};
use super::Station;
use super::{PostSessionError, PostSessionInput};
use crate::geometry::Pose;
use crate::parallel::Workers;
use crate::recording::layout::OutputDir;
use crate::source::FrameReader;
use crate::trajectory::{at_time, SAME_FRAME_S};

/// The session on the recording's frames.
pub struct OnRecording {
    /// The odometry pose of each frame that has one, by recording frame.
    pub odometry: BTreeMap<usize, Pose>,
    /// The graph's stations (registered frames), by recording frame.
    pub stations: BTreeMap<usize, Station>,
    /// Odometry edges between recording frames (and, after
    /// [`recover_dropped`], the recovered ones).
    pub edges: Vec<Edge>,
    /// The keyframes and map samples the session kept, by recording frame.
    pub keyframes: KeyframeCache,
    pub map_samples: FxHashMap<usize, Arc<FrameSamples>>,
    /// The station held fixed (graph.g2o's `FIX`), by recording frame:
    /// the first when `None`.
    pub fixed: Option<usize>,
}

impl OnRecording {
    /// The stations in time order.
    pub fn station_list(&self) -> Vec<Station> {
        self.stations.values().copied().collect()
    }
}

/// Every recorded frame's time; an error when they are not in time order.
pub fn recording_times(reader: &dyn FrameReader) -> Result<Vec<f64>, PostSessionError> {
    let times: Vec<f64> = (0..reader.len()).map(|i| reader.timestamp(i)).collect();
    if times.windows(2).any(|w| w[1] < w[0]) {
        return Err(PostSessionError::Input(
            "the recording's frames are not in time order".into(),
        ));
    }
    Ok(times)
}

/// Puts the session's odometry on the recording's frames, matched by time
/// ([`at_time`]). Poses and stations after the recording's last frame are
/// of frames the live registration took but the recorder never wrote (the
/// recording stopped for disk space, or the process was killed with frames
/// still queued); those inside its span, of frames the record queue lost.
/// Both are left out with a warning; a graph none of whose stations is in
/// the recording belongs to another one, an error.
pub fn on_recording(
    odometry: SessionOdometry,
    times: &[f64],
    out: &OutputDir,
) -> Result<OnRecording, PostSessionError> {
    let SessionOdometry {
        poses,
        graph,
        keyframes,
        map_samples,
    } = odometry;
    let frame_at = |t: f64| at_time(times, |&x| x, t);
    let recording_end = times
        .last()
        .map_or(f64::NEG_INFINITY, |&t| t + SAME_FRAME_S);
    let mut past_the_end = 0;
    let mut unrecorded_poses = 0;
    let mut odo_pose: BTreeMap<usize, Pose> = BTreeMap::new();
    for s in &poses {
        match frame_at(s.timestamp) {
            Some(k) => {
                odo_pose.insert(k, s.pose);
            }
            None if s.timestamp > recording_end => past_the_end += 1,
            None => unrecorded_poses += 1,
        }
    }
    let mut frame_of_vertex = FxHashMap::default();
    let mut stations: BTreeMap<usize, Station> = BTreeMap::new();
    let mut unrecorded = 0;
    for v in &graph.vertices {
        let Some(k) = frame_at(v.timestamp) else {
            if v.timestamp <= recording_end {
                unrecorded += 1;
            }
            continue;
        };
        frame_of_vertex.insert(v.id, k);
        let pose = odo_pose.get(&k).copied().unwrap_or(v.world_from_camera);
        odo_pose.entry(k).or_insert(pose);
        stations.insert(
            k,
            Station {
                frame: k,
                timestamp: times[k],
                world_from_camera: pose,
            },
        );
    }
    if stations.is_empty() && !graph.vertices.is_empty() {
        return Err(PostSessionError::Input(format!(
            "{}: none of its {} stations is a frame of the recording (first at {:.6} s): \
             the graph is another recording's",
            out.graph().display(),
            graph.vertices.len(),
            graph.vertices[0].timestamp
        )));
    }
    if unrecorded > 0 || unrecorded_poses > 0 {
        warn!(
            "{}: {unrecorded_poses} poses ({unrecorded} stations) are of frames the recording \
             does not have (lost by the record queue): they are left out",
            out.odometry().display()
        );
    }
    // No station (the live registration had posed nothing yet): the first
    // recorded frame is the origin, as it would have been live, and the
    // others are registered from it as dropped frames are.
    if stations.is_empty() && !times.is_empty() {
        odo_pose.insert(0, Pose::identity());
        stations.insert(
            0,
            Station {
                frame: 0,
                timestamp: times[0],
                world_from_camera: Pose::identity(),
            },
        );
    }
    if past_the_end > 0 {
        warn!(
            "{}: {past_the_end} poses are of frames after the recording's last ({} frames): \
             registered live but never recorded, they are left out",
            out.odometry().display(),
            times.len()
        );
    }
    let renumber = |id: usize| frame_of_vertex.get(&id).copied();
    let edges = graph
        .edges
        .iter()
        .filter(|e| !e.kind.is_loop())
        .filter_map(|e| {
            Some(Edge {
                from: renumber(e.from)?,
                to: renumber(e.to)?,
                ..*e
            })
        })
        // A frame delivered twice with one timestamp is one frame of the
        // recording: the edge between its two deliveries joins a station
        // to itself, and says nothing.
        .filter(|e| e.from != e.to)
        .collect();
    Ok(OnRecording {
        odometry: odo_pose,
        stations,
        fixed: graph.fixed.and_then(renumber),
        edges,
        keyframes: keyframes.renumbered(renumber),
        map_samples: map_samples
            .iter()
            .filter_map(|(id, s)| Some((renumber(*id)?, Arc::clone(s))))
            .collect(),
    })
}

/// Registers from the recording the frames the odometry has no pose for
/// (the live queue dropped them) and retries those whose live
/// registration failed (a pose but no station), when `adjust.recover_dropped`.
pub fn recover_dropped(
    session: &mut OnRecording,
    input: &PostSessionInput<'_>,
    times: &[f64],
    workers: Workers,
) -> RecoveryStats {
    let missing: Vec<usize> = (0..times.len())
        .filter(|k| !session.odometry.contains_key(k))
        .collect();
    let retry: Vec<usize> = session
        .odometry
        .keys()
        .filter(|k| !session.stations.contains_key(k))
        .copied()
        .collect();
    if !input.adjust.recover_dropped || (missing.is_empty() && retry.is_empty()) {
        return RecoveryStats {
            missing: missing.len(),
            ..RecoveryStats::default()
        };
    }
    let (new, new_edges, stats) = recover::recover(
        input.reader,
        &missing,
        &retry,
        &session.stations,
        input.registration,
        input.calibration,
        workers,
    );
    for s in new {
        session.stations.insert(s.frame, s);
        session.odometry.insert(s.frame, s.world_from_camera);
    }
    session.edges.extend(new_edges);
    stats
}

/// Every frame's pose after the adjustment of `graph`, and the odometry
/// with the same frames.
pub struct FramePoses {
    pub trajectory: BTreeMap<usize, Pose>,
    pub odometry: BTreeMap<usize, Pose>,
    /// Frames posed without registration, between their neighbours.
    pub interpolated: Vec<usize>,
    /// Frames whose registration was tried and failed, live and after the
    /// session: they get no pose.
    pub lost: Vec<usize>,
    /// The largest move of a station by the adjustment.
    pub largest_correction_m: f64,
    pub largest_correction_deg: f64,
}

/// Stations as adjusted. A frame whose registration failed, live and
/// again after the session (`recovery_failed`, or never retried), is lost:
/// it has no pose, since any pose would be a guess with nothing measured
/// behind it (a covered sensor, a blank or blurred frame). Frames never
/// tried (dropped by the live queue with `adjust.recover_dropped` off) are
/// interpolated between their neighbours.
pub fn every_frame(
    times: &[f64],
    session: &OnRecording,
    graph: &PoseGraph,
    recovery_failed: &[usize],
) -> FramePoses {
    let adjusted: BTreeMap<usize, Pose> = graph
        .vertices
        .iter()
        .map(|v| (v.id, v.world_from_camera))
        .collect();
    let (mut largest_m, mut largest_deg) = (0.0f64, 0.0f64);
    for (k, p) in &adjusted {
        let d = session.odometry[k].inverse() * p;
        largest_m = largest_m.max(d.translation.vector.norm());
        largest_deg = largest_deg.max(d.rotation.angle().to_degrees());
    }
    let mut lost: Vec<usize> = session
        .odometry
        .keys()
        .filter(|k| !adjusted.contains_key(k))
        .chain(recovery_failed)
        .copied()
        .collect();
    lost.sort_unstable();
    lost.dedup();
    let mut trajectory = adjusted;
    let mut odo_pose: BTreeMap<usize, Pose> = trajectory
        .keys()
        .map(|k| (*k, session.odometry[k]))
        .collect();
    let interpolated: Vec<usize> = (0..times.len())
        .filter(|k| !trajectory.contains_key(k) && lost.binary_search(k).is_err())
        .collect();
    for &k in &interpolated {
        let fill = |poses: &BTreeMap<usize, Pose>| -> Option<Pose> {
            let before = poses.range(..k).next_back();
            let after = poses.range(k + 1..).next();
            Some(match (before, after) {
                (Some((&a, pa)), Some((&b, pb))) => {
                    recover::interpolate(pa, times[a], pb, times[b], times[k])
                }
                (Some((_, p)), None) | (None, Some((_, p))) => *p,
                (None, None) => return None,
            })
        };
        if let (Some(o), Some(p)) = (fill(&odo_pose), fill(&trajectory)) {
            odo_pose.insert(k, o);
            trajectory.insert(k, p);
        }
    }
    FramePoses {
        trajectory,
        odometry: odo_pose,
        interpolated,
        lost,
        largest_correction_m: largest_m,
        largest_correction_deg: largest_deg,
    }
}
