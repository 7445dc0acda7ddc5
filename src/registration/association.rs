//! Keypoint → 3D (§2.2.1.4). SIFT keypoints live in the colour image; their
//! 3D points come from the depth image, which is another camera unless the
//! input is registered. Every depth pixel is projected into the colour
//! camera through the calibration (`color_from_depth`, colour intrinsics and
//! distortion) and the nearest one wins each colour pixel (a z-buffer); a
//! keypoint takes the depth sample nearest to it within one pixel, and its
//! point is that depth pixel's, with the depth averaged over its surface
//! (the same smoothing as the registration clouds). Keypoints with no such
//! sample are dropped, and counted.
//!
//! This replaces the epipolar-line search of dos Santos & Khoshelham (2015)
//! that the paper cites: with the calibration known, projecting the depth
//! pixels gives the same association directly.

use crate::calibration::Calibration;
use crate::cloud::BackProjector;
use crate::frame::DepthImage;

/// Where each depth pixel's ray goes in the colour camera, computed once
/// per image size: `R·ray` per pixel, so that a depth sample costs one
/// multiply-add per axis and a division to project.
pub struct ColorProjection {
    width: usize,
    height: usize,
    /// `R·(x, y, 1)` of each depth pixel's ray (`color_from_depth` rotation).
    rotated: Vec<[f32; 3]>,
    translation: [f32; 3],
    /// Colour intrinsics fx, fy, cx, cy.
    k: [f32; 4],
    /// The colour distortion (k1, k2, p1, p2, k3), when not zero.
    distortion: Option<[f32; 5]>,
    /// Depth registered to colour at the same size: the identity map.
    registered: bool,
}

impl ColorProjection {
    pub fn new(
        calibration: &Calibration,
        projector: &BackProjector,
        color_size: (usize, usize),
    ) -> Self {
        let rays = projector.rays();
        let (width, height) = (rays.width, rays.height);
        let registered = calibration.depth_registered_to_color && color_size == (width, height);
        let r = if calibration.depth_registered_to_color {
            nalgebra::Matrix3::identity()
        } else {
            calibration
                .color_from_depth
                .rotation
                .to_rotation_matrix()
                .into_inner()
        };
        let t = if calibration.depth_registered_to_color {
            nalgebra::Vector3::zeros()
        } else {
            calibration.color_from_depth.translation.vector
        };
        let rotated = (0..width * height)
            .map(|i| {
                let [x, y] = rays.ray(i);
                let v = r * nalgebra::Vector3::new(f64::from(x), f64::from(y), 1.0);
                [v.x as f32, v.y as f32, v.z as f32]
            })
            .collect();
        let c = &calibration.color;
        let d = &c.distortion;
        Self {
            width,
            height,
            rotated,
            translation: [t.x as f32, t.y as f32, t.z as f32],
            k: [c.fx as f32, c.fy as f32, c.cx as f32, c.cy as f32],
            distortion: (!d.is_zero()).then(|| [d.k1, d.k2, d.p1, d.p2, d.k3].map(|v| v as f32)),
            registered,
        }
    }

    pub fn fits(&self, depth: &DepthImage, color_size: (usize, usize)) -> bool {
        (self.width, self.height) == (depth.width, depth.height)
            && (!self.registered || color_size == (depth.width, depth.height))
    }

    /// The colour pixel (u, v) of depth pixel `i` at depth `z` m.
    #[inline]
    fn project(&self, i: usize, z: f32) -> Option<(f32, f32)> {
        let [a, b, c] = self.rotated[i];
        let [tx, ty, tz] = self.translation;
        let (qx, qy, qz) = (z * a + tx, z * b + ty, z * c + tz);
        if qz <= 0.0 || qz.is_nan() {
            return None;
        }
        let (mut x, mut y) = (qx / qz, qy / qz);
        if let Some([k1, k2, p1, p2, k3]) = self.distortion {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            (x, y) = (xd, yd);
        }
        Some((self.k[0] * x + self.k[2], self.k[1] * y + self.k[3]))
    }
}

/// The depth pixel seen at each colour pixel.
pub struct DepthInColor {
    width: usize,
    height: usize,
    /// Depth pixel index per colour pixel (`u32::MAX`: none).
    source: Vec<u32>,
    z: Vec<f32>,
}

impl DepthInColor {
    /// Projects every depth pixel with depth in range into a colour image of
    /// `color_size`; `projection` must fit the depth image (see
    /// [`ColorProjection::fits`]).
    pub fn build(
        depth: &DepthImage,
        projector: &BackProjector,
        projection: &ColorProjection,
        color_size: (usize, usize),
        range_m: (f32, f32),
    ) -> Self {
        let (cw, ch) = color_size;
        let mut map = Self {
            width: cw,
            height: ch,
            source: vec![u32::MAX; cw * ch],
            z: vec![f32::INFINITY; cw * ch],
        };
        for i in 0..depth.data.len() {
            let z = projector.depth_m(depth, i);
            if !(z >= range_m.0 && z <= range_m.1 && z > 0.0) {
                continue;
            }
            let target = if projection.registered {
                i
            } else {
                let Some((u, v)) = projection.project(i, z) else {
                    continue;
                };
                // The nearest pixel: + ½ then truncation (non-negative here), no libm call.
                let (u, v) = (u + 0.5, v + 0.5);
                if !(u >= 0.0 && v >= 0.0 && u < cw as f32 && v < ch as f32) {
                    continue;
                }
                v as usize * cw + u as usize
            };
            if z < map.z[target] {
                map.z[target] = z;
                map.source[target] = i as u32;
            }
        }
        map
    }

    /// The depth pixel nearest to colour position (u, v) within one pixel.
    pub fn depth_pixel_near(&self, u: f32, v: f32) -> Option<usize> {
        let mut best: Option<(f32, usize)> = None;
        let (u0, v0) = (u.floor() as isize, v.floor() as isize);
        for y in v0..=v0 + 1 {
            for x in u0..=u0 + 1 {
                if x < 0 || y < 0 || x >= self.width as isize || y >= self.height as isize {
                    continue;
                }
                let k = y as usize * self.width + x as usize;
                if self.source[k] == u32::MAX {
                    continue;
                }
                let d2 = (x as f32 - u).powi(2) + (y as f32 - v).powi(2);
                if d2 <= 1.0 && best.is_none_or(|(b, _)| d2 < b) {
                    best = Some((d2, self.source[k] as usize));
                }
            }
        }
        best.map(|(_, i)| i)
    }
}

/// 3D points (depth camera frame) of keypoints at colour positions.
pub fn keypoint_points(
    positions: impl Iterator<Item = (f32, f32)>,
    map: &DepthInColor,
    depth: &DepthImage,
    projector: &BackProjector,
    smoothing_radius: usize,
    range_m: (f32, f32),
) -> Vec<Option<[f32; 3]>> {
    positions
        .map(|(u, v)| {
            map.depth_pixel_near(u, v)
                .and_then(|i| projector.point(depth, i, smoothing_radius, range_m.0, range_m.1))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::DepthUnits;

    #[test]
    fn a_keypoint_finds_the_depth_point_behind_it() {
        // A flat wall at 2 m seen by the Kinect's depth camera; the colour
        // camera sits 2.5 cm to the side.
        let calib = Calibration::kinect_default();
        let raw = calib.disparity.disparity_of_depth(2.0).round() as u16;
        let z = calib.disparity.depth_m(raw).unwrap() as f32;
        let depth = DepthImage {
            width: 640,
            height: 480,
            data: vec![raw; 640 * 480].into(),
            units: DepthUnits::RawDisparity,
        };
        let projector = BackProjector::new(&calib, 640, 480);
        let projection = ColorProjection::new(&calib, &projector, (640, 480));
        let map = DepthInColor::build(&depth, &projector, &projection, (640, 480), (0.4, 7.0));
        let p = keypoint_points(
            [(400.3f32, 120.6f32)].into_iter(),
            &map,
            &depth,
            &projector,
            0,
            (0.4, 7.0),
        )[0]
        .expect("depth behind it");
        // Projecting the point back into the colour camera lands on the keypoint.
        let (u, v) = calib
            .color_pixel_of_depth_point(&nalgebra::Point3::new(
                f64::from(p[0]),
                f64::from(p[1]),
                f64::from(p[2]),
            ))
            .unwrap();
        assert!(
            (u - 400.3).abs() <= 1.0 && (v - 120.6).abs() <= 1.0,
            "({u}, {v})"
        );
        assert!((p[2] - z).abs() < 1e-6);
        // Outside the depth camera's view there is no point.
        assert!(map.depth_pixel_near(-5.0, 10.0).is_none());
    }
}
