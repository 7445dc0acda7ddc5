//! Frame sources. The pipeline sees only [`FrameSource`]; it never knows
//! whether frames come from a device, a recording or the synthetic renderer.
//!
//! - [`replay`]: fakenect recordings (`INDEX.txt`), TUM RGB-D folders
//!   (`rgb.txt` + `depth.txt`) and kinectd session directories, with pacing.
//! - [`synthetic`]: a seeded, textured room rendered with the Kinect's noise
//!   along a known trajectory: the ground truth for tests and the demo.
//! - [`freenect`]: the live Kinect through libfreenect (bindgen).

pub mod acquisition;
pub mod concat;
pub mod fakenect;
pub mod freenect;
pub mod pairing;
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
    /// A live Kinect through libfreenect.
    Device,
    /// Several sessions read one after another (`kinectd merge`).
    Merged,
}

impl SourceKind {
    pub fn name(&self) -> &'static str {
        match self {
            SourceKind::Fakenect => "fakenect recording",
            SourceKind::Session => "kinectd session",
            SourceKind::Tum => "TUM RGB-D folder",
            SourceKind::Synthetic => "synthetic room",
            SourceKind::Device => "Kinect",
            SourceKind::Merged => "merged sessions",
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
    /// Frames of a depth image alone, far from every RGB image
    /// ([`pairing::DEPTH_ONLY_AFTER_S`]); counted in `frames`.
    pub depth_only: usize,
    /// A ground-truth trajectory that comes with the input.
    pub groundtruth: Option<PathBuf>,
    /// A live sensor: frames cannot wait, so queues drop rather than block.
    pub live: bool,
    /// The device's serial number, for live sources.
    pub device_serial: Option<String>,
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
    #[error("{} does not exist: name a fakenect recording, a TUM RGB-D folder or a kinectd session", path.display())]
    NoInput { path: PathBuf },
    #[error("{} is not a recording kinectd can replay: {reason}", path.display())]
    NotARecording { path: PathBuf, reason: String },
    /// One frame could not be read; the source can go on with the next.
    #[error("frame {index} skipped: {reason}")]
    BadFrame { index: usize, reason: String },
    /// The live device stopped delivering frames.
    #[error("the Kinect (serial {serial}) was lost: {reason}")]
    DeviceLost { serial: String, reason: String },
}

impl SourceError {
    /// True when the source can continue after this error (a bad frame).
    pub fn is_recoverable(&self) -> bool {
        matches!(self, SourceError::BadFrame { .. })
    }
}

/// A source cut short after a number of frames or a time, whichever first.
pub struct Limited<S> {
    inner: S,
    max_frames: Option<usize>,
    max_duration: Option<std::time::Duration>,
    started: std::time::Instant,
    delivered: usize,
}

impl<S: FrameSource> Limited<S> {
    pub fn new(
        inner: S,
        max_frames: Option<usize>,
        max_duration: Option<std::time::Duration>,
    ) -> Self {
        Self {
            inner,
            max_frames,
            max_duration,
            started: std::time::Instant::now(),
            delivered: 0,
        }
    }
}

impl<S: FrameSource> FrameSource for Limited<S> {
    fn info(&self) -> &SourceInfo {
        self.inner.info()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.max_frames.is_some_and(|n| self.delivered >= n)
            || self
                .max_duration
                .is_some_and(|d| self.started.elapsed() >= d)
        {
            return Ok(None);
        }
        let frame = self.inner.next_frame()?;
        self.delivered += usize::from(frame.is_some());
        Ok(frame)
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

/// Random access to the frames of a recording, from any thread: the
/// post-session stage reads the frames it needs by index, in parallel.
pub trait FrameReader: Send + Sync {
    fn info(&self) -> &SourceInfo;
    /// Frames `0..len`.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Time of frame `index` (its depth image), known without reading it.
    fn timestamp(&self, index: usize) -> f64;
    /// Frame `index`; a [`SourceError::BadFrame`] when it cannot be read.
    fn read(&self, index: usize) -> Result<Frame, SourceError>;
}

/// A producer of RGB + depth frames.
pub trait FrameSource: Send {
    fn info(&self) -> &SourceInfo;

    /// The next frame, `Ok(None)` at the end. A [`SourceError::BadFrame`]
    /// means this frame is lost but the next call may succeed.
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError>;
}
