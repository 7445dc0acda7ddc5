//! File names of a session or output directory (docs/formats.md: "A
//! recording, and a kinectd session" and "The outputs").

use std::path::{Path, PathBuf};

pub use crate::source::fakenect::INDEX_FILE;

pub use crate::source::replay::MANIFEST_FILE;
pub const CALIBRATION_FILE: &str = "calibration.toml";
pub const GROUNDTRUTH_FILE: &str = "groundtruth.txt";
pub const ODOMETRY_FILE: &str = "odometry.tum";
pub const TRAJECTORY_FILE: &str = "trajectory.tum";
pub const MAP_FILE: &str = "map.ply";
pub const MESH_FILE: &str = "mesh.ply";
pub const LANDMARKS_FILE: &str = "landmarks.ply";
pub const REPORT_FILE: &str = "report.json";
pub const REPORT_HTML_FILE: &str = "report.html";
pub const GRAPH_FILE: &str = "graph.g2o";
/// `kinectd export`'s files when no `--out` is given.
pub const EXPORT_DIR: &str = "export";
/// `kinectd merge`: one folder per merged session, under the output directory.
pub const MERGED_SESSIONS_DIR: &str = "sessions";
/// The per-frame lines of report.json while the session runs ([`crate::pipeline::frame_log`]).
pub const FRAME_LOG_FILE: &str = "report.frames.jsonl";

/// The paths of one output directory.
#[derive(Debug, Clone)]
pub struct OutputDir {
    pub root: PathBuf,
}

impl OutputDir {
    pub fn new(root: &Path) -> Self {
        Self {
            root: root.to_owned(),
        }
    }

    /// The directory's own name: what the service, the report and the
    /// live view call the session.
    pub fn name(&self) -> String {
        self.root
            .file_name()
            .unwrap_or(self.root.as_os_str())
            .to_string_lossy()
            .into_owned()
    }

    pub fn odometry(&self) -> PathBuf {
        self.root.join(ODOMETRY_FILE)
    }

    pub fn trajectory(&self) -> PathBuf {
        self.root.join(TRAJECTORY_FILE)
    }

    pub fn map(&self) -> PathBuf {
        self.root.join(MAP_FILE)
    }

    pub fn report(&self) -> PathBuf {
        self.root.join(REPORT_FILE)
    }

    pub fn mesh(&self) -> PathBuf {
        self.root.join(MESH_FILE)
    }

    /// The bundle adjustment's landmarks.
    pub fn landmarks(&self) -> PathBuf {
        self.root.join(LANDMARKS_FILE)
    }

    /// Where `kinectd export` writes without `--out`.
    pub fn exports(&self) -> PathBuf {
        self.root.join(EXPORT_DIR)
    }

    /// `kinectd merge`'s outputs for one of the sessions it merged:
    /// `sessions/NAME/` (its trajectory.tum, and map.ply when it shares no
    /// place with the others).
    pub fn merged_session(&self, name: &str) -> OutputDir {
        OutputDir::new(&self.root.join(MERGED_SESSIONS_DIR).join(name))
    }

    /// The figures: `report.html`, drawn from the other outputs.
    pub fn report_html(&self) -> PathBuf {
        self.root.join(REPORT_HTML_FILE)
    }

    pub fn frame_log(&self) -> PathBuf {
        self.root.join(FRAME_LOG_FILE)
    }

    pub fn graph(&self) -> PathBuf {
        self.root.join(GRAPH_FILE)
    }

    pub fn groundtruth(&self) -> PathBuf {
        self.root.join(GROUNDTRUTH_FILE)
    }

    pub fn calibration(&self) -> PathBuf {
        self.root.join(CALIBRATION_FILE)
    }

    pub fn manifest(&self) -> PathBuf {
        self.root.join(MANIFEST_FILE)
    }

    pub fn index(&self) -> PathBuf {
        self.root.join(INDEX_FILE)
    }

    /// True when the directory already holds a recording (frames that must
    /// never be overwritten).
    pub fn holds_recording(&self) -> bool {
        self.index().exists()
    }
}
