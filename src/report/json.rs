//! `report.json`: per-frame statistics and timings, totals, drops, the
//! post-session stage, and the configuration and calibration used.
//!
//! One set of types writes it and reads it back ([`read`]): every field is
//! required, `Option` ones too (as `null`), so that a report from another
//! version, or a renamed field, is refused with the field's name instead of
//! read as zero.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::pipeline::frame_log::LoggedFrames;
use crate::pipeline::frame_report::FrameReport;
use crate::pipeline::totals::{BadFrame, Totals};
use crate::pipeline::weighting::WeightingTable;

/// The whole report. Written with its frames streamed from the session's
/// frame log ([`LoggedFrames`]); read back with them in memory.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report<Frames = LoggedFrames> {
    pub software: String,
    pub input: serde_json::Value,
    pub calibration: serde_json::Value,
    pub config: serde_json::Value,
    /// Why the frames stopped.
    pub ending: crate::pipeline::Ending,
    /// Live captures: the device and the driver's counters.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub acquisition: Option<serde_json::Value>,
    pub totals: Totals,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub post_session: Option<crate::adjust::PostSession>,
    pub bad_frames: Vec<BadFrame>,
    /// The three weightings of the coarse step on the same pairs (paper, Figs. 11–13).
    #[serde(deserialize_with = "crate::io::json::required")]
    pub weighting_comparison: Option<WeightingTable>,
    /// One line a frame.
    pub frames: Frames,
}

/// A report as read back.
pub type ReadReport = Report<Vec<FrameReport>>;

/// Why `report.json` could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not a kinectd report (line {line}, column {column}): {problem}", path.display())]
    Json {
        path: std::path::PathBuf,
        line: usize,
        column: usize,
        problem: String,
    },
}

impl ReadError {
    /// True when the file is not there at all.
    pub fn is_missing(&self) -> bool {
        matches!(self, ReadError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound)
    }
}

/// Reads `report.json` through the writer's own types, streamed from the
/// file (a 30-minute session's report is hundreds of MB).
pub fn read(path: &Path) -> Result<ReadReport, ReadError> {
    let file = std::fs::File::open(path).map_err(|source| ReadError::Io {
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_reader(std::io::BufReader::with_capacity(1 << 16, file)).map_err(|e| {
        if e.is_io() {
            ReadError::Io {
                path: path.to_owned(),
                source: e.into(),
            }
        } else {
            ReadError::Json {
                path: path.to_owned(),
                line: e.line(),
                column: e.column(),
                problem: e.to_string(),
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::Ending;
    use crate::registration::Method;

    fn written(dir: &Path) -> (std::path::PathBuf, String) {
        let report: ReadReport = Report {
            software: "kinectd test".into(),
            input: serde_json::json!({ "kind": "tum" }),
            calibration: serde_json::json!({}),
            config: serde_json::json!({}),
            ending: Ending::EndOfInput,
            acquisition: None,
            totals: Totals::default(),
            post_session: None,
            bad_frames: Vec::new(),
            weighting_comparison: None,
            frames: vec![
                FrameReport::example(0, Method::First),
                FrameReport::example(1, Method::Failed),
            ],
        };
        let path = dir.join("report.json");
        crate::io::json::write_json(&path, &report).unwrap();
        (path.clone(), std::fs::read_to_string(&path).unwrap())
    }

    #[test]
    fn a_report_reads_back_through_the_writers_types() {
        let dir = tempfile::tempdir().unwrap();
        let (path, text) = written(dir.path());
        let back = read(&path).unwrap();
        assert_eq!(serde_json::to_string_pretty(&back).unwrap() + "\n", text);
        assert_eq!(back.frames[1].method, Method::Failed);
    }

    #[test]
    fn a_renamed_or_missing_field_is_refused_by_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let (path, text) = written(dir.path());
        for (from, to, named) in [
            (
                "\"mean_registration_ms\"",
                "\"mean_ms\"",
                "mean_registration_ms",
            ),
            // An Option field: absent is not null.
            ("\"acquisition\": null,", "", "acquisition"),
            ("\"sigma_rotation_rad\": null,", "", "sigma_rotation_rad"),
        ] {
            assert!(text.contains(from), "{from}");
            std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
            let e = read(&path).unwrap_err().to_string();
            assert!(
                e.contains("report.json") && e.contains(&format!("missing field `{named}`")),
                "{e}"
            );
        }
        assert!(read(&dir.path().join("none.json"))
            .unwrap_err()
            .is_missing());
    }
}
