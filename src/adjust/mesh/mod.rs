//! The mesh of the room (`mesh.ply`): the frames fused at their adjusted
//! poses into a sparse TSDF volume ([`volume`], weighted by the paper's
//! error model), its isosurface by Surface Nets ([`surface`]), small
//! fragments removed, written as binary little-endian PLY (float x y z,
//! uchar red green blue per vertex, int triangles).
//!
//! The poses are those `trajectory.tum` holds, read back from the file,
//! and the frames are picked on them by motion (`mesh.min_motion_m`,
//! `min_motion_deg`): so the post-session stage and `kinectd mesh DIR`
//! build the same mesh, byte for byte.

pub mod surface;
pub mod volume;

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};

pub use self::surface::Mesh;
use self::volume::{DepthView, SampleModel, Volume};
use crate::calibration::Calibration;
use crate::cloud::{color_of, BackProjector};
use crate::frame::Frame;
use crate::frame::RgbImage;
use crate::geometry::camera::PixelRays;
use crate::geometry::Pose;
use crate::io::{write_atomically_with, WriteError};
use crate::source::FrameReader;

/// How each depth sample counts in the fusion (`mesh.weighting`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionWeighting {
    /// By the inverse variance of its depth (σ_Z ∝ Z², eq. 20), with the
    /// truncation following σ_Z.
    SigmaZ,
    /// Every sample the same, a fixed truncation band.
    Uniform,
}

/// Mesh settings (`[mesh]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshConfig {
    /// Build mesh.ply after the session.
    pub enabled: bool,
    /// Voxel edge: 0.01 (1 cm); 0.005 for finer detail at 8× the memory.
    pub voxel_m: f64,
    pub weighting: FusionWeighting,
    /// `sigma_z`: the truncation is this many σ_Z of the sample's depth ...
    pub truncation_sigmas: f64,
    /// ... and never under this many voxels (the whole band under `uniform`).
    pub min_truncation_voxels: f64,
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// Pixels the fusion reads: every n-th in each direction. 2 saved 6 %
    /// of the mesh's time on fr1/rpy and cost 6 % of its accuracy on the
    /// known room (1.89 mm against 1.78), so all of them by default.
    pub image_stride_px: usize,
    /// Of those, the pixels that allocate blocks: every n-th in each
    /// direction (every voxel of an allocated block is still updated from
    /// its own pixel).
    pub allocation_stride_px: usize,
    /// Connected pieces with fewer triangles are removed.
    pub min_fragment_triangles: usize,
    /// The surface runs only through voxels this many fused frames saw.
    pub min_observations: u16,
    /// Fuse a frame only when it moved this much, or turned this much,
    /// from the last fused one (on trajectory.tum's poses).
    pub min_motion_m: f64,
    pub min_motion_deg: f64,
}

impl Default for MeshConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            voxel_m: 0.01,
            weighting: FusionWeighting::SigmaZ,
            truncation_sigmas: 3.0,
            min_truncation_voxels: 3.0,
            min_depth_m: 0.4,
            max_depth_m: 4.0,
            image_stride_px: 1,
            allocation_stride_px: 4,
            min_fragment_triangles: 200,
            min_observations: 1,
            min_motion_m: 0.05,
            min_motion_deg: 5.0,
        }
    }
}

impl MeshConfig {
    /// When a frame has moved enough from the last fused one to be fused.
    pub fn frame_gate(&self) -> crate::geometry::se3::MotionGate {
        crate::geometry::se3::MotionGate {
            translation_m: self.min_motion_m,
            rotation_deg: self.min_motion_deg,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(0.002..=0.1).contains(&self.voxel_m) {
            return Err(format!(
                "mesh.voxel_m = {} must be within 0.002..=0.1 (metres)",
                self.voxel_m
            ));
        }
        if !(self.truncation_sigmas > 0.0 && self.truncation_sigmas.is_finite()) {
            return Err(format!(
                "mesh.truncation_sigmas = {} must be positive",
                self.truncation_sigmas
            ));
        }
        if !(1.0..=20.0).contains(&self.min_truncation_voxels) {
            return Err(format!(
                "mesh.min_truncation_voxels = {} must be within 1..=20",
                self.min_truncation_voxels
            ));
        }
        if !(self.min_depth_m >= 0.0
            && self.max_depth_m > self.min_depth_m
            && self.max_depth_m <= 20.0)
        {
            return Err(format!(
                "mesh.min_depth_m = {} and mesh.max_depth_m = {} must satisfy 0 <= min < max <= 20",
                self.min_depth_m, self.max_depth_m
            ));
        }
        crate::adjust::zero_or_positive(
            "mesh",
            &[
                ("min_motion_m", self.min_motion_m),
                ("min_motion_deg", self.min_motion_deg),
            ],
        )?;
        if self.min_observations == 0 {
            return Err("mesh.min_observations = 0 must be at least 1".into());
        }
        if !(1..=8).contains(&self.image_stride_px) {
            return Err(format!(
                "mesh.image_stride_px = {} must be within 1..=8",
                self.image_stride_px
            ));
        }
        if !(1..=32).contains(&self.allocation_stride_px) {
            return Err(format!(
                "mesh.allocation_stride_px = {} must be within 1..=32",
                self.allocation_stride_px
            ));
        }
        Ok(())
    }
}

/// What the mesh step did (report.json `post_session.mesh`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct MeshStats {
    pub frames: usize,
    /// Frames that could not be read, left out.
    pub unreadable_frames: usize,
    pub voxel_m: f64,
    pub weighting: String,
    pub blocks: usize,
    pub volume_mb: f64,
    pub vertices: usize,
    pub triangles: usize,
    /// Reading the frames and making them ready (on every core, ahead of
    /// the integration and overlapping it: the readers' busy time), and
    /// the fusion's wall time, reading included.
    pub reading_ms: f64,
    pub fusion_ms: f64,
    /// Of the fusion, the time spent integrating (on every core), reading
    /// left out (absent, read as 0, in reports from before it).
    #[serde(default)]
    pub integration_ms: f64,
    pub extraction_ms: f64,
}

/// For each kept pixel of the depth camera's ideal (undistorted) grid,
/// the recorded pixel its ray falls on (nearest), or `None` outside the
/// image: made once per recording, so that the fusion projects voxels by
/// the pinhole alone instead of distorting each (as Open3D's fusion, which
/// takes undistorted images, does).
struct IdealGrid {
    width: usize,
    height: usize,
    stride: usize,
    recorded: Vec<Option<u32>>,
    /// When depth is not registered to colour: each recorded pixel's ray
    /// turned into the colour camera (`R · ray`, so that its point at depth
    /// d is `d · R · ray + t` there), instead of turning every point.
    color_rays: Option<Vec<[f32; 3]>>,
}

impl IdealGrid {
    /// The grid of `rays`' image size (the depth camera's rays, which the
    /// colour rays are turned from).
    fn new(calibration: &Calibration, rays: &PixelRays, stride: usize) -> Self {
        let (width, height) = (rays.width, rays.height);
        let k = &calibration.depth;
        let (ws, hs) = (width.div_ceil(stride), height.div_ceil(stride));
        let recorded = (0..ws * hs)
            .map(|j| {
                let (u, v) = ((j % ws * stride) as f64, (j / ws * stride) as f64);
                let (x, y) = ((u - k.cx) / k.fx, (v - k.cy) / k.fy);
                let (xd, yd) = k.distortion.distort(x, y);
                let (ud, vd) = ((k.fx * xd + k.cx).round(), (k.fy * yd + k.cy).round());
                (ud >= 0.0 && vd >= 0.0 && ud < width as f64 && vd < height as f64)
                    .then(|| (vd as usize * width + ud as usize) as u32)
            })
            .collect();
        let color_rays = (!calibration.depth_registered_to_color).then(|| {
            let rotation = calibration.color_from_depth.rotation.to_rotation_matrix();
            (0..width * height)
                .map(|i| {
                    let r = rays.point(i, 1.0).cast::<f64>();
                    let c = rotation * r;
                    [c.x as f32, c.y as f32, c.z as f32]
                })
                .collect()
        });
        Self {
            width: ws,
            height: hs,
            stride,
            recorded,
            color_rays,
        }
    }

    /// The colour of recorded pixel `i` at depth `d` (its 3D point
    /// `point`), where the colour camera sees it: the nearest colour pixel.
    fn color(
        &self,
        calibration: &Calibration,
        rgb: &RgbImage,
        (i, depth_width): (usize, usize),
        (point, d): (&[f32; 3], f32),
    ) -> Option<[u8; 3]> {
        let Some(rays) = &self.color_rays else {
            return color_of(calibration, rgb, point, i as u32, depth_width);
        };
        let t = &calibration.color_from_depth.translation.vector;
        let r = rays[i];
        let q = [
            f64::from(d * r[0]) + t.x,
            f64::from(d * r[1]) + t.y,
            f64::from(d * r[2]) + t.z,
        ];
        if q[2] <= 0.0 {
            return None;
        }
        let k = &calibration.color;
        let (xd, yd) = k.distortion.distort(q[0] / q[2], q[1] / q[2]);
        let (u, v) = (k.fx * xd + k.cx + 0.5, k.fy * yd + k.cy + 0.5);
        if !(u >= 0.0 && v >= 0.0 && u < rgb.width as f64 && v < rgb.height as f64) {
            return None;
        }
        Some(rgb.pixel(u as usize, v as usize))
    }
}

/// What a recording's frames are made ready with: the rays of its depth
/// size and the ideal grid, made once (a ray per pixel, each an
/// undistortion: 18 % of the mesh's time when made per batch).
struct Prepared {
    projector: BackProjector,
    grid: IdealGrid,
}

impl Prepared {
    fn new(calibration: &Calibration, width: usize, height: usize, stride: usize) -> Self {
        let projector = BackProjector::new(calibration, width, height);
        let grid = IdealGrid::new(calibration, projector.rays(), stride);
        Self { projector, grid }
    }

    /// A frame's depth and colour as the fusion reads them.
    fn view_of(&self, frame: &Frame, calibration: &Calibration, config: &MeshConfig) -> DepthView {
        view_of(frame, &self.projector, &self.grid, calibration, config)
    }
}

/// A frame's depth and colour as the fusion reads them.
fn view_of(
    frame: &Frame,
    projector: &BackProjector,
    grid: &IdealGrid,
    calibration: &Calibration,
    config: &MeshConfig,
) -> DepthView {
    let depth = &frame.depth;
    let w = depth.width;
    let n = grid.width * grid.height;
    let (lo, hi) = (config.min_depth_m as f32, config.max_depth_m as f32);
    let model = SampleModel::new(config, calibration);
    let mut z = vec![0.0f32; n];
    // The colour on a grid of 2 × 2 pixels, from the first of each with
    // depth (its point): at most a pixel from any of them, under a voxel
    // at any depth, for a quarter of the projections into the colour
    // camera (12 % of the 7-Scenes kitchen's mesh phase when made per
    // pixel).
    let color_width = grid.width.div_ceil(2);
    let mut color = vec![None; color_width * grid.height.div_ceil(2)];
    let mut samples = Vec::new();
    let stride = config.allocation_stride_px;
    for (j, recorded) in grid.recorded.iter().enumerate() {
        let Some(i) = recorded.map(|i| i as usize) else {
            continue;
        };
        let d = projector.depth_m(depth, i);
        if !(d >= lo && d <= hi) {
            continue;
        }
        let p = projector.rays().point(i, d);
        if !p.x.is_finite() {
            continue;
        }
        z[j] = d;
        let (us, vs) = (j % grid.width, j / grid.width);
        let cell = &mut color[vs / 2 * color_width + us / 2];
        if cell.is_none() {
            let point = [p.x, p.y, p.z];
            *cell = frame
                .rgb
                .as_ref()
                .and_then(|rgb| grid.color(calibration, rgb, (i, w), (&point, d)));
        }
        if us % stride == 0 && vs % stride == 0 {
            samples.push([p.x, p.y, p.z, model.band(d)]);
        }
    }
    DepthView {
        width: grid.width,
        height: grid.height,
        stride: grid.stride,
        z,
        model,
        color,
        color_width,
        samples,
    }
}

/// Fuses `frames` (frame index, world_from_camera) of `reader` and
/// extracts the mesh, on `workers.threads` threads.
pub fn build(
    reader: &dyn FrameReader,
    frames: &[(usize, Pose)],
    calibration: &Calibration,
    config: &MeshConfig,
    workers: crate::parallel::Workers,
) -> (Mesh, MeshStats) {
    let threads = workers.threads.max(1);
    let bar = workers.progress.start("mesh", frames.len(), "frames");
    let t = Instant::now();
    let mut volume = Volume::new(config.voxel_m, threads);
    let mut unreadable = 0;
    let mut integration_ms = 0.0;
    let shared = std::sync::OnceLock::new();
    let read_view = |k: usize| -> Option<DepthView> {
        let frame = reader.read(k).ok()?;
        let (w, h) = (frame.depth.width, frame.depth.height);
        let stride = config.image_stride_px;
        let first: &Prepared = shared.get_or_init(|| Prepared::new(calibration, w, h, stride));
        Some(if first.projector.fits(&frame.depth) {
            first.view_of(&frame, calibration, config)
        } else {
            // A frame of another size: never in one recording.
            Prepared::new(calibration, w, h, stride).view_of(&frame, calibration, config)
        })
    };
    // Frames read and made ready a batch at a time on every core, one
    // batch ahead of the integration (which runs on every core too), so
    // that neither waits for the other's slowest thread; integrated in
    // order.
    let batches: Vec<&[(usize, Pose)]> = frames.chunks(2 * threads).collect();
    let (send, receive) = crossbeam_channel::bounded::<Vec<Option<DepthView>>>(1);
    let reading_ms = std::thread::scope(|scope| {
        let reading = scope.spawn(|| {
            let mut busy_ms = 0.0;
            for batch in &batches {
                let read = Instant::now();
                let (views, _) = crate::parallel::map_indexed(
                    batch.len(),
                    threads,
                    || (),
                    |(), k| read_view(batch[k].0),
                );
                busy_ms += crate::registration::ms_since(read);
                if send.send(views).is_err() {
                    break;
                }
            }
            drop(send);
            busy_ms
        });
        for (views, batch) in receive.iter().zip(&batches) {
            for (view, (_, pose)) in views.iter().zip(batch.iter()) {
                match view {
                    Some(view) => {
                        let t = Instant::now();
                        volume.integrate(view, pose, calibration);
                        integration_ms += crate::registration::ms_since(t);
                    }
                    None => unreadable += 1,
                }
                bar.inc(1);
            }
        }
        reading.join()
    });
    // A panic while reading resurfaces here, in the caller's thread.
    let reading_ms = reading_ms.unwrap_or_else(|panic| std::panic::resume_unwind(panic));
    bar.finish();
    let fusion_ms = crate::registration::ms_since(t);
    let t = Instant::now();
    let mesh = surface::extract(
        &volume,
        config.min_fragment_triangles,
        config.min_observations,
        threads,
    );
    let stats = MeshStats {
        frames: frames.len() - unreadable,
        unreadable_frames: unreadable,
        voxel_m: config.voxel_m,
        weighting: match config.weighting {
            FusionWeighting::SigmaZ => "sigma_z",
            FusionWeighting::Uniform => "uniform",
        }
        .to_owned(),
        blocks: volume.blocks(),
        volume_mb: volume.bytes() as f64 / f64::from(1 << 20),
        vertices: mesh.positions.len(),
        triangles: mesh.triangles.len(),
        reading_ms,
        fusion_ms,
        integration_ms,
        extraction_ms: crate::registration::ms_since(t),
    };
    (mesh, stats)
}

impl Mesh {
    /// Writes the mesh as binary little-endian PLY: float x y z, uchar
    /// red green blue per vertex, int triangles (`list uchar int`).
    pub fn write_ply(&self, path: &Path, voxel_m: f64) -> Result<(), WriteError> {
        write_atomically_with(path, |w| {
            write!(
                w,
                "ply\nformat binary_little_endian 1.0\ncomment kinectd mesh, voxel {voxel_m} m, world = first depth camera frame\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
                self.positions.len(),
                self.triangles.len()
            )?;
            let mut bytes =
                Vec::with_capacity(self.positions.len() * 15 + self.triangles.len() * 13);
            for (p, c) in self.positions.iter().zip(&self.colors) {
                for v in p {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
                bytes.extend_from_slice(c);
            }
            for t in &self.triangles {
                bytes.push(3);
                for &v in t {
                    bytes.extend_from_slice(&(v as i32).to_le_bytes());
                }
            }
            w.write_all(&bytes)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::synthetic::{SyntheticConfig, SyntheticSource};
    use crate::source::{SourceError, SourceInfo};
    use nalgebra::{Point3, Vector3};

    /// The synthetic walk as a recording.
    struct Walk(SyntheticSource);

    impl FrameReader for Walk {
        fn info(&self) -> &SourceInfo {
            crate::source::FrameSource::info(&self.0)
        }
        fn len(&self) -> usize {
            150
        }
        fn timestamp(&self, index: usize) -> f64 {
            self.0.timestamp(index).0
        }
        fn read(&self, index: usize) -> Result<Frame, SourceError> {
            Ok(self.0.render(index))
        }
    }

    /// Distance from `p` to the nearest surface of the scene, within
    /// `limit`: to the room's walls exactly (its planes), to the objects as
    /// the shortest hit over 200 directions spread on the sphere of rays
    /// through `p` from `limit` before it (so that a point just inside an
    /// object counts as near its face; within 1 % of the distance).
    fn surface_distance(
        scene: &crate::source::synthetic::scene::Scene,
        p: &Point3<f64>,
        limit: f64,
    ) -> f64 {
        let walls = (0..3)
            .map(|a| p[a].abs().min((p[a] - scene.size[a]).abs()))
            .fold(limit, f64::min);
        let n = 200u32;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .filter_map(|k| {
                let y = 1.0 - 2.0 * (f64::from(k) + 0.5) / f64::from(n);
                let r = (1.0 - y * y).sqrt();
                let a = golden * f64::from(k);
                let dir = Vector3::new(r * a.cos(), y, r * a.sin());
                let hit = scene.intersect(&(p - dir * limit), &dir, 0.0, 2.0 * limit)?;
                Some((hit.t - limit).abs())
            })
            .fold(walls, f64::min)
    }

    /// The synthetic room fused from its true poses (every 3rd frame of the
    /// walk): the mesh's vertices lie on the true surfaces (mean distance
    /// under 3 mm at 1 cm voxels), it covers what the sensor saw, its
    /// triangles face the camera, and its PLY reads back with an
    /// independent parser.
    #[test]
    fn the_known_room_is_meshed_within_tolerance_and_whole() {
        let source = SyntheticSource::new(&SyntheticConfig::default()).unwrap();
        let calibration = source.calibration().clone();
        let frames: Vec<(usize, Pose)> = (0..150).step_by(3).map(|k| (k, source.pose(k))).collect();
        let walk = Walk(source);
        let config = MeshConfig::default();
        let (mesh, stats) = build(
            &walk,
            &frames,
            &calibration,
            &config,
            crate::parallel::Workers {
                threads: 2,
                progress: crate::progress::ProgressMode::Quiet,
            },
        );
        assert_eq!((stats.frames, stats.triangles), (50, mesh.triangles.len()));
        let scene = &walk.0.renderer().scene;
        let vertex = |p: &[f32; 3]| Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        // Vertices: the mean distance to the true surfaces, over 3000.
        let step = (mesh.positions.len() / 3000).max(1);
        let d: Vec<f64> = mesh
            .positions
            .iter()
            .step_by(step)
            .map(|p| surface_distance(scene, &vertex(p), 0.05))
            .collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        assert!(mean < 0.003, "mean distance {:.2} mm", mean * 1e3);
        // Coverage: of the true surface points behind the pixels where a
        // fused frame measured depth (every 8th pixel of every 5th fused
        // frame), the share with a mesh vertex within one voxel.
        let cell = |p: &Point3<f64>| (p.coords / config.voxel_m).map(|c| c.floor() as i64);
        let mut grid: rustc_hash::FxHashMap<Vector3<i64>, Vec<Point3<f64>>> = Default::default();
        for p in &mesh.positions {
            grid.entry(cell(&vertex(p))).or_default().push(vertex(p));
        }
        let near = |p: &Point3<f64>| {
            let c = cell(p);
            (0..27).any(|k| {
                let o = Vector3::new(k % 3 - 1, k / 3 % 3 - 1, k / 9 - 1);
                grid.get(&(c + o))
                    .is_some_and(|v| v.iter().any(|q| (q - p).norm() <= config.voxel_m))
            })
        };
        let (mut seen, mut covered) = (0usize, 0usize);
        for &(k, pose) in frames.iter().step_by(5) {
            let frame = walk.read(k).unwrap();
            let projector = BackProjector::new(&calibration, frame.depth.width, frame.depth.height);
            let origin = Point3::from(pose.translation.vector);
            for i in (0..frame.depth.data.len()).step_by(8) {
                let z = projector.depth_m(&frame.depth, i);
                if !(z >= config.min_depth_m as f32 && z <= config.max_depth_m as f32) {
                    continue;
                }
                let dir = pose.rotation * projector.rays().point(i, 1.0).cast::<f64>().normalize();
                let Some(hit) = scene.intersect(&origin, &dir, 0.0, 10.0) else {
                    continue;
                };
                seen += 1;
                covered += usize::from(near(&(origin + dir * hit.t)));
            }
        }
        let coverage = covered as f64 / seen as f64;
        assert!(
            coverage > 0.98,
            "{covered} of {seen} seen surface points meshed"
        );
        // Triangles face the sensor: from the first camera, the faces it
        // looks at straight on turn their front to it.
        let eye = Point3::from(frames[0].1.translation.vector);
        let facing: Vec<f64> = mesh
            .triangles
            .iter()
            .step_by(50)
            .map(|t| {
                let [a, b, c] = t.map(|i| vertex(&mesh.positions[i as usize]));
                let n = (b - a).cross(&(c - a)).normalize();
                n.dot(&(eye - a).normalize())
            })
            .filter(|c| c.abs() > 0.9)
            .collect();
        let front = facing.iter().filter(|&&c| c > 0.0).count();
        assert!(
            front as f64 > 0.95 * facing.len() as f64,
            "{front} of {}",
            facing.len()
        );
        // The PLY, read back by another parser.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mesh.ply");
        mesh.write_ply(&path, config.voxel_m).unwrap();
        let parser = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new();
        let ply = parser
            .read_ply(&mut std::fs::File::open(&path).unwrap())
            .unwrap();
        assert_eq!(ply.payload["vertex"].len(), mesh.positions.len());
        assert_eq!(ply.payload["face"].len(), mesh.triangles.len());
        let k = mesh.triangles.len() / 2;
        match &ply.payload["face"][k]["vertex_indices"] {
            ply_rs_bw::ply::Property::ListInt(v) => {
                assert_eq!(v, &mesh.triangles[k].map(|i| i as i32).to_vec());
            }
            other => panic!("unexpected face property {other:?}"),
        }
        let v = &ply.payload["vertex"][k.min(mesh.positions.len() - 1)];
        match (&v["x"], &v["red"]) {
            (ply_rs_bw::ply::Property::Float(x), ply_rs_bw::ply::Property::UChar(r)) => {
                let i = k.min(mesh.positions.len() - 1);
                assert_eq!((*x, *r), (mesh.positions[i][0], mesh.colors[i][0]));
            }
            other => panic!("unexpected vertex properties {other:?}"),
        }
    }
}
