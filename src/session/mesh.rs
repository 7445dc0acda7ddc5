//! `kinectd mesh DIR [--voxel-mm N]`: mesh.ply rebuilt from a session or
//! output directory (its trajectory.tum and its recording), as the
//! post-session stage builds it; report.json's `post_session.mesh` updated.

use std::path::Path;

use crate::adjust::mesh::MeshStats;
use crate::adjust::PostSessionInput;
use crate::config::Config;
use crate::error::AppError;
use crate::progress::ProgressMode;
use crate::recording::layout::OutputDir;
use crate::source::replay;

/// Rebuilds `dir`'s mesh.ply, at `voxel_mm` when given.
pub fn mesh_session(
    dir: &Path,
    calibration: Option<&Path>,
    config: &Config,
    voxel_mm: Option<f64>,
    progress: ProgressMode,
) -> Result<MeshStats, AppError> {
    let out = OutputDir::new(dir);
    if !out.trajectory().is_file() {
        return Err(AppError::NoInput(format!(
            "{} has no trajectory.tum: run `kinectd replay`, `capture` or `adjust` into it first",
            dir.display()
        )));
    }
    let mut mesh = config.mesh.clone();
    if let Some(mm) = voxel_mm {
        mesh.voxel_m = mm / 1000.0;
        mesh.validate()
            .map_err(|e| AppError::Usage(format!("--voxel-mm {mm}: {e} (that is, 2 to 100 mm)")))?;
    }
    let recording = super::adjust::recording_of(dir)?;
    let kind = replay::detect(&recording)?;
    let calibration = super::calibration::resolve(calibration, Some(&recording), kind)?;
    let reader = replay::open_reader(&recording, &config.replay)?;
    let input = PostSessionInput {
        reader: reader.as_ref(),
        calibration: &calibration,
        registration: &config.registration,
        adjust: &config.adjust,
        map: &config.map,
        mesh: &mesh,
        closures: &[],
        out: &out,
        sessions: &[],
        progress,
    };
    let (built, stats) = crate::adjust::mesh_of_trajectory(&input, &mesh)?;
    if stats.triangles == 0 {
        return Err(AppError::NoInput(format!(
            "{}: no surface to mesh in its {} frames at trajectory.tum's poses: nothing written",
            dir.display(),
            stats.frames
        )));
    }
    built
        .write_ply(&out.mesh(), mesh.voxel_m)
        .map_err(crate::adjust::PostSessionError::from)?;
    // report.json says what mesh.ply is now.
    match crate::report::json::read(&out.report()) {
        Ok(report) => {
            if let Some(mut post) = report.post_session {
                post.mesh = Some(stats.clone());
                super::report::replace_post_session(&out, &post)?;
            }
        }
        Err(e) if e.is_missing() => {}
        Err(e) => return Err(e.into()),
    }
    Ok(stats)
}
