//! Wavefront OBJ, text: a vertex per line with its colour (`v x y z r g b`,
//! the colours 0–1: the extension MeshLab, Blender and CloudCompare read),
//! then a triangle per line (`f a b c`, 1-based, counter-clockwise seen
//! from where the sensor was, as in mesh.ply).

use std::path::Path;

use super::ply::Ply;
use crate::io::{write_atomically_with, WriteError};

pub fn write(path: &Path, mesh: &Ply, name: &str) -> Result<(), WriteError> {
    write_atomically_with(path, |w| {
        writeln!(
            w,
            "# kinectd mesh of {name}: {} vertices, {} triangles, metres, world = first depth camera frame",
            mesh.positions.len(),
            mesh.triangles.len()
        )?;
        writeln!(w, "o {}", name.replace(char::is_whitespace, "_"))?;
        for (p, c) in mesh.positions.iter().zip(&mesh.colors) {
            let [r, g, b] = c.map(|v| f32::from(v) / 255.0);
            writeln!(w, "v {} {} {} {r:.4} {g:.4} {b:.4}", p[0], p[1], p[2])?;
        }
        for t in &mesh.triangles {
            writeln!(w, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1)?;
        }
        Ok(())
    })
}
