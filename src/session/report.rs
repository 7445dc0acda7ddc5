//! `report.json`: per-frame statistics and timings, totals, drops, and the
//! configuration and calibration used.

use serde::{Deserialize, Serialize};

use crate::geometry::se3::tum_from_pose;

use crate::geometry::Pose;
use crate::registration::weights::Weighting;
use crate::registration::{
    CoarseReport, FrameRegistration, IcpStats, Method, RegistrationFailure, StageTimings,
};

/// One frame's line in the report.
#[derive(Debug, Clone, Serialize)]
pub struct FrameReport {
    pub index: usize,
    pub timestamp: f64,
    pub method: Method,
    /// No colour image came with the depth image (the colour stream
    /// stalled): ICP alone registered the frame, and it gives the map no
    /// points. Absent when false.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub depth_only: bool,
    /// The frame this one was registered against.
    pub reference: Option<usize>,
    pub points: usize,
    pub centroids: usize,
    /// The coarse step (§2.2.1): keypoints, matches, RANSAC inliers,
    /// correspondences with depth; absent for the first frame or when disabled.
    pub coarse: Option<CoarseReport>,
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
            depth_only: r.depth_only,
            reference: r.reference,
            points: r.points,
            centroids: r.centroids,
            coarse: r.coarse.clone(),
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
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Drops {
    /// Dropped (oldest first) because the registration queue was full.
    pub registration_queue: u64,
    /// Lost because the recorder queue overflowed (an error: the recorder is lossless by design).
    pub record_queue: u64,
    /// Frames the recorder could not write.
    pub record_errors: u64,
    /// Frames not recorded because the recording stopped for disk space
    /// (the first is the one that did not fit).
    pub disk_full: u64,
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
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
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
    /// Live frames whose SIFT started one octave up because frames were
    /// waiting behind them (`[pipeline] catch_up`).
    pub caught_up: u64,
    pub drops: Drops,
    pub unpaired_rgb: usize,
    pub unpaired_depth: usize,
    /// Registered frames of a depth image alone, far from every colour
    /// image (`source::pairing::DEPTH_ONLY_AFTER_S`).
    pub depth_only: usize,
    /// Odometry edges whose covariance could not be inverted; graph.g2o gives
    /// them a weak fallback information (1 cm, 1°).
    pub fallback_information_edges: usize,
    /// Wall time of each phase of the command, seconds (filled in when the
    /// post-session stage has run).
    pub phases_s: Phases,
}

/// Where a command's wall time went, seconds: the live registration, then
/// the post-session stage's steps one after another.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Phases {
    pub registration: f64,
    pub re_registration: f64,
    pub loop_closure: f64,
    pub adjustment: f64,
    pub map: f64,
    pub writing: f64,
    /// Registration plus the whole post-session stage.
    pub total: f64,
}

impl Phases {
    /// The phases of a run that registered for `registration_s` and whose
    /// post-session stage took `post`.
    pub fn new(registration_s: f64, post: Option<&crate::adjust::PostTimings>) -> Self {
        let mut phases = Phases {
            registration: registration_s,
            total: registration_s,
            ..Phases::default()
        };
        if let Some(p) = post {
            phases.re_registration = p.recovery_ms / 1e3;
            phases.loop_closure = p.loop_closure_ms() / 1e3;
            phases.adjustment = p.adjustment_ms / 1e3;
            phases.map = p.map_ms / 1e3;
            phases.writing = p.writing_ms / 1e3;
            phases.total += p.total_ms / 1e3;
        }
        phases
    }

    /// One line for the terminal.
    pub fn line(&self) -> String {
        format!(
            "registration {:.1} s, re-registration {:.1} s, loop closure {:.1} s, adjustment {:.2} s, map {:.1} s, writing {:.1} s; total {:.1} s",
            self.registration,
            self.re_registration,
            self.loop_closure,
            self.adjustment,
            self.map,
            self.writing,
            self.total
        )
    }
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub software: String,
    pub input: serde_json::Value,
    pub calibration: serde_json::Value,
    pub config: serde_json::Value,
    /// Why the frames stopped.
    pub ending: crate::session::Ending,
    /// Live captures: the device and the driver's counters.
    pub acquisition: Option<serde_json::Value>,
    pub totals: Totals,
    pub post_session: Option<crate::adjust::PostSession>,
    pub bad_frames: Vec<BadFrame>,
    /// The three weightings of the coarse step on the same pairs (paper, Figs. 11–13).
    pub weighting_comparison: Option<WeightingTable>,
    /// One line a frame, streamed from the session's [`super::frame_log`].
    pub frames: super::frame_log::LoggedFrames,
}

/// One weighting's solution of one pair.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModeResult {
    pub weights: Weighting,
    /// Unweighted RMS of the keypoint discrepancies under this solution, m (Fig. 11).
    pub rmse_m: f64,
    /// |Δt| and the rotation angle between this solution and the unweighted one (Fig. 13).
    pub closure_distance_m: f64,
    pub closure_angle_deg: f64,
}

/// One pair of the comparison.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WeightingRow {
    pub index: usize,
    pub reference: Option<usize>,
    /// RANSAC inliers (Fig. 12) and those with depth in both frames.
    pub ransac_inliers: usize,
    pub correspondences: usize,
    pub modes: Vec<ModeResult>,
}

/// One weighting over the whole run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModeSummary {
    pub weights: Weighting,
    pub mean_rmse_m: f64,
    pub mean_closure_distance_m: f64,
    pub max_closure_distance_m: f64,
    pub mean_closure_angle_deg: f64,
    pub max_closure_angle_deg: f64,
    /// The pairs' solutions chained over the run, compared with the chained
    /// unweighted ones at the last pair: how far the weighting moves the end.
    pub chained_distance_m: f64,
    pub chained_angle_deg: f64,
}

/// The comparison of the weightings, built from every frame whose coarse
/// step solved (the trajectory itself uses `used`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WeightingTable {
    pub used: Option<Weighting>,
    pub pairs: usize,
    pub summary: Vec<ModeSummary>,
    pub rows: Vec<WeightingRow>,
}

fn difference(a: &Pose, b: &Pose) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        (a.rotation * b.rotation.inverse()).angle().to_degrees(),
    )
}

/// Builds a [`WeightingTable`] frame by frame, as registrations come.
#[derive(Default)]
pub struct WeightingTableBuilder {
    rows: Vec<WeightingRow>,
    chains: Vec<(Weighting, Pose)>,
    used: Option<Weighting>,
}

impl WeightingTableBuilder {
    /// Takes frame `r`'s comparison, if it carries one.
    pub fn offer(&mut self, r: &FrameRegistration) {
        let Some(cmp) = &r.weighting else { return };
        let Some(none) = cmp.solutions.iter().find(|s| s.weights == Weighting::None) else {
            return;
        };
        self.used = self
            .used
            .or(r.coarse.as_ref().and_then(|c| c.stats.weights));
        let modes = cmp
            .solutions
            .iter()
            .map(|s| {
                let (closure_distance_m, closure_angle_deg) =
                    difference(&s.ref_from_cur, &none.ref_from_cur);
                ModeResult {
                    weights: s.weights,
                    rmse_m: s.rmse_m,
                    closure_distance_m,
                    closure_angle_deg,
                }
            })
            .collect();
        // Chain only pairs every weighting solved, so the chains stay comparable.
        for s in cmp.solutions.iter().filter(|_| cmp.solutions.len() == 3) {
            match self.chains.iter_mut().find(|c| c.0 == s.weights) {
                Some(c) => c.1 *= s.ref_from_cur,
                None => self.chains.push((s.weights, s.ref_from_cur)),
            }
        }
        self.rows.push(WeightingRow {
            index: r.index,
            reference: r.reference,
            ransac_inliers: r.coarse.as_ref().map_or(0, |c| c.stats.ransac_inliers),
            correspondences: cmp.correspondences,
            modes,
        });
    }

    /// `None` when no frame carried a comparison (`compare_weightings` off or no coarse result).
    pub fn finish(self) -> Option<WeightingTable> {
        let Self { rows, chains, used } = self;
        if rows.is_empty() {
            return None;
        }
        let chained_none = chains
            .iter()
            .find(|c| c.0 == Weighting::None)
            .map(|c| c.1)
            .unwrap_or_else(Pose::identity);
        let summary = [Weighting::None, Weighting::Z, Weighting::Xyz]
            .into_iter()
            .filter_map(|mode| {
                let results: Vec<&ModeResult> = rows
                    .iter()
                    .flat_map(|r| r.modes.iter().filter(|m| m.weights == mode))
                    .collect();
                if results.is_empty() {
                    return None;
                }
                let n = results.len() as f64;
                let mean =
                    |f: &dyn Fn(&ModeResult) -> f64| results.iter().map(|m| f(m)).sum::<f64>() / n;
                let max = |f: &dyn Fn(&ModeResult) -> f64| {
                    results.iter().map(|m| f(m)).fold(0.0, f64::max)
                };
                let (chained_distance_m, chained_angle_deg) = chains
                    .iter()
                    .find(|c| c.0 == mode)
                    .map_or((0.0, 0.0), |c| difference(&c.1, &chained_none));
                Some(ModeSummary {
                    weights: mode,
                    mean_rmse_m: mean(&|m| m.rmse_m),
                    mean_closure_distance_m: mean(&|m| m.closure_distance_m),
                    max_closure_distance_m: max(&|m| m.closure_distance_m),
                    mean_closure_angle_deg: mean(&|m| m.closure_angle_deg),
                    max_closure_angle_deg: max(&|m| m.closure_angle_deg),
                    chained_distance_m,
                    chained_angle_deg,
                })
            })
            .collect();
        Some(WeightingTable {
            used,
            pairs: rows.len(),
            summary,
            rows,
        })
    }
}
