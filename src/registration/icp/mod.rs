//! ICP refinement (§2.2.2): the reference cloud's cell centroids (eq. 29,
//! [`super::cells`]) against their correspondents in the search cloud, found
//! with a k-d tree (§2.2.2.2), solved at every iteration by rigid-body least
//! squares, with the paper's adaptive distance threshold, angular criterion
//! and RMSE-change stopping rule.
//!
//! What the paper leaves open, and what we chose (each measured on the
//! synthetic walk with exact and with Kinect-quantised depth, and on real
//! Kinect data; see the closing notes of issue #2):
//!
//! - **Direction.** The reference is frame p−1, the search cloud frame p; the
//!   estimate is `ref_from_search` (eq. 15's R, T map search points onto
//!   reference points). Centroids are moved into the search frame with the
//!   current estimate's inverse and looked up in a tree built once per frame.
//! - **Correspondent.** The nearest search point (`correspondent_neighbours =
//!   1`, the paper) or the mean of the k nearest (default 8): a 10 cm
//!   centroid paired with one pixel pairs an average with a single noisy
//!   sample on the pixel grid; the mean of the neighbourhood halves the RMSE.
//!   Pairs whose neighbourhood touches the border of what the search view
//!   saw (image border, holes, depth discontinuities) are dropped
//!   (`reject_edges`): there the neighbourhood is one-sided, and since the
//!   border is fixed to the camera it pulls the estimate towards no motion.
//! - **Metric.** `point_to_point` is eq. 15: the closed-form least-squares
//!   rotation and translation (Horn/Kabsch) of the pairs. On point-to-point
//!   pairs the tangential component of each residual comes from where the
//!   pixels happen to fall, which is fixed to the camera; where the geometry
//!   constrains a direction only weakly (a wall with a cabinet seen
//!   face-on), that component dominates and the motion along it is
//!   underestimated. `point_to_plane` (the paper's recommendation for future
//!   work, §3) measures each residual along the normal of the reference
//!   cell's fitted plane instead and solves the linearised least squares
//!   (Chen & Medioni 1992) by Gauss–Newton; the default, because it is the
//!   more accurate on every sequence we measured (synthetic walk, 5 seeds:
//!   2–9 mm ATE against 13–58 mm; 7-Scenes redkitchen 9.5 against 9.7 mm;
//!   SUN3D office 11.6 against 17.9 mm). Two safeguards go with it: Cauchy
//!   weights on the normal residuals (`robust_scale`), so that the few
//!   pairs on surfaces that changed or were mismatched do not steer the
//!   solution, and degeneracy handling (`degeneracy_ratio`): directions of
//!   motion the geometry hardly observes (sliding along a wall seen
//!   face-on) keep the motion prediction instead of taking noise for a step.
//!   Reference cells whose points are not flat ([`super::cells`]) are left
//!   out, as their normals mean nothing.
//! - **Adaptive distance criterion.** The paper takes the last iteration's
//!   RMSE between reference and search (RMSE_MP) as the new threshold. Used
//!   literally, a threshold equal to the RMS of the pairs it admitted shrinks
//!   every iteration (the RMS of a sample truncated at T is below T) and
//!   collapses onto the nearest few pairs. We keep the idea with threshold =
//!   `rmse_threshold_factor × RMSE_MP` (3: the 3σ rule), never below
//!   `min_distance_threshold_m`; the first iteration uses
//!   `initial_distance_threshold_m`.
//! - **Angular criterion.** The paper rejects a pair whose joining line makes
//!   too large an angle with the sensor's X axis, the direction of the
//!   hand-held motion in its experiments (and, in the coarse step, with the
//!   line joining the perspective centres). We generalise the reference
//!   direction to the mean residual vector of all candidate pairs, i.e. the
//!   current misalignment, and reject pairs whose residual points more than
//!   `max_angle_deg` (45°) away from it. The test only applies while the
//!   misalignment is coherent (mean residual longer than half the RMS
//!   residual) and only to residuals longer than the distance floor: once the
//!   clouds are aligned the residuals are noise in every direction, and the
//!   test would then throw away good pairs at random.
//! - **Stopping.** When RMSE_MP changes by less than `rmse_change_threshold_m`
//!   (50 µm) between iterations (the paper's rule) and the update is below
//!   `step_tolerance_m` (0.2 mm) and `step_tolerance_deg` (0.01°), or after
//!   `max_iterations`. The step tolerances are a tenth of a Kinect frame
//!   pair's typical σ (1–3 mm, 0.1–0.2°): once the adaptive threshold has
//!   settled, the last iterations only trade correspondences near the
//!   threshold, moving the pose by tenths of a millimetre each. The earlier
//!   tolerances (50 µm, 50 µrad, an RMSE change of 10 µm) took ICP's mean
//!   iterations from 14 to 22 per frame on tum-fr1-rpy-10hz and from 6 to
//!   12 on 7-Scenes, and the odometry ATE was no better for it: 8.6 mm
//!   against 7.2 on 7-Scenes, 50 against 46 on rpy, 12.3 against 13.3 on
//!   SUN3D.
//!   Point-to-point ICP creeps along surfaces in ever smaller steps and would
//!   stop millimetres short, so with it the three tolerances are a fifth of
//!   these (the values before this rule: 10 µm, 40 µm, 0.002°);
//!   `accelerate` extrapolates updates that keep their direction (Besl &
//!   McKay 1992, §IV-C).
//! - **Covariance.** `σ̂₀² N⁻¹` of the final pairs in the parameters
//!   (ω, φ, κ, tx, ty, tz) of eq. 15: for point-to-point from [`wls::solve`];
//!   for point-to-plane from the normal-distance Jacobian, carried over to
//!   those parameters by the Jacobian of the parameterisation.
//!
//! The iteration is here; each iteration's correspondences (nearest
//! neighbours warm-started from the last, the distance and angle tests) are
//! in `neighbours.rs`, its least-squares step and the covariance in
//! `solve.rs`.

mod neighbours;
mod solve;

use self::neighbours::*;
use self::solve::*;

use nalgebra::{Matrix6, Point3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use super::cells::{Cell, Flatness};
use super::nn::{distance_sq, NearestNeighbour};
use super::wls::{self, RigidConfig, RigidError};
use crate::geometry::rigid::kabsch;
use crate::geometry::se3::{params_from_pose, renormalized, scale_motion, skew};
use crate::geometry::Pose;

/// The residual ICP minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// Eq. 15: Euclidean distance between paired points.
    PointToPoint,
    /// Distance along the reference cell's normal.
    PointToPlane,
}

/// ICP settings (`[registration.icp]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpConfig {
    /// Edge of the reference cloud's cubic cells (§2.2.2.1: 10 cm).
    pub cell_size_m: f64,
    /// Cells with fewer points give no centroid.
    pub min_points_per_cell: usize,
    /// Cells whose smallest principal spread exceeds this fraction of the
    /// middle one (not flat: edges, corners, curved surfaces) give no
    /// centroid, unless the sensor's noise explains the spread; 1 keeps every cell.
    pub max_cell_flatness: f64,
    /// Thickness within this many σ_Z (eq. 20) of the depth noise is flat.
    pub cell_noise_allowance: f64,
    /// Replace a cell that is not flat by its flat half-size cells.
    pub subdivide_cells: bool,
    pub metric: Metric,
    /// The correspondent of a centroid is the mean of this many nearest
    /// search points (1 = the nearest point).
    pub correspondent_neighbours: usize,
    /// Drop pairs whose correspondent involves a search point on the border
    /// of the search view (image border, hole, depth discontinuity).
    pub reject_edges: bool,
    pub max_iterations: usize,
    /// Distance threshold of the first iteration.
    pub initial_distance_threshold_m: f64,
    /// Threshold of later iterations = this × the last RMSE_MP.
    pub rmse_threshold_factor: f64,
    /// The threshold never goes below this.
    pub min_distance_threshold_m: f64,
    /// Stop when RMSE_MP changes by less than this between iterations ...
    pub rmse_change_threshold_m: f64,
    /// ... and the update moved the pose by less than this ...
    pub step_tolerance_m: f64,
    /// ... and turned it by less than this.
    pub step_tolerance_deg: f64,
    /// Apply the angular criterion.
    pub angular_test: bool,
    /// Largest angle between a pair's residual and the mean residual.
    pub max_angle_deg: f64,
    /// Extrapolate point-to-point updates that keep their direction.
    pub accelerate: bool,
    /// Point-to-plane: Cauchy robust weights with this scale, in robust
    /// standard deviations of the residuals (0: unweighted least squares).
    pub robust_scale: f64,
    /// Point-to-plane: directions of motion whose information is below this
    /// fraction of the best-observed direction's are left at the initial
    /// guess (0: never).
    pub degeneracy_ratio: f64,
    /// Fewer correspondences than this is a failure.
    pub min_correspondences: usize,
}

impl Default for IcpConfig {
    fn default() -> Self {
        Self {
            cell_size_m: 0.10,
            min_points_per_cell: 8,
            max_cell_flatness: 0.2,
            cell_noise_allowance: 1.0,
            subdivide_cells: true,
            metric: Metric::PointToPlane,
            correspondent_neighbours: 8,
            reject_edges: true,
            max_iterations: 60,
            initial_distance_threshold_m: 0.15,
            rmse_threshold_factor: 3.0,
            min_distance_threshold_m: 0.01,
            rmse_change_threshold_m: 5e-5,
            step_tolerance_m: 2e-4,
            step_tolerance_deg: 0.01,
            angular_test: true,
            max_angle_deg: 45.0,
            accelerate: true,
            robust_scale: 0.5,
            degeneracy_ratio: 0.01,
            min_correspondences: 50,
        }
    }
}

impl IcpConfig {
    /// The flatness test of the reference cells for a sensor whose depth
    /// noise is `noise_at_1m` × Z².
    pub fn flatness(&self, noise_at_1m: f64) -> Flatness {
        Flatness {
            max_ratio: self.max_cell_flatness,
            noise_allowance: self.cell_noise_allowance,
            noise_at_1m,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("cell_size_m", self.cell_size_m),
            (
                "initial_distance_threshold_m",
                self.initial_distance_threshold_m,
            ),
            ("rmse_threshold_factor", self.rmse_threshold_factor),
            ("min_distance_threshold_m", self.min_distance_threshold_m),
            ("rmse_change_threshold_m", self.rmse_change_threshold_m),
            ("step_tolerance_m", self.step_tolerance_m),
            ("step_tolerance_deg", self.step_tolerance_deg),
            ("max_cell_flatness", self.max_cell_flatness),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "registration.icp.{name} = {v} must be a positive number"
                ));
            }
        }
        if self.cell_size_m > 2.0 {
            return Err(format!("registration.icp.cell_size_m = {} is larger than a room's features (metres, not cm?)", self.cell_size_m));
        }
        if !(self.cell_noise_allowance >= 0.0 && self.cell_noise_allowance <= 10.0) {
            return Err(format!(
                "registration.icp.cell_noise_allowance = {} must be within 0..=10",
                self.cell_noise_allowance
            ));
        }
        if self.max_cell_flatness > 1.0 {
            return Err(format!(
                "registration.icp.max_cell_flatness = {} must be at most 1",
                self.max_cell_flatness
            ));
        }
        if !(self.robust_scale >= 0.0 && self.robust_scale <= 100.0) {
            return Err(format!(
                "registration.icp.robust_scale = {} must be within 0..=100",
                self.robust_scale
            ));
        }
        if !(0.0..1.0).contains(&self.degeneracy_ratio) {
            return Err(format!(
                "registration.icp.degeneracy_ratio = {} must be within 0..1",
                self.degeneracy_ratio
            ));
        }
        if self.max_iterations == 0 {
            return Err("registration.icp.max_iterations must be at least 1".into());
        }
        if self.correspondent_neighbours == 0 || self.correspondent_neighbours > 256 {
            return Err(format!(
                "registration.icp.correspondent_neighbours = {} must be 1..=256",
                self.correspondent_neighbours
            ));
        }
        if !(self.max_angle_deg > 0.0 && self.max_angle_deg <= 180.0) {
            return Err(format!(
                "registration.icp.max_angle_deg = {} must be in (0, 180]",
                self.max_angle_deg
            ));
        }
        if self.min_correspondences < 6 {
            return Err(format!(
                "registration.icp.min_correspondences = {} must be at least 6",
                self.min_correspondences
            ));
        }
        Ok(())
    }
}

/// What a successful ICP run found.
#[derive(Debug, Clone)]
pub struct IcpResult {
    pub ref_from_search: Pose,
    /// Covariance of (ω, φ, κ, tx, ty, tz), rad and m.
    pub covariance: Matrix6<f64>,
    pub stats: IcpStats,
    /// The final correspondences, to judge other poses by (see
    /// [`IcpResult::geometric_rms`]).
    pairs: Pairs,
    metric: Metric,
}

impl IcpResult {
    /// RMS residual of ICP's final correspondences under `ref_from_search`
    /// in ICP's own metric (distance to the reference cell's plane, or
    /// between the points), metres: how well another pose explains the
    /// geometry ICP fitted.
    pub fn geometric_rms(&self, ref_from_search: &Pose) -> f64 {
        match self.metric {
            Metric::PointToPoint => rms_distance(&self.pairs, ref_from_search),
            Metric::PointToPlane => {
                let p = &self.pairs;
                let sum: f64 = (0..p.len())
                    .map(|i| {
                        let tp = (ref_from_search * Point3::from(p.sources[i])).coords;
                        p.normals[i].dot(&(tp - p.targets[i])).powi(2)
                    })
                    .sum();
                (sum / p.len().max(1) as f64).sqrt()
            }
        }
    }
}

/// How an ICP run went, for the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IcpStats {
    pub iterations: usize,
    /// RMSE_MP of the final correspondences, metres.
    pub rmse_m: f64,
    pub correspondences: usize,
    /// Pairs the angular criterion removed in the last iteration.
    pub angular_rejections: usize,
    /// Iterations whose update was extrapolated.
    pub accelerations: usize,
    /// Directions of motion the last point-to-plane step left at the
    /// initial guess for lack of information.
    pub weak_directions: usize,
    /// True when the stopping rule ended the iterations (not `max_iterations`).
    pub converged: bool,
}

/// Why ICP gave up. In report.json it sits inside a frame's failure, whose
/// own tag is `reason` (`"icp"`): its tag is `icp_reason`, so that the
/// object does not hold the key twice.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize, Deserialize)]
#[serde(tag = "icp_reason", rename_all = "snake_case")]
pub enum IcpFailure {
    #[error("{found} reference centroids or search points, at least {needed} needed")]
    TooFewPoints { found: usize, needed: usize },
    #[error("iteration {iteration}: {found} correspondences within {threshold_m:.3} m, at least {needed} needed")]
    TooFewCorrespondences {
        iteration: usize,
        found: usize,
        needed: usize,
        threshold_m: f64,
    },
    #[error("the correspondences do not constrain all six parameters (condition {condition:.1e})")]
    Degenerate { condition: f64 },
}

/// The pairs of one iteration.
#[derive(Debug, Clone, Default)]
struct Pairs {
    /// Reference centroids (reference frame).
    targets: Vec<Vector3<f64>>,
    /// Their cells' normals (reference frame).
    normals: Vec<Vector3<f64>>,
    /// Correspondents (search frame).
    sources: Vec<Vector3<f64>>,
}

impl Pairs {
    fn clear(&mut self) {
        self.targets.clear();
        self.normals.clear();
        self.sources.clear();
    }

    fn len(&self) -> usize {
        self.targets.len()
    }

    fn retain(&mut self, keep: &[bool]) {
        for v in [&mut self.targets, &mut self.normals, &mut self.sources] {
            let mut flags = keep.iter();
            v.retain(|_| *flags.next().unwrap_or(&true));
        }
    }
}

#[inline]
fn to_f32(p: &Point3<f64>) -> [f32; 3] {
    [p.x as f32, p.y as f32, p.z as f32]
}

/// Keypoint pairs that a point-to-plane ICP also fits (`refinement =
/// "joint"`): `targets` in the reference frame, `sources` in the search
/// frame, relative weights per coordinate, and the variance factor of unit
/// weight they had at their own optimum.
pub struct KeypointPrior<'a> {
    pub targets: &'a [Vector3<f64>],
    pub sources: &'a [Vector3<f64>],
    pub weights: &'a [Vector3<f64>],
    pub variance_factor: f64,
    /// Relative weight of the keypoint term (1: each observation by its own
    /// variance).
    pub strength: f64,
}

impl KeypointPrior<'_> {
    /// `Σ JᵀWJ` and `Σ JᵀWv` of the keypoint residuals `v = T·p − q` for a
    /// left perturbation of T, divided by the variance factor.
    fn normal_equations(&self, ref_from_search: &Pose) -> (Matrix6<f64>, Vector6<f64>) {
        let mut n = Matrix6::zeros();
        let mut g = Vector6::zeros();
        for ((q, p), w) in self.targets.iter().zip(self.sources).zip(self.weights) {
            let tp = (ref_from_search * Point3::from(*p)).coords;
            let v = tp - q;
            let k = skew(&tp);
            for axis in 0..3 {
                // Row of J for this coordinate: d v_axis / d(ω, t) = (−[tp]× row, e_axis).
                let j = Vector6::new(
                    -k[(axis, 0)],
                    -k[(axis, 1)],
                    -k[(axis, 2)],
                    f64::from(axis == 0),
                    f64::from(axis == 1),
                    f64::from(axis == 2),
                );
                n += j * j.transpose() * w[axis];
                g += j * (w[axis] * v[axis]);
            }
        }
        let s = self.variance_factor.max(1e-12);
        (n / s, g / s)
    }
}

/// The plane residuals' σ is taken as at least this when it weighs the
/// keypoints (a perfect fit must not silence them): below the Kinect's
/// depth noise at its nearest range.
const MIN_PLANE_SIGMA_M: f64 = 5e-4;

/// Registers the search cloud (through `search`) to the reference cells,
/// starting from `initial` (`ref_from_search`).
pub fn register(
    reference: &[Cell],
    search: &dyn NearestNeighbour,
    initial: &Pose,
    config: &IcpConfig,
) -> Result<IcpResult, IcpFailure> {
    register_with(reference, search, initial, config, None)
}

/// [`register`], with keypoint pairs fitted jointly in the point-to-plane
/// metric (Henry et al. 2012, RGB-D Mapping: one cost over sparse features
/// and dense geometry). Each term is weighted by its own variance: the
/// plane residuals' weighted mean square, re-estimated every iteration, and
/// the keypoints' variance factor.
pub fn register_with(
    reference: &[Cell],
    search: &dyn NearestNeighbour,
    initial: &Pose,
    config: &IcpConfig,
    prior: Option<&KeypointPrior>,
) -> Result<IcpResult, IcpFailure> {
    let needed = config.min_correspondences;
    if reference.len() < needed || search.len() < needed {
        return Err(IcpFailure::TooFewPoints {
            found: reference.len().min(search.len()),
            needed,
        });
    }
    let mut ref_from_search = renormalized(initial);
    let mut threshold = config.initial_distance_threshold_m;
    let mut previous_rmse = f64::INFINITY;
    let mut converged = false;
    let mut iterations = 0;
    let mut pairs = Pairs::default();
    let mut residuals: Vec<Vector3<f64>> = Vec::with_capacity(reference.len());
    let mut near = Vec::with_capacity(config.correspondent_neighbours + 1);
    let mut warm = WarmStart::new(reference.len(), config.correspondent_neighbours);
    let mut rmse = f64::INFINITY;
    let mut angular_rejections = 0;
    let mut accelerations = 0;
    let mut last_delta: Option<Vector6<f64>> = None;
    let mut weak_directions = 0;
    let cos_max = config.max_angle_deg.to_radians().cos();
    let tolerance = match config.metric {
        Metric::PointToPlane => 1.0,
        Metric::PointToPoint => POINT_TO_POINT_TOLERANCE,
    };
    let step_tolerance_m = tolerance * config.step_tolerance_m;
    let step_tolerance_rad = tolerance * config.step_tolerance_deg.to_radians();
    let rmse_tolerance_m = tolerance * config.rmse_change_threshold_m;
    for iteration in 1..=config.max_iterations {
        iterations = iteration;
        let search_from_ref = ref_from_search.inverse();
        pairs.clear();
        residuals.clear();
        let threshold_sq = threshold * threshold;
        for (c, cell) in reference.iter().enumerate() {
            let q_s = search_from_ref * Point3::from(cell.centroid);
            let Some(p) = correspondent(
                search,
                &to_f32(&q_s),
                config,
                threshold,
                &mut near,
                warm.cell(c),
            ) else {
                continue;
            };
            let r = p - q_s.coords;
            if r.norm_squared() <= threshold_sq {
                pairs.targets.push(cell.centroid);
                pairs.normals.push(cell.normal);
                pairs.sources.push(p);
                residuals.push(r);
            }
        }
        angular_rejections = angular_filter(&mut pairs, &residuals, cos_max, config);
        if pairs.len() < needed {
            return Err(IcpFailure::TooFewCorrespondences {
                iteration,
                found: pairs.len(),
                needed,
                threshold_m: threshold,
            });
        }
        let before = ref_from_search;
        ref_from_search = match config.metric {
            Metric::PointToPoint => kabsch(&pairs.targets, &pairs.sources, None),
            Metric::PointToPlane => {
                let (mut n, mut g, sum) =
                    plane_normal_equations(&pairs, &ref_from_search, config.robust_scale);
                let (mut geometry, _, _) =
                    if config.robust_scale > 0.0 && config.degeneracy_ratio > 0.0 {
                        plane_normal_equations(&pairs, &ref_from_search, 0.0)
                    } else {
                        (n, g, 0.0)
                    };
                if let Some(prior) = prior {
                    let plane_variance = (sum / (pairs.len().saturating_sub(6)).max(1) as f64)
                        .max(MIN_PLANE_SIGMA_M * MIN_PLANE_SIGMA_M);
                    let (nk, gk) = prior.normal_equations(&ref_from_search);
                    let scale = prior.strength * plane_variance;
                    n += nk * scale;
                    g += gk * scale;
                    geometry += nk * scale;
                }
                let (delta, weak) = constrained_step(
                    &n,
                    &g,
                    &geometry,
                    config.degeneracy_ratio,
                    lever_arm(&pairs),
                )
                .ok_or(IcpFailure::Degenerate {
                    condition: f64::INFINITY,
                })?;
                weak_directions = weak;
                renormalized(&(exp_twist(&delta) * ref_from_search))
            }
        };
        rmse = rms_distance(&pairs, &ref_from_search);
        let step = before.inverse() * ref_from_search;
        let small_step = step.translation.vector.norm() < step_tolerance_m
            && step.rotation.angle() < step_tolerance_rad;
        if (previous_rmse - rmse).abs() < rmse_tolerance_m && small_step {
            converged = true;
            break;
        }
        if config.accelerate && config.metric == Metric::PointToPoint {
            let delta = twist(&step);
            if let Some(last) = last_delta.filter(|_| rmse < previous_rmse) {
                let (a, b) = (delta.norm(), last.norm());
                let ratio = a / b;
                if a > 0.0
                    && b > 0.0
                    && delta.dot(&last) / (a * b) > ACCELERATION_COS
                    && ratio < 0.95
                {
                    // The updates form a geometric series: jump towards its limit.
                    let jump = (ratio / (1.0 - ratio)).min(MAX_ACCELERATION);
                    ref_from_search = renormalized(&(ref_from_search * scale_motion(&step, jump)));
                    accelerations += 1;
                }
            }
            last_delta = Some(delta);
        }
        previous_rmse = rmse;
        threshold = (config.rmse_threshold_factor * rmse).max(config.min_distance_threshold_m);
    }
    let covariance = match config.metric {
        Metric::PointToPoint => {
            let solution = wls::solve(
                &pairs.targets,
                &pairs.sources,
                None,
                &RigidConfig {
                    max_iterations: 1,
                    tolerance: 1e-12,
                },
            )
            .map_err(|e| match e {
                RigidError::Degenerate { condition } => IcpFailure::Degenerate { condition },
                RigidError::TooFewPairs { found } => IcpFailure::TooFewCorrespondences {
                    iteration: iterations,
                    found,
                    needed,
                    threshold_m: threshold,
                },
            })?;
            ref_from_search = solution.target_from_source;
            solution.covariance
        }
        Metric::PointToPlane => {
            plane_covariance(&pairs, &ref_from_search, config.robust_scale, prior)?
        }
    };
    Ok(IcpResult {
        ref_from_search,
        covariance,
        stats: IcpStats {
            iterations,
            rmse_m: rmse,
            correspondences: pairs.len(),
            angular_rejections,
            accelerations,
            weak_directions,
            converged,
        },
        pairs,
        metric: config.metric,
    })
}

/// RMSE_MP: the RMS Euclidean distance between the paired points.
fn rms_distance(pairs: &Pairs, ref_from_search: &Pose) -> f64 {
    let sum: f64 = pairs
        .targets
        .iter()
        .zip(&pairs.sources)
        .map(|(q, p)| ((ref_from_search * Point3::from(*p)).coords - q).norm_squared())
        .sum();
    (sum / pairs.len() as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::super::cells::cells;
    use super::super::nn::{BruteForce, KdIndex};
    use super::*;
    use crate::geometry::se3::pose_from_params;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Densely sampled surfaces of a room corner with a box, in camera frame:
    /// enough 3D structure to fix all six parameters.
    fn corner_scene(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vector3<f64>> {
        let mut pts = Vec::with_capacity(n);
        while pts.len() < n {
            let k = rng.random_range(0..5);
            let (a, b): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let p = match k {
                0 => Vector3::new(a * 1.5, b * 1.0, 3.0),
                1 => Vector3::new(-1.5, b * 1.0, 2.0 + a),
                2 => Vector3::new(a * 1.5, 1.0, 2.0 + b),
                3 => Vector3::new(0.3 + 0.2 * a, 0.2 * b, 2.2),
                _ => Vector3::new(0.5, 0.2 * b, 2.2 + 0.2 * (a + 1.0)),
            };
            pts.push(p);
        }
        pts
    }

    fn run_with(truth: Pose, noise_m: f64, seed: u64, cfg: &IcpConfig, n: usize) -> IcpResult {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let reference = corner_scene(&mut rng, n);
        // Search cloud: the same surfaces sampled afresh and seen from the moved camera.
        let noise = Normal::new(0.0, noise_m.max(1e-12)).unwrap();
        let search: Vec<[f32; 3]> = corner_scene(&mut rng, n)
            .into_iter()
            .map(|p| {
                let s = truth.inverse() * Point3::from(p);
                [
                    (s.x + noise.sample(&mut rng)) as f32,
                    (s.y + noise.sample(&mut rng)) as f32,
                    (s.z + noise.sample(&mut rng)) as f32,
                ]
            })
            .collect();
        let ref_f32: Vec<[f32; 3]> = reference
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let reference_cells = cells(&ref_f32, 0.1, 8, Flatness::ANY, false);
        register(
            &reference_cells,
            &KdIndex::new(search),
            &Pose::identity(),
            cfg,
        )
        .unwrap()
    }

    fn errors(est: &Pose, truth: &Pose) -> (f64, f64) {
        let d = est.inverse() * truth;
        (d.translation.vector.norm(), d.rotation.angle().to_degrees())
    }

    #[test]
    fn icp_recovers_5cm_shift_within_1mm() {
        let truth = pose_from_params(&[0.0, 0.0, 0.0, 0.05, -0.02, 0.03]);
        for metric in [Metric::PointToPlane, Metric::PointToPoint] {
            let cfg = IcpConfig {
                metric,
                ..IcpConfig::default()
            };
            let r = run_with(truth, 0.0, 11, &cfg, 240_000);
            let (t, a) = errors(&r.ref_from_search, &truth);
            // Noise-free surfaces resampled at ~8 mm spacing: well under a millimetre.
            assert!(t < 0.001 && a < 0.05, "{metric:?}: error {t} m, {a}°");
            assert!(r.stats.converged, "{metric:?}");
        }
    }

    #[test]
    fn icp_recovers_rotation_and_shift_with_kinect_noise_within_3mm_and_0_2deg() {
        // 3° about y and 4 cm: a fast hand-held frame step. σ = 6 mm is the
        // Kinect's depth noise at 2 m; the k = 8 correspondent means average it.
        let truth = pose_from_params(&[0.01, 3f64.to_radians(), -0.01, 0.04, 0.01, -0.02]);
        for metric in [Metric::PointToPlane, Metric::PointToPoint] {
            let cfg = IcpConfig {
                metric,
                ..IcpConfig::default()
            };
            let r = run_with(truth, 0.006, 12, &cfg, 60_000);
            let (t, a) = errors(&r.ref_from_search, &truth);
            assert!(t < 0.003 && a < 0.2, "{metric:?}: error {t} m, {a}°");
            // The covariance is a proper covariance and reports mm-level precision.
            let sd_tx = r.covariance[(3, 3)].sqrt();
            assert!(sd_tx > 0.0 && sd_tx < 0.002, "{metric:?}: σ_tx = {sd_tx}");
            assert!(r
                .covariance
                .symmetric_eigenvalues()
                .iter()
                .all(|e| *e > 0.0));
            // Its own pose explains its pairs best; 1 cm off along the
            // walls' normals explains them worse, by about that much.
            let own = r.geometric_rms(&r.ref_from_search);
            let off = pose_from_params(&[0.0, 0.0, 0.0, 0.01, 0.01, 0.01]) * r.ref_from_search;
            let shifted = r.geometric_rms(&off);
            assert!(own > 0.0 && own < 0.015, "{metric:?}: own {own}");
            assert!(
                shifted > own + 0.003 && shifted < 0.03,
                "{metric:?}: own {own}, shifted {shifted}"
            );
        }
    }

    #[test]
    fn too_few_points_is_a_typed_failure() {
        let few = vec![
            Cell {
                centroid: Vector3::new(0.0, 0.0, 1.0),
                normal: -Vector3::z(),
                points: 10
            };
            10
        ];
        let err = register(
            &few,
            &BruteForce {
                points: vec![[0.0, 0.0, 1.0]; 10],
            },
            &Pose::identity(),
            &IcpConfig::default(),
        )
        .unwrap_err();
        assert!(matches!(err, IcpFailure::TooFewPoints { .. }));
    }

    #[test]
    fn disjoint_clouds_fail_for_lack_of_correspondences() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let reference: Vec<Cell> = (0..500)
            .map(|_| Cell {
                centroid: Vector3::new(rng.random_range(0.0..1.0), rng.random_range(0.0..1.0), 2.0),
                normal: -Vector3::z(),
                points: 9,
            })
            .collect();
        let search: Vec<[f32; 3]> = (0..500)
            .map(|_| [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0), 5.0])
            .collect();
        let err = register(
            &reference,
            &KdIndex::new(search),
            &Pose::identity(),
            &IcpConfig::default(),
        )
        .unwrap_err();
        assert!(
            matches!(err, IcpFailure::TooFewCorrespondences { iteration: 1, .. }),
            "{err}"
        );
    }

    #[test]
    fn a_single_plane_is_degenerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let plane: Vec<[f32; 3]> = (0..20_000)
            .map(|_| {
                [
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    2.0,
                ]
            })
            .collect();
        let reference_cells = cells(&plane, 0.1, 8, Flatness::ANY, false);
        let err = register(
            &reference_cells,
            &KdIndex::new(plane),
            &Pose::identity(),
            &IcpConfig::default(),
        )
        .unwrap_err();
        assert!(matches!(err, IcpFailure::Degenerate { .. }), "{err}");
    }

    #[test]
    fn keypoints_fitted_jointly_fix_what_a_plane_cannot() {
        // A textured wall: the geometry fixes depth and tilt, only the
        // keypoints can fix the slide along it and the turn about its normal.
        let mut rng = ChaCha8Rng::seed_from_u64(16);
        let truth = pose_from_params(&[0.0, 0.0, 0.02, 0.04, -0.03, 0.01]);
        let wall = |rng: &mut ChaCha8Rng| {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                2.0,
            )
        };
        let reference: Vec<[f32; 3]> = (0..20_000)
            .map(|_| {
                let p = wall(&mut rng);
                [p.x as f32, p.y as f32, p.z as f32]
            })
            .collect();
        let noise = Normal::new(0.0, 0.001).unwrap();
        let search: Vec<[f32; 3]> = (0..20_000)
            .map(|_| {
                let s = truth.inverse() * Point3::from(wall(&mut rng));
                [
                    s.x as f32,
                    s.y as f32,
                    (s.z + noise.sample(&mut rng)) as f32,
                ]
            })
            .collect();
        let targets: Vec<Vector3<f64>> = (0..60).map(|_| wall(&mut rng)).collect();
        let sources: Vec<Vector3<f64>> = targets
            .iter()
            .map(|q| {
                (truth.inverse() * Point3::from(*q)).coords
                    + Vector3::from_fn(|_, _| noise.sample(&mut rng))
            })
            .collect();
        let weights = vec![Vector3::new(1.0, 1.0, 1.0); targets.len()];
        let prior = KeypointPrior {
            targets: &targets,
            sources: &sources,
            weights: &weights,
            variance_factor: 1e-6,
            strength: 1.0,
        };
        let reference_cells = cells(&reference, 0.1, 8, Flatness::ANY, false);
        let search = KdIndex::new(search);
        let config = IcpConfig::default();
        let alone = register(&reference_cells, &search, &Pose::identity(), &config);
        assert!(alone.is_err(), "a plane alone must not fix the slide");
        let joint = register_with(
            &reference_cells,
            &search,
            &Pose::identity(),
            &config,
            Some(&prior),
        )
        .expect("the keypoints fix the rest");
        let (t, a) = errors(&joint.ref_from_search, &truth);
        assert!(t < 0.002 && a < 0.1, "error {t} m, {a}°");
        // The slide along the wall is known to about σ / √n, not to the plane's precision.
        let sd_tx = joint.covariance[(3, 3)].sqrt();
        assert!(sd_tx > 1e-5 && sd_tx < 1e-3, "σ_tx = {sd_tx}");
    }

    /// An index that counts its k-nearest searches.
    struct Counting(KdIndex, std::cell::Cell<usize>);

    impl NearestNeighbour for Counting {
        fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
            self.0.nearest(q)
        }
        fn nearest_k(&self, q: &[f32; 3], k: usize) -> Vec<(usize, f32)> {
            self.0.nearest_k(q, k)
        }
        fn nearest_k_within(&self, q: &[f32; 3], k: usize, max_sq: f32) -> Vec<(usize, f32)> {
            self.1.set(self.1.get() + 1);
            self.0.nearest_k_within(q, k, max_sq)
        }
        fn point(&self, i: usize) -> [f32; 3] {
            self.0.point(i)
        }
        fn len(&self) -> usize {
            self.0.len()
        }
    }

    #[test]
    fn the_warm_start_finds_the_neighbours_of_a_fresh_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let points: Vec<[f32; 3]> = corner_scene(&mut rng, 20_000)
            .into_iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let index = Counting(KdIndex::new(points.clone()), std::cell::Cell::new(0));
        let config = IcpConfig::default();
        let (mut fresh, mut warmed) = (Vec::new(), Vec::new());
        let jitter = |rng: &mut ChaCha8Rng, s: f32| rng.random_range(-s..s);
        let (mut queries, mut searches) = (0, 0);
        for n in 0..500 {
            let mut warm = WarmStart::new(1, config.correspondent_neighbours);
            // A centroid near the surface, moved as ICP's iterations move
            // it: by centimetres, then millimetres, then tenths.
            let p = points[rng.random_range(0..points.len())];
            let mut q = [
                p[0] + jitter(&mut rng, 0.01),
                p[1] + jitter(&mut rng, 0.01),
                p[2] + jitter(&mut rng, 0.01),
            ];
            for (step, threshold) in [
                (0.02, 0.15),
                (0.005, 0.05),
                (0.002, 0.02),
                (0.0005, 0.01),
                (0.0002, 0.01),
                (0.0001, 0.01),
                (0.00005, 0.01),
            ] {
                for c in &mut q {
                    *c += jitter(&mut rng, step);
                }
                let before = index.1.get();
                let a = correspondent(&index, &q, &config, threshold, &mut warmed, warm.cell(0));
                searches += index.1.get() - before;
                queries += 1;
                let b = correspondent(&index, &q, &config, threshold, &mut fresh, None);
                assert_eq!(warmed, fresh, "centroid {n}, step {step}");
                assert_eq!(a, b);
            }
        }
        // The late, small steps often need no search (measured: 43 % of
        // all queries here with 8 extra kept, 20 % with none).
        assert!(
            searches * 3 < queries * 2,
            "{searches} searches for {queries} queries"
        );
    }

    #[test]
    fn brute_force_and_kd_tree_give_the_same_registration() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let truth = pose_from_params(&[0.0, 0.02, 0.01, 0.02, 0.0, 0.01]);
        let reference = corner_scene(&mut rng, 8_000);
        let search: Vec<[f32; 3]> = corner_scene(&mut rng, 8_000)
            .into_iter()
            .map(|p| {
                let s = truth.inverse() * Point3::from(p);
                [s.x as f32, s.y as f32, s.z as f32]
            })
            .collect();
        let ref_f32: Vec<[f32; 3]> = reference
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let reference_cells = cells(&ref_f32, 0.1, 3, Flatness::ANY, false);
        for metric in [Metric::PointToPlane, Metric::PointToPoint] {
            let cfg = IcpConfig {
                metric,
                ..IcpConfig::default()
            };
            let a = register(
                &reference_cells,
                &KdIndex::new(search.clone()),
                &Pose::identity(),
                &cfg,
            )
            .unwrap();
            let b = register(
                &reference_cells,
                &BruteForce {
                    points: search.clone(),
                },
                &Pose::identity(),
                &cfg,
            )
            .unwrap();
            assert_eq!(a.stats.iterations, b.stats.iterations);
            assert_eq!(a.stats.correspondences, b.stats.correspondences);
            let (t, r) = errors(&a.ref_from_search, &b.ref_from_search);
            assert!(t < 1e-9 && r < 1e-7);
        }
    }
}
