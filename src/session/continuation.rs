//! `--continue DIR`: an earlier session's places, to continue in its map.
//! The keyframes of loop closure's rule on DIR's trajectory.tum (its
//! adjusted poses: its world frame), read from DIR's recording and made
//! ready for registration (SIFT, cloud, index) on every core. The new
//! session tracks in its own frame until a frame relocalises against one of
//! them; that frame then holds DIR's frame (graph.g2o's `FIX`), so that the
//! post-session stage adjusts the whole session into DIR's map
//! (`pipeline/tracking.rs`). A session that never sees one of DIR's places
//! keeps its own frame, and says so.

use std::path::Path;
use std::sync::Arc;

use tracing::info;

use crate::adjust::relocalise::PriorPlaces;
use crate::adjust::Station;
use crate::calibration::Calibration;
use crate::config::Config;
use crate::error::AppError;
use crate::geometry::se3::MotionSelector;
use crate::recording::layout::OutputDir;
use crate::registration::{Preparer, StageTimings};
use crate::source::replay;
use crate::trajectory::{at_time, read_tum};

/// DIR's keyframes in its world frame; an error naming what DIR lacks.
pub fn places(
    dir: &Path,
    calibration: &Calibration,
    config: &Config,
) -> Result<PriorPlaces, AppError> {
    let out = OutputDir::new(dir);
    let path = out.trajectory();
    if !path.is_file() {
        return Err(AppError::NoInput(format!(
            "--continue {}: it has no trajectory.tum, so no map to continue in \
             (a session or replay output directory that finished; `kinectd adjust {}` finishes one)",
            dir.display(),
            dir.display()
        )));
    }
    let trajectory = read_tum(&path).map_err(crate::adjust::PostSessionError::from)?;
    let recording = super::adjust::recording_of(dir)?;
    let reader = replay::open_reader(&recording, &config.replay)?;
    let times: Vec<f64> = (0..reader.len()).map(|k| reader.timestamp(k)).collect();
    let mut selector = MotionSelector::new(config.adjust.loop_closure.keyframe_gate());
    let keyframes: Vec<Station> = trajectory
        .iter()
        .filter_map(|s| {
            let frame = at_time(&times, |&t| t, s.timestamp)?;
            Some(Station {
                frame,
                timestamp: s.timestamp,
                world_from_camera: s.pose,
            })
        })
        .filter(|s| selector.offer(&s.world_from_camera))
        .collect();
    let started = std::time::Instant::now();
    let threads = crate::parallel::threads(config.adjust.threads);
    let (read, _) = crate::parallel::map_indexed(
        keyframes.len(),
        threads,
        || Preparer::new(config.registration.clone(), calibration.clone()),
        |preparer, k| {
            let s = &keyframes[k];
            let frame = reader.read(s.frame)?;
            let prepared = preparer.registration_frame(&frame, None, &mut StageTimings::default());
            Ok::<_, crate::source::SourceError>((Arc::new(prepared), s.world_from_camera))
        },
    );
    let frames = read.into_iter().collect::<Result<Vec<_>, _>>()?;
    let session = out.name();
    info!(
        "continuing {session}: {} keyframes of its map made ready in {:.1} s",
        frames.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(PriorPlaces { session, frames })
}
