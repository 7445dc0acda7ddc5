//! Pairwise registration (§2.2): each frame against the previous one.
//!
//! Built so far: the ICP refinement of §2.2.2 ([`icp`], over the cell
//! centroids of [`cells`] and the k-d tree of [`nn`]) and the rigid-body least
//! squares of eq. 15 ([`rigid`]). The coarse SIFT registration of §2.2.1 is not
//! built yet (issue #4); until it is, ICP starts from the motion prediction
//! chosen by `initial_guess`.
//!
//! [`Registrar`] holds the state between frames: the reference (the last
//! frame that registered), the chained `world_from_camera` (odometry) and the
//! last motion for the constant-velocity prediction. A frame that fails to
//! register gets the predicted pose, is marked failed with a typed reason,
//! and the next frame is registered against the same reference.

pub mod cells;
pub mod icp;
pub mod nn;
pub mod rigid;

use std::time::Instant;

use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

pub use self::icp::IcpStats;
use self::icp::{IcpConfig, IcpFailure};
use self::nn::KdIndex;
use crate::calibration::Calibration;
use crate::cloud::BackProjector;
use crate::frame::Frame;
use crate::geometry::se3::{renormalized, scale_motion};
use crate::geometry::Pose;

/// Where ICP starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialGuess {
    /// No motion since the previous frame.
    Identity,
    /// The previous frame's motion again, scaled to the frame interval.
    ConstantVelocity,
}

/// Registration settings (`[registration]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegistrationConfig {
    pub initial_guess: InitialGuess,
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
    /// A final RMSE above this is a failure.
    pub max_rmse_m: f64,
    /// Keep registering against the same reference frame until the sensor
    /// has moved this far from it (0: every frame is the next reference).
    pub keyframe_translation_m: f64,
    pub keyframe_rotation_deg: f64,
    pub icp: IcpConfig,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self {
            initial_guess: InitialGuess::ConstantVelocity,
            cloud_stride_px: 2,
            smoothing_radius_px: 2,
            min_depth_m: 0.4,
            max_depth_m: 6.0,
            max_translation_per_frame_m: 0.3,
            max_rotation_per_frame_deg: 20.0,
            max_rmse_m: 0.05,
            keyframe_translation_m: 0.0,
            keyframe_rotation_deg: 0.0,
            icp: IcpConfig::default(),
        }
    }
}

impl RegistrationConfig {
    pub fn validate(&self) -> Result<(), String> {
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
        self.icp.validate()
    }
}

/// How a frame's pose was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The first frame: the world origin.
    First,
    /// ICP from the motion prediction.
    Icp,
    /// Registration failed; the pose is the motion prediction.
    Failed,
}

/// Why a frame did not register.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum RegistrationFailure {
    #[error("ICP: {0}")]
    Icp(IcpFailure),
    #[error("ICP result moves {translation_m:.3} m and {rotation_deg:.1}° over {frames} frame interval(s), beyond the per-frame limits")]
    MotionTooLarge {
        translation_m: f64,
        rotation_deg: f64,
        frames: usize,
    },
    #[error("ICP ended with RMSE {rmse_m:.4} m, above the limit of {limit_m:.4} m")]
    RmseTooHigh { rmse_m: f64, limit_m: f64 },
}

/// Per-stage wall time of one frame, milliseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageTimings {
    pub cloud_ms: f64,
    pub cells_ms: f64,
    pub kdtree_ms: f64,
    pub icp_ms: f64,
    pub total_ms: f64,
}

/// The registration of one frame.
#[derive(Debug, Clone)]
pub struct FrameRegistration {
    pub index: usize,
    pub timestamp: f64,
    pub method: Method,
    /// Chained pose (odometry), the depth camera in the first frame's frame.
    pub world_from_camera: Pose,
    /// The frame registered against, and the relative pose and its covariance.
    pub reference: Option<usize>,
    pub ref_from_camera: Option<Pose>,
    pub covariance: Option<Matrix6<f64>>,
    pub icp: Option<IcpStats>,
    pub failure: Option<RegistrationFailure>,
    pub points: usize,
    pub centroids: usize,
    pub timings: StageTimings,
}

/// One frame made ready for registration: as search cloud now, as reference next.
struct Prepared {
    index: usize,
    cells: Vec<cells::Cell>,
    tree: KdIndex,
    points: usize,
}

struct Reference {
    frame: Prepared,
    world_from_ref: Pose,
}

/// Frame-to-frame registration state.
pub struct Registrar {
    config: RegistrationConfig,
    calibration: Calibration,
    projector: Option<BackProjector>,
    reference: Option<Reference>,
    /// Pose and time of the last frame seen (registered or predicted).
    last: Option<(Pose, f64)>,
    /// Motion over the last interval (`prev_from_curr`) and its length, s.
    velocity: Option<(Pose, f64)>,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl Registrar {
    pub fn new(config: RegistrationConfig, calibration: Calibration) -> Self {
        Self {
            config,
            calibration,
            projector: None,
            reference: None,
            last: None,
            velocity: None,
        }
    }

    fn prepare(&mut self, frame: &Frame, timings: &mut StageTimings) -> Prepared {
        let t = Instant::now();
        if !self
            .projector
            .as_ref()
            .is_some_and(|p| p.fits(&frame.depth))
        {
            self.projector = Some(BackProjector::new(
                &self.calibration,
                frame.depth.width,
                frame.depth.height,
            ));
        }
        let projector = self.projector.as_ref().expect("set just above");
        let cloud = projector.smoothed_cloud(
            &frame.depth,
            self.config.cloud_stride_px,
            self.config.min_depth_m as f32,
            self.config.max_depth_m as f32,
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
        let t = Instant::now();
        let points = cloud.points.len();
        let tree = KdIndex::with_edges(cloud.points, cloud.edges);
        timings.kdtree_ms = ms_since(t);

        Prepared {
            index: frame.index,
            cells,
            tree,
            points,
        }
    }

    /// The predicted `world_from_camera` at time `t`.
    fn predict(&self, t: f64) -> Pose {
        let Some((world_from_last, t_last)) = self.last else {
            return Pose::identity();
        };
        match (self.config.initial_guess, self.velocity) {
            (InitialGuess::ConstantVelocity, Some((motion, dt))) if dt > 0.0 => {
                renormalized(&(world_from_last * scale_motion(&motion, (t - t_last) / dt)))
            }
            _ => world_from_last,
        }
    }

    /// Registers one frame.
    pub fn process(&mut self, frame: &Frame) -> FrameRegistration {
        let start = Instant::now();
        let mut timings = StageTimings::default();
        let current = self.prepare(frame, &mut timings);
        let t = frame.timestamp.0;
        let mut out = FrameRegistration {
            index: frame.index,
            timestamp: t,
            method: Method::First,
            world_from_camera: Pose::identity(),
            reference: None,
            ref_from_camera: None,
            covariance: None,
            icp: None,
            failure: None,
            points: current.points,
            centroids: current.cells.len(),
            timings: StageTimings::default(),
        };
        let Some(reference) = self.reference.take() else {
            self.last = Some((Pose::identity(), t));
            self.reference = Some(Reference {
                frame: current,
                world_from_ref: Pose::identity(),
            });
            timings.total_ms = ms_since(start);
            out.timings = timings;
            return out;
        };
        let predicted = self.predict(t);
        let initial = reference.world_from_ref.inverse() * predicted;
        let t_icp = Instant::now();
        let result = icp::register(
            &reference.frame.cells,
            &current.tree,
            &initial,
            &self.config.icp,
        );
        timings.icp_ms = ms_since(t_icp);
        out.reference = Some(reference.frame.index);
        let outcome = result.map_err(RegistrationFailure::Icp).and_then(|r| {
            out.icp = Some(r.stats.clone());
            let frames = current.index.saturating_sub(reference.frame.index).max(1);
            let translation_m = r.ref_from_search.translation.vector.norm();
            let rotation_deg = r.ref_from_search.rotation.angle().to_degrees();
            if translation_m > self.config.max_translation_per_frame_m * frames as f64
                || rotation_deg > self.config.max_rotation_per_frame_deg * frames as f64
            {
                return Err(RegistrationFailure::MotionTooLarge {
                    translation_m,
                    rotation_deg,
                    frames,
                });
            }
            if r.stats.rmse_m > self.config.max_rmse_m {
                return Err(RegistrationFailure::RmseTooHigh {
                    rmse_m: r.stats.rmse_m,
                    limit_m: self.config.max_rmse_m,
                });
            }
            Ok(r)
        });
        let (world_from_last, t_last) = self.last.unwrap_or((Pose::identity(), t));
        match outcome {
            Ok(r) => {
                let world_from_camera =
                    renormalized(&(reference.world_from_ref * r.ref_from_search));
                out.method = Method::Icp;
                out.world_from_camera = world_from_camera;
                out.ref_from_camera = Some(r.ref_from_search);
                out.covariance = Some(r.covariance);
                if t > t_last {
                    self.velocity = Some((
                        renormalized(&(world_from_last.inverse() * world_from_camera)),
                        t - t_last,
                    ));
                }
                let moved = r.ref_from_search.translation.vector.norm()
                    >= self.config.keyframe_translation_m
                    || r.ref_from_search.rotation.angle().to_degrees()
                        >= self.config.keyframe_rotation_deg;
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
        timings.total_ms = ms_since(start);
        out.timings = timings;
        out
    }
}
