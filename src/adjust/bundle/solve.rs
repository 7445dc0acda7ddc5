//! The sparse bundle adjustment: stations and landmarks by
//! Levenberg–Marquardt, the landmarks eliminated by the Schur complement.
//!
//! - **Unknowns**: each station's `world_from_camera` of the component
//!   (perturbed as the pose graph's, `t ← t + δt`, `R ← R·Exp(δθ)`: the
//!   6-vector `(δt, δθ)`), the station held fixed excepted (the gauge: the
//!   first keyframe), and each landmark's world position `X`.
//! - **Observations**: keypoint `p` (its 3D point in its keyframe's depth
//!   camera) of landmark `X` from station `(R, t)`: `e = Rᵀ(X − t) − p`,
//!   with `∂e/∂δt = −Rᵀ`, `∂e/∂δθ = [Rᵀ(X − t)]×`, `∂e/∂X = Rᵀ`, weighted by
//!   the observation's information `W` (the inverse of its covariance) and
//!   a Huber kernel on `√(eᵀWe)`.
//! - **The pose graph's edges** stay in the problem with their information
//!   times the weight the pose graph's robust kernel ended with: they tie
//!   the frames between keyframes to them (so every frame keeps a pose,
//!   moved with its keyframes through its odometry), and hold a keyframe
//!   few landmarks see.
//! - **The normal equations** `[[U, V], [Vᵀ, L]]` (stations U, landmarks L,
//!   `L` block-diagonal 3 × 3) are reduced to the stations,
//!   `S = U − V L⁻¹ Vᵀ`, a block-sparse 6 × 6 system whose pattern is the
//!   pose graph's plus each pair of stations that see one landmark; it is
//!   factorised by faer's sparse Cholesky ([`crate::adjust::sparse`], AMD
//!   ordering, the symbolic factorisation made once), then each landmark's
//!   step follows from the stations' (`δX = L⁻¹(b_X − Vᵀ δ)`). The same
//!   solver the pose graph uses: faer is already the dependency, and the
//!   Schur complement keeps the factorised system the size of the stations,
//!   not the tens of thousands of landmark coordinates.
//! - **Iterations**: the Huber weights are held while a step lowers the
//!   weighted cost (iteratively reweighted least squares), with Marquardt's
//!   damping `λ·diag` on both blocks; the weights are then recomputed.

use nalgebra::{Matrix3, SMatrix, Vector3, Vector6};

use crate::adjust::graph::{edge_error, Component, PoseGraph};
use crate::adjust::optimize::{add_edge, retract};
use crate::adjust::sparse::{BlockSystem, SolveError};
use crate::geometry::se3::skew;
use crate::geometry::Pose;

/// One landmark seen from one station.
#[derive(Debug, Clone, Copy)]
pub struct Observation {
    /// Position of the station in the graph's vertices.
    pub station: usize,
    pub landmark: usize,
    /// The keypoint's 3D point in the station's camera, metres.
    pub point: Vector3<f64>,
    /// The inverse of its covariance.
    pub information: Matrix3<f64>,
}

/// What the solver is given: the graph (its edges), its component to
/// adjust, the final kernel weight of each edge, the observations (sorted
/// by landmark), and where the stations and landmarks start.
pub struct Problem<'a> {
    pub graph: &'a PoseGraph,
    pub component: &'a Component,
    /// Per edge of `graph`: the factor its information is scaled by.
    pub edge_weight: &'a [f64],
    pub observations: &'a [Observation],
    /// Where the stations (every vertex of the graph) and the landmarks start.
    pub poses: Vec<Pose>,
    pub landmarks: Vec<Vector3<f64>>,
    /// The Huber kernel's threshold on `√χ²` of an observation.
    pub huber: f64,
    pub max_iterations: usize,
    pub relative_tolerance: f64,
    /// The solver's working set may take at most this many bytes
    /// ([`SolveError::TooLarge`] beyond).
    pub max_bytes: usize,
}

/// The solution.
#[derive(Debug, Clone)]
pub struct Solution {
    /// Every vertex of the graph (those outside the component unchanged).
    pub poses: Vec<Pose>,
    pub landmarks: Vec<Vector3<f64>>,
    /// Robust cost, the edges' and the observations' together, before and after.
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: usize,
    pub converged: bool,
    /// Observations beyond the Huber threshold at the solution.
    pub downweighted: usize,
    /// The pose graph's edges' share of the cost, before and after: how
    /// far the landmarks pulled the stations from what the registrations say.
    pub initial_edge_cost: f64,
    pub final_edge_cost: f64,
    /// The solver's working set, bytes: the reduced system and its
    /// factor, and per observation and landmark what a step builds.
    pub memory_bytes: usize,
}

/// Huber weight (IRLS) and robust cost of an observation with `chi2`.
fn huber(chi2: f64, k: f64) -> (f64, f64) {
    let r = chi2.sqrt();
    if r <= k {
        (1.0, chi2)
    } else {
        (k / r, 2.0 * k * r - k * k)
    }
}

/// The observation's error and Jacobians with respect to the station's
/// `(δt, δθ)` and the landmark.
fn observation_terms(
    pose: &Pose,
    x: &Vector3<f64>,
    point: &Vector3<f64>,
) -> (Vector3<f64>, SMatrix<f64, 3, 6>, Matrix3<f64>) {
    let rt = pose.rotation.to_rotation_matrix().into_inner().transpose();
    let q = rt * (x - pose.translation.vector);
    let mut j = SMatrix::<f64, 3, 6>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rt));
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&skew(&q));
    (q - point, j, rt)
}

/// Each active edge of `component` (by its index in `graph.edges`) and its
/// χ² at `poses`, its information scaled by `weight`.
pub fn edge_chi2<'a>(
    graph: &'a PoseGraph,
    component: &'a Component,
    weight: &'a [f64],
    poses: &'a [Pose],
) -> impl Iterator<Item = (usize, f64)> + 'a {
    component.active.iter().map(move |&k| {
        let e = &graph.edges[k];
        let (a, b) = component.ends[k];
        let r = edge_error(&e.from_from_to, &poses[a], &poses[b]);
        (k, weight[k] * (r.transpose() * e.information * r)[(0, 0)])
    })
}

impl Observation {
    /// Its error `Rᵀ(X − t) − p` at `poses`, `landmarks`.
    pub fn error(&self, poses: &[Pose], landmarks: &[Vector3<f64>]) -> Vector3<f64> {
        observation_terms(&poses[self.station], &landmarks[self.landmark], &self.point).0
    }

    /// Its χ² at `poses`, `landmarks`.
    pub fn chi2(&self, poses: &[Pose], landmarks: &[Vector3<f64>]) -> f64 {
        let e = self.error(poses, landmarks);
        (e.transpose() * self.information * e)[(0, 0)]
    }
}

/// The squared Mahalanobis error of each edge (its weight applied) and of
/// each observation at `poses`, `landmarks`.
fn errors(
    problem: &Problem<'_>,
    poses: &[Pose],
    landmarks: &[Vector3<f64>],
) -> (Vec<f64>, Vec<f64>) {
    let edges = edge_chi2(problem.graph, problem.component, problem.edge_weight, poses)
        .map(|(_, c)| c)
        .collect();
    let observations = problem
        .observations
        .iter()
        .map(|o| o.chi2(poses, landmarks))
        .collect();
    (edges, observations)
}

/// `Σ edges + Σ weight·χ²` (weights held) and the robust cost.
fn costs(
    problem: &Problem<'_>,
    (edges, obs): &(Vec<f64>, Vec<f64>),
    weights: &[f64],
) -> (f64, f64) {
    let edges: f64 = edges.iter().sum();
    let weighted = edges + obs.iter().zip(weights).map(|(c, w)| c * w).sum::<f64>();
    let robust = edges + obs.iter().map(|&c| huber(c, problem.huber).1).sum::<f64>();
    (weighted, robust)
}

/// The landmarks' observations: `ranges[j]` is landmark `j`'s slice of
/// the (sorted) observations.
fn ranges(observations: &[Observation], landmarks: usize) -> Vec<std::ops::Range<usize>> {
    let mut out = vec![0..0; landmarks];
    let mut start = 0;
    while start < observations.len() {
        let j = observations[start].landmark;
        let end = start + observations[start..].partition_point(|o| o.landmark == j);
        out[j] = start..end;
        start = end;
    }
    out
}

/// Solves `problem` from its starting point.
pub fn solve(problem: &Problem<'_>) -> Result<Solution, SolveError> {
    let component = problem.component;
    let unknown = &component.unknown;
    let n = component.unknowns;
    debug_assert!(problem
        .observations
        .windows(2)
        .all(|w| w[0].landmark <= w[1].landmark));
    let by_landmark = ranges(problem.observations, problem.landmarks.len());
    let mut poses: Vec<Pose> = problem.poses.clone();
    let mut landmarks = problem.landmarks.clone();
    let mut errs = errors(problem, &poses, &landmarks);
    let weights_of =
        |obs: &[f64]| -> Vec<f64> { obs.iter().map(|&c| huber(c, problem.huber).0).collect() };
    let mut weights = weights_of(&errs.1);
    let initial_cost = costs(problem, &errs, &weights).1;
    let mut solution = Solution {
        poses: Vec::new(),
        landmarks: Vec::new(),
        initial_cost,
        final_cost: initial_cost,
        iterations: 0,
        converged: n == 0,
        downweighted: 0,
        initial_edge_cost: errs.0.iter().sum(),
        final_edge_cost: 0.0,
        memory_bytes: 0,
    };
    if n > 0 {
        // The pattern: the pose graph's links and every pair of stations
        // that see one landmark, each once; judged against `max_bytes` as
        // it grows (each is at least a 6 × 6 block of values), before
        // anything of the system's size is built.
        let too_large = |bytes: usize| SolveError::TooLarge {
            needed_mb: bytes as f64 / 1e6,
            limit_mb: problem.max_bytes as f64 / 1e6,
        };
        let fixed = step_bytes(problem);
        let block = 36 * std::mem::size_of::<f64>();
        let mut links: rustc_hash::FxHashSet<(usize, usize)> = component
            .active
            .iter()
            .filter_map(|&k| {
                let (a, b) = component.ends[k];
                let (a, b) = (unknown[a]?, unknown[b]?);
                (a != b).then_some((a.max(b), a.min(b)))
            })
            .collect();
        for r in &by_landmark {
            let seen: Vec<usize> = problem.observations[r.clone()]
                .iter()
                .filter_map(|o| unknown[o.station])
                .collect();
            for (i, &a) in seen.iter().enumerate() {
                links.extend(
                    seen[i + 1..]
                        .iter()
                        .filter(|&&b| b != a)
                        .map(|&b| (a.max(b), a.min(b))),
                );
            }
            let least = fixed + links.len() * block;
            if least > problem.max_bytes {
                return Err(too_large(least));
            }
        }
        let mut system = BlockSystem::<6>::new(n, links)?;
        solution.memory_bytes = system.heap_bytes() + step_bytes(problem);
        if solution.memory_bytes > problem.max_bytes {
            return Err(too_large(solution.memory_bytes));
        }
        let mut lambda = 1e-6;
        'iterations: for iteration in 1..=problem.max_iterations {
            solution.iterations = iteration;
            let cost = costs(problem, &errs, &weights).0;
            let mut step = None;
            for _ in 0..12 {
                let Some(trial) = try_step(
                    problem,
                    (&poses, &landmarks),
                    &weights,
                    &by_landmark,
                    &mut system,
                    lambda,
                )?
                else {
                    lambda *= 10.0;
                    continue;
                };
                let trial_errs = errors(problem, &trial.0, &trial.1);
                let trial_cost = costs(problem, &trial_errs, &weights).0;
                if trial_cost <= cost {
                    lambda = (lambda / 10.0).max(1e-12);
                    step = Some((trial, trial_errs, cost - trial_cost));
                    break;
                }
                lambda *= 10.0;
            }
            let Some(((p, l), e, decrease)) = step else {
                solution.converged = true;
                break 'iterations;
            };
            poses = p;
            landmarks = l;
            errs = e;
            // Converged when a step lowers the cost by less than the
            // tolerance: the Huber weights of observations near the
            // threshold may still flicker, by amounts that no longer move
            // the stations.
            weights = weights_of(&errs.1);
            if decrease <= problem.relative_tolerance * cost.max(f64::MIN_POSITIVE) {
                solution.converged = true;
                break;
            }
        }
    }
    solution.final_cost = costs(problem, &errs, &weights).1;
    solution.final_edge_cost = errs.0.iter().sum();
    solution.downweighted = errs.1.iter().filter(|&&c| c.sqrt() > problem.huber).count();
    solution.poses = poses;
    solution.landmarks = landmarks;
    Ok(solution)
}

/// What one step holds beside the reduced system ([`try_step`] and the
/// trial's errors): per observation its `V` block, error and weight; per
/// landmark its `L⁻¹`, right-hand side and trial position; per station its
/// trial pose and step.
fn step_bytes(problem: &Problem<'_>) -> usize {
    use std::mem::size_of;
    let observations = problem.observations.len()
        * (size_of::<Observation>() + size_of::<SMatrix<f64, 6, 3>>() + 3 * size_of::<f64>());
    let landmarks = problem.landmarks.len()
        * (size_of::<Matrix3<f64>>()
            + 3 * size_of::<Vector3<f64>>()
            + size_of::<std::ops::Range<usize>>());
    let stations = problem.poses.len()
        * (2 * size_of::<Pose>() + size_of::<Vector6<f64>>() + size_of::<f64>());
    observations + landmarks + stations
}

/// The stations and landmarks one damped step from `(poses, landmarks)`,
/// `None` when the damped system is not positive definite.
#[allow(clippy::type_complexity)]
fn try_step(
    problem: &Problem<'_>,
    (poses, landmarks): (&[Pose], &[Vector3<f64>]),
    weights: &[f64],
    by_landmark: &[std::ops::Range<usize>],
    system: &mut BlockSystem<6>,
    lambda: f64,
) -> Result<Option<(Vec<Pose>, Vec<Vector3<f64>>)>, SolveError> {
    let component = problem.component;
    let unknown = &component.unknown;
    system.clear();
    for &k in &component.active {
        let e = &problem.graph.edges[k];
        let (a, b) = component.ends[k];
        let r = edge_error(&e.from_from_to, &poses[a], &poses[b]);
        add_edge(
            system,
            e,
            ((a, b), unknown),
            (poses, &r),
            problem.edge_weight[k],
        );
    }
    // Per landmark: its block L (damped) inverted, its right-hand side, and
    // each observation's V block, kept for the back-substitution.
    let mut l_inverse: Vec<Matrix3<f64>> = Vec::with_capacity(landmarks.len());
    let mut l_rhs: Vec<Vector3<f64>> = Vec::with_capacity(landmarks.len());
    let mut v_blocks: Vec<SMatrix<f64, 6, 3>> = vec![SMatrix::zeros(); problem.observations.len()];
    for (j, r) in by_landmark.iter().enumerate() {
        let mut l = Matrix3::zeros();
        let mut b_x = Vector3::zeros();
        for (k, o) in problem.observations[r.clone()].iter().enumerate() {
            let (e, jp, jx) = observation_terms(&poses[o.station], &landmarks[j], &o.point);
            let w = o.information * weights[r.start + k];
            let jxw = jx.transpose() * w;
            l += jxw * jx;
            b_x -= jxw * e;
            if let Some(u) = unknown[o.station] {
                let jpw = jp.transpose() * w;
                system.add_diagonal(u, &(jpw * jp));
                system.add_rhs(u, &(-(jpw * e)));
                v_blocks[r.start + k] = jpw * jx;
            }
        }
        for d in 0..3 {
            l[(d, d)] += lambda * l[(d, d)] + 1e-12;
        }
        let Some(inverse) = l.try_inverse() else {
            return Ok(None);
        };
        // S = U − V L⁻¹ Vᵀ, b_S = b_U − V L⁻¹ b_X.
        let obs = &problem.observations[r.clone()];
        for (k1, o1) in obs.iter().enumerate() {
            let Some(u1) = unknown[o1.station] else {
                continue;
            };
            let vl = v_blocks[r.start + k1] * inverse;
            system.add_rhs(u1, &(-(vl * b_x)));
            for (k2, o2) in obs.iter().enumerate().skip(k1) {
                let Some(u2) = unknown[o2.station] else {
                    continue;
                };
                let block = -(vl * v_blocks[r.start + k2].transpose());
                if k1 == k2 {
                    system.add_diagonal(u1, &block);
                } else if u1 == u2 {
                    // Never from tracks (one keypoint per keyframe), but sound.
                    system.add_diagonal(u1, &(block + block.transpose()));
                } else {
                    system.add_off_diagonal(u1, u2, &block);
                }
            }
        }
        l_inverse.push(inverse);
        l_rhs.push(b_x);
    }
    let delta = match system.solve_damped(lambda, 1e-12) {
        Ok(d) => d,
        Err(SolveError::NotPositiveDefinite) => return Ok(None),
        Err(e) => return Err(e),
    };
    let step_of = |station: usize| -> Option<&Vector6<f64>> { unknown[station].map(|u| &delta[u]) };
    let trial_poses: Vec<Pose> = poses
        .iter()
        .enumerate()
        .map(|(k, p)| step_of(k).map_or(*p, |d| retract(p, d)))
        .collect();
    let trial_landmarks: Vec<Vector3<f64>> = by_landmark
        .iter()
        .enumerate()
        .map(|(j, r)| {
            let mut b = l_rhs[j];
            for (k, o) in problem.observations[r.clone()].iter().enumerate() {
                if let Some(d) = step_of(o.station) {
                    b -= v_blocks[r.start + k].transpose() * d;
                }
            }
            landmarks[j] + l_inverse[j] * b
        })
        .collect();
    Ok(Some((trial_poses, trial_landmarks)))
}
