//! The run's figures in `report.json`: frames, rates, every drop by cause,
//! and where the command's wall time went.

use serde::{Deserialize, Serialize};

/// Frames the pipeline could not take, by cause.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BadFrame {
    pub index: usize,
    pub error: String,
}

/// Whole-run figures.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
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
    /// `--continue DIR`: the earlier session, and the first frame that
    /// relocalised into its map (`null`: none did, and the session keeps its
    /// own frame). Absent for a session that continues none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continued: Option<Continued>,
}

/// A session continued in an earlier one's map.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Continued {
    pub session: String,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub joined_at: Option<usize>,
}

/// Where a command's wall time went, seconds: the live registration, then
/// the post-session stage's steps one after another.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Phases {
    pub registration: f64,
    pub re_registration: f64,
    pub loop_closure: f64,
    pub adjustment: f64,
    /// The bundle adjustment, all its weightings (absent in reports from before it).
    #[serde(default)]
    pub bundle: f64,
    pub map: f64,
    /// The mesh: fusion and isosurface (absent in reports from before it).
    #[serde(default)]
    pub mesh: f64,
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
            phases.bundle = p.bundle_ms / 1e3;
            phases.map = p.map_ms / 1e3;
            phases.mesh = p.mesh_ms / 1e3;
            phases.writing = p.writing_ms / 1e3;
            phases.total += p.total_ms / 1e3;
        }
        phases
    }

    /// One line for the terminal.
    pub fn line(&self) -> String {
        format!(
            "registration {:.1} s, re-registration {:.1} s, loop closure {:.1} s, adjustment {:.2} s, bundle adjustment {:.2} s, map {:.1} s, mesh {:.1} s, writing {:.1} s; total {:.1} s",
            self.registration,
            self.re_registration,
            self.loop_closure,
            self.adjustment,
            self.bundle,
            self.map,
            self.mesh,
            self.writing,
            self.total
        )
    }
}
