//! Pairwise registration (§2.2): each frame against the previous one, in two
//! steps. The coarse step of §2.2.1 ([`coarse`]: [`sift`], [`matching`],
//! [`ransac`], [`association`], [`weights`], [`wls`]) gives ICP its start;
//! the ICP refinement of §2.2.2 ([`icp`], over the cells of [`cells`] and
//! the nearest-neighbour index of [`nn`]) refines it. With fewer than 3 keypoint
//! correspondences the frame falls back to ICP alone from the motion
//! prediction (paper, results). When both succeed, `refinement` decides
//! which pose the frame keeps (ICP is not automatically an improvement on
//! real data; see [`coarse::Refinement`]).
//!
//! [`Registrar`] holds the state between frames: the reference (the last
//! frame that registered), the chained `world_from_camera` (odometry) and the
//! last motion for the constant-velocity prediction. A frame that fails to
//! register gets the predicted pose, is marked failed with a typed reason,
//! and the next frame is registered against the same reference.

pub mod association;
pub mod cells;
pub mod coarse;
pub mod icp;
pub mod matching;
pub mod nn;
pub mod pair;
mod prepare;
pub mod ransac;
mod registrar;
pub mod sift;
pub mod weights;
pub mod wls;

use std::time::Instant;

use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

use self::coarse::{CoarseConfig, FrameFeatures};
use self::icp::IcpConfig;
pub use self::icp::IcpStats;
pub use self::pair::{
    register_pair, CoarseReport, CoarseStep, PairOptions, PairResult, RegistrationFailure,
    RegistrationFrame, RelativePose, WeightingComparison,
};
pub use self::prepare::{HalfPrepared, PreparedFrame, Preparer};
pub use self::registrar::Registrar;
use self::sift::scale_space::Plane;
use self::sift::Sift;
use crate::calibration::Calibration;
use crate::cloud::BackProjector;
use crate::frame::Frame;
use crate::geometry::se3::{renormalized, scale_motion, MotionGate};
use crate::geometry::Pose;

/// Milliseconds since `t`, for the stage timings.
pub(crate) fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Where ICP starts when the coarse step gives nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialGuess {
    /// No motion since the previous frame.
    Identity,
    /// The previous frame's motion again, scaled to the frame interval.
    ConstantVelocity,
}

/// What a registration's covariance leaves out, as standard deviations of
/// the relative pose's error (`[registration.uncertainty]`). The covariance
/// of WLS and ICP, `σ̂₀² N⁻¹`, assumes independent errors; measured against
/// ground truth on real Kinect data its σ is 3–16 times smaller than the
/// errors (correlated keypoint and depth errors, calibration, the
/// rotation under-estimate of depth-based registration, the time between
/// the depth and colour images), and the excess grows with the motion: per
/// frame on TUM fr1 (6.5° steps) 0.6° and 6 mm, on keyframe pairs 10–30°
/// apart 1–3° and 12–20 mm. The adjustment adds this model to every edge's
/// covariance, so that odometry and loop edges are weighed by what they
/// are worth: `σ_θ = rotation_floor_deg + rotation_fraction·θ`,
/// `σ_t = translation_floor_m + translation_fraction·|t| + lever_m·σ_θ`
/// (per axis; θ, t the edge's motion; σ_θ in radians).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EdgeUncertainty {
    pub rotation_floor_deg: f64,
    pub rotation_fraction: f64,
    pub translation_floor_m: f64,
    pub translation_fraction: f64,
    /// Metres of translation error per radian of rotation error: a rotation
    /// error of ICP about the scene, about this far away, moves the camera.
    pub lever_m: f64,
}

impl EdgeUncertainty {
    /// No model: the registration's covariance alone.
    pub const NONE: EdgeUncertainty = EdgeUncertainty {
        rotation_floor_deg: 0.0,
        rotation_fraction: 0.0,
        translation_floor_m: 0.0,
        translation_fraction: 0.0,
        lever_m: 0.0,
    };

    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("rotation_floor_deg", self.rotation_floor_deg),
            ("rotation_fraction", self.rotation_fraction),
            ("translation_floor_m", self.translation_floor_m),
            ("translation_fraction", self.translation_fraction),
            ("lever_m", self.lever_m),
        ] {
            if !(v.is_finite() && (0.0..=10.0).contains(&v)) {
                return Err(format!(
                    "registration.uncertainty.{name} = {v} must be in [0, 10]"
                ));
            }
        }
        Ok(())
    }
}

impl Default for EdgeUncertainty {
    fn default() -> Self {
        Self {
            rotation_floor_deg: 0.1,
            rotation_fraction: 0.05,
            translation_floor_m: 0.002,
            translation_fraction: 0.02,
            lever_m: 0.5,
        }
    }
}

/// Registration settings (`[registration]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegistrationConfig {
    pub initial_guess: InitialGuess,
    /// The constant-velocity prediction extrapolates at most this long past
    /// the last registered frame; beyond (tracking lost for longer, the
    /// sensor covered, a gap in the timestamps) the pose holds still until
    /// the view comes back and registers against the last reference again.
    pub max_prediction_s: f64,
    /// Past `max_prediction_s` the guess is stale (the pose held while the
    /// camera moved on): ICP alone from it proves nothing, and on a walk
    /// covered for five seconds it converged 0.7 m from the truth and passed
    /// every gate. A frame that far from its reference in time then
    /// registers only with a coarse result of at least this many
    /// correspondences (the evidence loop closure asks of a place seen
    /// again); the odometry, and the frames registered after the session.
    pub stale_min_correspondences: usize,
    /// The constant velocity is the motion over the registered frames of
    /// the last this many seconds (at least the last interval), not over
    /// the last interval alone: one noisy registration then skews the
    /// prediction by a fraction of its error. It matters where the
    /// prediction is kept: for failed frames, and in the directions of
    /// motion that ICP alone cannot observe (a textureless wall).
    pub velocity_window_s: f64,
    /// Use every n-th pixel in each direction for the clouds.
    pub cloud_stride_px: usize,
    /// Average each depth over this radius on the same surface before
    /// registration (0: raw depths), see [`crate::cloud::BackProjector::smoothed_cloud`].
    pub smoothing_radius_px: usize,
    /// Depth range used for registration (the Kinect's noise grows with Z²).
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// A result moving more than this per frame interval is a failure
    /// (ICP diverged): 0.3 m and 20° in 33 ms are far beyond a hand-held sensor.
    pub max_translation_per_frame_m: f64,
    pub max_rotation_per_frame_deg: f64,
    /// A final ICP RMSE above this is a failure.
    pub max_rmse_m: f64,
    /// Keep registering against the same reference frame until the sensor
    /// has moved this far from it (0: every frame is the next reference).
    pub keyframe_translation_m: f64,
    pub keyframe_rotation_deg: f64,
    pub uncertainty: EdgeUncertainty,
    pub coarse: CoarseConfig,
    pub icp: IcpConfig,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self {
            initial_guess: InitialGuess::ConstantVelocity,
            max_prediction_s: 0.5,
            stale_min_correspondences: 20,
            velocity_window_s: 0.2,
            cloud_stride_px: 2,
            smoothing_radius_px: 2,
            min_depth_m: 0.4,
            max_depth_m: 6.0,
            max_translation_per_frame_m: 0.3,
            max_rotation_per_frame_deg: 20.0,
            max_rmse_m: 0.05,
            keyframe_translation_m: 0.0,
            keyframe_rotation_deg: 0.0,
            uncertainty: EdgeUncertainty::default(),
            coarse: CoarseConfig::default(),
            icp: IcpConfig::default(),
        }
    }
}

impl RegistrationConfig {
    /// The coarse correspondences a pair `dt_s` apart in time must have
    /// (see `stale_min_correspondences`); none within `max_prediction_s`.
    pub fn required_coarse(&self, dt_s: f64) -> Option<usize> {
        (dt_s.abs() > self.max_prediction_s).then_some(self.stale_min_correspondences)
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(self.velocity_window_s.is_finite() && (0.0..=2.0).contains(&self.velocity_window_s)) {
            return Err(format!(
                "registration.velocity_window_s = {} must be in [0, 2]",
                self.velocity_window_s
            ));
        }
        if !(self.max_prediction_s.is_finite() && (0.0..=10.0).contains(&self.max_prediction_s)) {
            return Err(format!(
                "registration.max_prediction_s = {} must be in [0, 10]",
                self.max_prediction_s
            ));
        }
        if self.stale_min_correspondences < 3 {
            return Err(format!(
                "registration.stale_min_correspondences = {} must be at least 3",
                self.stale_min_correspondences
            ));
        }
        if self.cloud_stride_px == 0 || self.cloud_stride_px > 16 {
            return Err(format!(
                "registration.cloud_stride_px = {} must be 1..=16",
                self.cloud_stride_px
            ));
        }
        if !(self.min_depth_m >= 0.0
            && self.min_depth_m < self.max_depth_m
            && self.max_depth_m <= 20.0)
        {
            return Err(format!(
                "registration depth range {}..{} m must satisfy 0 ≤ min < max ≤ 20",
                self.min_depth_m, self.max_depth_m
            ));
        }
        for (name, v) in [
            (
                "max_translation_per_frame_m",
                self.max_translation_per_frame_m,
            ),
            (
                "max_rotation_per_frame_deg",
                self.max_rotation_per_frame_deg,
            ),
            ("max_rmse_m", self.max_rmse_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("registration.{name} = {v} must be positive"));
            }
        }
        self.uncertainty.validate()?;
        self.coarse.validate()?;
        self.icp.validate()
    }
}

/// How a frame's pose was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The first frame: the world origin.
    First,
    /// ICP alone, from the motion prediction (no usable coarse result).
    Icp,
    /// The coarse SIFT + weighted least squares pose.
    Coarse,
    /// ICP started from the coarse pose, its refinement kept.
    CoarseIcp,
    /// Registration failed; the pose is the motion prediction.
    Failed,
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Method {
    /// The name report.json gives it.
    pub fn name(self) -> &'static str {
        match self {
            Method::First => "first",
            Method::Icp => "icp",
            Method::Coarse => "coarse",
            Method::CoarseIcp => "coarse_icp",
            Method::Failed => "failed",
        }
    }
}

/// Per-stage wall time of one frame, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageTimings {
    pub cloud_ms: f64,
    pub cells_ms: f64,
    pub kdtree_ms: f64,
    pub sift_ms: f64,
    pub association_ms: f64,
    pub match_ms: f64,
    pub ransac_ms: f64,
    pub wls_ms: f64,
    pub icp_ms: f64,
    /// Live relocalisation: the place index and the candidate places
    /// verified for this frame while tracking was lost (0 otherwise).
    #[serde(default)]
    pub relocalise_ms: f64,
    pub total_ms: f64,
}

impl StageTimings {
    /// The stages in pipeline order, by their report.json names, without
    /// the total.
    pub fn stages(&self) -> [(&'static str, f64); 10] {
        [
            ("cloud_ms", self.cloud_ms),
            ("cells_ms", self.cells_ms),
            ("kdtree_ms", self.kdtree_ms),
            ("sift_ms", self.sift_ms),
            ("association_ms", self.association_ms),
            ("match_ms", self.match_ms),
            ("ransac_ms", self.ransac_ms),
            ("wls_ms", self.wls_ms),
            ("icp_ms", self.icp_ms),
            ("relocalise_ms", self.relocalise_ms),
        ]
    }
}

/// The registration of one frame.
#[derive(Debug, Clone)]
pub struct FrameRegistration {
    pub index: usize,
    pub timestamp: f64,
    pub method: Method,
    /// The frame had no colour image: ICP alone registered it.
    pub depth_only: bool,
    /// Chained pose (odometry), the depth camera in the first frame's frame.
    pub world_from_camera: Pose,
    /// The frame registered against, and the relative pose and its covariance.
    pub reference: Option<usize>,
    pub ref_from_camera: Option<Pose>,
    pub covariance: Option<Matrix6<f64>>,
    pub coarse: Option<CoarseReport>,
    pub icp: Option<IcpStats>,
    pub failure: Option<RegistrationFailure>,
    pub weighting: Option<WeightingComparison>,
    pub points: usize,
    pub centroids: usize,
    pub timings: StageTimings,
    /// The frame made ready for registration (cloud, nearest-neighbour index, cells, SIFT
    /// features; shared with the registrar, not copied), for the
    /// post-session stage's loop closure.
    pub frame: Option<std::sync::Arc<RegistrationFrame>>,
    /// How tracking found its way back at this frame, after it was lost
    /// (live relocalisation); `None` for a frame tracked as usual.
    pub relocalisation: Option<Relocalisation>,
}

/// How the live tracking came back at a frame after it was lost (or weak
/// for too long): report.json's `relocalisation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Relocalisation {
    /// Registered against an earlier keyframe found through the place
    /// index and verified as loop closure verifies: the pose is in the
    /// session's world frame again. `lost_s`: since the first frame that
    /// failed (or went weak); `checks`: candidate keyframes verified until then.
    Relocalised {
        keyframe: usize,
        lost_s: f64,
        checks: usize,
        /// The earlier session whose keyframe it was (`--continue`): this
        /// frame joins the session to that session's map, and holds its
        /// frame (the gauge). Absent for a keyframe of this session.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        session: Option<String>,
    },
    /// Lost for `lost_s` on frames with data and no known place found: the
    /// odometry starts again from this frame, in its own frame (its pose the
    /// last one held), until a known place joins it to the session's.
    Restarted { lost_s: f64 },
}
