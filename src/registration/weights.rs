//! Weights from the theoretical random error of the 3D coordinates
//! (§2.2.1.6). `none`: all ones. `z`: eq. 21, one weight per pair from the
//! depth precision, applied to all three coordinates. `xyz`: a weight per
//! coordinate, eqs. 27–28 for X and Y and eq. 21 for Z.
//!
//! Derivation (the paper's eqs. 25–28 as printed have a coordinate that is
//! not squared and the same frame index twice; this is what eq. 24 gives).
//! With x̄ the image coordinate from the principal point and f the focal
//! length, X = Z x̄ / f (eq. 12). Propagating the errors of Z and x̄
//! (eq. 24):
//!
//! ```text
//! σ²_X = (x̄/f)² σ²_Z + (Z/f)² σ²_x̄,   σ²_Z = c2² σ²_d′ Z⁴   (eq. 20)
//!      = c2² σ²_d′ Z² (x̄² Z² / f²) + Z² σ²_x̄ / f²
//!      = c2² σ²_d′ Z² (X² + μ),        μ = σ²_x̄ / (c2² f² σ²_d′)
//! ```
//!
//! and the weight of a pair (eq. 17), reference r and current c, is
//!
//! ```text
//! w_X = c / (σ²_X,r + σ²_X,c) = Ψ / (Z_r² (X_r² + μ) + Z_c² (X_c² + μ))   (27, corrected)
//! w_Y = Ψ / (Z_r² (Y_r² + μ) + Z_c² (Y_c² + μ))                           (28, corrected)
//! w_Z = Ψ / (Z_r⁴ + Z_c⁴)                                                  (21)
//! ```
//!
//! with the same Ψ = c / (c2² σ²_d′) for all three, so the weights of
//! different axes stay commensurable; Ψ = 1 as in the paper (a common
//! factor changes neither the solution nor, through the a-posteriori
//! variance factor, its covariance).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// The weighting mode (`--weights`, `registration.coarse.weights`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Weighting {
    None,
    Z,
    Xyz,
}

/// What the weights need to know about the sensor.
#[derive(Debug, Clone, Copy)]
pub struct WeightModel {
    pub mode: Weighting,
    /// μ of eqs. 27–28: σ²_x̄ / (c2² f² σ²_d′), m².
    pub mu: f64,
}

impl Weighting {
    /// The name in the config, on the command line and in report.json.
    pub fn name(self) -> &'static str {
        match self {
            Weighting::None => "none",
            Weighting::Z => "z",
            Weighting::Xyz => "xyz",
        }
    }
}

impl WeightModel {
    /// From the calibration's disparity slope `c2` (m⁻¹), its disparity σ,
    /// the colour focal length (px) and the keypoint position σ (px).
    pub fn new(
        mode: Weighting,
        c2: f64,
        sigma_disparity: f64,
        focal_px: f64,
        sigma_keypoint_px: f64,
    ) -> Self {
        let mu = sigma_keypoint_px.powi(2)
            / (c2 * c2 * focal_px * focal_px * sigma_disparity * sigma_disparity);
        Self { mode, mu }
    }

    /// The per-coordinate weights of the pair (reference point, current point).
    pub fn weight(&self, r: &Vector3<f64>, c: &Vector3<f64>) -> Vector3<f64> {
        match self.mode {
            Weighting::None => Vector3::new(1.0, 1.0, 1.0),
            Weighting::Z => Vector3::repeat(w_z(r, c)),
            Weighting::Xyz => {
                let (zr2, zc2) = (r.z * r.z, c.z * c.z);
                let wx = 1.0 / (zr2 * (r.x * r.x + self.mu) + zc2 * (c.x * c.x + self.mu));
                let wy = 1.0 / (zr2 * (r.y * r.y + self.mu) + zc2 * (c.y * c.y + self.mu));
                Vector3::new(wx, wy, w_z(r, c))
            }
        }
    }
}

/// Eq. 21 with Ψ = 1.
fn w_z(r: &Vector3<f64>, c: &Vector3<f64>) -> f64 {
    1.0 / (r.z.powi(4) + c.z.powi(4))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_follow_the_error_model() {
        let model = WeightModel::new(Weighting::Xyz, -0.0030711016, 0.5, 525.0, 0.5);
        // μ = 0.25 / (9.43e-6 · 275625 · 0.25) = 0.385 m².
        assert!((model.mu - 0.385).abs() < 0.01, "μ = {}", model.mu);
        let near = model.weight(&Vector3::new(0.1, 0.0, 1.0), &Vector3::new(0.1, 0.0, 1.0));
        let far = model.weight(&Vector3::new(0.1, 0.0, 2.0), &Vector3::new(0.1, 0.0, 2.0));
        // Z precision falls with Z²: weight with Z⁴.
        assert!((near.z / far.z - 16.0).abs() < 1e-9);
        // X away from the axis is less precise than on it, at equal depth.
        let off = model.weight(&Vector3::new(1.0, 0.0, 2.0), &Vector3::new(1.0, 0.0, 2.0));
        assert!(off.x < far.x);
        // σ²_X from the formula matches first-order propagation numerically.
        let (z, xbar, f, sd, sx, c2) =
            (2.0f64, 150.0f64, 525.0f64, 0.5f64, 0.5f64, -0.0030711016f64);
        let var_z = c2 * c2 * sd * sd * z.powi(4);
        let var_x = (xbar / f).powi(2) * var_z + (z / f).powi(2) * sx * sx;
        let x = z * xbar / f;
        let closed = c2 * c2 * sd * sd * z * z * (x * x + model.mu);
        assert!((var_x - closed).abs() / var_x < 1e-9);
        assert_eq!(
            WeightModel::new(Weighting::None, c2, sd, f, sx)
                .weight(&Vector3::zeros(), &Vector3::zeros()),
            Vector3::new(1.0, 1.0, 1.0)
        );
    }
}
