//! The map (§2.3.1): every frame's cloud moved by its pose into the world
//! frame and fused in a voxel grid (one point per occupied voxel, the mean of
//! the points and colours that fell in it), written as a binary
//! little-endian PLY with float x y z and uchar red green blue.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use nalgebra::Point3;
use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};

use crate::calibration::Calibration;
use crate::cloud::{color_of, BackProjector};
use crate::frame::Frame;
use crate::geometry::Pose;

/// Map settings (`[map]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// Voxel edge of the fused map.
    pub voxel_m: f64,
    /// Pixels used per frame: every n-th in each direction.
    pub stride_px: usize,
    pub min_depth_m: f64,
    /// Far points are noisy (σ_Z ≈ 23 mm at 4 m) and smear the map.
    pub max_depth_m: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.01,
            stride_px: 1,
            min_depth_m: 0.4,
            max_depth_m: 4.5,
        }
    }
}

impl MapConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.voxel_m.is_finite() && self.voxel_m >= 0.001 && self.voxel_m <= 1.0) {
            return Err(format!(
                "map.voxel_m = {} must be within 0.001..=1 (metres)",
                self.voxel_m
            ));
        }
        if self.stride_px == 0 || self.stride_px > 16 {
            return Err(format!("map.stride_px = {} must be 1..=16", self.stride_px));
        }
        if !(self.min_depth_m >= 0.0 && self.min_depth_m < self.max_depth_m) {
            return Err("map.min_depth_m must be ≥ 0 and below map.max_depth_m".into());
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
#[error("cannot write map {}: {source}", path.display())]
pub struct MapError {
    pub path: PathBuf,
    pub source: std::io::Error,
}

#[derive(Clone, Copy, Default)]
struct Voxel {
    /// Sum of offsets from the voxel's corner, metres.
    offset: [f32; 3],
    color: [u32; 3],
    count: u32,
}

/// A voxel grid of coloured points.
pub struct VoxelMap {
    voxel_m: f64,
    voxels: FxHashMap<(i32, i32, i32), Voxel>,
    projector: Option<BackProjector>,
    pub frames: usize,
}

impl VoxelMap {
    pub fn new(voxel_m: f64) -> Self {
        Self {
            voxel_m,
            voxels: FxHashMap::default(),
            projector: None,
            frames: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.voxels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.voxels.is_empty()
    }

    /// Adds one point in world coordinates.
    #[inline]
    pub fn insert(&mut self, p: &Point3<f64>, color: [u8; 3]) {
        let inv = 1.0 / self.voxel_m;
        let key = (
            (p.x * inv).floor() as i32,
            (p.y * inv).floor() as i32,
            (p.z * inv).floor() as i32,
        );
        let corner = [
            f64::from(key.0) * self.voxel_m,
            f64::from(key.1) * self.voxel_m,
            f64::from(key.2) * self.voxel_m,
        ];
        let v = self.voxels.entry(key).or_default();
        v.offset[0] += (p.x - corner[0]) as f32;
        v.offset[1] += (p.y - corner[1]) as f32;
        v.offset[2] += (p.z - corner[2]) as f32;
        for (sum, c) in v.color.iter_mut().zip(color) {
            *sum += u32::from(c);
        }
        v.count += 1;
    }

    /// Fuses one frame seen from `world_from_camera`. Points without a colour
    /// (outside the colour camera's view) are left out.
    pub fn add_frame(
        &mut self,
        frame: &Frame,
        world_from_camera: &Pose,
        calibration: &Calibration,
        config: &MapConfig,
    ) {
        if !self
            .projector
            .as_ref()
            .is_some_and(|p| p.fits(&frame.depth))
        {
            self.projector = Some(BackProjector::new(
                calibration,
                frame.depth.width,
                frame.depth.height,
            ));
        }
        let Some(projector) = self.projector.as_ref() else {
            return;
        };
        let cloud = projector.cloud(
            &frame.depth,
            config.stride_px,
            config.min_depth_m as f32,
            config.max_depth_m as f32,
        );
        let mut colored = Vec::with_capacity(cloud.len());
        for (p, px) in cloud.points.iter().zip(&cloud.pixels) {
            if let Some(c) = color_of(calibration, &frame.rgb, p, *px, frame.depth.width) {
                let world = world_from_camera
                    * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                colored.push((world, c));
            }
        }
        for (p, c) in colored {
            self.insert(&p, c);
        }
        self.frames += 1;
    }

    /// The fused points: mean position and colour per voxel, in a stable order.
    pub fn points(&self) -> Vec<([f32; 3], [u8; 3])> {
        let mut keys: Vec<_> = self.voxels.keys().copied().collect();
        keys.sort_unstable();
        keys.into_iter()
            .map(|k| {
                let v = self.voxels[&k];
                let n = v.count as f32;
                let n64 = f64::from(v.count);
                let corner = [
                    f64::from(k.0) * self.voxel_m,
                    f64::from(k.1) * self.voxel_m,
                    f64::from(k.2) * self.voxel_m,
                ];
                let p = [
                    (corner[0] + f64::from(v.offset[0] / n)) as f32,
                    (corner[1] + f64::from(v.offset[1] / n)) as f32,
                    (corner[2] + f64::from(v.offset[2] / n)) as f32,
                ];
                let c = [0, 1, 2].map(|i| (f64::from(v.color[i]) / n64).round() as u8);
                (p, c)
            })
            .collect()
    }

    /// Writes the map as binary little-endian PLY.
    pub fn write_ply(&self, path: &Path) -> Result<usize, MapError> {
        let points = self.points();
        let err = |source| MapError {
            path: path.to_owned(),
            source,
        };
        let tmp = path.with_extension("ply.part");
        let file = std::fs::File::create(&tmp).map_err(err)?;
        let mut w = BufWriter::new(file);
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment kinectd map, voxel {} m, world = first depth camera frame\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
            self.voxel_m,
            points.len()
        )
        .map_err(err)?;
        for (p, c) in &points {
            for v in p {
                w.write_all(&v.to_le_bytes()).map_err(err)?;
            }
            w.write_all(c).map_err(err)?;
        }
        w.flush().map_err(err)?;
        drop(w);
        std::fs::rename(&tmp, path).map_err(err)?;
        Ok(points.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxels_average_points_and_colours() {
        let mut m = VoxelMap::new(0.01);
        m.insert(&Point3::new(0.001, 0.002, 0.003), [10, 20, 30]);
        m.insert(&Point3::new(0.003, 0.004, 0.005), [30, 40, 50]);
        m.insert(&Point3::new(-0.005, 0.0, 0.0), [0, 0, 0]);
        let pts = m.points();
        assert_eq!(pts.len(), 2);
        let (p, c) = pts.iter().find(|(p, _)| p[0] > 0.0).unwrap();
        assert!((p[0] - 0.002).abs() < 1e-6 && (p[2] - 0.004).abs() < 1e-6);
        assert_eq!(*c, [20, 30, 40]);
    }

    #[test]
    fn ply_reads_back_with_a_ply_parser() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ply");
        let mut m = VoxelMap::new(0.05);
        for i in 0..10 {
            m.insert(&Point3::new(i as f64 * 0.1, 1.0, -2.0), [i as u8, 2, 3]);
        }
        assert_eq!(m.write_ply(&path).unwrap(), 10);
        let mut f = std::fs::File::open(&path).unwrap();
        let parser = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new();
        let ply = parser.read_ply(&mut f).unwrap();
        let verts = &ply.payload["vertex"];
        assert_eq!(verts.len(), 10);
        match (&verts[3]["x"], &verts[3]["red"]) {
            (ply_rs_bw::ply::Property::Float(x), ply_rs_bw::ply::Property::UChar(r)) => {
                assert!((x - 0.3).abs() < 1e-5);
                assert_eq!(*r, 3);
            }
            other => panic!("unexpected property types {other:?}"),
        }
    }
}
