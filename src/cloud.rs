//! 3D points from a depth image (paper §2.2.1.3: eq. 14 for raw disparity,
//! eqs. 12–13 for X and Y) and their colour from the RGB image.

use nalgebra::Point3;

use crate::calibration::Calibration;
use crate::frame::RAW_DISPARITY_NO_DATA;
use crate::frame::{DepthImage, DepthUnits, RgbImage};
use crate::geometry::camera::PixelRays;

/// Points of one frame in the depth camera's frame, metres, with the pixel
/// each came from.
#[derive(Debug, Clone, Default)]
pub struct Cloud {
    pub points: Vec<[f32; 3]>,
    /// Pixel index `v·width + u` of each point.
    pub pixels: Vec<u32>,
    /// True for points on the border of what the sensor saw: next to the
    /// image border, a hole or a depth discontinuity. Their neighbourhoods
    /// are one-sided, and where they are is fixed to the camera, not the scene.
    pub edges: Vec<bool>,
    /// Width of the depth image and the pixel stride the points were taken
    /// at (0 when unknown): the grid that [`crate::registration::nn::ImageIndex`]
    /// builds on.
    pub width: usize,
    pub stride: usize,
}

impl Cloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Neighbouring depths differing by more than this fraction are a
/// discontinuity (one raw disparity step is under 1 % of Z below 3.3 m).
const EDGE_JUMP_RATIO: f32 = 0.05;

/// Back-projection for one calibration and image size: the per-pixel rays
/// and the disparity-to-depth table are computed once.
#[derive(Debug, Clone)]
pub struct BackProjector {
    rays: PixelRays,
    /// Eq. 14 for every raw value; 0 = no data.
    raw_depth_m: Vec<f32>,
}

impl BackProjector {
    pub fn new(calibration: &Calibration, width: usize, height: usize) -> Self {
        Self {
            rays: PixelRays::new(&calibration.depth, width, height),
            raw_depth_m: calibration.disparity.depth_table_m(),
        }
    }

    /// The per-pixel rays of the depth camera.
    pub fn rays(&self) -> &PixelRays {
        &self.rays
    }

    pub fn fits(&self, depth: &DepthImage) -> bool {
        self.rays.width == depth.width && self.rays.height == depth.height
    }

    /// The back-projector in `slot` when it is for `width` × `height`
    /// images, else a new one put there (a ray per pixel: costly to make,
    /// so every stage keeps one between frames).
    pub fn reuse<'a>(
        slot: &'a mut Option<BackProjector>,
        calibration: &Calibration,
        width: usize,
        height: usize,
    ) -> &'a BackProjector {
        let fits = |p: &BackProjector| p.rays.width == width && p.rays.height == height;
        if !slot.as_ref().is_some_and(fits) {
            *slot = Some(BackProjector::new(calibration, width, height));
        }
        slot.as_ref().expect("set just above")
    }

    /// Depth in metres of pixel `i`, 0 where there is none.
    #[inline]
    pub fn depth_m(&self, depth: &DepthImage, i: usize) -> f32 {
        let d = depth.data[i];
        match depth.units {
            DepthUnits::RawDisparity => {
                if d >= RAW_DISPARITY_NO_DATA {
                    0.0
                } else {
                    self.raw_depth_m[d as usize]
                }
            }
            DepthUnits::Scaled { per_metre } => (f64::from(d) / per_metre) as f32,
        }
    }

    /// Every `stride`-th pixel in both directions with depth in `[min_m, max_m]`.
    pub fn cloud(&self, depth: &DepthImage, stride: usize, min_m: f32, max_m: f32) -> Cloud {
        self.smoothed_cloud(depth, stride, min_m, max_m, 0)
    }

    /// As [`Self::cloud`], with each depth replaced by the mean depth of the
    /// valid pixels within `radius` pixels that lie on the same surface
    /// (within the discontinuity ratio). The Kinect's raw disparity is an
    /// integer: a slanted surface comes out as a staircase of steps of
    /// constant depth (2.8 cm apart at 3 m), and the steps are fixed to the
    /// camera, so that registering two raw clouds pulls the estimate towards
    /// no motion. Averaging across the steps restores the surface (the
    /// KinectFusion practice of filtering depth before ICP). A depth image
    /// of another size than this projector's gives an empty cloud (which
    /// registration reports as too few points).
    pub fn smoothed_cloud(
        &self,
        depth: &DepthImage,
        stride: usize,
        min_m: f32,
        max_m: f32,
        radius: usize,
    ) -> Cloud {
        let stride = stride.max(1);
        let (w, h) = (depth.width, depth.height);
        let n = depth.data.len() / (stride * stride);
        let mut cloud = Cloud {
            points: Vec::with_capacity(n),
            pixels: Vec::with_capacity(n),
            edges: Vec::with_capacity(n),
            width: w,
            stride,
        };
        if !self.fits(depth) || depth.data.len() != w * h {
            return cloud;
        }
        // Depths in metres once per pixel, 0 where there is none or it is
        // out of range, in a plane padded by `radius` zeros on every side:
        // the window below then needs no bounds and no validity test
        // beyond `z > 0`. Padding zeros are skipped like the invalid
        // pixels they stand for, and the window sums in the same order as
        // [`Self::surface_mean`], so the depths are the same to the bit.
        let pw = w + 2 * radius;
        let mut z = vec![0.0f32; pw * (h + 2 * radius)];
        for v in 0..h {
            let out = &mut z[(v + radius) * pw + radius..][..w];
            for (u, o) in out.iter_mut().enumerate() {
                let d = self.depth_m(depth, v * w + u);
                *o = if d >= min_m && d <= max_m && d > 0.0 {
                    d
                } else {
                    0.0
                };
            }
        }
        let at = |u: usize, v: usize| z[(v + radius) * pw + u + radius];
        let side = 2 * radius + 1;
        // Per output row, the window sums of every pixel of the row, tap by
        // tap over the whole row (loops that vectorise; the pixels between
        // the stride's are computed and not used, which is cheaper than a
        // strided gather), each pixel's taps in the scalar order.
        let (mut sum, mut count, mut jump) = (vec![0.0f32; w], vec![0.0f32; w], vec![0.0f32; w]);
        for v in (0..h).step_by(stride) {
            let centre = &z[(v + radius) * pw + radius..][..w];
            for (j, &z0) in jump.iter_mut().zip(centre) {
                *j = EDGE_JUMP_RATIO * z0;
            }
            if radius > 0 {
                sum.fill(0.0);
                count.fill(0.0);
                for b in 0..side {
                    for c in 0..side {
                        let row = &z[(v + b) * pw + c..][..w];
                        same_surface_sums(&mut sum, &mut count, centre, &jump, row);
                    }
                }
            }
            for u in (0..w).step_by(stride) {
                let z0 = centre[u];
                if z0 <= 0.0 {
                    continue;
                }
                let jump = jump[u];
                // `count` ≥ 1: the centre is on its own surface.
                let zs = if radius == 0 { z0 } else { sum[u] / count[u] };
                let i = v * w + u;
                let p = self.rays.point(i, zs);
                if !p.x.is_finite() {
                    continue;
                }
                let border = u < stride || v < stride || u + stride >= w || v + stride >= h;
                let edge = border
                    || [
                        (u - stride, v),
                        (u + stride, v),
                        (u, v - stride),
                        (u, v + stride),
                    ]
                    .into_iter()
                    .any(|(a, b)| {
                        let zn = at(a, b);
                        zn <= 0.0 || (zn - z0).abs() > jump
                    });
                cloud.points.push([p.x, p.y, p.z]);
                cloud.pixels.push(i as u32);
                cloud.edges.push(edge);
            }
        }
        cloud
    }
}

/// One tap of the same-surface window over a row: where `row`'s depth is
/// valid and within `jump` of `centre`'s, it is added to `sum` and counted.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+avx"))]
fn same_surface_sums(
    sum: &mut [f32],
    count: &mut [f32],
    centre: &[f32],
    jump: &[f32],
    row: &[f32],
) {
    let n = sum.len();
    let (count, centre, jump, row) = (&mut count[..n], &centre[..n], &jump[..n], &row[..n]);
    for u in 0..n {
        let zn = row[u];
        let same = zn > 0.0 && (zn - centre[u]).abs() <= jump[u];
        sum[u] += if same { zn } else { 0.0 };
        count[u] += if same { 1.0 } else { 0.0 };
    }
}

impl BackProjector {
    /// Mean depth of the valid pixels within `radius` of (u, v) on the same
    /// surface as `z0` (within the discontinuity ratio).
    #[allow(clippy::too_many_arguments)]
    fn surface_mean(
        &self,
        depth: &DepthImage,
        u: usize,
        v: usize,
        z0: f32,
        radius: usize,
        min_m: f32,
        max_m: f32,
    ) -> f32 {
        let (w, h) = (depth.width, depth.height);
        let (mut sum, mut count) = (0.0f32, 0u32);
        for b in v.saturating_sub(radius)..(v + radius + 1).min(h) {
            for a in u.saturating_sub(radius)..(u + radius + 1).min(w) {
                let zn = self.depth_m(depth, b * w + a);
                if zn >= min_m && zn <= max_m && zn > 0.0 && (zn - z0).abs() <= EDGE_JUMP_RATIO * z0
                {
                    sum += zn;
                    count += 1;
                }
            }
        }
        if count == 0 {
            z0
        } else {
            sum / count as f32
        }
    }

    /// The 3D point of depth pixel index `i`, depth averaged over `radius`
    /// on its surface (as [`Self::smoothed_cloud`]); `None` without depth in range.
    pub fn point(
        &self,
        depth: &DepthImage,
        i: usize,
        radius: usize,
        min_m: f32,
        max_m: f32,
    ) -> Option<[f32; 3]> {
        let (u, v) = (i % depth.width, i / depth.width);
        let z0 = self.depth_m(depth, i);
        if z0 < min_m || z0 > max_m || z0 <= 0.0 {
            return None;
        }
        let z = if radius == 0 {
            z0
        } else {
            self.surface_mean(depth, u, v, z0, radius, min_m, max_m)
        };
        let p = self.rays.point(i, z);
        p.x.is_finite().then_some([p.x, p.y, p.z])
    }
}

/// The colour of a depth-camera point: projected into the colour camera
/// through `color_from_depth` (or read at the same pixel when depth is
/// registered to colour) and taken from the nearest colour pixel.
#[inline]
pub fn color_of(
    calibration: &Calibration,
    rgb: &RgbImage,
    point: &[f32; 3],
    depth_pixel: u32,
    depth_width: usize,
) -> Option<[u8; 3]> {
    if calibration.depth_registered_to_color && rgb.width == depth_width {
        let i = depth_pixel as usize;
        let (u, v) = (i % depth_width, i / depth_width);
        return (v < rgb.height).then(|| rgb.pixel(u, v));
    }
    let p = Point3::new(
        f64::from(point[0]),
        f64::from(point[1]),
        f64::from(point[2]),
    );
    let (u, v) = calibration.color_pixel_of_depth_point(&p)?;
    let (u, v) = (u.round(), v.round());
    if u < 0.0 || v < 0.0 || u >= rgb.width as f64 || v >= rgb.height as f64 {
        return None;
    }
    Some(rgb.pixel(u as usize, v as usize))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_and_scaled_depth_back_project_to_the_same_point() {
        let calib = Calibration::kinect_default();
        let bp = BackProjector::new(&calib, 8, 6);
        let z = calib.disparity.depth_m(700).unwrap();
        let raw = DepthImage {
            width: 8,
            height: 6,
            data: vec![700; 48].into(),
            units: DepthUnits::RawDisparity,
        };
        let mm = DepthImage {
            width: 8,
            height: 6,
            data: vec![(z * 1000.0).round() as u16; 48].into(),
            units: DepthUnits::Scaled { per_metre: 1000.0 },
        };
        let a = bp.cloud(&raw, 1, 0.4, 7.0);
        let b = bp.cloud(&mm, 1, 0.4, 7.0);
        assert_eq!(a.len(), 48);
        for (p, q) in a.points.iter().zip(&b.points) {
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() < 1e-3);
            }
        }
        // Eq. 12: X = Z/f (u − cx) at pixel (7, 0).
        let p = a.points[7];
        assert!((f64::from(p[0]) - z / 585.0 * (7.0 - 320.0)).abs() < 1e-4);
    }

    #[test]
    fn no_data_and_range_are_respected() {
        let calib = Calibration::kinect_default();
        let bp = BackProjector::new(&calib, 4, 1);
        let d = DepthImage {
            width: 4,
            height: 1,
            data: vec![2047, 0, 700, 1050].into(),
            units: DepthUnits::RawDisparity,
        };
        let c = bp.cloud(&d, 1, 0.4, 7.0);
        // 0 → 0.30 m (below range), 1050 → 25 m (beyond), 2047 → none.
        assert_eq!(c.pixels, vec![2]);
        assert_eq!(c.edges, vec![true]);
    }

    /// The one-pass window of `smoothed_cloud` gives, to the bit, the depth
    /// `surface_mean` (the per-pixel definition, which keypoints use) gives,
    /// on an image with holes, out-of-range pixels, steps and borders.
    #[test]
    fn smoothed_cloud_equals_the_per_pixel_surface_mean() {
        use rand::{Rng, SeedableRng};
        let calib = Calibration::kinect_default();
        let (w, h) = (37, 29);
        let bp = BackProjector::new(&calib, w, h);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let data: Vec<u16> = (0..w * h)
            .map(|i| {
                let (u, v) = (i % w, i / w);
                match rng.random_range(0..20) {
                    0 => 2047,
                    1 => 200,
                    _ if u > 20 => 900 + (v as u16) + rng.random_range(0..3),
                    _ => 650 + (u as u16) / 3 + rng.random_range(0..2),
                }
            })
            .collect();
        let depth = DepthImage {
            width: w,
            height: h,
            data: data.into(),
            units: DepthUnits::RawDisparity,
        };
        let (min_m, max_m) = (0.5, 4.0);
        for stride in 1..=3 {
            for radius in 0..=3 {
                let cloud = bp.smoothed_cloud(&depth, stride, min_m, max_m, radius);
                let mut expected = 0;
                for v in (0..h).step_by(stride) {
                    for u in (0..w).step_by(stride) {
                        let z = bp.depth_m(&depth, v * w + u);
                        expected += usize::from(z >= min_m && z <= max_m && z > 0.0);
                    }
                }
                assert_eq!(cloud.len(), expected, "stride {stride} radius {radius}");
                for (p, &i) in cloud.points.iter().zip(&cloud.pixels) {
                    let q = bp.point(&depth, i as usize, radius, min_m, max_m).unwrap();
                    assert_eq!(*p, q, "pixel {i}, stride {stride}, radius {radius}");
                }
            }
        }
        let small = DepthImage {
            width: 4,
            height: 4,
            data: vec![700; 16].into(),
            units: DepthUnits::RawDisparity,
        };
        assert!(bp.smoothed_cloud(&small, 1, min_m, max_m, 2).is_empty());
    }

    #[test]
    fn colour_lookup_goes_through_color_from_depth() {
        let calib = Calibration::kinect_default();
        let rgb = RgbImage {
            width: 640,
            height: 480,
            data: (0..640 * 480)
                .flat_map(|i| [(i % 640 / 3) as u8, (i / 640 / 2) as u8, 0])
                .collect(),
        };
        // A point on the depth axis at 2 m appears 0.025·525/2 = 6.6 px right of the colour centre.
        let c = color_of(&calib, &rgb, &[0.0, 0.0, 2.0], 0, 640).unwrap();
        let u = (319.5f64 + 0.025 * 525.0 / 2.0).round() as usize;
        assert_eq!(c, rgb.pixel(u, 240));
    }
}
