//! `kinectd export DIR --format e57|las|pcd|obj|ply [--out FILE]`.

use std::path::Path;

use crate::error::AppError;
use crate::export::{export, Format};

pub fn run(dir: &Path, format: Format, out: Option<&Path>) -> Result<(), AppError> {
    let done = export(dir, format, out)?;
    if format.is_mesh() {
        println!(
            "kinectd export: {}  (the mesh as {}: {} vertices, {} triangles)",
            done.path.display(),
            format.name(),
            done.points,
            done.triangles
        );
    } else {
        println!(
            "kinectd export: {}  (the map as {}: {} points)",
            done.path.display(),
            format.name(),
            done.points
        );
    }
    Ok(())
}
