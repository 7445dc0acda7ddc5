//! Sessions: the run report ([`report`]) and the lifecycle every command
//! shares ([`runner`]).

use serde::Serialize;

pub mod frame_log;
pub mod report;
pub mod runner;

/// Why the frames stopped.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Ending {
    /// The recording or walk had no more frames.
    EndOfInput,
    /// `stop` was set (Ctrl-C, a frame or time limit).
    Stopped,
    /// The live device stopped delivering frames.
    DeviceLost { serial: String, reason: String },
    /// The recording stopped: its disk was full, or a frame would have left
    /// less than `storage.min_free_mb`. The frames written are kept.
    DiskFull {
        dir: std::path::PathBuf,
        reason: String,
    },
    /// The process was killed or the power cut before the session ended;
    /// `kinectd adjust` finished it from what was on disk.
    Interrupted,
}
