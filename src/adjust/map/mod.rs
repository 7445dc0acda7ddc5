//! The map (§2.3.1): every frame's cloud moved by its adjusted pose into
//! the world frame and fused in a voxel grid, written as a binary
//! little-endian PLY with float x y z and uchar red green blue.
//!
//! - **Noise-aware fusion.** Each sample counts by the inverse variance of
//!   its depth, `σ_Z ∝ Z²` (eqs. 20–21), so with weight `(1 m / Z)⁴`: a
//!   surface seen at 1 m and at 3 m lands where the 1 m view puts it. A
//!   voxel's point is the weighted mean of its samples, its colour the
//!   weighted mean of theirs.
//! - **Isolated voxels** (no occupied voxel among their 26 neighbours) are
//!   left out of the PLY: a lone sample is a flying pixel at a depth edge or
//!   a speck of noise, not a surface.
//! - **Parallel, and the same map for any number of threads.** The grid's
//!   blocks are dealt out among the threads by a hash of the block. The
//!   frames' samples are placed in the grid frame by frame in parallel,
//!   then every thread goes through every frame in order and adds the
//!   samples that fall in its blocks. Each voxel then sums its samples in frame order
//!   and pixel order whatever the thread count, so a session reprocessed
//!   gives the same map to the bit (merging per-thread grids made the sums'
//!   order, so the last bits, depend on which thread took which frame), and
//!   each thread touches only its own share of memory.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use nalgebra::Point3;
use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};
use tracing::warn;

mod samples;

pub use self::samples::{FrameSamples, SessionSamples};

use super::MemoryBudget;
use crate::calibration::Calibration;
use crate::cloud::{color_of, BackProjector};
use crate::frame::Frame;
use crate::geometry::se3::{MotionGate, MotionSelector};
use crate::geometry::Pose;
use crate::io::{write_atomically_with, WriteError};
use crate::parallel::map_indexed;
use crate::source::FrameReader;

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
    /// Weigh samples by their depth noise (false: every sample counts the same).
    pub noise_weighting: bool,
    /// Leave out voxels with no occupied neighbour.
    pub remove_isolated: bool,
    /// Fuse a frame only when it has moved this far or turned this much
    /// from the last frame fused (0 and 0: every frame). At 30 Hz a
    /// hand-held sensor moves about 1 cm and 1° per frame, so consecutive
    /// frames add the same surfaces from the same view again.
    pub min_motion_m: f64,
    pub min_motion_deg: f64,
    /// Memory for the samples of the map's frames kept while a session runs;
    /// past it, the post-session map reads the frames again.
    pub session_cache_mb: usize,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.01,
            stride_px: 2,
            min_depth_m: 0.4,
            max_depth_m: 4.5,
            noise_weighting: true,
            remove_isolated: true,
            min_motion_m: 0.02,
            min_motion_deg: 2.0,
            session_cache_mb: 512,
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
        super::zero_or_positive(
            "map",
            &[
                ("min_motion_m", self.min_motion_m),
                ("min_motion_deg", self.min_motion_deg),
            ],
        )
    }
}

#[derive(Clone, Copy, Default)]
struct Voxel {
    /// Weighted sum of offsets from the voxel's corner, metres.
    offset: [f32; 3],
    /// Weighted sum of colours.
    color: [f32; 3],
    weight: f32,
}

/// Voxel coordinates packed into one key: 21 bits each, ±10 km at 1 cm.
#[inline]
fn pack(x: i32, y: i32, z: i32) -> u64 {
    let b = |v: i32| (i64::from(v) + (1 << 20)) as u64 & ((1 << 21) - 1);
    b(x) << 42 | b(y) << 21 | b(z)
}

#[inline]
fn unpack(k: u64) -> (i32, i32, i32) {
    let b = |v: u64| (v & ((1 << 21) - 1)) as i64 as i32 - (1 << 20);
    (b(k >> 42), b(k >> 21), b(k))
}

/// Voxels are stored in blocks of 4 × 4 × 4 found by a hash of the block:
/// neighbouring samples of a frame fall in the same block, so most samples
/// cost no hash lookup (the last block is remembered) and touch memory that
/// is already in the cache. A voxel is 28 bytes, a block 1.8 KB.
const BLOCK_SHIFT: i32 = 2;
const BLOCK_MASK: i32 = (1 << BLOCK_SHIFT) - 1;
const BLOCK_VOXELS: usize = 1 << (3 * BLOCK_SHIFT);

#[inline]
fn split(x: i32, y: i32, z: i32) -> (u64, usize) {
    let block = pack(x >> BLOCK_SHIFT, y >> BLOCK_SHIFT, z >> BLOCK_SHIFT);
    let local = (x & BLOCK_MASK) as usize
        | ((y & BLOCK_MASK) as usize) << BLOCK_SHIFT
        | ((z & BLOCK_MASK) as usize) << (2 * BLOCK_SHIFT);
    (block, local)
}

/// A voxel grid of coloured points.
pub struct VoxelMap {
    voxel_m: f64,
    /// Block key → index into `blocks`.
    index: FxHashMap<u64, u32>,
    blocks: Vec<[Voxel; BLOCK_VOXELS]>,
    /// Occupied voxels.
    occupied: usize,
    /// The block the last sample went to.
    last: Option<(u64, u32)>,
    projector: Option<BackProjector>,
    pub frames: usize,
}

/// Neighbour offsets, the six faces first (most surface voxels have one).
const NEIGHBOURS: [(i32, i32, i32); 26] = {
    let mut out = [(0, 0, 0); 26];
    let faces = [
        (1, 0, 0),
        (-1, 0, 0),
        (0, 1, 0),
        (0, -1, 0),
        (0, 0, 1),
        (0, 0, -1),
    ];
    let mut n = 0;
    while n < 6 {
        out[n] = faces[n];
        n += 1;
    }
    let mut x = -1;
    while x <= 1 {
        let mut y = -1;
        while y <= 1 {
            let mut z = -1;
            while z <= 1 {
                let manhattan = (x * x + y * y + z * z) as usize;
                if manhattan > 1 {
                    out[n] = (x, y, z);
                    n += 1;
                }
                z += 1;
            }
            y += 1;
        }
        x += 1;
    }
    out
};

impl VoxelMap {
    pub fn new(voxel_m: f64) -> Self {
        Self {
            voxel_m,
            index: FxHashMap::default(),
            blocks: Vec::new(),
            occupied: 0,
            last: None,
            projector: None,
            frames: 0,
        }
    }

    /// Occupied voxels.
    pub fn len(&self) -> usize {
        self.occupied
    }

    pub fn is_empty(&self) -> bool {
        self.occupied == 0
    }

    /// The voxel at grid coordinates, made when it does not exist.
    #[inline]
    fn voxel_mut(&mut self, x: i32, y: i32, z: i32) -> &mut Voxel {
        let (block, local) = split(x, y, z);
        let b = match self.last {
            Some((key, b)) if key == block => b,
            _ => {
                let next = self.blocks.len() as u32;
                let b = *self.index.entry(block).or_insert(next);
                if b == next {
                    self.blocks.push([Voxel::default(); BLOCK_VOXELS]);
                }
                self.last = Some((block, b));
                b
            }
        };
        let v = &mut self.blocks[b as usize][local];
        if v.weight == 0.0 {
            self.occupied += 1;
        }
        v
    }

    /// The voxel at grid coordinates, if it holds samples.
    #[inline]
    fn voxel(&self, x: i32, y: i32, z: i32) -> Option<&Voxel> {
        let (block, local) = split(x, y, z);
        let b = *self.index.get(&block)?;
        let v = &self.blocks[b as usize][local];
        (v.weight > 0.0).then_some(v)
    }

    /// Adds one point in world coordinates with weight `w`.
    #[inline]
    pub fn insert_weighted(&mut self, p: &Point3<f64>, color: [u8; 3], w: f32) {
        if let Some(placed) = Placed::at(self.voxel_m, [p.x, p.y, p.z], color, w) {
            self.add(&placed);
        }
    }

    /// Adds a placed sample to its voxel.
    #[inline]
    fn add(&mut self, p: &Placed) {
        let (x, y, z) = p.cell;
        let v = self.voxel_mut(x, y, z);
        for k in 0..3 {
            v.offset[k] += p.weight * p.offset[k];
        }
        for (sum, c) in v.color.iter_mut().zip(p.color) {
            *sum += p.weight * f32::from(c);
        }
        v.weight += p.weight;
    }

    /// Adds one point in world coordinates with weight 1.
    #[inline]
    pub fn insert(&mut self, p: &Point3<f64>, color: [u8; 3]) {
        self.insert_weighted(p, color, 1.0);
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
        let samples = FrameSamples::of(frame, calibration, config, &mut self.projector);
        self.add_samples(&samples, world_from_camera, calibration, config);
    }

    /// Fuses a frame's samples (see [`FrameSamples`]) at `world_from_camera`.
    pub fn add_samples(
        &mut self,
        samples: &FrameSamples,
        world_from_camera: &Pose,
        calibration: &Calibration,
        config: &MapConfig,
    ) {
        let projector = BackProjector::reuse(
            &mut self.projector,
            calibration,
            samples.width,
            samples.height,
        );
        let placed = place_samples(
            self.voxel_m,
            projector,
            samples,
            world_from_camera,
            config,
            1,
        );
        self.add_placed(&placed[0]);
    }

    /// Adds one frame's samples, placed by [`place_samples`].
    fn add_placed(&mut self, placed: &[Placed]) {
        for p in placed {
            self.add(p);
        }
        self.frames += 1;
    }

    /// The union of grids that share no block (the parts of [`fuse`]).
    fn union(parts: Vec<VoxelMap>) -> Option<VoxelMap> {
        let mut parts = parts.into_iter();
        let mut out = parts.next()?;
        out.last = None;
        for part in parts {
            out.blocks.reserve(part.blocks.len());
            out.index.reserve(part.index.len());
            for (key, b) in part.index {
                let at = out.blocks.len() as u32;
                out.blocks.push(part.blocks[b as usize]);
                let clash = out.index.insert(key, at);
                debug_assert!(clash.is_none(), "parts share a block");
            }
            out.occupied += part.occupied;
            // Every part went through every frame.
            out.frames = out.frames.max(part.frames);
        }
        Some(out)
    }

    /// Whether any of the 26 neighbours of voxel `(x, y, z)`, which lies in
    /// `block`, is occupied: those in the same block first, read directly,
    /// then the others through the index.
    fn has_neighbour(&self, (x, y, z): (i32, i32, i32), block: &[Voxel; BLOCK_VOXELS]) -> bool {
        let inside = |(dx, dy, dz): &(i32, i32, i32)| {
            let (nx, ny, nz) = (x + dx, y + dy, z + dz);
            (nx >> BLOCK_SHIFT == x >> BLOCK_SHIFT
                && ny >> BLOCK_SHIFT == y >> BLOCK_SHIFT
                && nz >> BLOCK_SHIFT == z >> BLOCK_SHIFT)
                .then(|| split(nx, ny, nz).1)
        };
        NEIGHBOURS
            .iter()
            .filter_map(inside)
            .any(|local| block[local].weight > 0.0)
            || NEIGHBOURS
                .iter()
                .filter(|o| inside(o).is_none())
                .any(|(dx, dy, dz)| self.voxel(x + dx, y + dy, z + dz).is_some())
    }

    /// The fused points: weighted mean position and colour per voxel, in a
    /// stable order (block by block in block coordinate order, then by
    /// position in the block); isolated voxels left out when `remove_isolated`.
    pub fn points(&self, remove_isolated: bool) -> Vec<([f32; 3], [u8; 3])> {
        self.points_with(remove_isolated, 1)
    }

    /// [`Self::points`] on `threads` threads.
    pub fn points_with(&self, remove_isolated: bool, threads: usize) -> Vec<([f32; 3], [u8; 3])> {
        let mut blocks: Vec<((i32, i32, i32), u32)> = self
            .index
            .iter()
            .map(|(&key, &b)| (unpack(key), b))
            .collect();
        blocks.sort_unstable_by_key(|(c, _)| *c);
        const CHUNK: usize = 1 << 12;
        let chunks = blocks.len().div_ceil(CHUNK);
        let (parts, _) = map_indexed(
            chunks,
            threads,
            || (),
            |_, c| {
                let mut out = Vec::new();
                for &((bx, by, bz), b) in &blocks[c * CHUNK..((c + 1) * CHUNK).min(blocks.len())] {
                    let block = &self.blocks[b as usize];
                    for (local, v) in block.iter().enumerate() {
                        if v.weight <= 0.0 {
                            continue;
                        }
                        let l = local as i32;
                        let cell = (
                            (bx << BLOCK_SHIFT) | (l & BLOCK_MASK),
                            (by << BLOCK_SHIFT) | ((l >> BLOCK_SHIFT) & BLOCK_MASK),
                            (bz << BLOCK_SHIFT) | (l >> (2 * BLOCK_SHIFT)),
                        );
                        if !remove_isolated || self.has_neighbour(cell, block) {
                            out.push(self.point_of(cell, v));
                        }
                    }
                }
                out
            },
        );
        parts.into_iter().flatten().collect()
    }

    fn point_of(&self, (x, y, z): (i32, i32, i32), v: &Voxel) -> ([f32; 3], [u8; 3]) {
        let corner = [
            f64::from(x) * self.voxel_m,
            f64::from(y) * self.voxel_m,
            f64::from(z) * self.voxel_m,
        ];
        let p = [0, 1, 2].map(|i| (corner[i] + f64::from(v.offset[i] / v.weight)) as f32);
        let c = [0, 1, 2].map(|i| (v.color[i] / v.weight).round().clamp(0.0, 255.0) as u8);
        (p, c)
    }

    /// Writes the map as binary little-endian PLY; returns the points written.
    pub fn write_ply(
        &self,
        path: &Path,
        remove_isolated: bool,
        threads: usize,
    ) -> Result<usize, WriteError> {
        let points = self.points_with(remove_isolated, threads);
        write_atomically_with(path, |w| {
            write!(
                w,
                "ply\nformat binary_little_endian 1.0\ncomment kinectd map, voxel {} m, world = first depth camera frame\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
                self.voxel_m,
                points.len()
            )?;
            let mut bytes = Vec::with_capacity(points.len() * 15);
            for (p, c) in &points {
                for v in p {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
                bytes.extend_from_slice(c);
            }
            w.write_all(&bytes)
        })?;
        Ok(points.len())
    }
}

/// What the fusion did.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct FusionStats {
    pub frames: usize,
    /// Of them, fused from the samples the session kept (not read again).
    pub frames_from_session: usize,
    pub unreadable_frames: usize,
    pub voxels: usize,
    pub wall_ms: f64,
}

impl MapConfig {
    /// A frame is fused when it moved `min_motion_m` or turned
    /// `min_motion_deg` from the last fused one.
    pub fn frame_gate(&self) -> MotionGate {
        MotionGate {
            translation_m: self.min_motion_m,
            rotation_deg: self.min_motion_deg,
        }
    }
}

/// The frames of `poses` (in time order) that the map fuses: the first, then
/// each that passes [`MapConfig::frame_gate`] from the last kept. Given the
/// odometry, it picks what [`SessionSamples`] picked live.
pub fn select_frames(poses: &[(usize, Pose)], config: &MapConfig) -> Vec<usize> {
    let mut selector = MotionSelector::new(config.frame_gate());
    poses
        .iter()
        .filter(|(_, p)| selector.offer(p))
        .map(|&(k, _)| k)
        .collect()
}

/// Which of `parts` parts of a grid owns block `block`: a multiplicative
/// hash, so that neighbouring blocks, and the samples of any view, spread
/// evenly over the parts.
#[inline]
fn owner(block: u64, parts: usize) -> usize {
    if parts <= 1 {
        0
    } else {
        // The hash's top 32 bits scaled to 0..parts (a multiply, not a division).
        (((block.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 32) * parts as u64) >> 32) as usize
    }
}

/// A sample ready to add to its voxel: the voxel, the sample's offset from
/// the voxel's corner, its weight and colour.
#[derive(Debug, Clone, Copy)]
struct Placed {
    cell: (i32, i32, i32),
    offset: [f32; 3],
    weight: f32,
    color: [u8; 3],
}

impl Placed {
    /// The point `world` in the grid of `voxel_m`; `None` for a weight
    /// that would add nothing.
    #[inline]
    fn at(voxel_m: f64, world: [f64; 3], color: [u8; 3], weight: f32) -> Option<Self> {
        if weight <= 0.0 {
            return None;
        }
        let inv = 1.0 / voxel_m;
        let cell = world.map(|c| (c * inv).floor() as i32);
        let offset = [0, 1, 2].map(|k| (world[k] - f64::from(cell[k]) * voxel_m) as f32);
        Some(Self {
            cell: (cell[0], cell[1], cell[2]),
            offset,
            weight,
            color,
        })
    }
}

/// A frame's samples moved to the world by `world_from_camera` and placed
/// in the grid of `voxel_m`, grouped by the part of `parts` that owns their
/// block (see [`owner`]), each group in sample order. Compiled for SSE4.1
/// too where the CPU has it: `floor` is then one instruction, not a libm
/// call per coordinate.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+sse4.1"))]
fn place_samples(
    voxel_m: f64,
    projector: &BackProjector,
    samples: &FrameSamples,
    world_from_camera: &Pose,
    config: &MapConfig,
    parts: usize,
) -> Vec<Vec<Placed>> {
    let rotation = world_from_camera
        .rotation
        .to_rotation_matrix()
        .into_inner()
        .cast::<f32>();
    let translation = world_from_camera.translation.vector.cast::<f32>();
    let stride = samples.stride;
    let columns = samples.width.div_ceil(stride);
    let parts = parts.max(1);
    let mut out: Vec<Vec<Placed>> = (0..parts)
        .map(|_| Vec::with_capacity(samples.z.len() / parts + 16))
        .collect();
    // The pixel of each sample, row by row (no division per sample).
    let pixels = (0..samples.height)
        .step_by(stride)
        .flat_map(|v| (0..columns).map(move |c| v * samples.width + c * stride));
    for ((&z, &color), i) in samples.z.iter().zip(&samples.color).zip(pixels) {
        if z <= 0.0 {
            continue;
        }
        let p = projector.rays().point(i, z);
        let world = rotation * p + translation;
        let world = [f64::from(world.x), f64::from(world.y), f64::from(world.z)];
        // Inverse variance of eq. 20, relative to 1 m: (1/Z)⁴.
        let weight = if config.noise_weighting {
            let inv = 1.0 / z;
            (inv * inv) * (inv * inv)
        } else {
            1.0
        };
        if let Some(placed) = Placed::at(voxel_m, world, color, weight) {
            let (x, y, z) = placed.cell;
            out[owner(split(x, y, z).0, parts)].push(placed);
        }
    }
    out
}

/// Frames [`fuse`] takes at a time: those read from the recording are held
/// as samples until all parts have fused them (32 × 540 KB).
const FUSE_CHUNK: usize = 16;

/// Fuses the frames `poses` lists (frame index in `reader`, `world_from_camera`)
/// on `threads` threads, taking those in `cached` (by the same index) from
/// there instead of reading them. The map does not depend on `threads`
/// (see the module docs).
pub fn fuse(
    reader: &dyn FrameReader,
    poses: &[(usize, Pose)],
    cached: &FxHashMap<usize, Arc<FrameSamples>>,
    calibration: &Calibration,
    config: &MapConfig,
    workers: crate::parallel::Workers,
) -> (VoxelMap, FusionStats) {
    let crate::parallel::Workers { threads, progress } = workers;
    let t = Instant::now();
    let parts = threads.max(1);
    let mut maps: Vec<VoxelMap> = (0..parts).map(|_| VoxelMap::new(config.voxel_m)).collect();
    let mut unreadable_frames = 0;
    // Back-projectors (a ray per pixel: costly to make) kept from chunk to chunk.
    let projectors: std::sync::Mutex<Vec<BackProjector>> = std::sync::Mutex::default();
    let bar = progress.start("map", poses.len(), "frames");
    for chunk in poses.chunks(FUSE_CHUNK) {
        bar.inc(chunk.len() as u64);
        // Frame by frame in parallel: the samples (kept by the session, or
        // read), placed in the grid and dealt out to the parts.
        let (placed, used) = map_indexed(
            chunk.len(),
            threads,
            || projectors.lock().ok().and_then(|mut p| p.pop()),
            |projector: &mut Option<BackProjector>, i| {
                let (index, pose) = &chunk[i];
                let samples = match cached.get(index) {
                    Some(s) => Arc::clone(s),
                    None => match reader.read(*index) {
                        Ok(frame) => {
                            Arc::new(FrameSamples::of(&frame, calibration, config, projector))
                        }
                        Err(e) => {
                            warn!("map: {e}");
                            return None;
                        }
                    },
                };
                let p = BackProjector::reuse(projector, calibration, samples.width, samples.height);
                Some(place_samples(
                    config.voxel_m,
                    p,
                    &samples,
                    pose,
                    config,
                    parts,
                ))
            },
        );
        if let Ok(mut p) = projectors.lock() {
            p.extend(used.into_iter().flatten());
        }
        unreadable_frames += placed.iter().filter(|s| s.is_none()).count();
        // Part by part in parallel: each adds its samples, frame by frame.
        let fuse_part = |part: usize, map: &mut VoxelMap| {
            for frame in placed.iter().flatten() {
                map.add_placed(&frame[part]);
            }
        };
        std::thread::scope(|scope| {
            let (first, others) = maps.split_first_mut().expect("at least one part");
            for (part, map) in others.iter_mut().enumerate() {
                scope.spawn(move || fuse_part(part + 1, map));
            }
            fuse_part(0, first);
        });
    }
    bar.finish();
    let map = VoxelMap::union(maps).expect("at least one part");
    let stats = FusionStats {
        frames: map.frames,
        frames_from_session: poses.iter().filter(|(k, _)| cached.contains_key(k)).count(),
        unreadable_frames,
        voxels: map.len(),
        wall_ms: t.elapsed().as_secs_f64() * 1e3,
    };
    (map, stats)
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
        let pts = m.points(false);
        assert_eq!(pts.len(), 2);
        let (p, c) = pts.iter().find(|(p, _)| p[0] > 0.0).unwrap();
        assert!((p[0] - 0.002).abs() < 1e-6 && (p[2] - 0.004).abs() < 1e-6);
        assert_eq!(*c, [20, 30, 40]);
    }

    #[test]
    fn near_samples_count_more_and_lone_voxels_go() {
        let mut m = VoxelMap::new(0.01);
        // Two samples in one voxel: one seen at 1 m (weight 1), one at 2 m (1/16).
        m.insert_weighted(&Point3::new(0.001, 0.0, 0.0), [160, 0, 0], 1.0);
        m.insert_weighted(&Point3::new(0.009, 0.0, 0.0), [0, 0, 0], 1.0 / 16.0);
        // Its neighbour, and a voxel far from both.
        m.insert(&Point3::new(0.015, 0.0, 0.0), [0, 0, 0]);
        m.insert(&Point3::new(0.5, 0.5, 0.5), [9, 9, 9]);
        let all = m.points(false);
        assert_eq!(all.len(), 3);
        let kept = m.points(true);
        assert_eq!(kept.len(), 2, "the lone voxel goes");
        let (p, c) = kept[0];
        let expected = (0.001 + 0.009 / 16.0) / (1.0 + 1.0 / 16.0);
        assert!((f64::from(p[0]) - expected).abs() < 1e-6, "{p:?}");
        assert_eq!(c[0], (160.0f64 / (1.0 + 1.0 / 16.0)).round() as u8);
        assert_eq!(unpack(pack(-5, 7, -(1 << 20))), (-5, 7, -(1 << 20)));
    }

    /// Frames fused by parts of the grid on 2 and 3 threads, joined, give
    /// the map one thread gives, to the bit and in the same order.
    #[test]
    fn the_map_is_the_same_for_any_number_of_parts() {
        use rand::{Rng, SeedableRng};
        let calib = Calibration::kinect_default();
        let config = MapConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (width, height, stride) = (160usize, 120usize, 2usize);
        let n = width.div_ceil(stride) * height.div_ceil(stride);
        let frames: Vec<(FrameSamples, Pose)> = (0..6)
            .map(|f| {
                let samples = FrameSamples {
                    width,
                    height,
                    stride,
                    z: (0..n)
                        .map(|i| match rng.random_range(0..10) {
                            // One lone sample far behind the surface.
                            _ if f == 0 && i == n / 2 => 3.9,
                            0 => 0.0,
                            _ => 1.0 + (i % 80) as f32 * 0.01 + rng.random_range(0.0..0.004),
                        })
                        .collect(),
                    color: (0..n)
                        .map(|_| [rng.random(), rng.random(), rng.random()])
                        .collect(),
                };
                let pose = Pose::new(
                    nalgebra::Vector3::new(0.013 * f64::from(f), -0.007 * f64::from(f), 0.002),
                    nalgebra::Vector3::new(0.0, 0.02 * f64::from(f), 0.01),
                );
                (samples, pose)
            })
            .collect();
        let projector = BackProjector::new(&calib, width, height);
        let fused = |parts: usize| {
            let maps = (0..parts)
                .map(|part| {
                    let mut m = VoxelMap::new(0.01);
                    for (s, pose) in &frames {
                        let placed = place_samples(0.01, &projector, s, pose, &config, parts);
                        m.add_placed(&placed[part]);
                    }
                    m
                })
                .collect();
            VoxelMap::union(maps).unwrap()
        };
        let one = fused(1);
        assert!(one.len() > 1000, "{} voxels", one.len());
        let bits = |m: &VoxelMap| -> Vec<([u32; 3], [u8; 3])> {
            m.points_with(true, 2)
                .into_iter()
                .map(|(p, c)| (p.map(f32::to_bits), c))
                .collect()
        };
        for parts in [2, 3] {
            let m = fused(parts);
            assert_eq!(m.len(), one.len());
            assert_eq!(m.frames, one.frames);
            assert_eq!(bits(&m), bits(&one), "{parts} parts");
        }
        // And the same as inserting each sample by itself.
        let mut single = VoxelMap::new(0.01);
        for (s, pose) in &frames {
            let rotation = pose
                .rotation
                .to_rotation_matrix()
                .into_inner()
                .cast::<f32>();
            let translation = pose.translation.vector.cast::<f32>();
            for (k, (&z, &c)) in s.z.iter().zip(&s.color).enumerate() {
                if z > 0.0 {
                    let (v, u) = (k / (width / stride) * stride, k % (width / stride) * stride);
                    let w = rotation * projector.rays().point(v * width + u, z) + translation;
                    let p = Point3::new(f64::from(w.x), f64::from(w.y), f64::from(w.z));
                    let inv = 1.0 / z;
                    single.insert_weighted(&p, c, (inv * inv) * (inv * inv));
                }
            }
        }
        assert_eq!(bits(&single), bits(&one));
        // Isolated voxels go whichever block their neighbours are in.
        assert!(one.points(true).len() < one.points(false).len());
    }

    #[test]
    fn a_depth_only_frame_gives_the_map_no_points() {
        let cfg = crate::source::synthetic::SyntheticConfig {
            width: 80,
            height: 60,
            frames: 1,
            ..Default::default()
        };
        let src = crate::source::synthetic::SyntheticSource::new(&cfg).unwrap();
        let calibration = crate::source::synthetic::synthetic_calibration();
        let mut frame = src.render(0);
        let config = MapConfig::default();
        let with = |frame: &Frame| {
            let s = FrameSamples::of(frame, &calibration, &config, &mut None);
            s.z.iter().filter(|&&z| z > 0.0).count()
        };
        assert!(with(&frame) > 100, "a coloured frame gives points");
        frame.rgb = None;
        assert_eq!(with(&frame), 0);
    }

    #[test]
    fn ply_reads_back_with_a_ply_parser() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ply");
        let mut m = VoxelMap::new(0.05);
        for i in 0..10 {
            m.insert(&Point3::new(f64::from(i) * 0.1, 1.0, -2.0), [i as u8, 2, 3]);
        }
        assert_eq!(m.write_ply(&path, false, 2).unwrap(), 10);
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
