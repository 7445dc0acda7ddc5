//! `kinectd mesh DIR [--voxel-mm N] [--calibration FILE] [--config FILE]`.

use std::path::Path;

use crate::error::AppError;
use crate::recording::layout::OutputDir;
use crate::session::mesh::mesh_session;

pub fn run(
    dir: &Path,
    voxel_mm: Option<f64>,
    calibration: Option<&Path>,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let config = super::load_config(config)?;
    let stats = mesh_session(
        dir,
        calibration,
        &config,
        voxel_mm,
        super::progress_mode(&config),
    )?;
    println!(
        "kinectd mesh: {}  ({} vertices, {} triangles from {} frames at {} mm voxels, {} weighting; fusion {:.1} s, surface {:.1} s)",
        OutputDir::new(dir).mesh().display(),
        stats.vertices,
        stats.triangles,
        stats.frames,
        stats.voxel_m * 1e3,
        stats.weighting,
        stats.fusion_ms / 1e3,
        stats.extraction_ms / 1e3
    );
    Ok(())
}
