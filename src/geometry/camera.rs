//! Pinhole camera with Brown distortion (paper §2.1, eqs. 3–4; back-projection
//! eqs. 12–13).
//!
//! Coordinates: camera frame x right, y down, z forward (optical axis); pixel
//! (u, v) with (0, 0) the centre of the top-left pixel.
//!
//! Distortion model. Calibration files carry `[k1, k2, p1, p2, k3]` in OpenCV's
//! order, so the model is OpenCV's (Brown–Conrady) on normalised coordinates
//! `x = X/Z`, `y = Y/Z`, `r² = x² + y²`:
//!
//! ```text
//! x_d = x·(1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²)
//! y_d = y·(1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y
//! ```
//!
//! The paper's eqs. 3–4 state the same model in image millimetres with the
//! tangential coefficients named the other way round (its P1 goes with
//! `r² + 2x̄²`) and a misprinted `x̄ȳ²` for `x̄ȳ`; we follow OpenCV, which is what
//! the calibration tools that produce these files (MRPT, OpenCV, ROS) use.

use nalgebra::{Point3, Vector3};

/// Brown distortion coefficients, OpenCV order `k1 k2 p1 p2 k3`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// From the calibration array `[k1, k2, p1, p2, k3]`.
    pub fn from_opencv(c: [f64; 5]) -> Self {
        Self {
            k1: c[0],
            k2: c[1],
            p1: c[2],
            p2: c[3],
            k3: c[4],
        }
    }

    pub fn to_opencv(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    pub fn is_zero(&self) -> bool {
        self.to_opencv().iter().all(|c| *c == 0.0)
    }

    /// Ideal normalised coordinates to distorted ones (eqs. 3–4).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Jacobian of [`Self::distort`] at (x, y): `[[∂xd/∂x, ∂xd/∂y], [∂yd/∂x, ∂yd/∂y]]`.
    fn distort_jacobian(&self, x: f64, y: f64) -> [[f64; 2]; 2] {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d(radial)/d(r2)
        let dradial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * self.k3 * r2);
        let dxd_dx = radial + x * dradial * 2.0 * x + 2.0 * self.p1 * y + self.p2 * 6.0 * x;
        let dxd_dy = x * dradial * 2.0 * y + 2.0 * self.p1 * x + self.p2 * 2.0 * y;
        let dyd_dx = y * dradial * 2.0 * x + self.p1 * 2.0 * x + 2.0 * self.p2 * y;
        let dyd_dy = radial + y * dradial * 2.0 * y + self.p1 * 6.0 * y + 2.0 * self.p2 * x;
        [[dxd_dx, dxd_dy], [dyd_dx, dyd_dy]]
    }

    /// Distorted normalised coordinates to ideal ones: the inverse of
    /// [`Self::distort`], by Newton's method started at the distorted point
    /// (the model has no closed-form inverse). Converges to 1e-12 within the
    /// field of view of any physically plausible lens; returns `None` where
    /// the model folds back on itself (Jacobian singular) or does not converge.
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        if self.is_zero() {
            return Some((xd, yd));
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let (fx, fy) = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-14 && ey.abs() < 1e-14 {
                return Some((x, y));
            }
            let j = self.distort_jacobian(x, y);
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if det.abs() < 1e-12 || !det.is_finite() {
                return None;
            }
            x -= (j[1][1] * ex - j[0][1] * ey) / det;
            y -= (-j[1][0] * ex + j[0][0] * ey) / det;
        }
        let (fx, fy) = self.distort(x, y);
        ((fx - xd).abs() < 1e-9 && (fy - yd).abs() < 1e-9).then_some((x, y))
    }
}

/// Pinhole intrinsics of one camera, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
}

impl Intrinsics {
    /// Pixel of a point in this camera's frame, distortion applied; `None`
    /// behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        if p.z <= 0.0 {
            return None;
        }
        let (xd, yd) = self.distortion.distort(p.x / p.z, p.y / p.z);
        Some((self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// Ideal (undistorted) normalised ray `(x, y)` of pixel (u, v), so that the
    /// point at depth Z is `(Z·x, Z·y, Z)` (eqs. 12–13 with the distortion
    /// correction δx, δy folded in).
    pub fn unproject_normalized(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let xd = (u - self.cx) / self.fx;
        let yd = (v - self.cy) / self.fy;
        self.distortion.undistort(xd, yd)
    }

    /// Back-projection (eqs. 12–13): the 3D point of pixel (u, v) at depth `z_m`.
    pub fn back_project(&self, u: f64, v: f64, z_m: f64) -> Option<Point3<f64>> {
        let (x, y) = self.unproject_normalized(u, v)?;
        Some(Point3::new(x * z_m, y * z_m, z_m))
    }
}

/// Per-pixel ideal rays of a camera for one image size: the undistortion is
/// solved once per pixel, so back-projecting a frame is one multiply per axis.
#[derive(Debug, Clone)]
pub struct PixelRays {
    pub width: usize,
    pub height: usize,
    /// `(x, y)` normalised ray per pixel, row-major; NaN where the distortion
    /// model cannot be inverted (never for sane calibrations).
    rays: Vec<[f32; 2]>,
}

impl PixelRays {
    pub fn new(intrinsics: &Intrinsics, width: usize, height: usize) -> Self {
        let mut rays = Vec::with_capacity(width * height);
        for v in 0..height {
            for u in 0..width {
                let ray = intrinsics
                    .unproject_normalized(u as f64, v as f64)
                    .map(|(x, y)| [x as f32, y as f32])
                    .unwrap_or([f32::NAN, f32::NAN]);
                rays.push(ray);
            }
        }
        Self {
            width,
            height,
            rays,
        }
    }

    /// The ray of pixel index `i = v·width + u`.
    #[inline]
    pub fn ray(&self, i: usize) -> [f32; 2] {
        self.rays[i]
    }

    /// The 3D point of pixel index `i` at depth `z_m`.
    #[inline]
    pub fn point(&self, i: usize, z_m: f32) -> Vector3<f32> {
        let [x, y] = self.rays[i];
        Vector3::new(x * z_m, y * z_m, z_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// TUM fr1's published RGB calibration: strong k3, the hardest real case.
    fn tum_fr1() -> Intrinsics {
        Intrinsics {
            fx: 517.3,
            fy: 516.5,
            cx: 318.6,
            cy: 255.3,
            distortion: Distortion::from_opencv([0.2624, -0.9531, -0.0054, 0.0026, 1.1633]),
        }
    }

    #[test]
    fn distort_undistort_round_trip_over_the_image() {
        let cam = tum_fr1();
        let mut worst: f64 = 0.0;
        for v in (0..480).step_by(7) {
            for u in (0..640).step_by(7) {
                let (x, y) = cam
                    .unproject_normalized(f64::from(u), f64::from(v))
                    .expect("invertible");
                let (xd, yd) = cam.distortion.distort(x, y);
                let (u2, v2) = (cam.fx * xd + cam.cx, cam.fy * yd + cam.cy);
                worst = worst
                    .max((u2 - f64::from(u)).abs())
                    .max((v2 - f64::from(v)).abs());
            }
        }
        // Newton stops at 1e-14 in normalised units, ~5e-12 px.
        assert!(worst < 1e-9, "worst round-trip error {worst} px");
    }

    #[test]
    fn undistort_distort_round_trip_on_ideal_points() {
        let d = tum_fr1().distortion;
        for i in 0..100 {
            let x = -0.6 + 1.2 * f64::from(i) / 99.0;
            let y = 0.45 - 0.9 * f64::from(i * 37 % 100) / 99.0;
            let (xd, yd) = d.distort(x, y);
            let (x2, y2) = d.undistort(xd, yd).expect("invertible");
            assert!(
                (x - x2).abs() < 1e-10 && (y - y2).abs() < 1e-10,
                "({x},{y})"
            );
        }
    }

    #[test]
    fn project_back_project_round_trip() {
        let cam = tum_fr1();
        for (u, v, z) in [
            (0.0, 0.0, 0.5),
            (320.0, 240.0, 2.0),
            (639.0, 479.0, 6.5),
            (100.5, 400.25, 1.2),
        ] {
            let p = cam.back_project(u, v, z).unwrap();
            assert!((p.z - z).abs() < 1e-15);
            let (u2, v2) = cam.project(&p).unwrap();
            assert!(
                (u2 - u).abs() < 1e-9 && (v2 - v).abs() < 1e-9,
                "({u},{v}) -> ({u2},{v2})"
            );
        }
        assert!(cam.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = tum_fr1().distortion;
        let (x, y, h) = (0.31, -0.22, 1e-7);
        let j = d.distort_jacobian(x, y);
        let (a, b) = d.distort(x + h, y);
        let (c, e) = d.distort(x - h, y);
        assert!(((a - c) / (2.0 * h) - j[0][0]).abs() < 1e-6);
        assert!(((b - e) / (2.0 * h) - j[1][0]).abs() < 1e-6);
        let (a, b) = d.distort(x, y + h);
        let (c, e) = d.distort(x, y - h);
        assert!(((a - c) / (2.0 * h) - j[0][1]).abs() < 1e-6);
        assert!(((b - e) / (2.0 * h) - j[1][1]).abs() < 1e-6);
    }

    #[test]
    fn pixel_rays_agree_with_direct_back_projection() {
        let cam = tum_fr1();
        let rays = PixelRays::new(&cam, 64, 48);
        let i = 17 * 64 + 33;
        let p = rays.point(i, 2.0);
        let q = cam.back_project(33.0, 17.0, 2.0).unwrap();
        assert!((f64::from(p.x) - q.x).abs() < 1e-6 && (f64::from(p.y) - q.y).abs() < 1e-6);
    }
}
