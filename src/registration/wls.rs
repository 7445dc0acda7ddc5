//! The rigid-body model of eq. 15 solved by least squares: Gauss–Newton on
//! the six parameters (ω, φ, κ, tx, ty, tz), `R = Rz(κ)·Ry(φ)·Rx(ω)`, with an
//! optional diagonal weight per coordinate of each correspondence, the
//! a-posteriori variance factor and the 6×6 covariance of the parameters.
//!
//! Model: `target_i ≈ R·source_i + t`; residual `v_i = R·source_i + t − target_i`.
//! The solution minimises `Σ v_iᵀ W_i v_i` with `W_i = diag(w_i)`.
//!
//! Start: the closed-form weighted Kabsch/Horn solution with each pair's
//! scalar weight the mean of its three; it is already the exact minimiser
//! when the weights are isotropic, so Gauss–Newton then only has to absorb
//! the anisotropy of per-axis weights (§2.2.1.6, `xyz` mode). Parameters are
//! updated additively (the Euler angles are the parameters, as in the paper);
//! iteration stops when the update is below `tolerance` or after
//! `max_iterations`.
//!
//! Covariance (Lu & Milios / standard adjustment): with the normal matrix
//! `N = Σ J_iᵀ W_i J_i` at the solution and the variance factor
//! `σ̂₀² = Σ v_iᵀ W_i v_i / (3n − 6)`, `Σ_params = σ̂₀² N⁻¹`. Order of rows and
//! columns: ω, φ, κ (rad), tx, ty, tz (m).

use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};

use crate::geometry::rigid::kabsch;

use crate::geometry::se3::{params_from_pose, pose_from_params, rotation_from_opk};
use crate::geometry::Pose;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidConfig {
    pub max_iterations: usize,
    /// Stop when the parameter update's norm is below this (rad / m).
    pub tolerance: f64,
}

impl Default for RigidConfig {
    fn default() -> Self {
        Self {
            max_iterations: 10,
            tolerance: 1e-10,
        }
    }
}

#[derive(Debug, Clone)]
pub struct RigidSolution {
    pub target_from_source: Pose,
    /// (ω, φ, κ, tx, ty, tz) of `target_from_source`.
    pub params: [f64; 6],
    /// Covariance of `params`, `σ̂₀² N⁻¹`.
    pub covariance: Matrix6<f64>,
    /// The cofactor matrix `N⁻¹`: the covariance when the weights are the
    /// inverse variances (a-priori variance factor 1).
    pub cofactor: Matrix6<f64>,
    /// A-posteriori variance factor σ̂₀².
    pub variance_factor: f64,
    /// Unweighted RMS of the residual distances, metres.
    pub rmse_m: f64,
    /// Gauss–Newton iterations after the closed-form start.
    pub iterations: usize,
    pub converged: bool,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigidError {
    #[error("{found} correspondences, at least 3 are needed")]
    TooFewPairs { found: usize },
    #[error("the correspondences do not fix all six parameters (normal matrix condition {condition:.1e})")]
    Degenerate { condition: f64 },
}

/// Derivatives of `R = Rz(κ)·Ry(φ)·Rx(ω)` with respect to ω, φ, κ.
fn rotation_derivatives(omega: f64, phi: f64, kappa: f64) -> [Matrix3<f64>; 3] {
    let (so, co) = omega.sin_cos();
    let (sp, cp) = phi.sin_cos();
    let (sk, ck) = kappa.sin_cos();
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, co, -so, 0.0, so, co);
    let ry = Matrix3::new(cp, 0.0, sp, 0.0, 1.0, 0.0, -sp, 0.0, cp);
    let rz = Matrix3::new(ck, -sk, 0.0, sk, ck, 0.0, 0.0, 0.0, 1.0);
    let drx = Matrix3::new(0.0, 0.0, 0.0, 0.0, -so, -co, 0.0, co, -so);
    let dry = Matrix3::new(-sp, 0.0, cp, 0.0, 0.0, 0.0, -cp, 0.0, -sp);
    let drz = Matrix3::new(-sk, -ck, 0.0, ck, -sk, 0.0, 0.0, 0.0, 0.0);
    [rz * ry * drx, rz * dry * rx, drz * ry * rx]
}

/// Normal matrix, gradient and weighted residual sum at `params`.
fn normal_equations(
    target: &[Vector3<f64>],
    source: &[Vector3<f64>],
    weights: Option<&[Vector3<f64>]>,
    params: &[f64; 6],
) -> (Matrix6<f64>, Vector6<f64>, f64, f64) {
    let r = rotation_from_opk(params[0], params[1], params[2]);
    let t = Vector3::new(params[3], params[4], params[5]);
    let d = rotation_derivatives(params[0], params[1], params[2]);
    let mut n = Matrix6::zeros();
    let mut g = Vector6::zeros();
    let mut vwv = 0.0;
    let mut sq = 0.0;
    for i in 0..source.len() {
        let s = &source[i];
        let v = r * s + t - target[i];
        let w = weights.map_or(Vector3::new(1.0, 1.0, 1.0), |w| w[i]);
        // Jacobian rows: dv/d(ω, φ, κ, tx, ty, tz), one row per axis.
        let cols = [d[0] * s, d[1] * s, d[2] * s];
        for axis in 0..3 {
            let j = Vector6::new(cols[0][axis], cols[1][axis], cols[2][axis], 0.0, 0.0, 0.0)
                + Vector6::from_fn(|k, _| if k == 3 + axis { 1.0 } else { 0.0 });
            n += j * j.transpose() * w[axis];
            g += j * (w[axis] * v[axis]);
            vwv += w[axis] * v[axis] * v[axis];
        }
        sq += v.norm_squared();
    }
    (n, g, vwv, sq)
}

/// Solves eq. 15 for `target_from_source`.
pub fn solve(
    target: &[Vector3<f64>],
    source: &[Vector3<f64>],
    weights: Option<&[Vector3<f64>]>,
    config: &RigidConfig,
) -> Result<RigidSolution, RigidError> {
    assert_eq!(target.len(), source.len(), "target and source must pair up");
    let n_pairs = source.len();
    if n_pairs < 3 {
        return Err(RigidError::TooFewPairs { found: n_pairs });
    }
    let scalar: Option<Vec<f64>> =
        weights.map(|w| w.iter().map(|w| (w.x + w.y + w.z) / 3.0).collect());
    let start = kabsch(target, source, scalar.as_deref());
    let mut params = params_from_pose(&start);
    let mut iterations = 0;
    let mut converged = false;
    let (mut n, mut g, mut vwv, mut sq) = normal_equations(target, source, weights, &params);
    for _ in 0..config.max_iterations {
        let Some(inv) = n.try_inverse() else { break };
        let delta = -(inv * g);
        for k in 0..6 {
            params[k] += delta[k];
        }
        iterations += 1;
        (n, g, vwv, sq) = normal_equations(target, source, weights, &params);
        if delta.norm() < config.tolerance {
            converged = true;
            break;
        }
    }
    if config.max_iterations == 0 {
        converged = true;
    }
    let eig = SymmetricEigen::new(n);
    let (min, max) = eig
        .eigenvalues
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| {
            (lo.min(e), hi.max(e.abs()))
        });
    let condition = if min > 0.0 { max / min } else { f64::INFINITY };
    if !condition.is_finite() || condition > 1e12 {
        return Err(RigidError::Degenerate { condition });
    }
    let inv = n
        .try_inverse()
        .ok_or(RigidError::Degenerate { condition })?;
    let dof = (3 * n_pairs).saturating_sub(6).max(1) as f64;
    let variance_factor = vwv / dof;
    Ok(RigidSolution {
        target_from_source: pose_from_params(&params),
        params,
        covariance: inv * variance_factor,
        cofactor: inv,
        variance_factor,
        rmse_m: (sq / n_pairs as f64).sqrt(),
        iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn scene(n: usize, rng: &mut ChaCha8Rng) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-1.5..1.5),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(1.0..4.0),
                )
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_motion_exactly_without_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let source = scene(50, &mut rng);
        let truth = pose_from_params(&[0.05, -0.03, 0.1, 0.2, -0.1, 0.05]);
        let target: Vec<_> = source
            .iter()
            .map(|s| truth * nalgebra::Point3::from(*s))
            .map(|p| p.coords)
            .collect();
        let sol = solve(&target, &source, None, &RigidConfig::default()).unwrap();
        for (a, b) in sol.params.iter().zip(params_from_pose(&truth).iter()) {
            assert!((a - b).abs() < 1e-10);
        }
        assert!(sol.rmse_m < 1e-10 && sol.converged);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let (o, p, k) = (0.2, -0.3, 0.4);
        let d = rotation_derivatives(o, p, k);
        let h = 1e-6;
        let num = [
            (rotation_from_opk(o + h, p, k).matrix() - rotation_from_opk(o - h, p, k).matrix())
                / (2.0 * h),
            (rotation_from_opk(o, p + h, k).matrix() - rotation_from_opk(o, p - h, k).matrix())
                / (2.0 * h),
            (rotation_from_opk(o, p, k + h).matrix() - rotation_from_opk(o, p, k - h).matrix())
                / (2.0 * h),
        ];
        for i in 0..3 {
            assert!((d[i] - num[i]).norm() < 1e-8, "parameter {i}");
        }
    }

    #[test]
    fn covariance_matches_monte_carlo_spread() {
        // With σ = 5 mm isotropic noise, the predicted std of tx must match the
        // spread over repeated trials within 15 % (200 trials: ±10 % sampling error).
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let source = scene(80, &mut rng);
        let truth = pose_from_params(&[0.01, 0.02, -0.01, 0.05, 0.0, -0.02]);
        let noise = Normal::new(0.0, 0.005).unwrap();
        let mut tx = Vec::new();
        let mut predicted = 0.0;
        for _ in 0..200 {
            let target: Vec<_> = source
                .iter()
                .map(|s| {
                    (truth * nalgebra::Point3::from(*s)).coords
                        + Vector3::from_fn(|_, _| noise.sample(&mut rng))
                })
                .collect();
            let sol = solve(&target, &source, None, &RigidConfig::default()).unwrap();
            tx.push(sol.params[3]);
            predicted += sol.covariance[(3, 3)].sqrt() / 200.0;
        }
        let mean = tx.iter().sum::<f64>() / tx.len() as f64;
        let sd =
            (tx.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (tx.len() - 1) as f64).sqrt();
        assert!(
            (sd / predicted - 1.0).abs() < 0.15,
            "empirical {sd}, predicted {predicted}"
        );
    }

    #[test]
    fn covariance_shrinks_as_the_weights_grow() {
        // The same scene observed with noise σ = 4, 2 and 1 mm, weighted by
        // 1/σ²: each halving of σ multiplies the weights by 4. The motion is
        // recovered every time and the cofactor N⁻¹ shrinks 4× (up to the
        // linearisation point). The noise is the same draw scaled, so σ̂₀²
        // stays put (near 1) and the a-posteriori covariance σ̂₀²N⁻¹ shrinks
        // 4× as well.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let source = scene(60, &mut rng);
        let truth = pose_from_params(&[0.03, -0.02, 0.01, 0.08, -0.04, 0.02]);
        let unit = Normal::new(0.0, 1.0).unwrap();
        let draws: Vec<Vector3<f64>> = (0..source.len())
            .map(|_| Vector3::from_fn(|_, _| unit.sample(&mut rng)))
            .collect();
        let mut previous: Option<RigidSolution> = None;
        for sigma in [0.004, 0.002, 0.001] {
            let target: Vec<_> = source
                .iter()
                .zip(&draws)
                .map(|(s, e)| (truth * nalgebra::Point3::from(*s)).coords + e * sigma)
                .collect();
            let weights = vec![Vector3::repeat(1.0 / (sigma * sigma)); source.len()];
            let sol = solve(&target, &source, Some(&weights), &RigidConfig::default()).unwrap();
            let truth_params = params_from_pose(&truth);
            for (k, t) in truth_params.iter().enumerate() {
                let err = (sol.params[k] - t).abs();
                assert!(
                    err < 4.0 * sol.covariance[(k, k)].sqrt(),
                    "σ {sigma}: parameter {k} off by {err}"
                );
            }
            assert!(
                (0.6..1.5).contains(&sol.variance_factor),
                "σ̂₀² = {}",
                sol.variance_factor
            );
            if let Some(p) = &previous {
                let cofactor = p.cofactor.trace() / sol.cofactor.trace();
                let covariance = p.covariance.trace() / sol.covariance.trace();
                assert!((cofactor - 4.0).abs() < 4e-3, "cofactor ratio {cofactor}");
                assert!(
                    (covariance - 4.0).abs() < 4e-2,
                    "covariance ratio {covariance}"
                );
            }
            previous = Some(sol);
        }
    }

    #[test]
    fn anisotropic_weights_are_honoured() {
        // z is 100× noisier than x and y; weighting by 1/σ² must beat the unweighted fit.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let source = scene(60, &mut rng);
        let truth = pose_from_params(&[0.02, -0.01, 0.03, 0.1, 0.05, 0.0]);
        let (sxy, sz) = (0.001, 0.1);
        let mut err_w = 0.0;
        let mut err_u = 0.0;
        for _ in 0..30 {
            let target: Vec<_> = source
                .iter()
                .map(|s| {
                    let p = (truth * nalgebra::Point3::from(*s)).coords;
                    p + Vector3::new(
                        Normal::new(0.0, sxy).unwrap().sample(&mut rng),
                        Normal::new(0.0, sxy).unwrap().sample(&mut rng),
                        Normal::new(0.0, sz).unwrap().sample(&mut rng),
                    )
                })
                .collect();
            let w = vec![
                Vector3::new(1.0 / (sxy * sxy), 1.0 / (sxy * sxy), 1.0 / (sz * sz));
                source.len()
            ];
            let a = solve(&target, &source, Some(&w), &RigidConfig::default()).unwrap();
            let b = solve(&target, &source, None, &RigidConfig::default()).unwrap();
            err_w += (a.target_from_source.translation.vector - truth.translation.vector).norm();
            err_u += (b.target_from_source.translation.vector - truth.translation.vector).norm();
        }
        assert!(
            err_w < 0.5 * err_u,
            "weighted {err_w} vs unweighted {err_u}"
        );
    }

    #[test]
    fn collinear_points_are_degenerate_and_two_are_too_few() {
        let pts: Vec<_> = (0..10)
            .map(|i| Vector3::new(f64::from(i) * 0.1, 0.0, 2.0))
            .collect();
        assert!(matches!(
            solve(&pts, &pts, None, &RigidConfig::default()),
            Err(RigidError::Degenerate { .. })
        ));
        assert_eq!(
            solve(&pts[..2], &pts[..2], None, &RigidConfig::default()).unwrap_err(),
            RigidError::TooFewPairs { found: 2 }
        );
    }
}
