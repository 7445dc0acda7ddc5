//! `report.json`: per-frame statistics and timings, totals, drops, and the
//! configuration and calibration used.

use serde::Serialize;

use crate::geometry::se3::tum_from_pose;

use crate::registration::{FrameRegistration, IcpStats, Method, RegistrationFailure, StageTimings};

/// One frame's line in the report.
#[derive(Debug, Clone, Serialize)]
pub struct FrameReport {
    pub index: usize,
    pub timestamp: f64,
    pub method: Method,
    /// The frame this one was registered against.
    pub reference: Option<usize>,
    pub points: usize,
    pub centroids: usize,
    pub icp: Option<IcpStats>,
    /// Present when registration failed; the pose is then the prediction.
    pub failure: Option<FailureReport>,
    /// `reference_from_camera` as TUM numbers `tx ty tz qx qy qz qw`: the
    /// edge the global adjustment will use.
    pub relative_pose: Option<[f64; 7]>,
    /// Its 6×6 covariance, row-major, parameters (ω, φ, κ, tx, ty, tz) in rad and m.
    pub covariance: Option<Vec<f64>>,
    /// σ of the relative rotation (rad) and translation (m): the covariance's diagonal.
    pub sigma_rotation_rad: Option<[f64; 3]>,
    pub sigma_translation_m: Option<[f64; 3]>,
    pub timings_ms: StageTimings,
}

#[derive(Debug, Clone, Serialize)]
pub struct FailureReport {
    pub message: String,
    #[serde(flatten)]
    pub detail: RegistrationFailure,
}

impl FrameReport {
    pub fn from_registration(r: &FrameRegistration) -> Self {
        let sigma = |c: &nalgebra::Matrix6<f64>, k0: usize| {
            [0, 1, 2].map(|k| c[(k0 + k, k0 + k)].max(0.0).sqrt())
        };
        let sigma_rotation_rad = r.covariance.as_ref().map(|c| sigma(c, 0));
        let sigma_translation_m = r.covariance.as_ref().map(|c| sigma(c, 3));
        Self {
            index: r.index,
            timestamp: r.timestamp,
            method: r.method,
            reference: r.reference,
            points: r.points,
            centroids: r.centroids,
            icp: r.icp.clone(),
            relative_pose: r.ref_from_camera.as_ref().map(tum_from_pose),
            covariance: r.covariance.map(|c| c.transpose().as_slice().to_vec()),
            failure: r.failure.clone().map(|f| FailureReport {
                message: f.to_string(),
                detail: f,
            }),
            sigma_translation_m,
            sigma_rotation_rad,
            timings_ms: r.timings.clone(),
        }
    }
}

/// Frames the pipeline could not take, by cause.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Drops {
    /// Dropped (oldest first) because the registration queue was full.
    pub registration_queue: u64,
    /// Lost because the recorder queue overflowed (an error: the recorder is lossless by design).
    pub record_queue: u64,
    /// Frames the recorder could not write.
    pub record_errors: u64,
    /// Frames the source could not read (corrupt or missing files).
    pub bad_frames: u64,
}

/// A frame the source could not read.
#[derive(Debug, Clone, Serialize)]
pub struct BadFrame {
    pub index: usize,
    pub error: String,
}

/// Whole-run figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Totals {
    /// Frames registered (each has a line in odometry.tum and trajectory.tum).
    pub frames: usize,
    /// Frames the source delivered (more than `frames` when the registration
    /// queue dropped some, or when only recording).
    pub frames_in: usize,
    pub registered: usize,
    pub failed: usize,
    /// Frames registered per second of wall time, source start to last pose.
    pub fps: f64,
    pub wall_s: f64,
    pub mean_registration_ms: f64,
    pub drops: Drops,
    pub unpaired_rgb: usize,
    pub unpaired_depth: usize,
}

/// What the post-session stage did.
#[derive(Debug, Clone, Serialize)]
pub struct PostSession {
    /// False until the global adjustment (§2.3) is built; trajectory.tum is then a copy of odometry.tum.
    pub adjusted: bool,
    pub note: String,
    pub map_points: usize,
    pub map_voxel_m: f64,
    pub map_frames: usize,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub software: String,
    pub input: serde_json::Value,
    pub calibration: serde_json::Value,
    pub config: serde_json::Value,
    /// Why the frames stopped.
    pub ending: crate::pipeline::Ending,
    /// Live captures: the device and the driver's counters.
    pub acquisition: Option<serde_json::Value>,
    pub totals: Totals,
    pub post_session: Option<PostSession>,
    pub bad_frames: Vec<BadFrame>,
    pub frames: Vec<FrameReport>,
}
