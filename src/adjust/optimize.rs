//! Pose-graph optimisation (`adjust.method = "pose-graph"`): the 6-DoF
//! stations that best explain every edge, by Levenberg–Marquardt on the
//! sparse normal equations ([`super::sparse`]), with a robust kernel on the
//! loop edges so that one wrong loop cannot bend the map.
//!
//! - Unknowns: each station's `world_from_camera` `T = (R, t)`, perturbed as
//!   `R ← R·Exp(δθ)`, `t ← t + δt`; per station `(δt, δθ)`. The first
//!   station of the component stays fixed (it is the world origin).
//! - Residual of an edge: `(e_t, e_θ)` of [`super::graph::edge_error`],
//!   weighted by the edge's information. Jacobians, with `d = R_iᵀ(t_j − t_i)`:
//!   `∂e_t/∂δt_i = −R_zᵀR_iᵀ`, `∂e_t/∂δt_j = R_zᵀR_iᵀ`, `∂e_t/∂δθ_i = R_zᵀ[d]×`,
//!   `∂e_θ/∂δθ_j = J_r⁻¹(e_θ)`, `∂e_θ/∂δθ_i = −J_r⁻¹(e_θ)·R_jᵀR_i` (tested
//!   against finite differences).
//! - Robust kernel: dynamic covariance scaling (Agarwal, Tipaldi, Spinello,
//!   Stachniss & Burgard, ICRA 2013), the closed form of switchable
//!   constraints: a loop edge with `χ² = eᵀΛe` is weighted by `s²` with
//!   `s = min(1, 2Φ/(Φ + χ²))`, recomputed at every iteration. Its cost
//!   `s²χ² + Φ(1 − s)²` equals `χ²` up to `Φ` and stays at `Φ` beyond: an edge
//!   that the rest of the graph contradicts cannot pull harder than that.
//! - Start: the chordal initialisation of [`initialize`] (rotations, then
//!   translations, each a linear solve), so that a drifted odometry does not
//!   cost a dozen iterations of slow, nonlinear progress.
//! - Iterations: the kernel weights of a stage of graduated non-convexity
//!   are held while Levenberg–Marquardt lowers the weighted cost; a stage
//!   whose weights are those of the stage before is skipped.
//! - Stations that no edge links to the fixed one (a frame whose registration
//!   failed) are not unknowns; the caller carries them along.

use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use super::graph::{edge_error, Component, PoseGraph, StructureError};
use super::initialize;
use super::sparse::{BlockSystem, SolveError};
use crate::geometry::se3::{renormalized, skew};
use crate::geometry::Pose;

/// The robust kernel of loop edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobustKernel {
    /// Plain least squares: every loop edge counts fully.
    None,
    /// Dynamic covariance scaling (switchable constraints in closed form).
    Dcs,
}

/// Where the optimisation starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Initialization {
    /// The stations as they are (the chained odometry).
    Odometry,
    /// Rotations, then translations, by linear least squares over every
    /// edge ([`initialize::chordal`]).
    Chordal,
}

/// Pose-graph settings (`[adjust.pose_graph]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseGraphConfig {
    pub initialization: Initialization,
    pub max_iterations: usize,
    /// Stop when an iteration lowers the cost by less than this fraction.
    pub relative_tolerance: f64,
    pub robust_kernel: RobustKernel,
    /// Φ of the kernel, in units of χ² (squared Mahalanobis distance).
    pub dcs_phi: f64,
    /// Graduated non-convexity: Φ starts above every loop edge's χ² and is
    /// divided by this each time the solution settles (≤ 1: start at `dcs_phi`).
    pub gnc_factor: f64,
    /// A loop edge whose final kernel weight `s` is below this is reported
    /// as rejected (it no longer shapes the solution).
    pub reject_below_scale: f64,
}

impl Default for PoseGraphConfig {
    fn default() -> Self {
        Self {
            initialization: Initialization::Chordal,
            max_iterations: 100,
            relative_tolerance: 1e-6,
            robust_kernel: RobustKernel::Dcs,
            dcs_phi: 10.0,
            gnc_factor: 10.0,
            reject_below_scale: 0.5,
        }
    }
}

impl PoseGraphConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.max_iterations == 0 || self.max_iterations > 10_000 {
            return Err(format!(
                "adjust.pose_graph.max_iterations = {} must be 1..=10000",
                self.max_iterations
            ));
        }
        if !(self.relative_tolerance > 0.0 && self.relative_tolerance < 1.0) {
            return Err(format!(
                "adjust.pose_graph.relative_tolerance = {} must be in (0, 1)",
                self.relative_tolerance
            ));
        }
        if !(self.dcs_phi > 0.0 && self.dcs_phi.is_finite()) {
            return Err(format!(
                "adjust.pose_graph.dcs_phi = {} must be positive",
                self.dcs_phi
            ));
        }
        if !(self.gnc_factor.is_finite() && self.gnc_factor >= 0.0) {
            return Err(format!(
                "adjust.pose_graph.gnc_factor = {} must be zero or positive",
                self.gnc_factor
            ));
        }
        if !(0.0..=1.0).contains(&self.reject_below_scale) {
            return Err(format!(
                "adjust.pose_graph.reject_below_scale = {} must be in [0, 1]",
                self.reject_below_scale
            ));
        }
        Ok(())
    }
}

/// Why the optimisation could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OptimizeError {
    #[error(transparent)]
    Structure(#[from] StructureError),
    #[error(transparent)]
    Solve(#[from] SolveError),
}

/// What the optimisation did.
#[derive(Debug, Clone, Serialize)]
pub struct OptimizeResult {
    pub iterations: usize,
    /// Sparse Cholesky factorisations (an iteration whose first step raises
    /// the cost factorises again with more damping).
    pub factorizations: usize,
    pub converged: bool,
    /// Robust cost `Σ ρ(χ²)` before and after.
    pub initial_cost: f64,
    pub final_cost: f64,
    /// Stations optimised (those linked to the fixed one).
    pub optimised_vertices: usize,
    /// Per edge, in the graph's order: χ² at the solution and the kernel's
    /// weight `s` (1 for edges without a kernel); `None` for edges outside
    /// the optimised component.
    pub edge_chi2: Vec<Option<f64>>,
    pub edge_scale: Vec<Option<f64>>,
}

/// `J_r⁻¹(φ)`, the inverse right Jacobian of SO(3).
fn right_jacobian_inverse(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = skew(phi);
    if theta < 1e-6 {
        return Matrix3::identity() + k * 0.5 + k * k / 12.0;
    }
    let c = 1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
    Matrix3::identity() + k * 0.5 + k * k * c
}

/// The Jacobians of the error `e` of edge `z` at `ti`, `tj` with respect to
/// `(δt, δθ)` of both stations.
fn jacobians(e: &Vector6<f64>, z: &Pose, ti: &Pose, tj: &Pose) -> (Matrix6<f64>, Matrix6<f64>) {
    let rz_t = z.rotation.to_rotation_matrix().into_inner().transpose();
    let ri = ti.rotation.to_rotation_matrix().into_inner();
    let rj = tj.rotation.to_rotation_matrix().into_inner();
    let d = ri.transpose() * (tj.translation.vector - ti.translation.vector);
    let jr_inv = right_jacobian_inverse(&Vector3::new(e[3], e[4], e[5]));
    let mut a = Matrix6::zeros();
    let mut b = Matrix6::zeros();
    let rzri = rz_t * ri.transpose();
    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rzri));
    a.fixed_view_mut::<3, 3>(0, 3).copy_from(&(rz_t * skew(&d)));
    a.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(-jr_inv * rj.transpose() * ri));
    b.fixed_view_mut::<3, 3>(0, 0).copy_from(&rzri);
    b.fixed_view_mut::<3, 3>(3, 3).copy_from(&jr_inv);
    (a, b)
}

/// Adds edge `e` (its ends' positions `(a, b)` and their unknowns, its
/// error `r` at `poses`) to the normal equations, its information scaled by
/// `weight`.
pub(crate) fn add_edge(
    system: &mut BlockSystem<6>,
    e: &super::graph::Edge,
    ((a, b), unknown): ((usize, usize), &[Option<usize>]),
    (poses, r): (&[Pose], &Vector6<f64>),
    weight: f64,
) {
    let (ja, jb) = jacobians(r, &e.from_from_to, &poses[a], &poses[b]);
    let info = e.information * weight;
    let (wa, wb) = (ja.transpose() * info, jb.transpose() * info);
    if let Some(ua) = unknown[a] {
        system.add_diagonal(ua, &(wa * ja));
        system.add_rhs(ua, &(-(wa * r)));
    }
    if let Some(ub) = unknown[b] {
        system.add_diagonal(ub, &(wb * jb));
        system.add_rhs(ub, &(-(wb * r)));
    }
    if let (Some(ua), Some(ub)) = (unknown[a], unknown[b]) {
        system.add_off_diagonal(ua, ub, &(wa * jb));
    }
}

/// Kernel weight `s` and robust cost of an edge with `chi2`.
fn kernel(chi2: f64, robust: bool, phi: f64) -> (f64, f64) {
    if !robust {
        return (1.0, chi2);
    }
    let s = (2.0 * phi / (phi + chi2)).min(1.0);
    (s, s * s * chi2 + phi * (1.0 - s) * (1.0 - s))
}

pub(crate) fn retract(pose: &Pose, delta: &Vector6<f64>) -> Pose {
    let mut p = *pose;
    p.translation.vector += Vector3::new(delta[0], delta[1], delta[2]);
    p.rotation *= UnitQuaternion::from_scaled_axis(Vector3::new(delta[3], delta[4], delta[5]));
    renormalized(&p)
}

/// Optimises the stations of `graph` linked to vertex `fixed`, which stays
/// where it is, in place. Loop edges (`EdgeKind::is_loop`) get the robust kernel.
pub fn optimize(
    graph: &mut PoseGraph,
    fixed: usize,
    config: &PoseGraphConfig,
) -> Result<OptimizeResult, OptimizeError> {
    let component = graph.component(fixed)?;
    let Component {
        ends,
        unknown,
        unknowns: n,
        active,
        ..
    } = &component;
    let n = *n;
    let mut result = OptimizeResult {
        iterations: 0,
        factorizations: 0,
        converged: true,
        initial_cost: 0.0,
        final_cost: 0.0,
        optimised_vertices: n,
        edge_chi2: vec![None; graph.edges.len()],
        edge_scale: vec![None; graph.edges.len()],
    };
    let phi = config.dcs_phi;
    let robust: Vec<bool> = active
        .iter()
        .map(|&k| config.robust_kernel == RobustKernel::Dcs && graph.edges[k].kind.is_loop())
        .collect();
    // Each active edge's error and χ² at `poses`: computed once per set of
    // stations, then shared by the cost, the kernel weights and the
    // linearisation.
    let errors_at = |poses: &[Pose]| -> Vec<(Vector6<f64>, f64)> {
        active
            .iter()
            .map(|&k| {
                let e = &graph.edges[k];
                let (a, b) = ends[k];
                let r = edge_error(&e.from_from_to, &poses[a], &poses[b]);
                (r, (r.transpose() * e.information * r)[(0, 0)])
            })
            .collect()
    };
    let robust_cost = |errors: &[(Vector6<f64>, f64)]| -> f64 {
        errors
            .iter()
            .zip(&robust)
            .map(|(&(_, chi2), &r)| kernel(chi2, r, phi).1)
            .sum()
    };
    // Iteratively reweighted: each iteration fixes the kernel weights s² at
    // the current stations and takes a Levenberg–Marquardt step on that
    // weighted least-squares problem. (Judging steps by the robust cost
    // itself would stall: it is flat for an edge beyond Φ, and a correct loop
    // edge starts there when the odometry has drifted far.)
    let weights_of = |errors: &[(Vector6<f64>, f64)], phi: f64| -> Vec<f64> {
        errors
            .iter()
            .zip(&robust)
            .map(|(&(_, chi2), &r)| kernel(chi2, r, phi).0.powi(2))
            .collect()
    };
    let weighted_cost = |errors: &[(Vector6<f64>, f64)], weights: &[f64]| -> f64 {
        errors
            .iter()
            .zip(weights)
            .map(|((_, chi2), w)| w * chi2)
            .sum()
    };
    let same_weights = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-4);
    let mut poses: Vec<Pose> = graph.vertices.iter().map(|v| v.world_from_camera).collect();
    let mut errors = errors_at(&poses);
    result.initial_cost = robust_cost(&errors);
    if n > 0 {
        if config.initialization == Initialization::Chordal {
            initialize::chordal(graph, &component, &mut poses)?;
            errors = errors_at(&poses);
        }
        let links = active.iter().filter_map(|&k| {
            let (a, b) = ends[k];
            Some((unknown[a]?, unknown[b]?))
        });
        let mut system = BlockSystem::<6>::new(n, links)?;
        // Marquardt's damping λ·diag(N), started near Gauss–Newton. On a long
        // chain the smoothest modes — the drift a loop edge corrects — have
        // eigenvalues ~1/n² of the diagonal: a λ even of 1e-4 holds them back
        // for a dozen iterations (10,000 stations: 11 iterations from the
        // chordal start at λ₀ = 1e-4 and ÷3, 3 at λ₀ = 1e-8 and ÷10).
        let mut lambda = 1e-8;
        // Graduated non-convexity: start with Φ above every loop edge's χ²
        // (plain least squares, convex in the loop edges) and lower it by
        // `gnc_factor` each time the solution settles, down to `dcs_phi`. A
        // correct loop edge far from a drifted odometry then pulls the graph
        // closed before the kernel judges it; started at `dcs_phi`, the
        // kernel would switch it off on sight.
        let largest = errors
            .iter()
            .zip(&robust)
            .filter(|(_, &r)| r)
            .map(|(&(_, chi2), _)| chi2)
            .fold(0.0, f64::max);
        let mut stage_phi = if config.gnc_factor > 1.0 {
            largest.max(phi)
        } else {
            phi
        };
        let mut weights = weights_of(&errors, stage_phi);
        result.converged = false;
        'iterations: for iteration in 1..=config.max_iterations {
            result.iterations = iteration;
            let cost = weighted_cost(&errors, &weights);
            system.clear();
            for ((&k, &w), (r, _)) in active.iter().zip(&weights).zip(&errors) {
                add_edge(
                    &mut system,
                    &graph.edges[k],
                    (ends[k], unknown),
                    (&poses, r),
                    w,
                );
            }
            // Try steps, raising the damping until one lowers the cost.
            let mut step = None;
            for _ in 0..16 {
                result.factorizations += 1;
                let delta = match system.solve_damped(lambda, 1e-12) {
                    Ok(d) => d,
                    Err(SolveError::NotPositiveDefinite) => {
                        lambda *= 10.0;
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                };
                let trial: Vec<Pose> = poses
                    .iter()
                    .enumerate()
                    .map(|(k, p)| match unknown[k] {
                        Some(u) => retract(p, &delta[u]),
                        None => *p,
                    })
                    .collect();
                let trial_errors = errors_at(&trial);
                let trial_cost = weighted_cost(&trial_errors, &weights);
                if trial_cost <= cost {
                    let size = delta.iter().map(nalgebra::Matrix::amax).fold(0.0, f64::max);
                    step = Some((trial, trial_errors, cost - trial_cost, size));
                    lambda = (lambda / 10.0).max(1e-12);
                    break;
                }
                lambda *= 10.0;
            }
            // No step lowers the cost: at a minimum to working precision.
            let (decrease, size) = match step {
                Some((trial, trial_errors, decrease, size)) => {
                    poses = trial;
                    errors = trial_errors;
                    (decrease, size)
                }
                None => (0.0, 0.0),
            };
            let new_weights = weights_of(&errors, stage_phi);
            let settled = same_weights(&weights, &new_weights);
            weights = new_weights;
            // Stages before the last only need to bring the graph near their
            // optimum for the next Φ to judge the edges: 1e-3 of the cost.
            let strict = decrease <= config.relative_tolerance * cost.max(f64::MIN_POSITIVE);
            let small =
                strict || (stage_phi > phi && decrease <= 1e-3 * cost.max(f64::MIN_POSITIVE));
            let at_minimum = size < 1e-12;
            if (small && settled) || at_minimum {
                // Lower Φ; a stage whose weights are those of the one before
                // is the same problem, already solved: go on to the next.
                loop {
                    if stage_phi <= phi {
                        if (strict && settled) || at_minimum {
                            result.converged = true;
                            break 'iterations;
                        }
                        break;
                    }
                    stage_phi = (stage_phi / config.gnc_factor).max(phi);
                    let lowered = weights_of(&errors, stage_phi);
                    let unchanged = same_weights(&weights, &lowered);
                    weights = lowered;
                    if !unchanged {
                        break;
                    }
                }
            }
        }
    }
    result.final_cost = robust_cost(&errors);
    for ((&k, &(_, chi2)), &r) in active.iter().zip(&errors).zip(&robust) {
        result.edge_chi2[k] = Some(chi2);
        result.edge_scale[k] = Some(kernel(chi2, r, phi).0);
    }
    for (v, p) in graph.vertices.iter_mut().zip(poses) {
        v.world_from_camera = p;
    }
    Ok(result)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::adjust::graph::{Edge, EdgeKind, Vertex};
    use crate::geometry::se3::pose_from_params;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    #[test]
    fn jacobians_match_finite_differences() {
        let z = pose_from_params(&[0.1, -0.2, 0.3, 0.5, -0.1, 0.2]);
        let ti = pose_from_params(&[0.4, 0.1, -0.7, 1.0, 2.0, -0.5]);
        let tj = ti * z * pose_from_params(&[0.02, -0.03, 0.01, 0.01, 0.02, -0.03]);
        let e0 = edge_error(&z, &ti, &tj);
        let (a, b) = jacobians(&e0, &z, &ti, &tj);
        let h = 1e-7;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let da = (edge_error(&z, &retract(&ti, &d), &tj) - e0) / h;
            let db = (edge_error(&z, &ti, &retract(&tj, &d)) - e0) / h;
            for r in 0..6 {
                assert!(
                    (da[r] - a[(r, k)]).abs() < 1e-5,
                    "∂e/∂i col {k}: {da} vs {a}"
                );
                assert!(
                    (db[r] - b[(r, k)]).abs() < 1e-5,
                    "∂e/∂j col {k}: {db} vs {b}"
                );
            }
        }
    }

    /// A ring walk with noisy odometry and one loop edge from the last station to the first.
    pub(crate) fn ring(n: usize, seed: u64) -> (PoseGraph, Vec<Pose>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let truth: Vec<Pose> = (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                pose_from_params(&[
                    0.0,
                    0.0,
                    a,
                    2.0 * a.cos(),
                    2.0 * a.sin(),
                    0.1 * (3.0 * a).sin(),
                ])
            })
            .collect();
        let noise = Normal::new(0.0, 1.0).unwrap();
        let (st, sr) = (0.01, 0.01);
        let mut info = Matrix6::zeros();
        for k in 0..3 {
            info[(k, k)] = 1.0 / (st * st);
            info[(k + 3, k + 3)] = 1.0 / (sr * sr);
        }
        let mut edges = Vec::new();
        let mut measure = |a: usize, b: usize, kind| {
            let mut p = [0.0; 6];
            for (k, v) in p.iter_mut().enumerate() {
                *v = noise.sample(&mut rng) * if k < 3 { sr } else { st };
            }
            edges.push(Edge {
                from: a,
                to: b,
                from_from_to: truth[a].inverse() * truth[b] * pose_from_params(&p),
                information: info,
                kind,
            });
        };
        for k in 1..n {
            measure(k - 1, k, EdgeKind::Odometry);
        }
        measure(n - 1, 0, EdgeKind::Loop);
        // Odometry chained from the first station.
        let graph = PoseGraph::chained(truth[0], edges, |k| k as f64);
        (graph, truth)
    }

    pub(crate) fn position_rmse(graph: &PoseGraph, truth: &[Pose]) -> f64 {
        let s: f64 = graph
            .vertices
            .iter()
            .zip(truth)
            .map(|(v, t)| {
                (v.world_from_camera.translation.vector - t.translation.vector).norm_squared()
            })
            .sum();
        (s / truth.len() as f64).sqrt()
    }

    #[test]
    fn loop_edge_pulls_the_ring_closed_and_the_kernel_keeps_it() {
        let (mut graph, truth) = ring(100, 7);
        let before = position_rmse(&graph, &truth);
        let r = optimize(&mut graph, 0, &PoseGraphConfig::default()).unwrap();
        let after = position_rmse(&graph, &truth);
        assert!(r.converged && r.final_cost < r.initial_cost, "{r:?}");
        // One closure halves a random walk's error (a Brownian bridge keeps
        // the noise between the closures): measured 0.24 → 0.13 m here.
        assert!(after < before / 1.5, "{before} → {after}");
        assert_eq!(graph.vertices[0].world_from_camera, truth[0]);
        // The loop edge is consistent: the kernel ends at full weight and the
        // result is plain least squares'.
        assert_eq!(r.edge_scale.last().unwrap().unwrap(), 1.0);
        let (mut plain, _) = ring(100, 7);
        let config = PoseGraphConfig {
            robust_kernel: RobustKernel::None,
            ..PoseGraphConfig::default()
        };
        optimize(&mut plain, 0, &config).unwrap();
        assert!((position_rmse(&plain, &truth) - after).abs() < 1e-6);
    }

    #[test]
    fn a_wrong_loop_edge_is_switched_off() {
        let (clean, truth) = ring(100, 11);
        let mut good = clean.clone();
        optimize(&mut good, 0, &PoseGraphConfig::default()).unwrap();
        let reference = position_rmse(&good, &truth);
        let mut bad = clean.clone();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        bad.edges.push(Edge {
            from: 20,
            to: 70,
            from_from_to: pose_from_params(&[0.0, 0.0, rng.random_range(2.0..3.0), 0.5, -0.3, 0.0]),
            information: clean.edges[0].information,
            kind: EdgeKind::Loop,
        });
        let mut plain = bad.clone();
        let r = optimize(&mut bad, 0, &PoseGraphConfig::default()).unwrap();
        let with_wrong = position_rmse(&bad, &truth);
        assert!(
            r.edge_scale.last().unwrap().unwrap() < 0.1,
            "{:?}",
            r.edge_scale.last()
        );
        // The bar: one wrong loop edge raises the error by at most 10 %.
        assert!(with_wrong < reference * 1.1, "{reference} → {with_wrong}");
        // Plain least squares lets it bend the map.
        let config = PoseGraphConfig {
            robust_kernel: RobustKernel::None,
            ..PoseGraphConfig::default()
        };
        optimize(&mut plain, 0, &config).unwrap();
        assert!(position_rmse(&plain, &truth) > 3.0 * reference);
    }

    #[test]
    fn stations_without_edges_stay_put() {
        let (mut graph, _) = ring(10, 1);
        let lonely = Pose::translation(5.0, 5.0, 5.0);
        graph.vertices.push(Vertex {
            id: 99,
            timestamp: 99.0,
            world_from_camera: lonely,
        });
        let r = optimize(&mut graph, 0, &PoseGraphConfig::default()).unwrap();
        assert_eq!(r.optimised_vertices, 9);
        assert_eq!(graph.vertices.last().unwrap().world_from_camera, lonely);
        assert!(matches!(
            optimize(&mut graph, 1234, &PoseGraphConfig::default()),
            Err(OptimizeError::Structure(StructureError::NoSuchVertex(1234)))
        ));
    }
}
