//! ICP's least-squares step (§2.2.2): point-to-point by Kabsch or eq. 15,
//! point-to-plane linearised (Chen & Medioni 1992) with Cauchy weights and
//! the weakly observed directions held to the prediction; and the
//! covariance of the final pairs.

use super::*;

/// RMS distance of the paired reference points from the sensor: the lever
/// arm that makes a rotation comparable with a translation.
pub(super) fn lever_arm(pairs: &Pairs) -> f64 {
    let n = pairs.len().max(1) as f64;
    (pairs
        .targets
        .iter()
        .map(nalgebra::Matrix::norm_squared)
        .sum::<f64>()
        / n)
        .sqrt()
        .max(0.1)
}

/// The Gauss–Newton step `−N⁻¹g`, with the directions the pairs barely
/// observe left out (Zhang, Kaess & Singh 2016, "solution remapping").
/// Which directions those are is a property of the geometry, so it is read
/// from the unweighted normal matrix `geometry`: in units where a rotation
/// is measured by the motion it gives at the lever arm, the eigen-directions
/// whose information is below `ratio` times the largest are weak. The step
/// solves the (weighted) system `N δ = −g` within the span of the others;
/// weak directions keep the initial guess (the motion prediction), where a
/// plain step would move them by noise. Returns the step and the number of
/// directions left out.
pub(super) fn constrained_step(
    n: &Matrix6<f64>,
    g: &Vector6<f64>,
    geometry: &Matrix6<f64>,
    ratio: f64,
    lever: f64,
) -> Option<(Vector6<f64>, usize)> {
    // ξ = S ξ', S = diag(1/L, 1/L, 1/L, 1, 1, 1): N' = S N S, g' = S g.
    let s = Vector6::new(1.0 / lever, 1.0 / lever, 1.0 / lever, 1.0, 1.0, 1.0);
    let scaled = |m: &Matrix6<f64>| Matrix6::from_fn(|i, j| m[(i, j)] * s[i] * s[j]);
    let (ns, gs) = (scaled(n), g.component_mul(&s));
    let eig = nalgebra::SymmetricEigen::new(scaled(geometry));
    let max = eig.eigenvalues.max();
    if !(max.is_finite() && max > 0.0) {
        return None;
    }
    let strong: Vec<usize> = (0..6)
        .filter(|&k| eig.eigenvalues[k] >= ratio * max && eig.eigenvalues[k] > 0.0)
        .collect();
    if strong.is_empty() {
        return None;
    }
    // Basis of the strong subspace, and the system restricted to it.
    let basis =
        nalgebra::DMatrix::from_fn(6, strong.len(), |i, j| eig.eigenvectors[(i, strong[j])]);
    let ns = nalgebra::DMatrix::from_fn(6, 6, |i, j| ns[(i, j)]);
    let gs = nalgebra::DVector::from_fn(6, |i, _| gs[i]);
    let reduced = basis.transpose() * &ns * &basis;
    let rhs = -(basis.transpose() * gs);
    let y = reduced.cholesky()?.solve(&rhs);
    let step = basis * y;
    Some((Vector6::from_fn(|i, _| step[i] * s[i]), 6 - strong.len()))
}

/// Successive updates closer than 10° in direction are accelerated.
/// Point-to-point's stopping tolerances, as a fraction of the configured ones.
pub(super) const POINT_TO_POINT_TOLERANCE: f64 = 0.2;

pub(super) const ACCELERATION_COS: f64 = 0.984_807_753;
pub(super) const MAX_ACCELERATION: f64 = 20.0;

/// A small motion as (rotation vector, translation), radians and metres.
pub(super) fn twist(pose: &Pose) -> Vector6<f64> {
    let r = pose.rotation.scaled_axis();
    let t = pose.translation.vector;
    Vector6::new(r.x, r.y, r.z, t.x, t.y, t.z)
}

/// The motion of a twist (rotation vector, translation) applied on the left.
pub(super) fn exp_twist(xi: &Vector6<f64>) -> Pose {
    Pose::from_parts(
        Vector3::new(xi[3], xi[4], xi[5]).into(),
        UnitQuaternion::from_scaled_axis(Vector3::new(xi[0], xi[1], xi[2])),
    )
}

/// Point-to-plane normal equations at `ref_from_search`, for the left
/// perturbation `exp(ξ)·ref_from_search`, ξ = (δθ, δt): residual
/// `r = n·(T p − q)`, Jacobian row `[(T p × n)ᵀ, nᵀ]`, weight `w` (1, or the
/// Cauchy weight `1 / (1 + (r / (c·ŝ))²)` with ŝ the residuals' robust
/// scale, 1.4826 × their median absolute value, when `c` > 0). Returns
/// N = Σ w JᵀJ, g = Σ w J r and Σ w r².
pub(super) fn plane_normal_equations(
    pairs: &Pairs,
    ref_from_search: &Pose,
    c: f64,
) -> (Matrix6<f64>, Vector6<f64>, f64) {
    let rows: Vec<(Vector6<f64>, f64)> = (0..pairs.len())
        .map(|i| {
            let tp = (ref_from_search * Point3::from(pairs.sources[i])).coords;
            let normal = pairs.normals[i];
            let x = tp.cross(&normal);
            (
                Vector6::new(x.x, x.y, x.z, normal.x, normal.y, normal.z),
                normal.dot(&(tp - pairs.targets[i])),
            )
        })
        .collect();
    let scale = if c > 0.0 {
        let mut abs: Vec<f64> = rows.iter().map(|(_, r)| r.abs()).collect();
        let mid = abs.len() / 2;
        abs.select_nth_unstable_by(mid, f64::total_cmp);
        (c * 1.4826 * abs[mid]).max(1e-6)
    } else {
        f64::INFINITY
    };
    let mut n = Matrix6::zeros();
    let mut g = Vector6::zeros();
    let mut sum = 0.0;
    for (j, r) in rows {
        let w = 1.0 / (1.0 + (r / scale).powi(2));
        n += j * j.transpose() * w;
        g += j * (w * r);
        sum += w * r * r;
    }
    (n, g, sum)
}

/// Covariance of eq. 15's parameters from the point-to-plane fit:
/// `Σ_ξ = σ̂₀² N⁻¹` with `σ̂₀² = Σ r² / (n − 6)`, then `A Σ_ξ Aᵀ` with A the
/// Jacobian of the parameters of `exp(ξ)·T` at ξ = 0 (central differences).
/// With keypoints fitted jointly, N includes their term.
pub(super) fn plane_covariance(
    pairs: &Pairs,
    ref_from_search: &Pose,
    robust_scale: f64,
    prior: Option<&KeypointPrior>,
) -> Result<Matrix6<f64>, IcpFailure> {
    let (mut n, _, sum) = plane_normal_equations(pairs, ref_from_search, robust_scale);
    let dof = (pairs.len().saturating_sub(6)).max(1) as f64;
    if let Some(prior) = prior {
        // N/σ̂² + N_k/s_k, kept in the plane term's units: N + (σ̂²/s_k)·N_k.
        let plane_variance = (sum / dof).max(MIN_PLANE_SIGMA_M * MIN_PLANE_SIGMA_M);
        n += prior.normal_equations(ref_from_search).0 * (prior.strength * plane_variance);
    }
    let eig = n.symmetric_eigenvalues();
    let (min, max) = eig.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| {
        (lo.min(e), hi.max(e.abs()))
    });
    let condition = if min > 0.0 { max / min } else { f64::INFINITY };
    if !condition.is_finite() || condition > 1e12 {
        return Err(IcpFailure::Degenerate { condition });
    }
    let inv = n
        .try_inverse()
        .ok_or(IcpFailure::Degenerate { condition })?;
    let cov_xi = inv * (sum / dof);
    let h = 1e-6;
    let mut a = Matrix6::zeros();
    for k in 0..6 {
        let mut xi = Vector6::zeros();
        xi[k] = h;
        let plus = params_from_pose(&(exp_twist(&xi) * ref_from_search));
        let minus = params_from_pose(&(exp_twist(&-xi) * ref_from_search));
        for r in 0..6 {
            a[(r, k)] = (plus[r] - minus[r]) / (2.0 * h);
        }
    }
    Ok(a * cov_xi * a.transpose())
}
