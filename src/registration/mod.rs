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
pub mod ransac;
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
use self::sift::scale_space::Plane;
use self::sift::Sift;
use crate::calibration::Calibration;
use crate::cloud::BackProjector;
use crate::frame::Frame;
use crate::geometry::se3::{renormalized, scale_motion, MotionGate};
use crate::geometry::Pose;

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
    pub total_ms: f64,
}

impl StageTimings {
    /// The stages in pipeline order, by their report.json names, without
    /// the total.
    pub fn stages(&self) -> [(&'static str, f64); 9] {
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
}

/// A frame made ready for registration: its cloud and cells, SIFT features
/// and the keypoints' 3D points. Independent of the registration state, so
/// that a [`Preparer`] can ready frame n + 1 while [`Registrar::register`]
/// works on frame n (nearest-neighbour index, matching, RANSAC, WLS, ICP): the two halves
/// of a frame's work cost about the same.
pub struct PreparedFrame {
    pub(crate) index: usize,
    pub(crate) cells: Vec<cells::Cell>,
    pub(crate) cloud: crate::cloud::Cloud,
    pub(crate) features: Option<std::sync::Arc<FrameFeatures>>,
    pub timings: StageTimings,
}

struct Reference {
    frame: std::sync::Arc<RegistrationFrame>,
    world_from_ref: Pose,
}

/// The per-frame work that needs no other frame: the registration cloud and
/// its cells (§2.2.2), SIFT and the keypoints' 3D points (§2.2.1.1,
/// §2.2.1.4). Keeps its buffers between frames.
pub struct Preparer {
    config: RegistrationConfig,
    calibration: Calibration,
    projector: Option<BackProjector>,
    projection: Option<association::ColorProjection>,
    sift: Sift,
    /// SIFT one octave up, for frames that must catch up (made when first needed).
    hurried: Option<Sift>,
}

/// Frame-to-frame registration state.
pub struct Registrar {
    config: RegistrationConfig,
    calibration: Calibration,
    preparer: Preparer,
    reference: Option<Reference>,
    /// Pose and time of the last frame seen (registered or predicted).
    last: Option<(Pose, f64)>,
    /// Poses and times of the frames registered in the velocity window,
    /// oldest first: the velocity is the motion from the first to the last.
    recent: std::collections::VecDeque<(Pose, f64)>,
    /// The last intervals between frames, s: their median is the stream's
    /// frame interval.
    intervals: std::collections::VecDeque<f64>,
    /// Time of the last frame that registered.
    last_registered_t: Option<f64>,
}

pub(crate) fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl Preparer {
    pub fn new(config: RegistrationConfig, calibration: Calibration) -> Self {
        let sift = Sift::new(config.coarse.sift.clone());
        Self {
            config,
            calibration,
            projector: None,
            projection: None,
            sift,
            hurried: None,
        }
    }

    /// The frame's registration cloud and its cells (§2.2.2).
    fn geometry(
        &mut self,
        frame: &Frame,
        timings: &mut StageTimings,
    ) -> (Vec<cells::Cell>, crate::cloud::Cloud) {
        let t = Instant::now();
        let projector = BackProjector::reuse(
            &mut self.projector,
            &self.calibration,
            frame.depth.width,
            frame.depth.height,
        );
        let range = (
            self.config.min_depth_m as f32,
            self.config.max_depth_m as f32,
        );
        let cloud = projector.smoothed_cloud(
            &frame.depth,
            self.config.cloud_stride_px,
            range.0,
            range.1,
            self.config.smoothing_radius_px,
        );
        timings.cloud_ms = ms_since(t);
        let t = Instant::now();
        let noise_at_1m = self.calibration.disparity.depth_sigma_m(1.0);
        let cells = cells::cells(
            &cloud.points,
            self.config.icp.cell_size_m,
            self.config.icp.min_points_per_cell,
            self.config.icp.flatness(noise_at_1m),
            self.config.icp.subdivide_cells,
        );
        timings.cells_ms = ms_since(t);
        (cells, cloud)
    }

    /// SIFT features of the frame and the keypoints' 3D points (§2.2.1.1,
    /// §2.2.1.4); `None` when the coarse step is off, or the frame is
    /// depth-only (then registered by ICP alone, as with a reference
    /// without features).
    pub fn features(&mut self, frame: &Frame, timings: &mut StageTimings) -> Option<FrameFeatures> {
        self.features_with(frame, timings, false)
    }

    /// [`Self::features`]; when `hurry`, the SIFT pyramid starts one octave
    /// up (at most at +1: the image halved), about a third of the work.
    fn features_with(
        &mut self,
        frame: &Frame,
        timings: &mut StageTimings,
        hurry: bool,
    ) -> Option<FrameFeatures> {
        let rgb = frame.rgb.as_ref().filter(|_| self.config.coarse.enabled)?;
        let projector = BackProjector::reuse(
            &mut self.projector,
            &self.calibration,
            frame.depth.width,
            frame.depth.height,
        );
        let range = (
            self.config.min_depth_m as f32,
            self.config.max_depth_m as f32,
        );
        let t = Instant::now();
        let grey = Plane::from_rgb(rgb.width, rgb.height, &rgb.data);
        let configured = &self.config.coarse.sift;
        let sift = if hurry && configured.first_octave < 1 {
            self.hurried.get_or_insert_with(|| {
                Sift::new(sift::SiftConfig {
                    first_octave: configured.first_octave + 1,
                    ..configured.clone()
                })
            })
        } else {
            &mut self.sift
        };
        let features = sift.detect(&grey);
        timings.sift_ms = ms_since(t);
        let t = Instant::now();
        let color_size = (rgb.width, rgb.height);
        if !self
            .projection
            .as_ref()
            .is_some_and(|p| p.fits(&frame.depth, color_size))
        {
            self.projection = Some(association::ColorProjection::new(
                &self.calibration,
                projector,
                color_size,
            ));
        }
        let projection = self.projection.as_ref().expect("set just above");
        let points = association::keypoint_points(
            features.keypoints.iter().map(|k| (k.x, k.y)),
            &frame.depth,
            projector,
            projection,
            &self.calibration,
            color_size,
            self.config.smoothing_radius_px,
            range,
        );
        timings.association_ms = ms_since(t);
        Some(FrameFeatures { features, points })
    }

    /// The frame with its cloud and cells and the given features (computed
    /// earlier by [`Self::features`], or none).
    pub fn prepare_with(
        &mut self,
        frame: &Frame,
        features: Option<std::sync::Arc<FrameFeatures>>,
    ) -> PreparedFrame {
        let start = Instant::now();
        let mut timings = StageTimings::default();
        let (cells, cloud) = self.geometry(frame, &mut timings);
        timings.total_ms = ms_since(start);
        PreparedFrame {
            index: frame.index,
            cells,
            cloud,
            features,
            timings,
        }
    }

    /// One frame ready to be either side of [`register_pair`]: prepared
    /// with `features` when they were computed earlier, else with its own;
    /// the stage times go into `timings`.
    pub fn registration_frame(
        &mut self,
        frame: &Frame,
        features: Option<std::sync::Arc<FrameFeatures>>,
        timings: &mut StageTimings,
    ) -> RegistrationFrame {
        let prepared = match features {
            Some(f) => self.prepare_with(frame, Some(f)),
            None => self.prepare(frame),
        };
        *timings = prepared.timings.clone();
        RegistrationFrame::from_prepared(prepared, frame.timestamp.0, timings)
    }

    /// Makes one frame ready for [`Registrar::register`].
    pub fn prepare(&mut self, frame: &Frame) -> PreparedFrame {
        let half = self.features_of(frame);
        self.complete(frame, half)
    }

    /// The first half of [`Self::prepare`]: SIFT and the keypoints' 3D
    /// points, the part that needs the colour image.
    pub fn features_of(&mut self, frame: &Frame) -> HalfPrepared {
        self.features_of_with(frame, false)
    }

    /// [`Self::features_of`], in a hurry or not (see `Self::features_with`).
    pub fn features_of_with(&mut self, frame: &Frame, hurry: bool) -> HalfPrepared {
        let start = Instant::now();
        let mut timings = StageTimings::default();
        let features = self
            .features_with(frame, &mut timings, hurry)
            .map(std::sync::Arc::new);
        timings.total_ms = ms_since(start);
        HalfPrepared {
            index: frame.index,
            features,
            timings,
        }
    }

    /// The second half: the cloud and its cells. Either half can run on
    /// either stage of the pipeline (see [`crate::pipeline`]); the result
    /// does not depend on which.
    pub fn complete(&mut self, frame: &Frame, half: HalfPrepared) -> PreparedFrame {
        assert_eq!(half.index, frame.index, "features of another frame");
        let mut prepared = self.prepare_with(frame, half.features);
        prepared.timings.sift_ms = half.timings.sift_ms;
        prepared.timings.association_ms = half.timings.association_ms;
        prepared.timings.total_ms += half.timings.total_ms;
        prepared
    }
}

/// A frame with its SIFT features only ([`Preparer::features_of`]).
pub struct HalfPrepared {
    index: usize,
    features: Option<std::sync::Arc<FrameFeatures>>,
    timings: StageTimings,
}

impl Registrar {
    pub fn new(config: RegistrationConfig, calibration: Calibration) -> Self {
        let preparer = Preparer::new(config.clone(), calibration.clone());
        Self {
            config,
            calibration,
            preparer,
            reference: None,
            last: None,
            recent: std::collections::VecDeque::new(),
            intervals: std::collections::VecDeque::new(),
            last_registered_t: None,
        }
    }

    /// The stream's frame interval, s: the median of the last intervals
    /// between frames, taking the one that ends at `t`.
    fn frame_interval(&mut self, t: f64) -> Option<f64> {
        const KEPT: usize = 31;
        if let Some((_, t_last)) = self.last {
            let dt = t - t_last;
            if dt > 0.0 && dt.is_finite() {
                if self.intervals.len() == KEPT {
                    self.intervals.pop_front();
                }
                self.intervals.push_back(dt);
            }
        }
        pair::median_interval(self.intervals.iter().copied())
    }

    /// Takes the registered pose `world_from_camera` at `t` into the
    /// velocity window: the registered frames of the last
    /// `velocity_window_s`, and the one before them.
    fn update_velocity(&mut self, world_from_camera: Pose, t: f64) {
        if self.recent.back().is_some_and(|&(_, last)| t <= last) {
            return;
        }
        self.recent.push_back((world_from_camera, t));
        let window = self.config.velocity_window_s;
        while self.recent.len() > 2 && t - self.recent[1].1 >= window {
            self.recent.pop_front();
        }
    }

    /// The motion over the velocity window (`oldest_from_newest`) and its
    /// length, s; none before two frames have registered.
    fn velocity(&self) -> Option<(Pose, f64)> {
        let (&(oldest, t0), &(newest, t1)) = (self.recent.front()?, self.recent.back()?);
        (t1 > t0).then(|| (renormalized(&(oldest.inverse() * newest)), t1 - t0))
    }

    /// The predicted `world_from_camera` at time `t`: the last motion
    /// extrapolated, up to `max_prediction_s` past the last registered
    /// frame; the last pose from there on, and for a time that goes back.
    fn predict(&self, t: f64) -> Pose {
        let Some((world_from_last, t_last)) = self.last else {
            return Pose::identity();
        };
        let horizon = self.last_registered_t.map_or(t_last, |r| r) + self.config.max_prediction_s;
        match (self.config.initial_guess, self.velocity()) {
            (InitialGuess::ConstantVelocity, Some((motion, dt))) if dt > 0.0 && t > t_last => {
                let until = t.min(horizon);
                if until <= t_last {
                    return world_from_last;
                }
                renormalized(&(world_from_last * scale_motion(&motion, (until - t_last) / dt)))
            }
            _ => world_from_last,
        }
    }

    /// The cloud and cells of a frame whose features were found elsewhere
    /// ([`Preparer::complete`] with this registrar's own preparer).
    pub fn complete(&mut self, frame: &Frame, half: HalfPrepared) -> PreparedFrame {
        self.preparer.complete(frame, half)
    }

    /// Prepares and registers one frame.
    pub fn process(&mut self, frame: &Frame) -> FrameRegistration {
        let prepared = self.preparer.prepare(frame);
        self.register(frame, prepared)
    }

    /// Registers `frame`, its features readied by a [`Preparer`] with the
    /// same configuration and calibration, against the reference frame by
    /// [`register_pair`]. `timings.total_ms` is the sum of both steps' wall
    /// times.
    pub fn register(&mut self, frame: &Frame, prepared: PreparedFrame) -> FrameRegistration {
        let start = Instant::now();
        assert_eq!(prepared.index, frame.index, "features of another frame");
        let mut timings = prepared.timings.clone();
        let prepare_ms = timings.total_ms;
        let t = frame.timestamp.0;
        let current =
            std::sync::Arc::new(RegistrationFrame::from_prepared(prepared, t, &mut timings));
        let mut out = FrameRegistration {
            index: current.index,
            timestamp: t,
            method: Method::First,
            depth_only: frame.is_depth_only(),
            world_from_camera: Pose::identity(),
            reference: None,
            ref_from_camera: None,
            covariance: None,
            coarse: None,
            icp: None,
            failure: None,
            weighting: None,
            points: current.points,
            centroids: current.centroids(),
            timings: StageTimings::default(),
            frame: Some(std::sync::Arc::clone(&current)),
        };
        let Some(reference) = self.reference.take() else {
            self.last = Some((Pose::identity(), t));
            self.reference = Some(Reference {
                frame: current,
                world_from_ref: Pose::identity(),
            });
            timings.total_ms = prepare_ms + ms_since(start);
            out.timings = timings;
            return out;
        };
        out.reference = Some(reference.frame.index);
        let predicted = self.predict(t);
        let guess = reference.world_from_ref.inverse() * predicted;
        let interval = self.frame_interval(t);
        let options = PairOptions {
            frames_apart: pair::frames_apart(
                current.index.saturating_sub(reference.frame.index),
                t - reference.frame.timestamp,
                interval,
            ),
            min_coarse_correspondences: None,
            coarse: None,
        };
        let pair = register_pair(
            &reference.frame,
            &current,
            &guess,
            options,
            &self.config,
            &self.calibration,
            &mut timings,
        );
        out.coarse = pair.coarse;
        out.icp = pair.icp;
        out.weighting = pair.weighting;
        let t_last = self.last.map_or(t, |(_, t_last)| t_last);
        match pair.outcome {
            Ok(relative) => {
                let ref_from_cur = relative.ref_from_cur;
                let world_from_camera = renormalized(&(reference.world_from_ref * ref_from_cur));
                out.method = pair.method;
                out.world_from_camera = world_from_camera;
                out.ref_from_camera = Some(ref_from_cur);
                out.covariance = Some(relative.covariance);
                // After the prediction held still (tracking lost for longer
                // than `max_prediction_s`), the motion since the last
                // predicted pose is not a velocity: start afresh.
                let resumed = self
                    .last_registered_t
                    .is_some_and(|r| t_last - r > self.config.max_prediction_s);
                self.last_registered_t = Some(t);
                if resumed {
                    self.recent.clear();
                }
                self.update_velocity(world_from_camera, t);
                let moved = MotionGate {
                    translation_m: self.config.keyframe_translation_m,
                    rotation_deg: self.config.keyframe_rotation_deg,
                }
                .passed_by(&ref_from_cur);
                self.reference = if moved {
                    Some(Reference {
                        frame: current,
                        world_from_ref: world_from_camera,
                    })
                } else {
                    Some(reference)
                };
            }
            Err(failure) => {
                out.method = Method::Failed;
                out.world_from_camera = predicted;
                out.failure = Some(failure);
                self.reference = Some(reference);
            }
        }
        self.last = Some((out.world_from_camera, t));
        timings.total_ms = prepare_ms + ms_since(start);
        out.timings = timings;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    /// A registrar fed registered poses moving 1 cm a frame along x at
    /// 30 Hz, the fifth 13 mm off (one noisy registration, as at 320×240):
    /// its prediction for the next frame, and the true next pose.
    fn predicted_after_a_noisy_pose(window_s: f64) -> (Pose, Pose) {
        let config = RegistrationConfig {
            velocity_window_s: window_s,
            ..RegistrationConfig::default()
        };
        let mut r = Registrar::new(config, Calibration::kinect_default());
        let at = |k: usize| {
            Pose::from_parts(
                Vector3::new(0.01 * k as f64, 0.0, 0.0).into(),
                UnitQuaternion::identity(),
            )
        };
        let dt = 1.0 / 30.0;
        for k in 0..=5 {
            let mut pose = at(k);
            if k == 5 {
                pose.translation.vector.y += 0.013;
            }
            let t = k as f64 * dt;
            r.update_velocity(pose, t);
            r.last = Some((pose, t));
            r.last_registered_t = Some(t);
        }
        (r.predict(6.0 * dt), at(6))
    }

    #[test]
    fn one_noisy_registration_skews_the_windowed_velocity_by_a_fraction_of_its_error() {
        let skew = |window_s| {
            let (predicted, truth) = predicted_after_a_noisy_pose(window_s);
            (predicted.translation.vector - truth.translation.vector).norm()
        };
        // The last interval alone carries the 13 mm into the next frame
        // (26 mm off); the window over 0.2 s (5 intervals here) a fifth of it.
        let (last_interval, windowed) = (skew(0.0), skew(0.2));
        assert!((last_interval - 0.026).abs() < 1e-9, "{last_interval}");
        assert!((windowed - 0.013 * 1.2).abs() < 1e-9, "{windowed}");
        // A frame with no newer time (delivered twice) leaves it as it was.
        let config = RegistrationConfig::default();
        let mut r = Registrar::new(config, Calibration::kinect_default());
        r.update_velocity(Pose::identity(), 1.0);
        r.update_velocity(Pose::identity(), 1.0);
        assert!(r.velocity().is_none() && r.recent.len() == 1);
    }
}
