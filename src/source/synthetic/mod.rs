//! The synthetic source: a seeded, textured room ([`scene`], [`texture`])
//! rendered along a known walk to RGB and raw 11-bit disparity with the
//! Kinect v1's error model:
//!
//! - depth from the IR camera, colour from the colour camera through the
//!   calibration's `color_from_depth` (they are different cameras, with lens
//!   distortion);
//! - disparity noise: Gaussian σ on d' (default 0.4), then rounding to the
//!   integer the sensor reports, so that σ_Z ∝ Z² (eq. 20) and one step at
//!   2 m is ~12 mm;
//! - no data (2047) outside 0.4–7 m, at grazing incidence (> 80° from the
//!   normal), and in the shadow of the IR projector 7.5 cm to the right of
//!   the IR camera, as on the real sensor;
//! - sensor noise on the colour image;
//! - a device clock that wraps (32-bit, 60 MHz) during the walk.
//!
//! It is the ground truth of the tests and the data of `kinectd demo`, and it
//! can write itself out as a fakenect recording ([`crate::recording::recorder`]).

pub mod scene;
pub mod texture;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use self::scene::Scene;
use super::{FrameSource, SourceError, SourceInfo, SourceKind};
use crate::calibration::{Calibration, CalibrationOrigin};
use crate::frame::RAW_DISPARITY_NO_DATA;
use crate::frame::{DepthImage, DepthUnits, DeviceTicks, Frame, RgbImage, Timestamp};
use crate::geometry::camera::PixelRays;
use crate::geometry::{Distortion, Pose};
use crate::trajectory::Stamped;

/// Settings of the synthetic room walk (`[synthetic]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SyntheticConfig {
    /// Seed of the room layout, textures and noise.
    pub seed: u64,
    /// Number of frames of the walk.
    pub frames: usize,
    pub fps: f64,
    pub width: usize,
    pub height: usize,
    /// σ of the raw disparity noise before rounding, disparity units.
    pub disparity_noise: f64,
    /// σ of the colour noise, 8-bit levels.
    pub rgb_noise: f64,
    /// No depth where the surface is seen at more than this from its normal.
    pub grazing_limit_deg: f64,
    /// Render the IR projector's shadows (no depth where it cannot see).
    pub projector_shadows: bool,
    pub min_depth_m: f64,
    pub max_depth_m: f64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            frames: 150,
            fps: 30.0,
            width: 640,
            height: 480,
            disparity_noise: 0.4,
            rgb_noise: 2.0,
            grazing_limit_deg: 80.0,
            projector_shadows: true,
            min_depth_m: 0.4,
            max_depth_m: 7.0,
        }
    }
}

impl SyntheticConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.frames == 0 {
            return Err("synthetic.frames must be at least 1".into());
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 120.0) {
            return Err(format!("synthetic.fps = {} must be in (0, 120]", self.fps));
        }
        if self.width < 16 || self.height < 16 || self.width > 4096 || self.height > 4096 {
            return Err(format!(
                "synthetic image size {}×{} must be 16..=4096 each way",
                self.width, self.height
            ));
        }
        let noise_ok =
            (0.0..10.0).contains(&self.disparity_noise) && (0.0..50.0).contains(&self.rgb_noise);
        if !noise_ok {
            return Err("synthetic noise levels must be ≥ 0 (disparity < 10, rgb < 50)".into());
        }
        if !(self.grazing_limit_deg > 0.0 && self.grazing_limit_deg <= 90.0) {
            return Err(format!(
                "synthetic.grazing_limit_deg = {} must be in (0, 90]",
                self.grazing_limit_deg
            ));
        }
        if !(self.min_depth_m > 0.0 && self.min_depth_m < self.max_depth_m) {
            return Err("synthetic.min_depth_m must be > 0 and below max_depth_m".into());
        }
        Ok(())
    }
}

/// Projector position in the IR camera frame (x right), metres.
const PROJECTOR_OFFSET_M: f64 = 0.075;
/// First host time of the walk, seconds; device clock start (wraps at frame 45).
const HOST_TIME_0: f64 = 1_700_000_000.0;
const TICKS_0: u32 = u32::MAX - 45 * 2_000_000;
/// The colour image is taken this long after the depth image.
const RGB_DELAY_S: f64 = 0.001;

/// The calibration of the synthetic sensor: Kinect defaults with mild lens
/// distortion on both cameras, so that the distortion paths are exercised.
pub fn synthetic_calibration() -> Calibration {
    let mut c = Calibration::kinect_default();
    c.depth.distortion = Distortion::from_opencv([-0.03, 0.02, 0.0005, -0.0005, 0.0]);
    c.color.distortion = Distortion::from_opencv([0.06, -0.12, -0.001, 0.0008, 0.0]);
    c.origin = CalibrationOrigin::BuiltIn {
        name: "synthetic".into(),
    };
    c
}

/// The camera walk: a slow circle around the middle of the room, looking
/// outward at the walls and furniture with a gentle look-around, head bob
/// and roll. ~0.3 m/s and ~27°/s, a hand-held walk.
#[derive(Debug, Clone)]
pub struct Walk {
    center: (f64, f64),
    radius_m: f64,
    rate_rad_s: f64,
}

impl Walk {
    pub fn new() -> Self {
        Self {
            center: (scene::ROOM_SIZE[0] / 2.0, scene::ROOM_SIZE[1] / 2.0),
            radius_m: 0.7,
            rate_rad_s: 0.45,
        }
    }

    /// The region the walk needs clear of furniture: centre and radius.
    pub fn keep_clear(&self) -> (f64, f64, f64) {
        (self.center.0, self.center.1, self.radius_m + 0.5)
    }

    /// `world_from_depth` at time `t` seconds after the start.
    pub fn world_from_depth(&self, t: f64) -> Pose {
        let a = self.rate_rad_s * t;
        let position = Vector3::new(
            self.center.0 + self.radius_m * a.cos(),
            self.center.1 + self.radius_m * a.sin(),
            1.4 + 0.03 * (std::f64::consts::TAU * 1.7 * t).sin(),
        );
        let yaw = a + 0.6 + 0.25 * (0.7 * t).sin();
        let pitch = -0.35 + 0.06 * (0.9 * t + 1.0).sin();
        let roll = 0.04 * (1.3 * t).sin();
        let forward = Vector3::new(
            pitch.cos() * yaw.cos(),
            pitch.cos() * yaw.sin(),
            pitch.sin(),
        );
        let right = Vector3::new(yaw.sin(), -yaw.cos(), 0.0);
        let down = forward.cross(&right);
        let rot = Matrix3::from_columns(&[right, down, forward]);
        let rolled = Rotation3::from_matrix_unchecked(rot)
            * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
        Isometry3::from_parts(
            Translation3::from(position),
            UnitQuaternion::from_rotation_matrix(&rolled),
        )
    }
}

impl Default for Walk {
    fn default() -> Self {
        Self::new()
    }
}

/// Renders the room for any camera pose.
pub struct Renderer {
    pub scene: Scene,
    pub calibration: Calibration,
    config: SyntheticConfig,
    depth_rays: PixelRays,
    color_rays: PixelRays,
}

impl Renderer {
    pub fn new(config: &SyntheticConfig, calibration: Calibration, walk: &Walk) -> Self {
        let scene = Scene::furnished(config.seed, walk.keep_clear());
        let depth_rays = PixelRays::new(&calibration.depth, config.width, config.height);
        let color_rays = PixelRays::new(&calibration.color, config.width, config.height);
        Self {
            scene,
            calibration,
            config: config.clone(),
            depth_rays,
            color_rays,
        }
    }

    fn rows<T: Send + Default + Clone>(
        &self,
        width: usize,
        height: usize,
        row: impl Fn(usize, &mut [T]) + Sync,
    ) -> Vec<T> {
        let mut out = vec![T::default(); width * height];
        let threads = std::thread::available_parallelism()
            .map_or(1, std::num::NonZero::get)
            .clamp(1, 8);
        let rows_per = height.div_ceil(threads);
        std::thread::scope(|s| {
            for (chunk_i, chunk) in out.chunks_mut(rows_per * width).enumerate() {
                let row = &row;
                s.spawn(move || {
                    for (k, r) in chunk.chunks_mut(width).enumerate() {
                        row(chunk_i * rows_per + k, r);
                    }
                });
            }
        });
        out
    }

    /// Raw 11-bit disparity seen by the IR camera at `world_from_depth`.
    pub fn render_depth(&self, world_from_depth: &Pose, noise_seed: u64) -> DepthImage {
        let (w, h) = (self.config.width, self.config.height);
        let origin = Point3::from(world_from_depth.translation.vector);
        let rot = world_from_depth.rotation.to_rotation_matrix();
        let projector = world_from_depth * Point3::new(PROJECTOR_OFFSET_M, 0.0, 0.0);
        let cos_limit = self.config.grazing_limit_deg.to_radians().cos();
        let model = self.calibration.disparity;
        let data = self.rows(w, h, |v, out: &mut [u16]| {
            let mut rng = ChaCha8Rng::seed_from_u64(
                noise_seed ^ (v as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
            );
            for (u, px) in out.iter_mut().enumerate() {
                *px = RAW_DISPARITY_NO_DATA;
                let [x, y] = self.depth_rays.ray(v * w + u);
                if !x.is_finite() {
                    continue;
                }
                let dir_c = Vector3::new(f64::from(x), f64::from(y), 1.0).normalize();
                let dir = rot * dir_c;
                let Some(hit) = self.scene.intersect(&origin, &dir, 0.01, 50.0) else {
                    continue;
                };
                let z = hit.t * dir_c.z;
                if z < self.config.min_depth_m
                    || z > self.config.max_depth_m
                    || hit.normal.dot(&dir).abs() < cos_limit
                {
                    continue;
                }
                if self.config.projector_shadows {
                    let p = origin + dir * hit.t;
                    let to_p = p - projector;
                    let dist = to_p.norm();
                    if self
                        .scene
                        .occluded(&projector, &(to_p / dist), 0.01, dist * (1.0 - 1e-3))
                    {
                        continue;
                    }
                }
                let noise: f64 = StandardNormal.sample(&mut rng);
                let d = model.disparity_of_depth(z) + self.config.disparity_noise * noise;
                *px = d.round().clamp(0.0, f64::from(RAW_DISPARITY_NO_DATA - 1)) as u16;
            }
        });
        DepthImage {
            width: w,
            height: h,
            data: data.into(),
            units: DepthUnits::RawDisparity,
        }
    }

    /// The colour image seen at `world_from_color`.
    pub fn render_rgb(&self, world_from_color: &Pose, noise_seed: u64) -> RgbImage {
        let (w, h) = (self.config.width, self.config.height);
        let origin = Point3::from(world_from_color.translation.vector);
        let rot = world_from_color.rotation.to_rotation_matrix();
        let f = self.calibration.color.fx;
        let pixels: Vec<[u8; 3]> = self.rows(w, h, |v, out: &mut [[u8; 3]]| {
            let mut rng = ChaCha8Rng::seed_from_u64(
                noise_seed ^ (v as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f),
            );
            for (u, px) in out.iter_mut().enumerate() {
                let [x, y] = self.color_rays.ray(v * w + u);
                let mut c = [0.0; 3];
                if x.is_finite() {
                    let dir_c = Vector3::new(f64::from(x), f64::from(y), 1.0).normalize();
                    let dir = rot * dir_c;
                    if let Some(hit) = self.scene.intersect(&origin, &dir, 0.01, 50.0) {
                        let p = origin + dir * hit.t;
                        let cos_view = hit.normal.dot(&dir).abs().max(0.2);
                        let footprint = hit.t / f / cos_view;
                        let albedo =
                            texture::albedo(&self.scene.materials[hit.material], hit.uv, footprint);
                        let to_light = self.scene.light - p;
                        let dl = to_light.norm();
                        let lambert = (hit.normal.dot(&to_light) / dl).max(0.0);
                        let light = 0.35 + 0.9 * lambert / (1.0 + 0.04 * dl * dl);
                        c = albedo.map(|a| a * light);
                    }
                }
                for k in 0..3 {
                    let noise: f64 = StandardNormal.sample(&mut rng);
                    px[k] = (255.0 * c[k] + self.config.rgb_noise * noise)
                        .round()
                        .clamp(0.0, 255.0) as u8;
                }
            }
        });
        RgbImage {
            width: w,
            height: h,
            data: pixels.into_iter().flatten().collect::<Vec<u8>>().into(),
        }
    }
}

/// The synthetic room walk as a [`FrameSource`], with its ground truth.
pub struct SyntheticSource {
    renderer: Renderer,
    walk: Walk,
    info: SourceInfo,
    next: usize,
}

impl SyntheticSource {
    pub fn new(config: &SyntheticConfig) -> Result<Self, String> {
        config.validate()?;
        let walk = Walk::new();
        let renderer = Renderer::new(config, synthetic_calibration(), &walk);
        let info = SourceInfo {
            kind: SourceKind::Synthetic,
            path: None,
            frames: Some(config.frames),
            unpaired_rgb: 0,
            unpaired_depth: 0,
            depth_only: 0,
            groundtruth: None,
            live: false,
            device_serial: None,
        };
        Ok(Self {
            renderer,
            walk,
            info,
            next: 0,
        })
    }

    pub fn calibration(&self) -> &Calibration {
        &self.renderer.calibration
    }

    fn seconds(&self, index: usize) -> f64 {
        index as f64 / self.renderer.config.fps
    }

    /// Host time of frame `index`'s depth image.
    pub fn timestamp(&self, index: usize) -> Timestamp {
        Timestamp(HOST_TIME_0 + self.seconds(index))
    }

    /// True `world_from_depth` of every frame, at its timestamp.
    pub fn groundtruth(&self) -> Vec<Stamped> {
        (0..self.renderer.config.frames)
            .map(|k| Stamped {
                timestamp: self.timestamp(k).0,
                pose: self.walk.world_from_depth(self.seconds(k)),
            })
            .collect()
    }

    /// `world_from_depth` of frame `index`.
    pub fn pose(&self, index: usize) -> Pose {
        self.walk.world_from_depth(self.seconds(index))
    }

    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// Renders frame `index`.
    pub fn render(&self, index: usize) -> Frame {
        let t = self.seconds(index);
        let world_from_depth = self.walk.world_from_depth(t);
        let depth_from_color = self.renderer.calibration.color_from_depth.inverse();
        let world_from_color = self.walk.world_from_depth(t + RGB_DELAY_S) * depth_from_color;
        let seed = self.renderer.config.seed.wrapping_mul(0x100_0000_01b3) ^ (index as u64);
        let depth = self.renderer.render_depth(&world_from_depth, seed);
        let rgb = self
            .renderer
            .render_rgb(&world_from_color, seed ^ 0xabcd_ef01);
        let ticks = TICKS_0.wrapping_add((t * DeviceTicks::HZ).round() as u64 as u32);
        Frame {
            index,
            timestamp: self.timestamp(index),
            depth_ticks: Some(DeviceTicks(ticks)),
            rgb_ticks: Some(DeviceTicks(
                ticks.wrapping_add((RGB_DELAY_S * DeviceTicks::HZ) as u32),
            )),
            rgb_timestamp: Timestamp(self.timestamp(index).0 + RGB_DELAY_S),
            rgb: Some(rgb),
            depth,
        }
    }
}

impl FrameSource for SyntheticSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.next >= self.renderer.config.frames {
            return Ok(None);
        }
        let frame = self.render(self.next);
        self.next += 1;
        Ok(Some(frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> SyntheticConfig {
        SyntheticConfig {
            width: 160,
            height: 120,
            frames: 3,
            ..SyntheticConfig::default()
        }
    }

    #[test]
    fn walk_is_smooth_and_camera_axes_are_right_handed() {
        let walk = Walk::new();
        for k in 0..300 {
            let a = walk.world_from_depth(f64::from(k) / 30.0);
            let b = walk.world_from_depth(f64::from(k + 1) / 30.0);
            let rel = a.inverse() * b;
            assert!(
                rel.translation.vector.norm() < 0.02,
                "step {k}: {} m",
                rel.translation.vector.norm()
            );
            assert!(rel.rotation.angle() < 1.5f64.to_radians());
            let r = a.rotation.to_rotation_matrix();
            assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
            // Camera y (down) points at the floor.
            assert!((r * Vector3::y()).z < -0.9);
        }
    }

    #[test]
    fn depth_follows_the_noise_model() {
        let cfg = SyntheticConfig {
            disparity_noise: 0.0,
            ..small()
        };
        let src = SyntheticSource::new(&cfg).unwrap();
        let f = src.render(0);
        let valid = f
            .depth
            .data
            .iter()
            .filter(|d| **d < RAW_DISPARITY_NO_DATA)
            .count();
        let n = f.depth.data.len();
        assert!(valid > n * 7 / 10, "{valid} of {n} pixels have depth");
        assert!(valid < n, "some holes (shadows, grazing) expected");
        // Without noise, every depth is within half a disparity step of the truth.
        let model = src.calibration().disparity;
        let pose = src.walk.world_from_depth(0.0);
        let rays = PixelRays::new(&src.calibration().depth, cfg.width, cfg.height);
        let origin = Point3::from(pose.translation.vector);
        for i in (0..n).step_by(97) {
            let d = f.depth.data[i];
            if d >= RAW_DISPARITY_NO_DATA {
                continue;
            }
            let [x, y] = rays.ray(i);
            let dir_c = Vector3::new(f64::from(x), f64::from(y), 1.0).normalize();
            let hit = src
                .renderer
                .scene
                .intersect(&origin, &(pose.rotation * dir_c), 0.01, 50.0)
                .unwrap();
            let z_true = hit.t * dir_c.z;
            let d_true = model.disparity_of_depth(z_true);
            assert!(
                (f64::from(d) - d_true).abs() <= 0.5 + 1e-9,
                "pixel {i}: {d} vs {d_true}"
            );
        }
    }

    #[test]
    fn frames_are_deterministic_textured_and_timed() {
        let src = SyntheticSource::new(&small()).unwrap();
        let a = src.render(1);
        let b = src.render(1);
        assert_eq!(a, b);
        let rgb = a.rgb.as_ref().expect("the synthetic room has colour");
        let mean = rgb.data.iter().map(|&c| f64::from(c)).sum::<f64>() / rgb.data.len() as f64;
        let var = rgb
            .data
            .iter()
            .map(|&c| (f64::from(c) - mean).powi(2))
            .sum::<f64>()
            / rgb.data.len() as f64;
        assert!(
            var.sqrt() > 20.0,
            "colour image too flat: σ = {}",
            var.sqrt()
        );
        assert!((a.timestamp.0 - HOST_TIME_0 - 1.0 / 30.0).abs() < 1e-6);
        let c = src.render(2);
        assert_ne!(a.depth.data, c.depth.data);
    }

    #[test]
    fn device_clock_wraps_during_the_default_walk() {
        let src = SyntheticSource::new(&SyntheticConfig {
            width: 16,
            height: 16,
            ..SyntheticConfig::default()
        })
        .unwrap();
        let t44 = src.render(44).depth_ticks.unwrap().0;
        let t46 = src.render(46).depth_ticks.unwrap().0;
        assert!(t46 < t44, "expected a wrap between frames 44 and 46");
    }
}
