//! The sparse TSDF volume: voxel blocks of 4³ in hash maps, allocated only
//! around the surfaces the frames see, so that memory grows with the
//! surface, not with the bounding box.
//!
//! Each frame is integrated voxel by voxel (projective TSDF, Curless &
//! Levoy 1996 as KinectFusion and Open3D's `VoxelBlockGrid` run it): the
//! blocks within the truncation band of the frame's depth samples are
//! allocated, then every voxel of them is projected into the depth image
//! and updated with the signed distance `d − z` along the optical axis,
//! truncated to ±μ and scaled to ±1, as a running weighted mean.
//!
//! **The paper's error model in the fusion** ([`FusionWeighting::SigmaZ`]):
//! each sample counts by the inverse variance of its depth, `σ_Z = |c2| σ_d′
//! Z²` (eq. 20, the `z` weighting of eq. 21), so its weight is `(1 m / Z)⁴`;
//! and the truncation follows the same σ: `μ(Z) = max(k·σ_Z(Z), m·voxel)`,
//! wide where the depth is uncertain, tight where it is precise.
//! [`FusionWeighting::Uniform`] counts every sample once, with the fixed
//! band `m·voxel`, as Open3D does.
//!
//! Colour is fused the same way, from the colour camera through the
//! calibration (depth and colour are different cameras).
//!
//! Parallel and deterministic: the blocks are dealt out among the threads
//! by a hash of their key; each thread updates only its own blocks, frame
//! after frame in order, so a voxel sums its samples in frame order
//! whatever the thread count.

use nalgebra::{Point3, Vector3};
use rustc_hash::FxHashMap;

use super::{FusionWeighting, MeshConfig};
use crate::calibration::Calibration;
use crate::geometry::Pose;

/// Voxels along a block's edge: 4 cm blocks at 1 cm voxels fit the
/// truncation band (±3 voxels) closely; 8³ blocks updated 1.4× as many
/// voxels for the same mesh (fr1/rpy: 3.3 s against 2.3 s) in 1.5× the memory.
pub const BLOCK: i32 = 4;
pub const BLOCK_VOXELS: usize = (BLOCK * BLOCK * BLOCK) as usize;

/// One voxel, as weighted sums of its samples (so that an update divides
/// nothing; the means are taken once, at extraction): the truncated signed
/// distance (metres, within ±μ of each sample) times its weight, the
/// weight of its samples (0: never observed), and their colour.
#[derive(Debug, Clone, Copy, Default)]
pub struct Voxel {
    pub weighted_tsdf: f32,
    pub weight: f32,
    pub weighted_color: [f32; 3],
    /// The weight of the samples that gave a colour.
    pub color_weight: f32,
    /// The frames whose samples updated it.
    pub observations: u16,
}

impl Voxel {
    /// The weighted mean signed distance (metres); a voxel never observed
    /// has none.
    #[inline]
    pub fn tsdf(&self) -> f32 {
        self.weighted_tsdf / self.weight
    }

    /// The weighted mean colour (0 where no sample gave one).
    #[inline]
    pub fn color(&self) -> [f32; 3] {
        if self.color_weight > 0.0 {
            self.weighted_color.map(|c| c / self.color_weight)
        } else {
            [0.0; 3]
        }
    }
}

pub type Block = Box<[Voxel; BLOCK_VOXELS]>;

/// A block's key: its voxel-grid corner divided by [`BLOCK`].
pub type Key = [i32; 3];

/// Position of voxel `(x, y, z)` (each 0..BLOCK) within its block.
#[inline]
pub fn local_index(x: i32, y: i32, z: i32) -> usize {
    (x + BLOCK * (y + BLOCK * z)) as usize
}

fn shard_of(key: &Key, shards: usize) -> usize {
    let h = (key[0] as u32).wrapping_mul(73_856_093)
        ^ (key[1] as u32).wrapping_mul(19_349_663)
        ^ (key[2] as u32).wrapping_mul(83_492_791);
    (h.wrapping_mul(0x9e37_79b9) >> 7) as usize % shards
}

/// A frame made ready for integration, on the depth camera's *ideal*
/// (undistorted) pixel grid, so that a voxel projects by the pinhole alone:
/// per pixel the depth in metres (0: none in range), its truncation band
/// and weight, and the colour of its point where the colour camera sees it.
pub struct DepthView {
    /// The ideal pixels kept: every `stride`-th each way.
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    /// The depth per pixel, metres (0: none).
    pub z: Vec<f32>,
    /// Its band and weight.
    pub model: SampleModel,
    /// The colour per 2 × 2 pixels (`color_width` of them a row).
    pub color: Vec<Option<[u8; 3]>>,
    pub color_width: usize,
    /// The depth camera's points of some of the pixels (metres, its
    /// frame) and their bands, for allocating blocks: `[x, y, z, band]`.
    pub samples: Vec<[f32; 4]>,
}

/// A depth sample's truncation band and weight, as functions of its depth
/// (see the module docs), cheap enough to evaluate per voxel: so that a
/// view holds one depth per pixel (fr1/rpy: a quarter of the integration
/// was waiting for the view's pixels when they held three values).
#[derive(Debug, Clone, Copy)]
pub struct SampleModel {
    /// The band is `max(min_band_m, per_m2 · z²)` ...
    min_band_m: f32,
    per_m2: f32,
    /// ... and the weight `1/z⁴` (else 1).
    sigma_weighting: bool,
}

impl SampleModel {
    pub fn new(config: &MeshConfig, calibration: &Calibration) -> Self {
        let sigma_weighting = config.weighting == FusionWeighting::SigmaZ;
        // σ_Z = |c2| σ_d′ Z² (eq. 20), the band k·σ_Z.
        let per_m2 = if sigma_weighting {
            (config.truncation_sigmas * calibration.disparity.depth_sigma_m(1.0)) as f32
        } else {
            0.0
        };
        Self {
            min_band_m: (config.min_truncation_voxels * config.voxel_m) as f32,
            per_m2,
            sigma_weighting,
        }
    }

    /// The truncation band at depth `z`.
    #[inline]
    pub fn band(&self, z: f32) -> f32 {
        self.min_band_m.max(self.per_m2 * z * z)
    }

    /// The weight of a sample at depth `z`.
    #[inline]
    pub fn weight(&self, z: f32) -> f32 {
        if self.sigma_weighting {
            let q = 1.0 / (z * z);
            q * q
        } else {
            1.0
        }
    }
}

/// The sparse volume; see the module docs.
pub struct Volume {
    pub voxel_m: f64,
    shards: Vec<FxHashMap<Key, Block>>,
}

impl Volume {
    pub fn new(voxel_m: f64, threads: usize) -> Self {
        Self {
            voxel_m,
            shards: (0..threads.max(1)).map(|_| FxHashMap::default()).collect(),
        }
    }

    pub fn blocks(&self) -> usize {
        self.shards.iter().map(FxHashMap::len).sum()
    }

    pub fn bytes(&self) -> usize {
        self.blocks() * (std::mem::size_of::<Voxel>() * BLOCK_VOXELS + 48)
    }

    pub fn block(&self, key: &Key) -> Option<&Block> {
        self.shards[shard_of(key, self.shards.len())].get(key)
    }

    /// Every block's key, sorted (the order extraction goes in).
    pub fn keys(&self) -> Vec<Key> {
        let mut keys: Vec<Key> = self.shards.iter().flat_map(|s| s.keys().copied()).collect();
        keys.sort_unstable();
        keys
    }

    /// Integrates `view` seen from `world_from_camera`.
    pub fn integrate(
        &mut self,
        view: &DepthView,
        world_from_camera: &Pose,
        calibration: &Calibration,
    ) {
        let block_m = self.voxel_m * f64::from(BLOCK);
        // The blocks within the band of each sample, along its ray.
        let mut touched: Vec<Key> = Vec::with_capacity(view.samples.len());
        for &[x, y, z, mu] in &view.samples {
            let p = Vector3::new(f64::from(x), f64::from(y), f64::from(z));
            for s in [1.0 - mu / z, 1.0, 1.0 + mu / z] {
                let w = world_from_camera * Point3::from(p * f64::from(s));
                let key = [
                    (w.x / block_m).floor() as i32,
                    (w.y / block_m).floor() as i32,
                    (w.z / block_m).floor() as i32,
                ];
                // Neighbouring samples mostly fall in the same blocks: the
                // repeats of the last few are left out before the sort.
                if !touched.iter().rev().take(6).any(|k| *k == key) {
                    touched.push(key);
                }
            }
        }
        touched.sort_unstable();
        touched.dedup();
        let camera_from_world = world_from_camera.inverse();
        let shards = self.shards.len();
        let voxel_m = self.voxel_m;
        // The camera-frame step of one voxel along each grid axis, and the
        // projection, in f32 (a voxel's centre to 1e-7 of its range).
        let rotation = camera_from_world.rotation.to_rotation_matrix();
        let step = [0, 1, 2].map(|k| (rotation.matrix().column(k) * voxel_m).cast::<f32>());
        // The pinhole onto the kept pixels (every `stride`-th), +0.5 so that
        // truncating gives the nearest (libm's round was 5 % of the mesh's time).
        let intrinsics = &calibration.depth;
        let per_pixel = 1.0 / view.stride as f64;
        let (fx, fy, cx, cy) = (
            (intrinsics.fx * per_pixel) as f32,
            (intrinsics.fy * per_pixel) as f32,
            (intrinsics.cx * per_pixel + 0.5) as f32,
            (intrinsics.cy * per_pixel + 0.5) as f32,
        );
        let (width, height) = (view.width as f32, view.height as f32);
        std::thread::scope(|scope| {
            for (s, shard) in self.shards.iter_mut().enumerate() {
                let touched = &touched;
                let camera_from_world = &camera_from_world;
                let step = &step;
                let mut work = move || {
                    for key in touched.iter().filter(|k| shard_of(k, shards) == s) {
                        let first = Point3::new(
                            (f64::from(key[0] * BLOCK) + 0.5) * voxel_m,
                            (f64::from(key[1] * BLOCK) + 0.5) * voxel_m,
                            (f64::from(key[2] * BLOCK) + 0.5) * voxel_m,
                        );
                        let origin = (camera_from_world * first).coords.cast::<f32>();
                        let block = shard
                            .entry(*key)
                            .or_insert_with(|| Box::new([Voxel::default(); BLOCK_VOXELS]));
                        for z in 0..BLOCK {
                            for y in 0..BLOCK {
                                let mut c = origin + step[1] * y as f32 + step[2] * z as f32;
                                for x in 0..BLOCK {
                                    let here = c;
                                    c += step[0];
                                    if here.z <= 0.0 {
                                        continue;
                                    }
                                    // The ideal pixel, nearest.
                                    let inv_z = 1.0 / here.z;
                                    let (u, v) =
                                        (fx * here.x * inv_z + cx, fy * here.y * inv_z + cy);
                                    if !(u >= 0.0 && v >= 0.0 && u < width && v < height) {
                                        continue;
                                    }
                                    let i = v as usize * view.width + u as usize;
                                    let d = view.z[i];
                                    if d <= 0.0 {
                                        continue;
                                    }
                                    let sdf = d - here.z;
                                    let mu = view.model.band(d);
                                    if sdf < -mu {
                                        continue;
                                    }
                                    let w = view.model.weight(d);
                                    // Metres, not sdf/μ: with μ per sample, a mean of
                                    // normalised values would weight each by w/μ and
                                    // the surface's interpolation between voxels would
                                    // mix scales.
                                    let tsdf = sdf.min(mu);
                                    let voxel = &mut block[local_index(x, y, z)];
                                    voxel.weighted_tsdf += tsdf * w;
                                    voxel.weight += w;
                                    // Colour only from samples near the surface.
                                    let cell = (v as usize / 2) * view.color_width + u as usize / 2;
                                    if let Some(rgb) = view.color[cell].filter(|_| tsdf < mu) {
                                        for (c, &r) in voxel.weighted_color.iter_mut().zip(&rgb) {
                                            *c += f32::from(r) * w;
                                        }
                                        voxel.color_weight += w;
                                    }
                                    voxel.observations = voxel.observations.saturating_add(1);
                                }
                            }
                        }
                    }
                };
                if shards == 1 {
                    work();
                } else {
                    scope.spawn(work);
                }
            }
        });
    }
}
