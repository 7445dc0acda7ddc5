//! The post-session stage: it reads only the session (or input) directory and
//! the odometry, so it can be rerun offline (`kinectd adjust DIR`).
//!
//! Built so far: the map (§2.3.1, [`map`]). The global adjustment of §2.3
//! (Lu & Milios, and the 6-DoF pose graph with loop closures) is not built
//! yet; until it is, `trajectory.tum` is the odometry and the report says so.

pub mod graph;
pub mod map;
pub mod optimize;
pub mod sparse;

use std::collections::HashSet;
use std::path::Path;

use tracing::{info, warn};

use self::map::{MapConfig, MapError, VoxelMap};
use crate::calibration::Calibration;
use crate::session::layout::OutputDir;
use crate::session::report::PostSession;
use crate::source::{FrameSource, SourceError};
use crate::trajectory::{write_tum, Stamped, TrajectoryError};

pub const NOT_ADJUSTED_NOTE: &str =
    "global adjustment (§2.3) is not built yet: trajectory.tum equals odometry.tum (chained pairwise registrations)";

#[derive(Debug, thiserror::Error)]
pub enum PostSessionError {
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Map(#[from] MapError),
}

/// Writes `trajectory.tum` and `map.ply` from the odometry `poses` (one per
/// frame, by timestamp) and the frames of `source`. Frames whose registration
/// failed (`skip`) are left out of the map: their pose is only a prediction.
pub fn run(
    source: &mut dyn FrameSource,
    poses: &[Stamped],
    skip: &HashSet<usize>,
    calibration: &Calibration,
    config: &MapConfig,
    out: &OutputDir,
) -> Result<PostSession, PostSessionError> {
    write_tum(&out.trajectory(), NOT_ADJUSTED_NOTE, poses)?;
    let mut map = VoxelMap::new(config.voxel_m);
    let mut k = 0;
    loop {
        let frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) if e.is_recoverable() => {
                warn!("map: {e}");
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        // Poses are matched to frames by timestamp, never by position.
        while k < poses.len() && poses[k].timestamp < frame.timestamp.0 - 1e-6 {
            k += 1;
        }
        let Some(p) = poses
            .get(k)
            .filter(|p| (p.timestamp - frame.timestamp.0).abs() <= 1e-6)
        else {
            continue;
        };
        if skip.contains(&frame.index) {
            continue;
        }
        map.add_frame(&frame, &p.pose, calibration, config);
    }
    let map_points = map.write_ply(&out.map())?;
    info!(
        "map: {} points from {} frames at {} m voxels → {}",
        map_points,
        map.frames,
        config.voxel_m,
        out.map().display()
    );
    Ok(PostSession {
        adjusted: false,
        note: NOT_ADJUSTED_NOTE.to_owned(),
        map_points,
        map_voxel_m: config.voxel_m,
        map_frames: map.frames,
    })
}

/// True when `dir` has an odometry to adjust.
pub fn has_odometry(dir: &Path) -> bool {
    OutputDir::new(dir).odometry().is_file()
}
