//! `session.toml`: what a recording is (device, modes, calibration, software).
//! Written when recording starts (`complete = false`) and again when it ends.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// The manifest of a session directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// `kinectd X.Y.Z`.
    pub software: String,
    /// Seconds since the Unix epoch when recording started.
    pub created_unix_s: f64,
    /// `device`, `synthetic`, …
    pub source: String,
    /// Device serial number (`synthetic-seed-N` for the synthetic source).
    pub device_serial: String,
    /// Video mode: `rgb` or `ir`, and its size.
    pub video: String,
    pub width: usize,
    pub height: usize,
    /// Depth mode: `11bit` (raw disparity).
    pub depth: String,
    /// The calibration file in the session directory.
    pub calibration: String,
    /// Frames (RGB + depth pairs) recorded; final once `complete`.
    pub frames: usize,
    /// False while recording, or if the recorder never finished (the
    /// process was killed, or the power cut).
    pub complete: bool,
    /// An unfinished session that `kinectd adjust` finished from what was
    /// on disk (`complete` stays false: the recording did not end cleanly).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recovered: Option<Recovered>,
}

/// How an unfinished session was finished.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recovered {
    /// Seconds since the Unix epoch.
    pub at_unix_s: f64,
    /// The frames read from the recording, up to its last listed one.
    pub frames: usize,
    /// What the repair changed ("" when nothing needed it), e.g. a torn
    /// last line of INDEX.txt left out.
    pub repairs: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not a valid session manifest: {message}", path.display())]
    Parse {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("cannot write {}: the manifest does not encode as TOML: {source}", path.display())]
    Encode {
        path: std::path::PathBuf,
        source: toml::ser::Error,
    },
    #[error(transparent)]
    Write(#[from] crate::io::WriteError),
}

fn now_unix_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl Manifest {
    /// The manifest of a recording that starts now (`complete = false`).
    pub fn started(
        source: &str,
        device_serial: &str,
        video: &str,
        width: usize,
        height: usize,
        calibration: &str,
    ) -> Self {
        Self {
            software: format!("kinectd {}", env!("CARGO_PKG_VERSION")),
            created_unix_s: now_unix_s(),
            source: source.to_owned(),
            device_serial: device_serial.to_owned(),
            video: video.to_owned(),
            width,
            height,
            depth: "11bit".into(),
            calibration: calibration.to_owned(),
            frames: 0,
            complete: false,
            recovered: None,
        }
    }

    /// This unfinished manifest, marked recovered with `frames` frames.
    pub fn save_recovered(
        &self,
        frames: usize,
        repairs: String,
        path: &Path,
    ) -> Result<(), ManifestError> {
        Manifest {
            frames,
            recovered: Some(Recovered {
                at_unix_s: now_unix_s(),
                frames,
                repairs,
            }),
            ..self.clone()
        }
        .save(path)
    }

    /// Saves this manifest as finished with `frames` frames.
    pub fn save_finished(&self, frames: usize, path: &Path) -> Result<(), ManifestError> {
        Manifest {
            frames,
            complete: true,
            ..self.clone()
        }
        .save(path)
    }

    pub fn load(path: &Path) -> Result<Self, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|source| ManifestError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses the text of a `session.toml` read from `path` (named in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ManifestError> {
        toml::from_str(text).map_err(|e| ManifestError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().to_owned(),
        })
    }

    pub fn save(&self, path: &Path) -> Result<(), ManifestError> {
        let body = toml::to_string(self).map_err(|source| ManifestError::Encode {
            path: path.to_owned(),
            source,
        })?;
        let text = format!("# kinectd session manifest\n{body}");
        Ok(crate::io::write_atomically(path, text.as_bytes())?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manifest_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let m = Manifest {
            software: "kinectd 0.1.0".into(),
            created_unix_s: 1.5e9,
            source: "synthetic".into(),
            device_serial: "synthetic-seed-1".into(),
            video: "rgb".into(),
            width: 640,
            height: 480,
            depth: "11bit".into(),
            calibration: "calibration.toml".into(),
            frames: 3,
            recovered: None,
            complete: true,
        };
        let p = dir.path().join("session.toml");
        m.save(&p).unwrap();
        assert_eq!(Manifest::load(&p).unwrap(), m);
        std::fs::write(&p, "software = 3\n").unwrap();
        assert!(Manifest::load(&p)
            .unwrap_err()
            .to_string()
            .contains("session.toml"));
    }
}
