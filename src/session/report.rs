//! `report.json`: per-frame statistics and timings, totals, drops, and the
//! configuration and calibration used.

use serde::Serialize;

use crate::pipeline::frame_log::LoggedFrames;
use crate::pipeline::totals::{BadFrame, Totals};
use crate::pipeline::weighting::WeightingTable;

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
    pub post_session: Option<crate::adjust::PostSession>,
    pub bad_frames: Vec<BadFrame>,
    /// The three weightings of the coarse step on the same pairs (paper, Figs. 11–13).
    pub weighting_comparison: Option<WeightingTable>,
    /// One line a frame, streamed from the session's [`crate::pipeline::frame_log`].
    pub frames: LoggedFrames,
}
