//! Pairwise registration (§2.2): frame B against frame A from an initial
//! guess, with no state of its own. The odometry ([`super::Registrar`]), the
//! post-session registration of frames the live queue dropped, and the
//! verification of loop-closure candidates all call [`register_pair`], so
//! that one code path and one set of gates decide what a relative pose is.
//!
//! The steps: the coarse SIFT + weighted least squares step of §2.2.1
//! ([`super::coarse`]); ICP (§2.2.2, [`super::icp`]) from the coarse pose, or
//! from the guess when the coarse step gave none; then the choice between the
//! two ([`super::coarse::Refinement`]) and the gates: ICP's RMSE limit and the
//! motion limit per frame interval.

use std::time::Instant;

use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

use super::cells::Cell;
use super::coarse::{
    self, CoarseFailure, CoarseResult, CoarseStats, FrameFeatures, Refinement, WeightingSolution,
};
use super::icp::{self, IcpFailure, IcpResult, IcpStats};
use super::nn::{ImageIndex, KdIndex, NearestNeighbour};
use super::weights::{WeightModel, Weighting};
use super::{ms_since, Method, PreparedFrame, RegistrationConfig, StageTimings};
use crate::calibration::Calibration;
use crate::geometry::se3::params_from_pose;
use crate::geometry::Pose;

/// One frame as pairwise registration uses it: its cells when it is the
/// reference, its nearest-neighbour index when it is the current frame, and its SIFT
/// features (when the coarse step runs) either way.
pub struct RegistrationFrame {
    pub index: usize,
    pub timestamp: f64,
    pub(crate) cells: Vec<Cell>,
    pub(crate) tree: Box<dyn NearestNeighbour + Send + Sync>,
    /// Points of the registration cloud.
    pub points: usize,
    pub(crate) features: Option<std::sync::Arc<FrameFeatures>>,
}

impl RegistrationFrame {
    /// Builds the frame's nearest-neighbour index from its prepared cloud
    /// (the image-grid index; a k-d tree for a cloud without its pixel
    /// grid); the time goes into `timings.kdtree_ms`.
    pub fn from_prepared(
        prepared: PreparedFrame,
        timestamp: f64,
        timings: &mut StageTimings,
    ) -> Self {
        let t = Instant::now();
        let points = prepared.cloud.points.len();
        let tree: Box<dyn NearestNeighbour + Send + Sync> = match ImageIndex::new(prepared.cloud) {
            Ok(index) => Box::new(index),
            Err(cloud) => Box::new(KdIndex::with_edges(cloud.points, cloud.edges)),
        };
        timings.kdtree_ms = ms_since(t);
        Self {
            index: prepared.index,
            timestamp,
            cells: prepared.cells,
            tree,
            points,
            features: prepared.features,
        }
    }

    /// Reference cell centroids (eq. 29).
    pub fn centroids(&self) -> usize {
        self.cells.len()
    }

    pub fn features(&self) -> Option<&FrameFeatures> {
        self.features.as_deref()
    }

    /// Keypoints with a 3D point behind them.
    pub fn keypoints_with_depth(&self) -> usize {
        self.features()
            .map_or(0, |f| f.points.iter().filter(|p| p.is_some()).count())
    }

    /// Whether the frame holds enough to register at all: the points ICP
    /// needs (`icp.min_correspondences`), or the keypoints with depth the
    /// coarse step needs (3). A covered sensor (no depth, a black image)
    /// gives neither.
    pub fn has_usable_data(&self, config: &RegistrationConfig) -> bool {
        self.points >= config.icp.min_correspondences || self.keypoints_with_depth() >= 3
    }

    /// The shared features, for a cache that outlives the frame.
    pub fn shared_features(&self) -> Option<std::sync::Arc<FrameFeatures>> {
        self.features.clone()
    }

    /// The memory the frame holds, approximately (the k-d tree's leaves
    /// counted as a copy of the points with their item numbers).
    pub fn heap_bytes(&self) -> usize {
        let per_point = 2 * std::mem::size_of::<[f32; 3]>() + std::mem::size_of::<u32>() + 1;
        let features = self.features.as_ref().map_or(0, |f| f.heap_bytes());
        self.points * per_point + self.cells.len() * std::mem::size_of::<Cell>() + features
    }
}

impl std::fmt::Debug for RegistrationFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RegistrationFrame")
            .field("index", &self.index)
            .field("timestamp", &self.timestamp)
            .field("points", &self.points)
            .field("cells", &self.cells.len())
            .field("keypoints", &self.features().map(|f| f.features.len()))
            .finish()
    }
}

/// Why a frame did not register.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum RegistrationFailure {
    #[error("ICP: {0}")]
    Icp(IcpFailure),
    #[error("result moves {translation_m:.3} m and {rotation_deg:.1}° over {frames} frame interval(s), beyond the per-frame limits")]
    MotionTooLarge {
        translation_m: f64,
        rotation_deg: f64,
        frames: usize,
    },
    #[error("ICP ended with RMSE {rmse_m:.4} m, above the limit of {limit_m:.4} m")]
    RmseTooHigh { rmse_m: f64, limit_m: f64 },
    /// The caller asked for a coarse result ([`PairOptions::min_coarse_correspondences`])
    /// and the coarse step gave none, or too few correspondences.
    #[error("the coarse step is required and gave {correspondences} correspondences (at least {needed} needed){}", failure.as_ref().map(|f| format!(": {f}")).unwrap_or_default())]
    CoarseRequired {
        correspondences: usize,
        needed: usize,
        #[serde(deserialize_with = "crate::io::json::required")]
        failure: Option<CoarseFailure>,
    },
}

/// The coarse step of one pair, for the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CoarseReport {
    #[serde(flatten)]
    pub stats: CoarseStats,
    /// Why it gave no pose, when it did not.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub failure: Option<CoarseFailure>,
    /// Weighted keypoint RMS under the coarse and the ICP pose, metres.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub keypoint_rms_coarse_m: Option<f64>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub keypoint_rms_icp_m: Option<f64>,
    /// Squared Mahalanobis distance of the ICP pose from the coarse one
    /// under the coarse covariance (6 degrees of freedom).
    #[serde(deserialize_with = "crate::io::json::required")]
    pub icp_mahalanobis2: Option<f64>,
    /// ICP's final geometric RMS under the coarse and the ICP pose, metres.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub geometric_rms_coarse_m: Option<f64>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub geometric_rms_icp_m: Option<f64>,
}

/// The pair's solution under each weighting.
#[derive(Debug, Clone)]
pub struct WeightingComparison {
    pub correspondences: usize,
    pub solutions: Vec<WeightingSolution>,
}

/// A registered pair: `ref_from_cur` and the covariance of its parameters
/// (ω, φ, κ, tx, ty, tz), radians and metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativePose {
    pub ref_from_cur: Pose,
    pub covariance: Matrix6<f64>,
}

/// What one pairwise registration found.
#[derive(Debug, Clone)]
pub struct PairResult {
    /// `Icp`, `Coarse`, `CoarseIcp`, or `Failed`.
    pub method: Method,
    pub outcome: Result<RelativePose, RegistrationFailure>,
    pub coarse: Option<CoarseReport>,
    pub icp: Option<IcpStats>,
    pub weighting: Option<WeightingComparison>,
}

impl PairResult {
    /// Correspondences the coarse step's WLS used (0 when it did not solve).
    pub fn coarse_correspondences(&self) -> usize {
        self.coarse
            .as_ref()
            .filter(|c| c.failure.is_none())
            .map_or(0, |c| c.stats.correspondences - c.stats.rejected_3d)
    }
}

/// Frame intervals between two frames `index_diff` frames and `dt_s`
/// seconds apart: the index difference, or the time in `interval_s` (the
/// stream's frame interval) when that is more. After a gap in the frames (a
/// stream that stalled, its images left unpaired) the motion limits then
/// scale with the time that passed, not with the frame numbers.
pub fn frames_apart(index_diff: usize, dt_s: f64, interval_s: Option<f64>) -> usize {
    let by_time = match interval_s {
        Some(i) if i > 0.0 && dt_s.is_finite() && dt_s > 0.0 => {
            (dt_s / i).round().min(1e6) as usize
        }
        _ => 0,
    };
    index_diff.max(by_time)
}

/// The median of `intervals` (positive, finite ones), s.
pub fn median_interval(intervals: impl Iterator<Item = f64>) -> Option<f64> {
    let mut v: Vec<f64> = intervals.filter(|d| d.is_finite() && *d > 0.0).collect();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied()
}

/// What the caller knows about the pair.
#[derive(Debug, Clone)]
pub struct PairOptions {
    /// Frame intervals between the two frames: the motion limits
    /// (`max_translation_per_frame_m`, `max_rotation_per_frame_deg`) scale with it.
    pub frames_apart: usize,
    /// Require the coarse step to solve with at least this many
    /// correspondences, else fail without running ICP (loop closure: the
    /// guess is only the drifting odometry, and the keypoints are the
    /// evidence that the two views show the same place).
    pub min_coarse_correspondences: Option<usize>,
    /// The pair's coarse step, when the caller ran it already on the two
    /// frames' features ([`CoarseStep::run`], e.g. to gate a loop candidate
    /// before building its clouds): it is used as it is, not run again.
    pub coarse: Option<CoarseStep>,
}

/// The weight model of `mode` for this calibration (§2.2.1.6).
pub fn weight_model(
    config: &RegistrationConfig,
    calibration: &Calibration,
    mode: Weighting,
) -> WeightModel {
    let d = &calibration.disparity;
    WeightModel::new(
        mode,
        d.c2,
        d.sigma,
        calibration.color.fx,
        config.coarse.keypoint_sigma_px,
    )
}

/// Registers `current` against `reference`, starting ICP from `guess`
/// (`ref_from_cur`) when the coarse step gives nothing. Stage times go into
/// `timings` (match, RANSAC, WLS, ICP).
pub fn register_pair(
    reference: &RegistrationFrame,
    current: &RegistrationFrame,
    guess: &Pose,
    options: PairOptions,
    config: &RegistrationConfig,
    calibration: &Calibration,
    timings: &mut StageTimings,
) -> PairResult {
    let mut out = PairResult {
        method: Method::Failed,
        outcome: Err(RegistrationFailure::CoarseRequired {
            correspondences: 0,
            needed: 0,
            failure: None,
        }),
        coarse: None,
        icp: None,
        weighting: None,
    };
    let frames = options.frames_apart.max(1);
    // The coarse step (§2.2.1), unless the caller ran it.
    let coarse = options
        .coarse
        .or_else(|| match (&reference.features, &current.features) {
            (Some(r), Some(c)) => Some(CoarseStep::run(r, c, config, calibration, timings)),
            _ => None,
        })
        .map(|c| c.checked(config, frames));
    if let Some(needed) = options.min_coarse_correspondences {
        let gate = coarse
            .as_ref()
            .map_or_else(|| Err(CoarseStep::missing(needed)), |c| c.require(needed));
        if let Err(failure) = gate {
            out.coarse = coarse.map(|c| c.report);
            out.outcome = Err(failure);
            return out;
        }
    }
    let (coarse, report) = coarse.map(|c| (c.result, c.report)).unzip();
    out.coarse = report;
    let coarse_ok = coarse.as_ref().and_then(|c| c.as_ref().ok());
    if let Some(c) = coarse_ok {
        if !c.alternatives.is_empty() {
            out.weighting = Some(WeightingComparison {
                correspondences: c.pairs.targets.len(),
                solutions: c.alternatives.clone(),
            });
        }
    }
    // The refinement (§2.2.2), from the coarse pose when there is one.
    let initial = coarse_ok.map_or(*guess, |c| c.ref_from_cur);
    let t_icp = Instant::now();
    let prior = coarse_ok
        .filter(|_| config.coarse.refinement == Refinement::Joint)
        .map(|c| icp::KeypointPrior {
            targets: &c.pairs.targets,
            sources: &c.pairs.sources,
            weights: &c.pairs.weights,
            variance_factor: c.variance_factor,
            strength: config.coarse.joint_strength,
        });
    let icp = icp::register_with(
        &reference.cells,
        current.tree.as_ref(),
        &initial,
        &config.icp,
        prior.as_ref(),
    );
    timings.icp_ms = ms_since(t_icp);
    if let Ok(r) = &icp {
        out.icp = Some(r.stats.clone());
    }
    let choice = choose(config, coarse_ok, icp, &mut out.coarse);
    let outcome = choice.and_then(|(method, pose, covariance)| {
        if let Some((translation_m, rotation_deg)) = beyond_motion_limits(config, &pose, frames) {
            return Err(RegistrationFailure::MotionTooLarge {
                translation_m,
                rotation_deg,
                frames,
            });
        }
        Ok((method, pose, covariance))
    });
    match outcome {
        Ok((method, ref_from_cur, covariance)) => {
            out.method = method;
            out.outcome = Ok(RelativePose {
                ref_from_cur,
                covariance,
            });
        }
        Err(failure) => {
            out.method = Method::Failed;
            out.outcome = Err(failure);
        }
    }
    out
}

/// The motion of `pose` (metres, degrees) when it exceeds the per-frame
/// limits over `frames` intervals.
fn beyond_motion_limits(
    config: &RegistrationConfig,
    pose: &Pose,
    frames: usize,
) -> Option<(f64, f64)> {
    let translation_m = pose.translation.vector.norm();
    let rotation_deg = pose.rotation.angle().to_degrees();
    (translation_m > config.max_translation_per_frame_m * frames as f64
        || rotation_deg > config.max_rotation_per_frame_deg * frames as f64)
        .then_some((translation_m, rotation_deg))
}

/// The coarse step of a pair (§2.2.1) on the two frames' features, and its
/// report.
#[derive(Debug, Clone)]
pub struct CoarseStep {
    result: Result<CoarseResult, CoarseFailure>,
    report: CoarseReport,
}

impl CoarseStep {
    pub fn run(
        reference: &FrameFeatures,
        current: &FrameFeatures,
        config: &RegistrationConfig,
        calibration: &Calibration,
        timings: &mut StageTimings,
    ) -> Self {
        let mut stats = CoarseStats::default();
        let result = coarse::register(
            reference,
            current,
            &config.coarse,
            &|mode| weight_model(config, calibration, mode),
            &mut stats,
            timings,
        );
        let report = CoarseReport {
            stats,
            failure: result.as_ref().err().cloned(),
            keypoint_rms_coarse_m: None,
            keypoint_rms_icp_m: None,
            icp_mahalanobis2: None,
            geometric_rms_coarse_m: None,
            geometric_rms_icp_m: None,
        };
        Self { result, report }
    }

    /// The coarse pose, unless no registration of the pair could be it: the
    /// keypoints fit it worse than `max_rmse_m` (the limit on ICP's RMSE;
    /// a right rigid fit leaves residuals of the depth noise, so RANSAC
    /// kept a wrong set of matches, which happens when few match), or it
    /// moves beyond the per-frame limits over `frames` intervals. Such a
    /// pose is a failure of the coarse step: ICP starts from the guess
    /// instead, and the pose is not offered as the pair's result. (Seen on
    /// tum-fr1-rpy with another RANSAC seed: 10 correspondences fitted to
    /// 0.2 m sent ICP 1.8 m away, and the frames after it failed.)
    fn checked(mut self, config: &RegistrationConfig, frames: usize) -> Self {
        let Ok(c) = &self.result else {
            return self;
        };
        let rmse_m = self.report.stats.rmse_m.unwrap_or(0.0);
        let failure = if rmse_m > config.max_rmse_m {
            CoarseFailure::PoorFit {
                rmse_m,
                limit_m: config.max_rmse_m,
            }
        } else if let Some((translation_m, rotation_deg)) =
            beyond_motion_limits(config, &c.ref_from_cur, frames)
        {
            CoarseFailure::MotionTooLarge {
                translation_m,
                rotation_deg,
                frames,
            }
        } else {
            return self;
        };
        self.report.failure = Some(failure.clone());
        self.result = Err(failure);
        self
    }

    /// The keypoint pairs (reference, current) the coarse solution kept:
    /// verified matches, empty when it failed.
    pub fn kept_keypoints(&self) -> &[(u32, u32)] {
        self.result
            .as_ref()
            .map_or(&[], |c| c.pairs.keypoints.as_slice())
    }

    /// [`PairOptions::min_coarse_correspondences`]: solved with at least
    /// `needed` correspondences. The same test [`register_pair`] applies, so
    /// a caller can run it before the frames' clouds exist.
    pub fn require(&self, needed: usize) -> Result<(), RegistrationFailure> {
        let correspondences = self.result.as_ref().map_or(0, |c| c.pairs.targets.len());
        if correspondences >= needed {
            return Ok(());
        }
        Err(RegistrationFailure::CoarseRequired {
            correspondences,
            needed,
            failure: self.result.as_ref().err().cloned(),
        })
    }

    /// The failure of a required coarse step that could not run (a frame
    /// without features).
    fn missing(needed: usize) -> RegistrationFailure {
        RegistrationFailure::CoarseRequired {
            correspondences: 0,
            needed,
            failure: None,
        }
    }
}

/// Which pose the pair keeps: the coarse one, the ICP refinement, or ICP
/// alone when the coarse step failed. Fills the comparison figures of `report`.
fn choose(
    config: &RegistrationConfig,
    coarse: Option<&CoarseResult>,
    icp: Result<IcpResult, IcpFailure>,
    report: &mut Option<CoarseReport>,
) -> Result<(Method, Pose, Matrix6<f64>), RegistrationFailure> {
    let icp = icp.map_err(RegistrationFailure::Icp).and_then(|r| {
        if r.stats.rmse_m > config.max_rmse_m {
            Err(RegistrationFailure::RmseTooHigh {
                rmse_m: r.stats.rmse_m,
                limit_m: config.max_rmse_m,
            })
        } else {
            Ok(r)
        }
    });
    let Some(c) = coarse else {
        return icp.map(|r| (Method::Icp, r.ref_from_search, r.covariance));
    };
    let coarse_pose = (Method::Coarse, c.ref_from_cur, c.covariance);
    let Ok(r) = icp else { return Ok(coarse_pose) };
    let keypoints = [
        c.pairs.rms(&c.ref_from_cur),
        c.pairs.rms(&r.ref_from_search),
    ];
    let geometry = [
        r.geometric_rms(&c.ref_from_cur),
        r.geometric_rms(&r.ref_from_search),
    ];
    if let Some(report) = report.as_mut() {
        report.keypoint_rms_coarse_m = Some(keypoints[0]);
        report.keypoint_rms_icp_m = Some(keypoints[1]);
        report.icp_mahalanobis2 = mahalanobis2(&c.ref_from_cur, &c.covariance, &r.ref_from_search);
        report.geometric_rms_coarse_m = Some(geometry[0]);
        report.geometric_rms_icp_m = Some(geometry[1]);
    }
    let refined = (Method::CoarseIcp, r.ref_from_search, r.covariance);
    Ok(match config.coarse.refinement {
        Refinement::Icp | Refinement::Joint => refined,
        Refinement::Coarse => coarse_pose,
        Refinement::KeepBetter
            if keep_refined(keypoints, geometry, config.coarse.acceptance_ratio) =>
        {
            refined
        }
        Refinement::KeepBetter => coarse_pose,
    })
}

/// The `keep_better` rule (see [`Refinement::KeepBetter`]): from the
/// keypoint RMS and the geometric RMS, each `[under coarse, under ICP]`,
/// whether ICP's pose is kept. Cross-multiplied, so that a zero RMS (a
/// perfect fit) cannot divide by zero.
fn keep_refined(keypoints: [f64; 2], geometry: [f64; 2], acceptance_ratio: f64) -> bool {
    keypoints[1] * geometry[1] <= acceptance_ratio * keypoints[0] * geometry[0]
}

/// `δᵀ C⁻¹ δ` with δ the difference of the six parameters (ω, φ, κ, tx, ty,
/// tz) of `other` and `estimate`, C the covariance of `estimate`'s; `None`
/// when C cannot be inverted.
fn mahalanobis2(estimate: &Pose, covariance: &Matrix6<f64>, other: &Pose) -> Option<f64> {
    let (a, b) = (params_from_pose(estimate), params_from_pose(other));
    let delta = nalgebra::Vector6::from_fn(|i, _| b[i] - a[i]);
    let inverse = covariance.try_inverse()?;
    let d2 = (delta.transpose() * inverse * delta)[(0, 0)];
    d2.is_finite().then_some(d2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_apart_counts_the_time_across_a_gap() {
        let interval = median_interval([0.033, 0.034, 1.0, 0.033, -1.0, f64::NAN].into_iter());
        assert_eq!(interval, Some(0.034));
        // Consecutive frames a frame interval apart: one.
        assert_eq!(frames_apart(1, 0.033, interval), 1);
        // Consecutive frames a second apart (a stalled stream): thirty.
        assert_eq!(frames_apart(1, 1.02, interval), 30);
        // A keyframe reference five frames back: five.
        assert_eq!(frames_apart(5, 0.17, interval), 5);
        // No interval known yet, or a time going back: the frame numbers.
        assert_eq!(frames_apart(2, 9.0, None), 2);
        assert_eq!(frames_apart(2, -0.5, interval), 2);
        assert_eq!(median_interval(std::iter::empty()), None);
    }

    #[test]
    fn an_icp_failure_names_each_reason_once_in_json() {
        let f = RegistrationFailure::Icp(IcpFailure::TooFewPoints {
            found: 0,
            needed: 50,
        });
        let text = serde_json::to_string(&f).unwrap();
        assert_eq!(
            text,
            r#"{"reason":"icp","icp_reason":"too_few_points","found":0,"needed":50}"#
        );
    }

    #[test]
    fn keep_better_weighs_each_pose_by_the_other_data() {
        // ICP 10 % worse on the keypoints, coarse 50 % worse on the geometry: ICP.
        assert!(keep_refined([4e-3, 4.4e-3], [6e-3, 4e-3], 1.0));
        // ICP 50 % worse on the keypoints, coarse 10 % worse on the geometry: coarse.
        assert!(!keep_refined([4e-3, 6e-3], [4.4e-3, 4e-3], 1.0));
        // A tie keeps ICP; a ratio above 1 favours it.
        assert!(keep_refined([4e-3, 4.4e-3], [4.4e-3, 4e-3], 1.0));
        assert!(keep_refined([4e-3, 6e-3], [4.4e-3, 4e-3], 1.5));
        // Perfect fits do not divide by zero.
        assert!(keep_refined([0.0, 0.0], [0.0, 0.0], 1.0));
        assert!(!keep_refined([0.0, 1e-3], [1e-3, 1e-3], 1.0));
    }

    /// A coarse step that solved to `pose` with residuals of `rmse_m`.
    fn solved(pose: Pose, rmse_m: f64) -> CoarseStep {
        let stats = CoarseStats {
            rmse_m: Some(rmse_m),
            ..CoarseStats::default()
        };
        CoarseStep {
            result: Ok(CoarseResult {
                ref_from_cur: pose,
                covariance: Matrix6::identity() * 1e-6,
                variance_factor: 1.0,
                pairs: coarse::Pairs {
                    targets: Vec::new(),
                    sources: Vec::new(),
                    weights: Vec::new(),
                    keypoints: Vec::new(),
                },
                alternatives: Vec::new(),
            }),
            report: CoarseReport {
                stats,
                failure: None,
                keypoint_rms_coarse_m: None,
                keypoint_rms_icp_m: None,
                icp_mahalanobis2: None,
                geometric_rms_coarse_m: None,
                geometric_rms_icp_m: None,
            },
        }
    }

    #[test]
    fn a_coarse_pose_no_registration_could_be_is_a_coarse_failure() {
        let config = RegistrationConfig::default();
        let step = |x: f64, yaw_deg: f64| {
            crate::geometry::se3::pose_from_params(&[0.0, 0.0, yaw_deg.to_radians(), x, 0.0, 0.0])
        };
        // A right fit: residuals of the depth noise, a frame's motion.
        let good = solved(step(0.03, 3.0), 0.004).checked(&config, 1);
        assert!(good.result.is_ok() && good.report.failure.is_none());
        // Keypoints 0.2 m off their partners: RANSAC kept wrong matches.
        let poor = solved(step(0.03, 3.0), 0.2).checked(&config, 1);
        assert!(
            matches!(poor.result, Err(CoarseFailure::PoorFit { rmse_m, .. }) if rmse_m == 0.2),
            "{:?}",
            poor.result.err()
        );
        assert_eq!(poor.report.failure, poor.result.clone().err());
        // 1.8 m in one interval is beyond the limit; over ten it is not.
        let far = solved(step(1.8, 3.0), 0.004);
        assert!(matches!(
            far.clone().checked(&config, 1).result,
            Err(CoarseFailure::MotionTooLarge { frames: 1, .. })
        ));
        assert!(far.checked(&config, 10).result.is_ok());
        let turned = solved(step(0.0, 120.0), 0.004).checked(&config, 2);
        assert!(matches!(
            turned.result,
            Err(CoarseFailure::MotionTooLarge { .. })
        ));
    }

    #[test]
    fn mahalanobis_distance_scales_with_the_covariance() {
        let a = Pose::identity();
        let b = crate::geometry::se3::pose_from_params(&[0.0, 0.0, 0.0, 0.002, 0.0, 0.0]);
        let c = Matrix6::identity() * 1e-6; // σ = 1 mm on every parameter
        let d2 = mahalanobis2(&a, &c, &b).expect("invertible");
        assert!((d2 - 4.0).abs() < 1e-9, "{d2}");
        assert_eq!(mahalanobis2(&a, &Matrix6::zeros(), &b), None);
    }
}
