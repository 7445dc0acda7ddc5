//! Outlier removal (§2.2.1.2): the fundamental matrix by the normalised
//! 8-point algorithm (eqs. 5–6; Hartley 1997, Hartley & Zisserman §11.2)
//! inside RANSAC with the adaptive number of iterations (H&Z §4.7.1), the
//! perpendicular distance to the epipolar line (eq. 7) as the test, in both
//! images, with threshold τ; then the paper's 45° criterion.
//!
//! The paper's stopping rule ("30 % of remaining inliers") is available as
//! `stop_at_inlier_fraction`: the search stops as soon as a model explains
//! that fraction of the matches. The random generator is seeded.
//!
//! The 45° criterion compares the line joining each pair of matched points
//! with the direction of motion. As in ICP (see `icp.rs`), we take the
//! direction of motion to be the mean displacement of the inlier matches in
//! the image, apply the test only while that mean is coherent (longer than
//! half the RMS displacement) and only to displacements longer than τ, and
//! reject matches more than `max_angle_deg` from it.

use nalgebra::{Matrix3, SMatrix, Vector3};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// RANSAC settings (`[registration.coarse.ransac]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacConfig {
    /// τ: largest distance of a point from its epipolar line, pixels.
    pub threshold_px: f64,
    /// Probability that some sample is outlier-free when the search stops.
    pub confidence: f64,
    pub max_iterations: usize,
    /// The paper's stopping rule: stop once a model has this inlier fraction (0: off).
    pub stop_at_inlier_fraction: f64,
    pub angle_test: bool,
    pub max_angle_deg: f64,
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            threshold_px: 1.5,
            confidence: 0.999,
            max_iterations: 2000,
            stop_at_inlier_fraction: 0.0,
            angle_test: true,
            max_angle_deg: 45.0,
            seed: 0x5eed,
        }
    }
}

impl RansacConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.threshold_px > 0.0 && self.threshold_px < 50.0) {
            return Err(format!(
                "registration.coarse.ransac.threshold_px = {} must be in (0, 50)",
                self.threshold_px
            ));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(format!(
                "registration.coarse.ransac.confidence = {} must be in (0, 1)",
                self.confidence
            ));
        }
        if self.max_iterations == 0 {
            return Err("registration.coarse.ransac.max_iterations must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.stop_at_inlier_fraction) {
            return Err(format!(
                "registration.coarse.ransac.stop_at_inlier_fraction = {} must be within 0..1",
                self.stop_at_inlier_fraction
            ));
        }
        Ok(())
    }
}

/// The outcome of RANSAC.
#[derive(Debug, Clone)]
pub struct RansacResult {
    /// F with x'ᵀ F x = 0 (x in the first image, x' in the second).
    pub fundamental: Matrix3<f64>,
    pub inliers: Vec<bool>,
    pub iterations: usize,
    /// Inliers the 45° criterion removed.
    pub angle_rejections: usize,
}

impl RansacResult {
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|i| **i).count()
    }
}

/// Hartley's normalisation: centroid to the origin, mean distance √2.
fn normalisation(points: &[[f64; 2]]) -> Matrix3<f64> {
    let n = points.len() as f64;
    let (cx, cy) = points
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    let (cx, cy) = (cx / n, cy / n);
    let mean = points
        .iter()
        .map(|p| ((p[0] - cx).powi(2) + (p[1] - cy).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    let s = if mean > 1e-12 {
        std::f64::consts::SQRT_2 / mean
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0)
}

/// The normalised 8-point estimate of F from ≥ 8 correspondences
/// `x[i] ↔ x2[i]` (least squares over all of them when more than 8).
pub fn eight_point(x: &[[f64; 2]], x2: &[[f64; 2]]) -> Option<Matrix3<f64>> {
    if x.len() < 8 || x.len() != x2.len() {
        return None;
    }
    let (t1, t2) = (normalisation(x), normalisation(x2));
    // AᵀA of eq. 6 (9×9), accumulated row by row.
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (p, q) in x.iter().zip(x2) {
        let a = t1 * Vector3::new(p[0], p[1], 1.0);
        let b = t2 * Vector3::new(q[0], q[1], 1.0);
        let row = SMatrix::<f64, 9, 1>::from_column_slice(&[
            b.x * a.x,
            b.x * a.y,
            b.x,
            b.y * a.x,
            b.y * a.y,
            b.y,
            a.x,
            a.y,
            1.0,
        ]);
        ata += row * row.transpose();
    }
    let eig = ata.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let f = eig.eigenvectors.column(k);
    let fm = Matrix3::new(f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]);
    // Rank 2: zero the smallest singular value.
    let svd = fm.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = svd.singular_values;
    let (imin, _) = s.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    s[imin] = 0.0;
    let f2 = u * Matrix3::from_diagonal(&s) * v_t;
    let f = t2.transpose() * f2 * t1;
    let norm = f.norm();
    (norm > 0.0 && norm.is_finite()).then(|| f / norm)
}

/// The larger of the distances of x' from F x and of x from Fᵀ x' (eq. 7 both ways).
pub fn epipolar_distance(f: &Matrix3<f64>, p: &[f64; 2], q: &[f64; 2]) -> f64 {
    let x = Vector3::new(p[0], p[1], 1.0);
    let x2 = Vector3::new(q[0], q[1], 1.0);
    let l2 = f * x;
    let l1 = f.transpose() * x2;
    let e = x2.dot(&l2).abs();
    let d2 = e / (l2.x * l2.x + l2.y * l2.y).sqrt().max(1e-12);
    let d1 = e / (l1.x * l1.x + l1.y * l1.y).sqrt().max(1e-12);
    d1.max(d2)
}

/// RANSAC for F over matched points; `None` with fewer than 8 matches or no model.
pub fn estimate(x: &[[f64; 2]], x2: &[[f64; 2]], config: &RansacConfig) -> Option<RansacResult> {
    let n = x.len();
    if n < 8 || n != x2.len() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut best: Option<(Matrix3<f64>, usize)> = None;
    let mut needed = config.max_iterations;
    let mut iterations = 0;
    let (mut a, mut b) = (Vec::with_capacity(8), Vec::with_capacity(8));
    while iterations < needed.min(config.max_iterations) {
        iterations += 1;
        a.clear();
        b.clear();
        for i in sample(&mut rng, n, 8) {
            a.push(x[i]);
            b.push(x2[i]);
        }
        let Some(f) = eight_point(&a, &b) else {
            continue;
        };
        let count = (0..n)
            .filter(|&i| epipolar_distance(&f, &x[i], &x2[i]) <= config.threshold_px)
            .count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((f, count));
            let w = count as f64 / n as f64;
            if config.stop_at_inlier_fraction > 0.0 && w >= config.stop_at_inlier_fraction {
                break;
            }
            // Adaptive: N = log(1 − p) / log(1 − w⁸).
            let all_good = w.powi(8);
            needed = if all_good >= 1.0 - 1e-12 {
                iterations
            } else if all_good <= 0.0 {
                config.max_iterations
            } else {
                ((1.0 - config.confidence).ln() / (1.0 - all_good).ln())
                    .ceil()
                    .max(1.0) as usize
            };
        }
    }
    let (mut f, _) = best?;
    let mut inliers: Vec<bool> = (0..n)
        .map(|i| epipolar_distance(&f, &x[i], &x2[i]) <= config.threshold_px)
        .collect();
    // Refit on all inliers, then re-classify once.
    let (ia, ib): (Vec<[f64; 2]>, Vec<[f64; 2]>) = (0..n)
        .filter(|&i| inliers[i])
        .map(|i| (x[i], x2[i]))
        .unzip();
    if let Some(refit) = eight_point(&ia, &ib) {
        let refit_inliers: Vec<bool> = (0..n)
            .map(|i| epipolar_distance(&refit, &x[i], &x2[i]) <= config.threshold_px)
            .collect();
        if refit_inliers.iter().filter(|v| **v).count() >= inliers.iter().filter(|v| **v).count() {
            f = refit;
            inliers = refit_inliers;
        }
    }
    let angle_rejections = if config.angle_test {
        angle_filter(x, x2, &mut inliers, config)
    } else {
        0
    };
    Some(RansacResult {
        fundamental: f,
        inliers,
        iterations,
        angle_rejections,
    })
}

/// The 45° criterion (module docs); returns how many inliers it removed.
fn angle_filter(
    x: &[[f64; 2]],
    x2: &[[f64; 2]],
    inliers: &mut [bool],
    config: &RansacConfig,
) -> usize {
    let d: Vec<(usize, [f64; 2])> = (0..x.len())
        .filter(|&i| inliers[i])
        .map(|i| (i, [x2[i][0] - x[i][0], x2[i][1] - x[i][1]]))
        .collect();
    if d.is_empty() {
        return 0;
    }
    let n = d.len() as f64;
    let mean = d
        .iter()
        .fold([0.0, 0.0], |m, (_, v)| [m[0] + v[0] / n, m[1] + v[1] / n]);
    let rms = (d
        .iter()
        .map(|(_, v)| v[0] * v[0] + v[1] * v[1])
        .sum::<f64>()
        / n)
        .sqrt();
    let mean_len = (mean[0] * mean[0] + mean[1] * mean[1]).sqrt();
    if mean_len < 0.5 * rms || mean_len == 0.0 {
        return 0;
    }
    let cos_max = config.max_angle_deg.to_radians().cos();
    let mut removed = 0;
    for (i, v) in d {
        let len = (v[0] * v[0] + v[1] * v[1]).sqrt();
        if len > config.threshold_px && (v[0] * mean[0] + v[1] * mean[1]) < cos_max * len * mean_len
        {
            inliers[i] = false;
            removed += 1;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se3::pose_from_params;
    use nalgebra::Point3;
    use rand::Rng;

    /// Points seen by two cameras (f = 525, 640×480) related by `motion`.
    fn views(n: usize, seed: u64) -> (Vec<[f64; 2]>, Vec<[f64; 2]>, Matrix3<f64>) {
        let k = Matrix3::new(525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0);
        let motion = pose_from_params(&[0.02, -0.05, 0.01, 0.12, -0.03, 0.04]); // second_from_first
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let project = |p: &Point3<f64>| {
            let h = k * p.coords;
            [h.x / h.z, h.y / h.z]
        };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        while a.len() < n {
            let p = Point3::new(
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.0..1.0),
                rng.random_range(1.0..5.0),
            );
            a.push(project(&p));
            b.push(project(&(motion * p)));
        }
        // F = K⁻ᵀ [t]× R K⁻¹ for x2 = K(R X + t).
        let t = motion.translation.vector;
        let e = crate::geometry::se3::skew(&t) * motion.rotation.to_rotation_matrix().matrix();
        let kinv = k.try_inverse().unwrap();
        let f = kinv.transpose() * e * kinv;
        (a, b, f / f.norm())
    }

    #[test]
    fn eight_point_recovers_f_from_noiseless_correspondences() {
        let (a, b, truth) = views(30, 1);
        let f = eight_point(&a, &b).unwrap();
        // F is defined up to sign.
        let err = (f - truth).norm().min((f + truth).norm());
        assert!(err < 1e-6, "‖F − F_true‖ = {err}");
        for (p, q) in a.iter().zip(&b) {
            assert!(epipolar_distance(&f, p, q) < 1e-6);
        }
    }

    #[test]
    fn ransac_recovers_f_with_half_outliers() {
        let (mut a, mut b, truth) = views(100, 2);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Half the matches replaced by random points.
        for i in 0..50 {
            b[2 * i] = [rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)];
        }
        // Sub-pixel noise on the rest.
        for p in &mut a {
            p[0] += rng.random_range(-0.3..0.3);
            p[1] += rng.random_range(-0.3..0.3);
        }
        let cfg = RansacConfig {
            angle_test: false,
            ..RansacConfig::default()
        };
        let r = estimate(&a, &b, &cfg).unwrap();
        let correct = (0..100).filter(|&i| r.inliers[i] == (i % 2 == 1)).count();
        assert!(correct >= 95, "{correct} of 100 classified right");
        // The true matches lie within τ of the estimated epipolar lines, and F is close.
        let err = (r.fundamental - truth)
            .norm()
            .min((r.fundamental + truth).norm());
        assert!(err < 0.05, "‖F − F_true‖ = {err}");
        assert_eq!(
            estimate(&a, &b, &cfg).unwrap().inliers,
            r.inliers,
            "seeded: deterministic"
        );
    }

    #[test]
    fn the_angle_test_removes_matches_against_the_motion() {
        // A sideways pan: every match moves ~+20 px in x, except two that move back.
        let a: Vec<[f64; 2]> = (0..20)
            .map(|i| [100.0 + 20.0 * f64::from(i), 200.0 + f64::from(i % 5) * 30.0])
            .collect();
        let mut b: Vec<[f64; 2]> = a.iter().map(|p| [p[0] + 20.0, p[1] + 0.5]).collect();
        b[3] = [a[3][0] - 15.0, a[3][1]];
        b[7] = [a[7][0], a[7][1] + 18.0];
        let mut inliers = vec![true; 20];
        let removed = angle_filter(&a, &b, &mut inliers, &RansacConfig::default());
        assert_eq!(removed, 2);
        assert!(!inliers[3] && !inliers[7]);
    }
}
