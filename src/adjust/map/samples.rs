//! What the map fuses of a frame ([`FrameSamples`]: its depth and colour
//! on a grid of pixels), and those the session keeps while it runs
//! ([`SessionSamples`]), so that the map after it need not read them again.

use super::*;
use crate::geometry::camera::PixelRays;

/// What the map takes from one frame: every `stride_px`-th depth pixel in
/// both directions, its depth in metres within `[min_depth_m, max_depth_m]`
/// (0: none) and its colour. All of fusion that needs the images, so that a
/// session can keep these instead of reading the frame again (540 KB for a
/// 640 × 480 frame at stride 2, against 1.5 MB of images).
#[derive(Debug, Clone)]
pub struct FrameSamples {
    /// Of the depth image.
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) stride: usize,
    /// Row by row over the sampled pixels.
    pub(super) z: Vec<f32>,
    pub(super) color: Vec<[u8; 3]>,
}

impl FrameSamples {
    /// The samples of `frame`; `projector` is kept between frames.
    pub fn of(
        frame: &Frame,
        calibration: &Calibration,
        config: &MapConfig,
        projector: &mut Option<BackProjector>,
    ) -> Self {
        let (w, h) = (frame.depth.width, frame.depth.height);
        let stride = config.stride_px.max(1);
        let n = w.div_ceil(stride) * h.div_ceil(stride);
        // A depth-only frame has no colour to give a point: no samples.
        let Some(rgb) = frame.rgb.as_ref() else {
            return Self {
                width: w,
                height: h,
                stride,
                z: vec![0.0; n],
                color: vec![[0; 3]; n],
            };
        };
        let p = BackProjector::reuse(projector, calibration, w, h);
        let (min_m, max_m) = (config.min_depth_m as f32, config.max_depth_m as f32);
        let mut z = Vec::with_capacity(n);
        let mut color = Vec::with_capacity(n);
        for v in (0..h).step_by(stride) {
            for u in (0..w).step_by(stride) {
                let i = v * w + u;
                let d = p.depth_m(&frame.depth, i);
                let sample = (d >= min_m && d <= max_m && d > 0.0)
                    .then(|| p.rays().point(i, d))
                    .filter(|q| q.x.is_finite())
                    .and_then(|q| color_of(calibration, rgb, &[q.x, q.y, q.z], i as u32, w));
                let (d, c) = sample.map_or((0.0, [0; 3]), |c| (d, c));
                z.push(d);
                color.push(c);
            }
        }
        Self {
            width: w,
            height: h,
            stride,
            z,
            color,
        }
    }

    /// The grid's pixels with depth as points in the depth camera's frame
    /// (metres) with their colours, every `every`-th sample in both
    /// directions: the samples at `every` times the stride, with no pass
    /// over the image. `rays` are the depth camera's, for this image size.
    pub fn camera_points(&self, every: usize, rays: &PixelRays) -> Vec<([f32; 3], [u8; 3])> {
        let every = every.max(1);
        let columns = self.width.div_ceil(self.stride);
        let rows = self.height.div_ceil(self.stride);
        let mut points = Vec::new();
        for r in (0..rows).step_by(every) {
            for c in (0..columns).step_by(every) {
                let k = r * columns + c;
                let z = self.z[k];
                if z <= 0.0 {
                    continue;
                }
                let i = r * self.stride * self.width + c * self.stride;
                let p = rays.point(i, z);
                points.push(([p.x, p.y, p.z], self.color[k]));
            }
        }
        points
    }

    /// The pixel grid's stride.
    pub fn stride(&self) -> usize {
        self.stride
    }

    pub fn heap_bytes(&self) -> usize {
        Self::bytes_for(self.width, self.height, self.stride)
    }

    /// What the samples of a `width` × `height` depth image at `stride` hold.
    pub(super) fn bytes_for(width: usize, height: usize, stride: usize) -> usize {
        width.div_ceil(stride) * height.div_ceil(stride) * (std::mem::size_of::<f32>() + 3)
    }
}

/// The map's frames picked while a session runs, by the rule of
/// [`select_frames`] on the odometry, with their [`FrameSamples`] kept up to
/// `session_cache_mb`: the post-session map then fuses them without
/// reading the recording again.
pub struct SessionSamples {
    pub(super) config: MapConfig,
    pub(super) calibration: Calibration,
    pub(super) selector: MotionSelector,
    pub(super) projector: Option<BackProjector>,
    pub(super) budget: MemoryBudget,
    /// By the session's frame index.
    pub samples: FxHashMap<usize, Arc<FrameSamples>>,
}

impl SessionSamples {
    pub fn new(config: &MapConfig, calibration: &Calibration) -> Self {
        Self {
            config: config.clone(),
            calibration: calibration.clone(),
            selector: MotionSelector::new(config.frame_gate()),
            projector: None,
            budget: MemoryBudget::megabytes(config.session_cache_mb),
            samples: FxHashMap::default(),
        }
    }

    /// A frame registered at `world_from_camera` (odometry): kept, and
    /// given back, when it is one of the map's frames and the budget allows.
    pub fn offer(&mut self, frame: &Frame, world_from_camera: &Pose) -> Option<Arc<FrameSamples>> {
        if !self.selector.offer(world_from_camera) {
            return None;
        }
        let (w, h) = (frame.depth.width, frame.depth.height);
        if !self
            .budget
            .spend(FrameSamples::bytes_for(w, h, self.config.stride_px.max(1)))
        {
            return None;
        }
        let s = Arc::new(FrameSamples::of(
            frame,
            &self.calibration,
            &self.config,
            &mut self.projector,
        ));
        self.samples.insert(frame.index, Arc::clone(&s));
        Some(s)
    }
}
