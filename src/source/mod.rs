//! Frame sources. The pipeline sees only [`FrameSource`]; it never knows
//! whether frames come from a device, a recording or the synthetic renderer.
//!
//! - [`replay`]: fakenect recordings (`INDEX.txt`), TUM RGB-D folders
//!   (`rgb.txt` + `depth.txt`) and kinectd session directories, with pacing.
//! - [`synthetic`]: a seeded, textured room rendered with the Kinect's noise
//!   along a known trajectory: the ground truth for tests and the demo.
//! - The live libfreenect driver is not built yet (issue #3).

pub mod fakenect;
pub mod pairing;
pub mod pnm;
pub mod replay;
pub mod synthetic;
pub mod tum;

use std::path::PathBuf;

use serde::Serialize;

use crate::frame::Frame;

/// What kind of input a source reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// A recording in libfreenect's fakenect layout.
    Fakenect,
    /// A kinectd session directory (fakenect layout + `session.toml`).
    Session,
    /// A TUM RGB-D benchmark folder.
    Tum,
    /// The synthetic renderer.
    Synthetic,
}

impl SourceKind {
    pub fn name(&self) -> &'static str {
        match self {
            SourceKind::Fakenect => "fakenect recording",
            SourceKind::Session => "kinectd session",
            SourceKind::Tum => "TUM RGB-D folder",
            SourceKind::Synthetic => "synthetic room",
        }
    }
}

/// What a source knows about itself before the first frame.
#[derive(Debug, Clone, Serialize)]
pub struct SourceInfo {
    pub kind: SourceKind,
    pub path: Option<PathBuf>,
    /// Number of frames it will produce, when known.
    pub frames: Option<usize>,
    /// RGB and depth images the time association left without a partner.
    pub unpaired_rgb: usize,
    pub unpaired_depth: usize,
    /// A ground-truth trajectory that comes with the input.
    pub groundtruth: Option<PathBuf>,
}

/// Errors of frame sources.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}, line {line}: expected {expected}, found {found:?}", path.display())]
    Index {
        path: PathBuf,
        line: usize,
        expected: String,
        found: String,
    },
    #[error("{}, line {line}, names {}, which does not exist", index.display(), file.display())]
    MissingFile {
        index: PathBuf,
        line: usize,
        file: PathBuf,
    },
    #[error("{} is not a recording kinectd can replay: {reason}", path.display())]
    NotARecording { path: PathBuf, reason: String },
    /// One frame could not be read; the source can go on with the next.
    #[error("frame {index} skipped: {reason}")]
    BadFrame { index: usize, reason: String },
}

impl SourceError {
    /// True when the source can continue after this error (a bad frame).
    pub fn is_recoverable(&self) -> bool {
        matches!(self, SourceError::BadFrame { .. })
    }
}

/// The next frame of a source that reads frames `0..len` by index: advances
/// `next`, and turns a failed read into a recoverable [`SourceError::BadFrame`].
pub(crate) fn next_indexed(
    next: &mut usize,
    len: usize,
    read: impl FnOnce(usize) -> Result<Frame, String>,
) -> Result<Option<Frame>, SourceError> {
    if *next >= len {
        return Ok(None);
    }
    let index = *next;
    *next += 1;
    read(index)
        .map(Some)
        .map_err(|reason| SourceError::BadFrame { index, reason })
}

/// A producer of RGB + depth frames.
pub trait FrameSource: Send {
    fn info(&self) -> &SourceInfo;

    /// The next frame, `Ok(None)` at the end. A [`SourceError::BadFrame`]
    /// means this frame is lost but the next call may succeed.
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError>;
}
