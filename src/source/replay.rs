//! Opening a recording for replay, whatever its layout, and pacing it.

use std::path::Path;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::fakenect::{FakenectSource, INDEX_FILE};
use super::tum::{is_tum_folder, TumSource};
use super::{FrameSource, SourceError, SourceInfo, SourceKind};
use crate::frame::Frame;

/// How fast a replay delivers frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Pace {
    /// Sleep so frames arrive at their recorded times, as from the sensor.
    Recorded,
    /// As fast as the pipeline takes them.
    Fast,
}

/// A kinectd session is a fakenect recording with this manifest beside it.
pub const MANIFEST_FILE: &str = "session.toml";

/// Replay settings (`[replay]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// RGB and depth images further apart than this are not paired (TUM's
    /// `associate.py` uses 20 ms; half a frame period at 30 Hz is 16.7 ms).
    pub max_pair_gap_ms: f64,
    /// Units per metre of TUM depth PNGs.
    pub tum_depth_per_metre: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            max_pair_gap_ms: crate::trajectory::BENCHMARK_MAX_DT_S * 1e3,
            tum_depth_per_metre: super::tum::TUM_DEPTH_PER_METRE,
        }
    }
}

/// What layout a directory holds, if any kinectd can replay.
pub fn detect(input: &Path) -> Result<SourceKind, SourceError> {
    if !input.exists() {
        return Err(SourceError::NoInput {
            path: input.to_owned(),
        });
    }
    if !input.is_dir() {
        return Err(SourceError::NotARecording {
            path: input.to_owned(),
            reason: "it is not a directory".into(),
        });
    }
    if input.join(INDEX_FILE).is_file() {
        if input.join(MANIFEST_FILE).is_file() {
            Ok(SourceKind::Session)
        } else {
            Ok(SourceKind::Fakenect)
        }
    } else if is_tum_folder(input) {
        Ok(SourceKind::Tum)
    } else {
        Err(SourceError::NotARecording {
            path: input.to_owned(),
            reason: format!(
                "it has neither {INDEX_FILE} (fakenect recording or kinectd session) nor rgb.txt and depth.txt (TUM RGB-D folder)"
            ),
        })
    }
}

/// A recording opened by its layout.
enum Opened {
    Fakenect(FakenectSource),
    Tum(TumSource),
}

fn open_layout(input: &Path, config: &ReplayConfig) -> Result<Opened, SourceError> {
    let tolerance_s = config.max_pair_gap_ms * 1e-3;
    Ok(match detect(input)? {
        kind @ (SourceKind::Session | SourceKind::Fakenect) => {
            Opened::Fakenect(FakenectSource::open(input, kind, tolerance_s)?)
        }
        SourceKind::Tum => Opened::Tum(TumSource::open(
            input,
            tolerance_s,
            config.tum_depth_per_metre,
        )?),
        SourceKind::Synthetic | SourceKind::Device | SourceKind::Merged => {
            unreachable!("detect returns only recorded layouts")
        }
    })
}

/// Opens any replayable input, frame after frame.
pub fn open(input: &Path, config: &ReplayConfig) -> Result<Box<dyn FrameSource>, SourceError> {
    Ok(match open_layout(input, config)? {
        Opened::Fakenect(s) => Box::new(s),
        Opened::Tum(s) => Box::new(s),
    })
}

/// Opens any replayable input for reading frames by index.
pub fn open_reader(
    input: &Path,
    config: &ReplayConfig,
) -> Result<Box<dyn super::FrameReader>, SourceError> {
    Ok(match open_layout(input, config)? {
        Opened::Fakenect(s) => Box::new(s),
        Opened::Tum(s) => Box::new(s),
    })
}

/// Delivers the frames of `inner` at their recorded times.
pub struct Paced<S> {
    inner: S,
    /// Wall clock and recording time of the first frame.
    origin: Option<(Instant, f64)>,
}

impl<S: FrameSource> Paced<S> {
    pub fn new(inner: S) -> Self {
        Self {
            inner,
            origin: None,
        }
    }
}

impl<S: FrameSource> FrameSource for Paced<S> {
    fn info(&self) -> &SourceInfo {
        self.inner.info()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let frame = self.inner.next_frame()?;
        if let Some(f) = &frame {
            match self.origin {
                None => self.origin = Some((Instant::now(), f.timestamp.0)),
                Some((wall0, t0)) => {
                    let due = wall0 + Duration::from_secs_f64((f.timestamp.0 - t0).max(0.0));
                    let now = Instant::now();
                    if due > now {
                        // Replay pacing is the one place kinectd sleeps.
                        std::thread::sleep(due - now);
                    }
                }
            }
        }
        Ok(frame)
    }
}

impl FrameSource for Box<dyn FrameSource> {
    fn info(&self) -> &SourceInfo {
        (**self).info()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        (**self).next_frame()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detect_explains_what_is_missing() {
        let dir = tempfile::tempdir().unwrap();
        let msg = detect(dir.path()).unwrap_err().to_string();
        assert!(
            msg.contains("INDEX.txt") && msg.contains("rgb.txt"),
            "{msg}"
        );
        let msg = detect(&dir.path().join("nope")).unwrap_err().to_string();
        assert!(msg.contains("does not exist"), "{msg}");
        std::fs::write(dir.path().join(INDEX_FILE), "").unwrap();
        assert_eq!(detect(dir.path()).unwrap(), SourceKind::Fakenect);
        std::fs::write(dir.path().join(MANIFEST_FILE), "").unwrap();
        assert_eq!(detect(dir.path()).unwrap(), SourceKind::Session);
    }
}
