//! Bundle adjustment over SIFT landmarks, after the pose graph and from its
//! solution (`[adjust] bundle`): the paper's error model (§2.2.1.6) weights
//! every 3D keypoint of every keyframe, not only each pair's relative pose.
//!
//! 1. **Landmarks** ([`tracks`]): the keypoints that loop closure's verified
//!    pairs matched, joined into tracks; a track holding two keypoints of
//!    one keyframe is dropped. Each landmark starts at the mean of its
//!    members' points at the pose graph's poses; a member farther from it
//!    than `max_member_distance_m` leaves the track, the mean is taken
//!    again, and a track with fewer than two members left is dropped.
//!    Before that, the guided search ([`guided`]) adds the keypoints of the
//!    keyframes the verified pairs left out: near the landmark at the pose
//!    graph's poses, near one of its members by descriptor, and not
//!    ambiguous (fr1/rpy: 3 887 members more, 12 012 → 15 893 observations).
//!    A keyframe whose landmarks are, for `redundant_share` of them,
//!    already seen by `redundant_observers` keyframes before it adds no
//!    observations (ORB-SLAM's keyframe culling rule): it keeps its pose
//!    graph edges and moves with the rest, so that a place revisited for
//!    hours does not tie every keyframe that ever saw it to every other
//!    (the reduced system would grow with the square of the visits).
//! 2. **Observations**: each member is its keypoint's 3D point in its
//!    keyframe's depth camera, with a 3 × 3 covariance by `weighting`:
//!    - `xyz`: the paper's model propagated whole. The point is
//!      `Z·(x̄/f, ȳ/f, 1)` with `σ_Z = |c2| σ_d′ Z²` (eq. 20) and the
//!      keypoint's image position known to `σ_px`, so
//!      `Σ = J diag(σ_Z², σ_px², σ_px²) Jᵀ`, `J = ∂(X, Y, Z)/∂(Z, x̄, ȳ)`:
//!      its diagonal is eqs. 27–28 (σ_X, σ_Y) and eq. 20 (σ_Z); its
//!      off-diagonal terms orient the ellipsoid along the ray, which is
//!      where the depth error goes.
//!    - `z`: eq. 21's weight for all three coordinates, `Σ = σ_Z² I`.
//!    - `none`: all alike, `Σ = s² I`, `s` the median σ_Z of the
//!      observations (so that the Huber threshold and the pose graph's
//!      edges meet the same scale as under the other two).
//! 3. **The adjustment** ([`solve`]): stations and landmarks, the gauge at
//!    the first keyframe, the pose graph's edges kept with the weights its
//!    kernel ended with (they carry the frames between keyframes), a Huber
//!    kernel on the observations, the Schur complement on the landmarks and
//!    faer's sparse Cholesky. Two rounds, the second without the
//!    observations the first shows to be outliers (χ² beyond
//!    `max_member_chi2`).
//! 4. **The two groups' scales** (variance component estimation, two
//!    steps): the edges' information is divided by their a-posteriori
//!    variance factor at the pose graph's solution (their χ² over its
//!    redundancy); the observations' covariances are multiplied by theirs,
//!    robustly (medians), under `xyz` for the depth and the keypoint's image
//!    position apart — judged at the pose graph's stations for the first
//!    round, at the first round's solution for the second. The models'
//!    absolute σ (the registrations' covariances, σ_d′, σ_px) are then only
//!    ratios, and neither group outweighs the other by a scale its model got
//!    wrong.
//! 5. **Fallback**: with fewer than `min_landmarks` landmarks (a scene of
//!    few features, or one whose matches contradict), or when the solver
//!    fails, or its working set would exceed `max_solver_mb` (judged
//!    before it is built), the pose graph's solution stays, and the report
//!    says why.
//!
//! With `compare_weightings`, all three weightings are solved from the same
//! landmarks and reported (final cost, landmarks and observations, time,
//! and ATE when the recording has ground truth); `weighting`'s solution is
//! the one kept.

pub mod guided;
pub mod solve;
pub mod tracks;

use std::sync::Arc;
use std::time::Instant;

use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use self::solve::{Observation, Problem};
use super::graph::PoseGraph;
use super::loop_closure::KeyframeMatches;
use super::sparse::SolveError;
use crate::calibration::Calibration;
use crate::registration::coarse::FrameFeatures;
use crate::registration::weights::Weighting;
use crate::trajectory::Stamped;

/// Bundle adjustment settings (`[adjust.bundle_adjustment]`; `[adjust]
/// bundle` turns it on or off).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BundleConfig {
    /// The weighting whose solution is kept.
    pub weighting: Weighting,
    /// Solve under all three weightings and report each (the kept one is
    /// `weighting`'s, solved first; the other two then side by side on
    /// `adjust.threads` workers, when that many working sets the size of
    /// the first fit in `max_solver_mb`).
    pub compare_weightings: bool,
    pub max_iterations: usize,
    /// Huber's threshold on an observation's Mahalanobis norm `√χ²`.
    pub huber_threshold: f64,
    /// A track's member farther than this from its landmark at the pose
    /// graph's poses leaves it before the adjustment (a wrong match: the
    /// pose graph's own error is centimetres, the keypoints' millimetres).
    pub max_member_distance_m: f64,
    /// After a first adjustment, an observation whose χ² (3 degrees of
    /// freedom, under its weighting's covariance) exceeds this leaves, and
    /// the adjustment runs again from there.
    pub max_member_chi2: f64,
    /// Fewer landmarks than this: the pose graph's solution stays.
    pub min_landmarks: usize,
    /// Converged when an iteration lowers the cost by less than this share.
    pub relative_tolerance: f64,
    /// A keyframe is redundant, and its observations stay out, when
    /// `redundant_share` of the landmarks it sees are already seen by
    /// `redundant_observers` keyframes before it (ORB-SLAM's keyframe
    /// culling rule, there 90 % and 3; 10 here, since these keyframes are
    /// sparser and a normal walk keeps them all): a place visited again and
    /// again adds stations, not observations, so the adjustment grows with
    /// the places, not the time spent in them. The redundant keyframes keep
    /// their pose graph edges, and move with the rest. 0 keeps every
    /// keyframe.
    pub redundant_observers: usize,
    pub redundant_share: f64,
    /// The solver's working set (the reduced system, its factor, a step)
    /// may take at most this much, the comparison's solves running at once
    /// included; beyond it the pose graph's solution stays, and the report
    /// says why.
    pub max_solver_mb: f64,
    /// The guided search ([`guided`]): a keypoint with depth within
    /// `guided_radius_m` of a landmark at the pose graph's poses (0: no
    /// search), nearer by descriptor to one of its members than the
    /// `guided_quantile` of the distances between members of one track,
    /// and nearer than
    /// `guided_ratio` × the next landmark there, joins its track.
    pub guided_radius_m: f64,
    pub guided_quantile: f64,
    pub guided_ratio: f64,
}

impl Default for BundleConfig {
    fn default() -> Self {
        Self {
            weighting: Weighting::Xyz,
            compare_weightings: true,
            max_iterations: 30,
            huber_threshold: 3.0,
            max_member_distance_m: 0.1,
            max_member_chi2: 16.27,
            min_landmarks: 30,
            relative_tolerance: 1e-5,
            redundant_observers: 10,
            redundant_share: 0.9,
            max_solver_mb: 1024.0,
            guided_radius_m: 0.05,
            guided_quantile: 0.9,
            guided_ratio: 0.8,
        }
    }
}

impl BundleConfig {
    pub fn validate(&self) -> Result<(), String> {
        let field = "adjust.bundle_adjustment";
        if !(1..=1000).contains(&self.max_iterations) {
            return Err(format!(
                "{field}.max_iterations = {} must be within 1..=1000",
                self.max_iterations
            ));
        }
        for (name, value) in [
            ("huber_threshold", self.huber_threshold),
            ("max_member_distance_m", self.max_member_distance_m),
            ("max_member_chi2", self.max_member_chi2),
        ] {
            if !(value > 0.0 && value.is_finite()) {
                return Err(format!("{field}.{name} = {value} must be positive"));
            }
        }
        if self.min_landmarks < 3 {
            return Err(format!(
                "{field}.min_landmarks = {} must be at least 3",
                self.min_landmarks
            ));
        }
        if !(self.max_solver_mb >= 1.0 && self.max_solver_mb.is_finite()) {
            return Err(format!(
                "{field}.max_solver_mb = {} must be at least 1",
                self.max_solver_mb
            ));
        }
        super::zero_or_positive(field, &[("guided_radius_m", self.guided_radius_m)])?;
        for (name, value) in [
            ("redundant_share", self.redundant_share),
            ("guided_quantile", self.guided_quantile),
            ("guided_ratio", self.guided_ratio),
        ] {
            if !(value > 0.0 && value <= 1.0) {
                return Err(format!("{field}.{name} = {value} must be within (0, 1]"));
            }
        }
        if !(self.relative_tolerance > 0.0 && self.relative_tolerance < 1.0) {
            return Err(format!(
                "{field}.relative_tolerance = {} must be within (0, 1)",
                self.relative_tolerance
            ));
        }
        Ok(())
    }
}

/// One weighting's adjustment (report.json `post_session.bundle.runs`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BundleRun {
    pub weighting: Weighting,
    /// The observations' a-posteriori variance factor (robust, at the
    /// first round's solution, the first round's own from the pose graph's
    /// stations): their covariances are the model's times it; under
    /// `xyz` the depth's (σ_Z²), the keypoints' image position's (σ_px²)
    /// apart.
    pub variance_factor: f64,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub pixel_variance_factor: Option<f64>,
    pub landmarks: usize,
    pub observations: usize,
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: usize,
    pub converged: bool,
    /// Observations beyond the Huber threshold at the solution.
    pub downweighted: usize,
    pub time_ms: f64,
    /// The pose graph's edges' χ² (their weights applied) at the pose
    /// graph's solution and at this one, and their number.
    pub pose_graph_edge_cost: f64,
    pub edge_cost: f64,
    pub edges: usize,
    /// Loop edges (registrations verified by ICP) this solution
    /// contradicts: χ² beyond 22.46 (6 degrees of freedom, 99.9 %), their
    /// information divided by the edges' variance factor; and those the
    /// pose graph's solution contradicted.
    pub loops_contradicted: usize,
    pub pose_graph_loops_contradicted: usize,
    /// ATE RMSE of the stations against the recording's ground truth.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub ate_m: Option<f64>,
    /// How far the stations moved from the pose graph's solution: RMS and
    /// largest, metres.
    pub moved_rms_m: f64,
    pub moved_max_m: f64,
    /// The solver's working set, megabytes (its reduced system and factor,
    /// and what a step builds per observation, landmark and station;
    /// absent, read as 0, in reports from before it).
    #[serde(default)]
    pub solver_mb: f64,
}

/// What the bundle adjustment did (report.json `post_session.bundle`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BundleReport {
    /// Whether trajectory.tum holds its solution.
    pub applied: bool,
    /// Why not, when not.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub fallback: Option<String>,
    /// The weighting kept.
    pub weighting: Weighting,
    pub keyframes: usize,
    /// Verified keyframe pairs whose matches made the tracks.
    pub pairs: usize,
    pub tracks: usize,
    /// Tracks dropped for holding two keypoints of one keyframe.
    pub contradicting_tracks: usize,
    /// Members the guided search added (absent, read as 0, in reports
    /// from before it).
    #[serde(default)]
    pub guided_members: usize,
    /// Members that left their track (too far from its landmark), and
    /// tracks left with fewer than two.
    pub members_removed: usize,
    pub tracks_dropped: usize,
    /// Keyframes left out as redundant (`redundant_observers`; absent,
    /// read as 0, in reports from before it).
    #[serde(default)]
    pub redundant_keyframes: usize,
    pub landmarks: usize,
    pub observations: usize,
    /// The pose graph's edges' a-posteriori variance factor (their χ² at
    /// its solution over its redundancy; 1 without redundancy): their
    /// information is divided by it.
    pub edge_variance_factor: f64,
    /// ATE RMSE of the pose graph's stations, for comparison.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub pose_graph_ate_m: Option<f64>,
    pub runs: Vec<BundleRun>,
}

/// A landmark of the kept solution (landmarks.ply).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    pub position: [f32; 3],
    pub color: [u8; 3],
    pub observations: u32,
}

/// What the adjustment needs beyond the graph.
pub struct BundleInput<'a> {
    /// The keyframes' frame indices, and their features in that order.
    pub keyframes: &'a [usize],
    pub features: &'a [Option<Arc<FrameFeatures>>],
    /// The verified pairs' matches.
    pub matches: &'a [KeyframeMatches],
    pub calibration: &'a Calibration,
    /// The keypoints' image precision, pixels (`registration.coarse.keypoint_sigma_px`).
    pub keypoint_sigma_px: f64,
    /// The recording's ground truth, when it has one.
    pub ground_truth: Option<&'a [Stamped]>,
    /// Workers for the comparison's weightings (`adjust.threads`).
    pub threads: usize,
}

/// The covariance of a keypoint's 3D point in its camera (see the module docs).
struct PointModel {
    /// `|c2| σ_d′`: σ_Z at 1 m.
    sigma_z_1m: f64,
    focal_px: f64,
    sigma_px: f64,
}

impl PointModel {
    fn new(calibration: &Calibration, sigma_px: f64) -> Self {
        Self {
            sigma_z_1m: calibration.disparity.depth_sigma_m(1.0),
            focal_px: calibration.color.fx,
            sigma_px,
        }
    }

    fn sigma_z(&self, p: &Vector3<f64>) -> f64 {
        self.sigma_z_1m * p.z * p.z
    }

    /// `J = ∂(X, Y, Z)/∂(Z, x̄, ȳ)` at `p`.
    fn jacobian(&self, p: &Vector3<f64>) -> Matrix3<f64> {
        let (z, f) = (p.z, self.focal_px);
        Matrix3::new(p.x / z, z / f, 0.0, p.y / z, 0.0, z / f, 1.0, 0.0, 0.0)
    }

    /// The covariance under `weighting`, its depth and pixel variances
    /// scaled by `factors` (the a-posteriori variance factors; for `z` and
    /// `none` the first scales all).
    fn covariance(
        &self,
        p: &Vector3<f64>,
        weighting: Weighting,
        none_sigma: f64,
        factors: [f64; 2],
    ) -> Matrix3<f64> {
        match weighting {
            Weighting::None => Matrix3::identity() * none_sigma * none_sigma * factors[0],
            Weighting::Z => Matrix3::identity() * self.sigma_z(p).powi(2) * factors[0],
            Weighting::Xyz => {
                let j = self.jacobian(p);
                let d = Matrix3::from_diagonal(&Vector3::new(
                    self.sigma_z(p).powi(2) * factors[0],
                    self.sigma_px.powi(2) * factors[1],
                    self.sigma_px.powi(2) * factors[1],
                ));
                j * d * j.transpose()
            }
        }
    }

    fn information(
        &self,
        p: &Vector3<f64>,
        weighting: Weighting,
        none_sigma: f64,
        factors: [f64; 2],
    ) -> Matrix3<f64> {
        self.covariance(p, weighting, none_sigma, factors)
            .try_inverse()
            .unwrap_or_else(Matrix3::zeros)
    }
}

/// A track's member as placed: its station, its point in the camera and
/// in the world, its colour.
type TrackMember = (usize, Vector3<f64>, Vector3<f64>, [u8; 3]);

/// A track member's station, its 3D point in its keyframe's camera and that
/// point in the world at the graph's pose; `None` for a keyframe off the
/// graph's main component or a keypoint without depth.
fn member_points(
    (kf, kp): tracks::Member,
    station_of: &[Option<usize>],
    features: &[Option<Arc<FrameFeatures>>],
    graph: &PoseGraph,
) -> Option<(usize, Vector3<f64>, Vector3<f64>)> {
    let station = station_of[kf as usize]?;
    let p = features[kf as usize]
        .as_ref()?
        .points
        .get(kp as usize)
        .copied()
        .flatten()?;
    let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    let w = (graph.vertices[station].world_from_camera * Point3::from(p)).coords;
    Some((station, p, w))
}

/// The landmarks placed at the pose graph's solution.
struct Placed {
    /// Per landmark: position, colour.
    positions: Vec<Vector3<f64>>,
    colors: Vec<[u8; 3]>,
    /// (station position, landmark, camera point), sorted by landmark.
    members: Vec<(usize, usize, Vector3<f64>)>,
    members_removed: usize,
    tracks_dropped: usize,
}

fn place(
    tracks: &[Vec<tracks::Member>],
    station_of: &[Option<usize>],
    features: &[Option<Arc<FrameFeatures>>],
    graph: &PoseGraph,
    max_distance_m: f64,
) -> Placed {
    let mut out = Placed {
        positions: Vec::new(),
        colors: Vec::new(),
        members: Vec::new(),
        members_removed: 0,
        tracks_dropped: 0,
    };
    for track in tracks {
        // (station, camera point, world point, colour)
        let mut members: Vec<TrackMember> = track
            .iter()
            .filter_map(|&(kf, kp)| {
                let (station, p, w) = member_points((kf, kp), station_of, features, graph)?;
                let color = features[kf as usize].as_ref()?.colors.get(kp as usize);
                Some((station, p, w, color.copied().unwrap_or([0; 3])))
            })
            .collect();
        let mean = |m: &[TrackMember]| m.iter().map(|x| x.2).sum::<Vector3<f64>>() / m.len() as f64;
        for _ in 0..2 {
            if members.len() < 2 {
                break;
            }
            let x = mean(&members);
            let before = members.len();
            members.retain(|(_, _, w, _)| (w - x).norm() <= max_distance_m);
            out.members_removed += before - members.len();
        }
        if members.len() < 2 {
            out.tracks_dropped += 1;
            continue;
        }
        let j = out.positions.len();
        out.positions.push(mean(&members));
        let n = members.len() as f64;
        let c = members.iter().fold([0.0f64; 3], |mut s, m| {
            for (total, &c) in s.iter_mut().zip(&m.3) {
                *total += f64::from(c);
            }
            s
        });
        out.colors.push(c.map(|v| (v / n).round() as u8));
        out.members.extend(
            members
                .into_iter()
                .map(|(station, p, _, _)| (station, j, p)),
        );
    }
    out
}

/// Leaves out the observations of redundant keyframes, in the stations'
/// order: a keyframe whose landmarks are, for `share` of them, already seen
/// by `observers` keyframes kept before it adds nothing the adjustment
/// needs (ORB-SLAM's keyframe culling, Mur-Artal et al. 2015, §VI-E, with
/// earlier keyframes kept first). Landmarks left with fewer than two
/// observations go. Returns the keyframes left out; `observers` 0 leaves
/// every keyframe in.
fn without_redundant_keyframes(placed: &mut Placed, observers: usize, share: f64) -> usize {
    if observers == 0 {
        return 0;
    }
    let mut by_station: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for (k, m) in placed.members.iter().enumerate() {
        by_station.entry(m.0).or_default().push(k);
    }
    let mut seen = vec![0usize; placed.positions.len()];
    let mut kept = vec![false; placed.members.len()];
    let mut redundant = 0;
    for members in by_station.values() {
        let covered = members
            .iter()
            .filter(|&&k| seen[placed.members[k].1] >= observers)
            .count();
        if covered as f64 >= share * members.len() as f64 {
            redundant += 1;
            continue;
        }
        for &k in members {
            seen[placed.members[k].1] += 1;
            kept[k] = true;
        }
    }
    if redundant == 0 {
        return 0;
    }
    let mut renumber = vec![None; placed.positions.len()];
    let mut positions = Vec::new();
    let mut colors = Vec::new();
    for j in 0..placed.positions.len() {
        if seen[j] >= 2 {
            renumber[j] = Some(positions.len());
            positions.push(placed.positions[j]);
            colors.push(placed.colors[j]);
        }
    }
    placed.members = placed
        .members
        .iter()
        .zip(&kept)
        .filter_map(|(&(station, j, p), &k)| Some((station, renumber[j].filter(|_| k)?, p)))
        .collect();
    placed.positions = positions;
    placed.colors = colors;
    redundant
}

/// The observations (their positions) that fit `solution` within
/// `max_chi2`, and each landmark's new number (`None`: fewer than two of
/// its observations left, so it goes).
fn without_outliers(
    observations: &[Observation],
    solution: &solve::Solution,
    max_chi2: f64,
) -> (Vec<usize>, Vec<Option<usize>>) {
    let fits: Vec<bool> = observations
        .iter()
        .map(|o| o.chi2(&solution.poses, &solution.landmarks) <= max_chi2)
        .collect();
    let mut count = vec![0usize; solution.landmarks.len()];
    for (o, &fit) in observations.iter().zip(&fits) {
        count[o.landmark] += usize::from(fit);
    }
    let mut next = 0;
    let renumber: Vec<Option<usize>> = count
        .iter()
        .map(|&c| {
            (c >= 2).then(|| {
                next += 1;
                next - 1
            })
        })
        .collect();
    let kept = observations
        .iter()
        .zip(&fits)
        .enumerate()
        .filter(|(_, (o, &fit))| fit && renumber[o.landmark].is_some())
        .map(|(k, _)| k)
        .collect();
    (kept, renumber)
}

/// Each observation's residual at `(poses, landmarks)`, and its share of
/// the landmark's redundancy: a landmark placed at the mean of its `n`
/// members leaves residuals `(n − 1)/n` of the errors' variance, so each
/// squared residual counts `n/(n − 1)` times.
fn residuals<'a>(
    observations: &'a [Observation],
    (poses, landmarks): (&'a [crate::geometry::Pose], &'a [Vector3<f64>]),
    members: &'a [usize],
) -> impl Iterator<Item = (&'a Observation, Vector3<f64>, f64)> + 'a {
    observations.iter().map(move |o| {
        let n = members[o.landmark] as f64;
        (o, o.error(poses, landmarks), n / (n - 1.0).max(1.0))
    })
}

fn median_of(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_unstable_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// The variance factor of unit weight of the observations with the
/// stations at the pose graph's solution and the landmarks at their
/// members' mean, robustly: the median χ² over the median of χ² with 3
/// degrees of freedom (2.366), so that gross errors do not inflate it.
/// Judged first at the pose graph's stations (a first round's landmarks
/// would otherwise look as precise as the residuals they have shrunk, and
/// outweigh the registrations), then at the first round's solution.
fn robust_variance_factor(
    observations: &[Observation],
    at: (&[crate::geometry::Pose], &[Vector3<f64>]),
    members: &[usize],
) -> f64 {
    let chi2 = residuals(observations, at, members)
        .map(|(o, e, k)| k * (e.transpose() * o.information * e)[(0, 0)])
        .collect();
    median_of(chi2).map_or(1.0, |m| (m / 2.366).max(1e-6))
}

/// Under `xyz`, the variance factors of the depth and of the keypoints'
/// image positions apart (two variance components), judged as
/// [`robust_variance_factor`]: each residual taken back through `J⁻¹` to
/// `(δZ, δx̄, δȳ)`, `median((δZ/σ_Z)²) / 0.455` and
/// `median((δx̄² + δȳ²)/σ_px²) / 1.386` (the medians of χ² with 1 and 2
/// degrees of freedom).
fn xyz_variance_factors(
    observations: &[Observation],
    at: (&[crate::geometry::Pose], &[Vector3<f64>]),
    members: &[usize],
    model: &PointModel,
) -> [f64; 2] {
    let (depth, pixel): (Vec<f64>, Vec<f64>) = residuals(observations, at, members)
        .filter_map(|(o, e, k)| {
            let c = model.jacobian(&o.point).try_inverse()? * e;
            Some((
                k * (c[0] / model.sigma_z(&o.point)).powi(2),
                k * (c[1] * c[1] + c[2] * c[2]) / model.sigma_px.powi(2),
            ))
        })
        .unzip();
    [
        median_of(depth).map_or(1.0, |m| (m / 0.455).max(1e-6)),
        median_of(pixel).map_or(1.0, |m| (m / 1.386).max(1e-6)),
    ]
}

/// The edges' variance factor of unit weight at `poses`:
/// `Σ w χ² / (6·edges − 6·unknowns)`, bounded to `[1e-3, 1e3]`; 1 when the
/// graph has no redundancy (a chain without loops says nothing of it).
fn edge_variance_factor(
    graph: &PoseGraph,
    component: &super::graph::Component,
    weight: &[f64],
    poses: &[crate::geometry::Pose],
) -> f64 {
    let redundancy = 6 * component.active.len() as i64 - 6 * component.unknowns as i64;
    if redundancy <= 0 {
        return 1.0;
    }
    let chi2: f64 = solve::edge_chi2(graph, component, weight, poses)
        .map(|(_, c)| c)
        .sum();
    (chi2 / redundancy as f64).clamp(1e-3, 1e3)
}

/// The loop edges whose χ² at `poses` exceeds 22.46 (6 degrees of
/// freedom, 99.9 %).
fn contradicted(
    graph: &PoseGraph,
    component: &super::graph::Component,
    weight: &[f64],
    poses: &[crate::geometry::Pose],
) -> usize {
    solve::edge_chi2(graph, component, weight, poses)
        .filter(|&(k, chi2)| graph.edges[k].kind.is_loop() && chi2 > 22.46)
        .count()
}

/// ATE RMSE of `poses` (the graph's vertices) against `truth`.
fn ate(
    graph: &PoseGraph,
    poses: &[crate::geometry::Pose],
    truth: Option<&[Stamped]>,
) -> Option<f64> {
    let truth = truth?;
    let est: Vec<Stamped> = graph
        .vertices
        .iter()
        .zip(poses)
        .map(|(v, p)| Stamped {
            timestamp: v.timestamp,
            pose: *p,
        })
        .collect();
    crate::eval::evaluate(&est, truth, crate::trajectory::BENCHMARK_MAX_DT_S).map(|e| e.ate_m.rmse)
}

/// One weighting's adjustment: its figures for the report, its solution,
/// the observations it kept (station, landmark, camera point) and the
/// colours of its landmarks.
struct WeightingRun {
    run: BundleRun,
    solution: solve::Solution,
    members: Vec<(usize, usize, Vector3<f64>)>,
    colors: Vec<[u8; 3]>,
}

/// Adjusts the stations of `graph`'s main component (the one its gauge
/// holds) and its landmarks, in place when it succeeds; `edge_scale` is
/// the pose graph's final kernel weight of each edge (`None`: 1). Returns
/// the report, and the landmarks of the kept solution.
pub fn adjust(
    graph: &mut PoseGraph,
    edge_scale: &[Option<f64>],
    input: &BundleInput<'_>,
    config: &BundleConfig,
) -> (BundleReport, Vec<Landmark>) {
    let mut report = BundleReport {
        applied: false,
        fallback: None,
        weighting: config.weighting,
        keyframes: input.keyframes.len(),
        pairs: input.matches.len(),
        tracks: 0,
        contradicting_tracks: 0,
        guided_members: 0,
        members_removed: 0,
        tracks_dropped: 0,
        redundant_keyframes: 0,
        landmarks: 0,
        observations: 0,
        edge_variance_factor: 1.0,
        pose_graph_ate_m: None,
        runs: Vec::new(),
    };
    let fall_back = |mut report: BundleReport, why: String| {
        report.fallback = Some(why);
        (report, Vec::new())
    };
    let Some(gauge) = graph.gauge() else {
        return fall_back(report, "no station to hold fixed".into());
    };
    let component = match graph.component(gauge) {
        Ok(c) => c,
        Err(e) => return fall_back(report, e.to_string()),
    };
    let pg_poses: Vec<_> = graph.vertices.iter().map(|v| v.world_from_camera).collect();
    report.pose_graph_ate_m = ate(graph, &pg_poses, input.ground_truth);
    // Keyframes as stations of the main component.
    let position: rustc_hash::FxHashMap<usize, usize> = graph
        .vertices
        .iter()
        .enumerate()
        .map(|(k, v)| (v.id, k))
        .collect();
    let station_of: Vec<Option<usize>> = input
        .keyframes
        .iter()
        .map(|f| {
            position
                .get(f)
                .copied()
                .filter(|&k| component.unknown[k].is_some() || k == component.root)
        })
        .collect();
    let mut built = tracks::build(input.matches);
    report.tracks = built.tracks.len();
    report.contradicting_tracks = built.contradicting;
    if config.guided_radius_m > 0.0 {
        report.guided_members = guided::extend(
            &mut built.tracks,
            &station_of,
            input.features,
            graph,
            guided::Gates {
                radius_m: config.guided_radius_m,
                quantile: config.guided_quantile,
                ratio: config.guided_ratio,
            },
        );
    }
    let model = PointModel::new(input.calibration, input.keypoint_sigma_px);
    let placed = place(
        &built.tracks,
        &station_of,
        input.features,
        graph,
        config.max_member_distance_m,
    );
    let mut placed = placed;
    report.redundant_keyframes = without_redundant_keyframes(
        &mut placed,
        config.redundant_observers,
        config.redundant_share,
    );
    report.members_removed = placed.members_removed;
    report.tracks_dropped = placed.tracks_dropped;
    report.landmarks = placed.positions.len();
    report.observations = placed.members.len();
    if placed.positions.len() < config.min_landmarks {
        let why = format!(
            "{} landmarks from {} verified keyframe pairs, fewer than adjust.bundle_adjustment.min_landmarks = {}: the pose graph's solution is kept",
            placed.positions.len(),
            input.matches.len(),
            config.min_landmarks
        );
        return fall_back(report, why);
    }
    let mut sigmas: Vec<f64> = placed.members.iter().map(|m| model.sigma_z(&m.2)).collect();
    sigmas.sort_unstable_by(f64::total_cmp);
    let none_sigma = sigmas[sigmas.len() / 2];
    let kernel_weight: Vec<f64> = (0..graph.edges.len())
        .map(|k| edge_scale.get(k).copied().flatten().map_or(1.0, |s| s * s))
        .collect();
    // The edges' a-posteriori variance factor at the pose graph's solution
    // (their χ² over the graph's redundancy): the registrations'
    // covariances are scaled to what the graph shows of them, as the
    // landmarks' are after the first round, so that neither group
    // outweighs the other by a scale its model got wrong.
    let edge_variance = edge_variance_factor(graph, &component, &kernel_weight, &pg_poses);
    report.edge_variance_factor = edge_variance;
    let edge_weight: Vec<f64> = kernel_weight.iter().map(|w| w / edge_variance).collect();
    let mut track_size = vec![0usize; placed.positions.len()];
    for m in &placed.members {
        track_size[m.1] += 1;
    }
    let mut order = vec![config.weighting];
    if config.compare_weightings {
        order.extend(
            [Weighting::None, Weighting::Z, Weighting::Xyz]
                .into_iter()
                .filter(|w| *w != config.weighting),
        );
    }
    // One weighting's adjustment from the same landmarks: its run for the
    // report and its solution, or the solver's error.
    let graph_ro: &PoseGraph = graph;
    let adjust_with = |weighting: Weighting| -> Result<WeightingRun, SolveError> {
        let t = Instant::now();
        let mut members = placed.members.clone();
        let mut landmarks = placed.positions.clone();
        let mut colors = placed.colors.clone();
        let mut poses = pg_poses.clone();
        let mut rounds = Vec::new();
        // The observations' a-posteriori variance factors, first at the
        // pose graph's solution: the model's σ scaled to what the data
        // show (under `xyz`, the depth's and the keypoint position's apart).
        let observe = |members: &[(usize, usize, Vector3<f64>)], factors: [f64; 2]| {
            members
                .iter()
                .map(|&(station, landmark, point)| Observation {
                    station,
                    landmark,
                    point,
                    information: model.information(&point, weighting, none_sigma, factors),
                })
                .collect::<Vec<_>>()
        };
        let unscaled = observe(&placed.members, [1.0, 1.0]);
        let at = (pg_poses.as_slice(), placed.positions.as_slice());
        let estimate = |at: (&[crate::geometry::Pose], &[Vector3<f64>])| match weighting {
            Weighting::Xyz => xyz_variance_factors(&unscaled, at, &track_size, &model),
            _ => [robust_variance_factor(&unscaled, at, &track_size); 2],
        };
        let mut factors = estimate(at);
        // Twice: the second time without the observations the first
        // solution shows to be outliers (χ² beyond `max_member_chi2`).
        for round in 0..2 {
            let observations = observe(&members, factors);
            let problem = Problem {
                graph: graph_ro,
                component: &component,
                edge_weight: &edge_weight,
                observations: &observations,
                poses: poses.clone(),
                landmarks: landmarks.clone(),
                huber: config.huber_threshold,
                max_iterations: config.max_iterations,
                max_bytes: (config.max_solver_mb * 1e6) as usize,
                // The first round only has to bring the landmarks near
                // enough to judge the observations.
                relative_tolerance: if round == 0 {
                    config.relative_tolerance.max(1e-3)
                } else {
                    config.relative_tolerance
                },
            };
            let solution = solve::solve(&problem)?;
            poses.clone_from(&solution.poses);
            if round == 0 {
                // Again at the first round's solution, for the second
                // round and its outlier test (two steps of variance
                // component estimation: the first judged against the pose
                // graph's stations, whose own errors it counts in, the
                // second against stations the landmarks have moved).
                factors = estimate((&solution.poses, &solution.landmarks));
                let (m, l) = without_outliers(
                    &observe(&members, factors),
                    &solution,
                    config.max_member_chi2,
                );
                members = m
                    .into_iter()
                    .map(|k| {
                        let (station, landmark, point) = placed.members[k];
                        (
                            station,
                            l[landmark].expect("kept with its observations"),
                            point,
                        )
                    })
                    .collect();
                let survivors: Vec<usize> = (0..l.len()).filter(|&j| l[j].is_some()).collect();
                landmarks = survivors.iter().map(|&j| solution.landmarks[j]).collect();
                colors = survivors.iter().map(|&j| placed.colors[j]).collect();
            }
            rounds.push((solution, members.len(), landmarks.len()));
        }
        let (solution, observations, landmark_count) =
            rounds.pop().expect("two rounds, or an error returned");
        let first_cost = rounds
            .first()
            .map_or(solution.initial_cost, |r| r.0.initial_cost);
        let moved: Vec<f64> = solution
            .poses
            .iter()
            .zip(&pg_poses)
            .map(|(a, b)| (a.translation.vector - b.translation.vector).norm())
            .collect();
        let run = BundleRun {
            weighting,
            variance_factor: factors[0],
            pixel_variance_factor: (weighting == Weighting::Xyz).then_some(factors[1]),
            landmarks: landmark_count,
            observations,
            initial_cost: first_cost,
            final_cost: solution.final_cost,
            iterations: rounds.first().map_or(0, |r| r.0.iterations) + solution.iterations,
            converged: solution.converged,
            downweighted: solution.downweighted,
            time_ms: t.elapsed().as_secs_f64() * 1e3,
            pose_graph_edge_cost: rounds
                .first()
                .map_or(solution.initial_edge_cost, |r| r.0.initial_edge_cost),
            edge_cost: solution.final_edge_cost,
            edges: component.active.len(),
            loops_contradicted: contradicted(graph_ro, &component, &edge_weight, &solution.poses),
            pose_graph_loops_contradicted: contradicted(
                graph_ro,
                &component,
                &edge_weight,
                &pg_poses,
            ),
            ate_m: ate(graph_ro, &solution.poses, input.ground_truth),
            moved_rms_m: (moved.iter().map(|m| m * m).sum::<f64>() / moved.len().max(1) as f64)
                .sqrt(),
            moved_max_m: moved.iter().copied().fold(0.0, f64::max),
            solver_mb: rounds
                .iter()
                .map(|r| r.0.memory_bytes)
                .chain([solution.memory_bytes])
                .max()
                .unwrap_or(0) as f64
                / 1e6,
        };
        Ok(WeightingRun {
            run,
            solution,
            members,
            colors,
        })
    };
    let kept = match adjust_with(config.weighting) {
        Ok(kept) => kept,
        Err(e) => {
            let why = match e {
                SolveError::TooLarge { .. } => format!(
                    "{e} (adjust.bundle_adjustment.max_solver_mb): the pose graph's solution is kept"
                ),
                e => format!("the solver failed: {e}"),
            };
            return fall_back(report, why);
        }
    };
    // The comparison's weightings side by side, one solve per worker (faer's
    // factorisation runs on one thread), when that many working sets the
    // size of the kept one's fit in max_solver_mb; one after the other
    // otherwise. A comparison the solver gives up on is left out of the report.
    let others = &order[1..];
    let side_by_side = if kept.run.solver_mb * input.threads as f64 <= config.max_solver_mb {
        input.threads
    } else {
        1
    };
    let (compared, _) = crate::parallel::map_indexed(
        others.len(),
        side_by_side,
        || (),
        |(), k| adjust_with(others[k]).ok().map(|other| other.run),
    );
    let WeightingRun {
        run,
        solution,
        members,
        colors,
    } = kept;
    report.runs.push(run);
    report.runs.extend(compared.into_iter().flatten());
    let mut counts = vec![0u32; solution.landmarks.len()];
    for m in &members {
        counts[m.1] += 1;
    }
    let landmarks = solution
        .landmarks
        .iter()
        .zip(&colors)
        .zip(&counts)
        .map(|((x, &color), &observations)| Landmark {
            position: [x.x as f32, x.y as f32, x.z as f32],
            color,
            observations,
        })
        .collect();
    for (v, p) in graph.vertices.iter_mut().zip(&solution.poses) {
        v.world_from_camera = *p;
    }
    report.applied = true;
    (report, landmarks)
}

/// Writes `landmarks` as binary little-endian PLY: float x y z, uchar red
/// green blue, uint observations (the keyframes that saw it).
pub fn write_landmarks_ply(
    path: &std::path::Path,
    landmarks: &[Landmark],
) -> Result<(), crate::io::WriteError> {
    crate::io::write_atomically_with(path, |w| {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment kinectd landmarks of the bundle adjustment, world = first depth camera frame\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uint observations\nend_header\n",
            landmarks.len()
        )?;
        let mut bytes = Vec::with_capacity(landmarks.len() * 19);
        for l in landmarks {
            for v in l.position {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(&l.color);
            bytes.extend_from_slice(&l.observations.to_le_bytes());
        }
        w.write_all(&bytes)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adjust::graph::{Edge, EdgeKind};
    use crate::geometry::se3::pose_from_params;
    use crate::geometry::Pose;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};

    /// A walk of `n` keyframes past `m` landmarks, everything known: the
    /// truth, the odometry-chained graph (5 mm and 0.3° of noise per step),
    /// each keyframe's keypoints (its landmarks' points, with noise drawn
    /// from the `xyz` covariance) and the matches between keyframes one and
    /// two apart.
    struct Scene {
        graph: PoseGraph,
        truth: Vec<Pose>,
        landmarks: Vec<Vector3<f64>>,
        keyframes: Vec<usize>,
        features: Vec<Option<Arc<FrameFeatures>>>,
        matches: Vec<KeyframeMatches>,
        calibration: Calibration,
    }

    fn scene(seed: u64, n: usize, m: usize) -> Scene {
        let pose = |k: usize| {
            let a = 0.05 * k as f64;
            [
                0.01 * a.sin(),
                a * 0.6,
                0.0,
                0.12 * k as f64,
                0.0,
                0.02 * k as f64,
            ]
        };
        walk(seed, n, m, pose, 2.5)
    }

    /// A walk of `n` keyframes, keyframe `k` at `pose(k)` (ω, φ, κ, t), past
    /// `m` landmarks spread from x = −1.5 to `x_max` m.
    fn walk(seed: u64, n: usize, m: usize, pose: impl Fn(usize) -> [f64; 6], x_max: f64) -> Scene {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let calibration = crate::source::synthetic::SyntheticSource::new(
            &crate::source::synthetic::SyntheticConfig::default(),
        )
        .unwrap()
        .calibration()
        .clone();
        let model = PointModel::new(&calibration, 0.5);
        let truth: Vec<Pose> = (0..n).map(|k| pose_from_params(&pose(k))).collect();
        let landmarks: Vec<Vector3<f64>> = (0..m)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-1.5..x_max),
                    rng.random_range(-0.8..0.8),
                    rng.random_range(1.5..3.5),
                )
            })
            .collect();
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let mut features = Vec::new();
        for pose in &truth {
            let points: Vec<Option<[f32; 3]>> = landmarks
                .iter()
                .map(|x| {
                    let q = (pose.inverse() * Point3::from(*x)).coords;
                    let visible = q.z > 0.5 && (q.x / q.z).abs() < 0.55 && (q.y / q.z).abs() < 0.42;
                    visible.then(|| {
                        let l = model
                            .covariance(&q, Weighting::Xyz, 0.0, [1.0, 1.0])
                            .cholesky()
                            .unwrap()
                            .l();
                        let p = q + l * Vector3::new(normal(), normal(), normal());
                        [p.x as f32, p.y as f32, p.z as f32]
                    })
                })
                .collect();
            features.push(Some(Arc::new(FrameFeatures {
                features: Default::default(),
                colors: vec![[100, 150, 200]; points.len()],
                points,
            })));
        }
        let mut matches = Vec::new();
        for a in 0..n {
            for b in [a + 1, a + 2].into_iter().filter(|&b| b < n) {
                let (fa, fb) = (features[a].as_ref().unwrap(), features[b].as_ref().unwrap());
                let keypoints = (0..m as u32)
                    .filter(|&j| fa.points[j as usize].is_some() && fb.points[j as usize].is_some())
                    .map(|j| (j, j))
                    .collect();
                matches.push(KeyframeMatches {
                    reference: a,
                    current: b,
                    keypoints,
                });
            }
        }
        let (st, sr) = (0.005, 0.3f64.to_radians());
        let mut information = Matrix6::zeros();
        for k in 0..3 {
            information[(k, k)] = 1.0 / (st * st);
            information[(k + 3, k + 3)] = 1.0 / (sr * sr);
        }
        let edges = (1..n)
            .map(|k| {
                let noise = [sr, sr, sr, st, st, st].map(|s| s * normal());
                Edge {
                    from: k - 1,
                    to: k,
                    from_from_to: truth[k - 1].inverse() * truth[k] * pose_from_params(&noise),
                    information,
                    kind: EdgeKind::Odometry,
                }
            })
            .collect();
        let graph = PoseGraph::chained(truth[0], edges, |k| k as f64);
        Scene {
            graph,
            truth,
            landmarks,
            keyframes: (0..n).collect(),
            features,
            matches,
            calibration,
        }
    }

    use nalgebra::Matrix6;

    fn rmse(poses: &[Pose], truth: &[Pose]) -> f64 {
        let s: f64 = poses
            .iter()
            .zip(truth)
            .map(|(p, t)| (p.translation.vector - t.translation.vector).norm_squared())
            .sum();
        (s / truth.len() as f64).sqrt()
    }

    fn run(scene: &mut Scene, config: &BundleConfig) -> (BundleReport, Vec<Landmark>) {
        run_on(scene, config, 2)
    }

    fn run_on(
        scene: &mut Scene,
        config: &BundleConfig,
        threads: usize,
    ) -> (BundleReport, Vec<Landmark>) {
        let input = BundleInput {
            keyframes: &scene.keyframes,
            features: &scene.features,
            matches: &scene.matches,
            calibration: &scene.calibration,
            keypoint_sigma_px: 0.5,
            ground_truth: None,
            threads,
        };
        adjust(&mut scene.graph, &[], &input, config)
    }

    fn poses(graph: &PoseGraph) -> Vec<Pose> {
        graph.vertices.iter().map(|v| v.world_from_camera).collect()
    }

    /// Known landmarks and poses: the adjustment recovers both within the
    /// noise, far closer than the odometry's drift.
    #[test]
    fn a_known_scene_is_recovered_within_the_noise() {
        let mut s = scene(1, 12, 300);
        let before = rmse(&poses(&s.graph), &s.truth);
        let config = BundleConfig {
            compare_weightings: false,
            ..BundleConfig::default()
        };
        let (report, landmarks) = run(&mut s, &config);
        assert!(report.applied, "{report:?}");
        let after = rmse(&poses(&s.graph), &s.truth);
        assert!(after < 0.003 && after < before / 3.0, "{before} → {after}");
        // Each landmark lies within a few millimetres of a true one.
        let error = |l: &Landmark| {
            let p = Vector3::new(
                f64::from(l.position[0]),
                f64::from(l.position[1]),
                f64::from(l.position[2]),
            );
            s.landmarks
                .iter()
                .map(|x| (x - p).norm())
                .fold(f64::INFINITY, f64::min)
        };
        let mean = landmarks.iter().map(error).sum::<f64>() / landmarks.len() as f64;
        assert!(mean < 0.006, "mean landmark error {mean}");
        assert!(landmarks.len() > 250, "{} landmarks", landmarks.len());
    }

    /// The weightings compared side by side (one solve per worker) give
    /// what they give one after the other, and the kept one's solution is
    /// the same.
    #[test]
    fn the_weightings_compared_side_by_side_match_one_after_the_other() {
        let config = BundleConfig::default();
        let mut alone = scene(4, 12, 300);
        let mut side_by_side = scene(4, 12, 300);
        let (a, la) = run_on(&mut alone, &config, 1);
        let (b, lb) = run_on(&mut side_by_side, &config, 2);
        assert!(a.applied && b.applied, "{a:?} {b:?}");
        let figures = |r: &BundleReport| -> Vec<_> {
            r.runs
                .iter()
                .map(|x| {
                    (
                        x.weighting,
                        x.final_cost,
                        x.landmarks,
                        x.observations,
                        x.iterations,
                    )
                })
                .collect()
        };
        assert_eq!(a.runs.len(), 3);
        assert_eq!(figures(&a), figures(&b));
        assert_eq!(poses(&alone.graph), poses(&side_by_side.graph));
        assert_eq!(la, lb);
    }

    /// Gives every keypoint its landmark's descriptor with a little noise
    /// (SIFT's descriptors of one point from nearby views), and keyframe
    /// `other`'s keypoints descriptors of nothing in the scene.
    fn with_descriptors(s: &mut Scene, seed: u64, other: usize) {
        use crate::registration::sift::descriptor::LEN;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let base: Vec<[u8; LEN]> = (0..s.landmarks.len())
            .map(|_| std::array::from_fn(|_| rng.random_range(0..=40u8)))
            .collect();
        for (k, f) in s.features.iter_mut().enumerate() {
            let f = Arc::get_mut(f.as_mut().unwrap()).unwrap();
            f.features.descriptors = base
                .iter()
                .map(|d| match k == other {
                    true => std::array::from_fn(|_| rng.random_range(0..=40u8)),
                    false => d.map(|v| v + rng.random_range(0..4u8)),
                })
                .collect();
        }
    }

    /// Keyframes without a verified pair (every third here, as blur leaves
    /// them in fr1/rpy) get their observations from the guided search: all
    /// of what they see, every one right, none from a keyframe whose
    /// descriptors match nothing; and the adjustment then places them
    /// better than their odometry alone does.
    #[test]
    fn the_guided_search_finds_what_unverified_keyframes_see() {
        let unpaired = |k: usize| k % 3 == 2;
        // The stations where a pose graph with loops would leave them
        // (1 cm and 0.2° from the truth), not where the odometry drifted.
        let setup = || {
            let mut s = scene(5, 12, 300);
            s.matches
                .retain(|m| !unpaired(m.reference) && !unpaired(m.current));
            with_descriptors(&mut s, 6, 8);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            let (st, sr) = (0.01, 0.2f64.to_radians());
            for (v, t) in s.graph.vertices.iter_mut().zip(&s.truth).skip(1) {
                let noise: [f64; 6] = std::array::from_fn(|i| {
                    let n: f64 = StandardNormal.sample(&mut rng);
                    n * if i < 3 { sr } else { st }
                });
                v.world_from_camera = t * pose_from_params(&noise);
            }
            s
        };
        let s = setup();
        let visible = |k: usize| {
            s.features[k]
                .as_ref()
                .unwrap()
                .points
                .iter()
                .flatten()
                .count()
        };
        let expected: usize = [2, 5, 11].into_iter().map(visible).sum();
        // Directly: what joins the tracks, and that it is right (keypoint
        // j is landmark j in every keyframe).
        let station_of: Vec<Option<usize>> = (0..12).map(Some).collect();
        let mut built = tracks::build(&s.matches);
        let gates = guided::Gates {
            radius_m: 0.05,
            quantile: 0.9,
            ratio: 0.8,
        };
        let added = guided::extend(&mut built.tracks, &station_of, &s.features, &s.graph, gates);
        for track in &built.tracks {
            assert!(track.iter().all(|m| m.1 == track[0].1), "{track:?}");
        }
        let of = |k: u32| built.tracks.iter().flatten().filter(|m| m.0 == k).count();
        assert_eq!(of(8), 0, "keyframe 8's descriptors match nothing");
        assert!(
            added >= expected * 9 / 10 && of(2) + of(5) + of(11) == added,
            "{added} added of {expected} seen"
        );
        // Through the adjustment, against the search turned off.
        let error = |config: &BundleConfig| {
            let mut s = setup();
            let (report, _) = run(&mut s, config);
            assert!(report.applied, "{report:?}");
            let unpaired_error = [2, 5, 11]
                .into_iter()
                .map(|k| {
                    (s.graph.vertices[k].world_from_camera.translation.vector
                        - s.truth[k].translation.vector)
                        .norm()
                })
                .fold(0.0, f64::max);
            (report.guided_members, unpaired_error)
        };
        let on = BundleConfig {
            compare_weightings: false,
            ..BundleConfig::default()
        };
        let off = BundleConfig {
            guided_radius_m: 0.0,
            ..on.clone()
        };
        let ((found, with), (none, without)) = (error(&on), error(&off));
        assert_eq!((found, none), (added, 0));
        assert!(
            with < without / 2.0,
            "unpaired keyframes: {without} m → {with} m"
        );
    }

    /// The solver's working set grows with the keyframes, not faster: a
    /// corridor walked 4 times as far, past 4 times as many landmarks (each
    /// seen from the keyframes within about a metre), takes 3.4–4.6 times
    /// the memory (3.9 measured). The reduced system's pattern is a band
    /// (the stations that share landmarks), and its factor stays near it.
    #[test]
    fn the_solvers_memory_grows_linearly_with_the_keyframes() {
        let memory = |n: usize| {
            // 200 landmarks a metre of corridor, from 1.5 m behind the
            // first keyframe to 1 m past the last.
            let x_max = 0.12 * n as f64 + 1.0;
            let mut s = walk(
                7,
                n,
                (200.0 * (x_max + 1.5)) as usize,
                |k| {
                    [
                        0.0,
                        0.15 * (0.3 * k as f64).sin(),
                        0.0,
                        0.12 * k as f64,
                        0.0,
                        0.0,
                    ]
                },
                x_max,
            );
            let config = BundleConfig {
                compare_weightings: false,
                ..BundleConfig::default()
            };
            let (report, _) = run(&mut s, &config);
            assert!(report.applied, "{report:?}");
            report.runs[0].solver_mb
        };
        let (short, long) = (memory(60), memory(240));
        assert!(short > 0.0);
        assert!(
            long <= 4.6 * short,
            "60 keyframes: {short} MB, 240: {long} MB"
        );
        assert!(
            long >= 3.4 * short,
            "60 keyframes: {short} MB, 240: {long} MB"
        );
    }

    /// A place walked past again and again: later passes' keyframes are
    /// redundant (their landmarks already seen by three keyframes), so four
    /// times the passes take little more memory (the stations' own), where
    /// keeping every keyframe grows faster than the passes (each landmark
    /// ties every keyframe that ever saw it). The adjustment still improves
    /// on the pose graph.
    #[test]
    fn passes_over_one_place_do_not_grow_the_adjustment() {
        const LEG: usize = 10;
        let solve = |passes: usize, redundant_observers: usize| {
            let n = 2 * LEG * passes;
            let x = |k: usize| {
                let phase = k % (2 * LEG);
                0.12 * phase.min(2 * LEG - phase) as f64
            };
            let x_max = 0.12 * LEG as f64 + 1.0;
            let mut s = walk(
                11,
                n,
                (200.0 * (x_max + 1.5)) as usize,
                |k| {
                    [
                        0.0,
                        0.1 * (0.7 * (k % (2 * LEG)) as f64).sin(),
                        0.0,
                        x(k),
                        0.0,
                        0.0,
                    ]
                },
                x_max,
            );
            // Loops: each keyframe with the one at its place a pass before.
            for b in 2 * LEG..n {
                let a = b - 2 * LEG;
                let (fa, fb) = (
                    s.features[a].clone().unwrap(),
                    s.features[b].clone().unwrap(),
                );
                let keypoints = (0..fa.points.len() as u32)
                    .filter(|&j| fa.points[j as usize].is_some() && fb.points[j as usize].is_some())
                    .map(|j| (j, j))
                    .collect();
                s.matches.push(KeyframeMatches {
                    reference: a,
                    current: b,
                    keypoints,
                });
                // And its loop edge, exact: the pose graph holds the
                // keyframes whose observations stay out.
                let odometry = s.graph.edges[0].information;
                s.graph.edges.push(Edge {
                    from: a,
                    to: b,
                    from_from_to: s.truth[a].inverse() * s.truth[b],
                    information: odometry,
                    kind: EdgeKind::Loop,
                });
            }
            // From the pose graph's solution, as after a session.
            crate::adjust::optimize::optimize(
                &mut s.graph,
                0,
                &crate::adjust::AdjustConfig::default().pose_graph,
            )
            .unwrap();
            let before = rmse(&poses(&s.graph), &s.truth);
            let config = BundleConfig {
                compare_weightings: false,
                redundant_observers,
                ..BundleConfig::default()
            };
            let (report, _) = run(&mut s, &config);
            assert!(report.applied, "{report:?}");
            let after = rmse(&poses(&s.graph), &s.truth);
            (report, before, after)
        };
        let (few, ..) = solve(2, 10);
        let (many, before, after) = solve(8, 10);
        // 132 of 160 keyframes redundant; 11.0 → 4.0 mm (1.4 mm with every
        // keyframe's observations, at 7 times the memory).
        assert!(many.redundant_keyframes > 100, "{many:?}");
        assert!(after < before / 2.0, "{before} → {after}");
        let (few_mb, many_mb) = (few.runs[0].solver_mb, many.runs[0].solver_mb);
        assert!(
            many_mb < 1.6 * few_mb,
            "2 passes: {few_mb} MB, 8: {many_mb} MB"
        );
        // Every keyframe kept: 4 times the passes take 5.7 times the memory.
        let (all_few, ..) = solve(2, 0);
        let (all_many, ..) = solve(8, 0);
        let (a, b) = (all_few.runs[0].solver_mb, all_many.runs[0].solver_mb);
        assert!(b > 4.5 * a, "every keyframe: 2 passes {a} MB, 8: {b} MB");
    }

    /// Under `xyz`, with the noise its covariance describes, the minimum
    /// cost over the redundancy averages 1 over seeds: the weights are
    /// consistent with the errors (as `χ²` with that many degrees of freedom).
    #[test]
    fn the_xyz_error_over_seeds_is_consistent_with_its_covariance() {
        let mut ratios = Vec::new();
        for seed in 0..8 {
            let s = scene(100 + seed, 8, 150);
            let model = PointModel::new(&s.calibration, 0.5);
            let built = tracks::build(&s.matches);
            let station_of: Vec<Option<usize>> = (0..8).map(Some).collect();
            let placed = place(&built.tracks, &station_of, &s.features, &s.graph, 1.0);
            let observations: Vec<Observation> = placed
                .members
                .iter()
                .map(|&(station, landmark, point)| Observation {
                    station,
                    landmark,
                    point,
                    information: model.information(&point, Weighting::Xyz, 0.0, [1.0, 1.0]),
                })
                .collect();
            let component = s.graph.component(0).unwrap();
            let problem = Problem {
                graph: &s.graph,
                component: &component,
                edge_weight: &vec![1.0; s.graph.edges.len()],
                observations: &observations,
                poses: poses(&s.graph),
                landmarks: placed.positions.clone(),
                huber: 1e9,
                max_iterations: 50,
                relative_tolerance: 1e-10,
                max_bytes: usize::MAX,
            };
            let solution = solve::solve(&problem).unwrap();
            let redundancy = 3 * observations.len() + 6 * s.graph.edges.len()
                - 3 * placed.positions.len()
                - 6 * component.unknowns;
            ratios.push(solution.final_cost / redundancy as f64);
        }
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        assert!((0.9..1.1).contains(&mean), "χ²/redundancy {ratios:?}");
    }

    /// A wrong track (two keyframes' keypoints of different points, 5 cm
    /// apart: inside the distance gate) moves no station by more than a
    /// tenth of a millimetre.
    #[test]
    fn one_wrong_track_does_not_move_the_solution() {
        let config = BundleConfig {
            compare_weightings: false,
            ..BundleConfig::default()
        };
        let mut clean = scene(7, 10, 250);
        run(&mut clean, &config);
        let mut wrong = scene(7, 10, 250);
        // One more keypoint in keyframes 4 and 5, matched, 5 cm apart in
        // the world.
        for (k, offset) in [(4, 0.0), (5, 0.05)] {
            let pose = wrong.truth[k];
            let x = Vector3::new(0.6 + offset, 0.1, 2.5);
            let q = (pose.inverse() * Point3::from(x)).coords;
            let mut f = (**wrong.features[k].as_ref().unwrap()).clone();
            f.points.push(Some([q.x as f32, q.y as f32, q.z as f32]));
            f.colors.push([0; 3]);
            wrong.features[k] = Some(Arc::new(f));
        }
        let extra = wrong.features[4].as_ref().unwrap().points.len() as u32 - 1;
        wrong.matches.push(KeyframeMatches {
            reference: 4,
            current: 5,
            keypoints: vec![(extra, extra)],
        });
        let (report, _) = run(&mut wrong, &config);
        assert!(report.applied);
        let moved = rmse(&poses(&wrong.graph), &poses(&clean.graph));
        assert!(moved < 1e-4, "moved {moved} m");
    }

    /// Too few landmarks (a scene of few features): the pose graph's
    /// solution stays, and the report says why.
    #[test]
    fn a_degenerate_scene_falls_back_to_the_pose_graph() {
        let mut s = scene(3, 6, 12);
        let before = poses(&s.graph);
        let (report, landmarks) = run(&mut s, &BundleConfig::default());
        assert!(!report.applied && landmarks.is_empty());
        let why = report.fallback.unwrap();
        assert!(why.contains("min_landmarks"), "{why}");
        assert_eq!(poses(&s.graph), before);
    }

    /// A problem whose working set would pass `max_solver_mb` is refused
    /// before it is built: the pose graph's solution stays, and the report
    /// names the setting.
    #[test]
    fn a_problem_beyond_the_memory_allowed_falls_back_to_the_pose_graph() {
        let mut s = scene(4, 12, 3000);
        let before = poses(&s.graph);
        let config = BundleConfig {
            max_solver_mb: 1.0,
            ..BundleConfig::default()
        };
        let (report, landmarks) = run(&mut s, &config);
        assert!(!report.applied && landmarks.is_empty());
        let why = report.fallback.unwrap();
        assert!(why.contains("max_solver_mb") && why.contains("MB"), "{why}");
        assert_eq!(poses(&s.graph), before);
        // With room enough it is solved, and takes more than that.
        let (report, _) = run(&mut scene(4, 12, 3000), &BundleConfig::default());
        assert!(
            report.applied && report.runs[0].solver_mb > 1.0,
            "{report:?}"
        );
    }

    #[test]
    fn tracks_and_config_validation() {
        assert!(BundleConfig::default().validate().is_ok());
        let bad = BundleConfig {
            huber_threshold: 0.0,
            ..BundleConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("huber_threshold"));
        let bad = BundleConfig {
            min_landmarks: 1,
            ..BundleConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("min_landmarks"));
        let bad = BundleConfig {
            redundant_share: 1.5,
            ..BundleConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("redundant_share"));
        let bad = BundleConfig {
            max_solver_mb: 0.0,
            ..BundleConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("max_solver_mb"));
        for (radius, quantile, ratio, name) in [
            (-0.01, 0.9, 0.8, "guided_radius_m"),
            (f64::NAN, 0.9, 0.8, "guided_radius_m"),
            (0.05, 0.0, 0.8, "guided_quantile"),
            (0.05, 0.9, 1.2, "guided_ratio"),
        ] {
            let bad = BundleConfig {
                guided_radius_m: radius,
                guided_quantile: quantile,
                guided_ratio: ratio,
                ..BundleConfig::default()
            };
            assert!(bad.validate().unwrap_err().contains(name), "{name}");
        }
        let off = BundleConfig {
            guided_radius_m: 0.0,
            ..BundleConfig::default()
        };
        assert!(off.validate().is_ok());
    }

    #[test]
    fn landmarks_ply_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("landmarks.ply");
        let l = [
            Landmark {
                position: [1.0, 2.0, 3.0],
                color: [10, 20, 30],
                observations: 4,
            },
            Landmark {
                position: [-1.0, 0.5, 2.0],
                color: [1, 2, 3],
                observations: 2,
            },
        ];
        write_landmarks_ply(&path, &l).unwrap();
        let parser = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new();
        let ply = parser
            .read_ply(&mut std::fs::File::open(&path).unwrap())
            .unwrap();
        let v = &ply.payload["vertex"];
        assert_eq!(v.len(), 2);
        match (&v[1]["x"], &v[1]["observations"]) {
            (ply_rs_bw::ply::Property::Float(x), ply_rs_bw::ply::Property::UInt(n)) => {
                assert_eq!((*x, *n), (-1.0, 2));
            }
            other => panic!("unexpected properties {other:?}"),
        }
    }
}
