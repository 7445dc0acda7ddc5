//! The recorder: writes frames losslessly in the fakenect layout, so that
//! libfreenect's `fakenect` and kinectd's replay both read the result.
//!
//! Crash safety: each image is written to a `.part` file, synced to disk and
//! renamed into place before its line is appended to `INDEX.txt` and
//! flushed, so INDEX.txt never names a partial file: after a crash every
//! frame listed is readable, and after a power loss every line that made it
//! to disk (INDEX.txt is synced every second and at the end) names a
//! complete frame.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::layout::INDEX_FILE;
use crate::frame::Frame;
use crate::source::fakenect::{entry_file_name, EntryKind};
use crate::source::pnm::{self, PnmError};

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error("{} already holds a recording (INDEX.txt); kinectd never writes over recorded frames — choose another directory", dir.display())]
    Exists { dir: PathBuf },
    #[error("cannot write {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Image(#[from] PnmError),
}

/// Where a session's frames are recorded, on the recorder thread.
pub trait FrameRecorder: Send {
    /// Writes one frame; an error loses that frame only (counted and logged
    /// by the caller), the recording goes on.
    fn write(&mut self, frame: &Frame) -> Result<(), RecorderError>;
    /// Makes what was written durable; the frames written, or why the
    /// recording could not be finished (the command then fails).
    fn finish(self: Box<Self>) -> Result<usize, RecorderError>;
}

impl FrameRecorder for FakenectWriter {
    fn write(&mut self, frame: &Frame) -> Result<(), RecorderError> {
        FakenectWriter::write(self, frame)
    }

    fn finish(self: Box<Self>) -> Result<usize, RecorderError> {
        FakenectWriter::finish(*self)
    }
}

/// Appends frames to a fakenect-layout directory.
pub struct FakenectWriter {
    dir: PathBuf,
    index: BufWriter<File>,
    frames: usize,
    last_sync: std::time::Instant,
}

/// INDEX.txt is synced to disk at least this often; every line in it names
/// files that were synced before the line was written.
const INDEX_SYNC_INTERVAL: std::time::Duration = std::time::Duration::from_secs(1);

impl FakenectWriter {
    /// Starts a recording in `dir` (created if needed). Refuses a directory
    /// that already has an INDEX.txt.
    pub fn create(dir: &Path) -> Result<Self, RecorderError> {
        std::fs::create_dir_all(dir).map_err(|source| RecorderError::Io {
            path: dir.to_owned(),
            source,
        })?;
        let path = dir.join(INDEX_FILE);
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|source| {
                if source.kind() == std::io::ErrorKind::AlreadyExists {
                    RecorderError::Exists {
                        dir: dir.to_owned(),
                    }
                } else {
                    RecorderError::Io {
                        path: path.clone(),
                        source,
                    }
                }
            })?;
        Ok(Self {
            dir: dir.to_owned(),
            index: BufWriter::new(file),
            frames: 0,
            last_sync: std::time::Instant::now(),
        })
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Writes one frame: its depth PGM and RGB PPM, then their INDEX lines.
    pub fn write(&mut self, frame: &Frame) -> Result<(), RecorderError> {
        let depth_ticks = frame.depth_ticks.map_or(0, |t| t.0);
        let rgb_ticks = frame.rgb_ticks.map_or(0, |t| t.0);
        let depth_name = entry_file_name(EntryKind::Depth, frame.timestamp.0, depth_ticks);
        let rgb_name = entry_file_name(EntryKind::Rgb, frame.rgb_timestamp.0, rgb_ticks);
        pnm::write_disparity_pgm(&self.dir.join(&depth_name), &frame.depth)?;
        pnm::write_ppm(&self.dir.join(&rgb_name), &frame.rgb)?;
        let (first, second) = if frame.rgb_timestamp.0 < frame.timestamp.0 {
            (&rgb_name, &depth_name)
        } else {
            (&depth_name, &rgb_name)
        };
        let index = self.dir.join(INDEX_FILE);
        let io = |source| RecorderError::Io {
            path: index.clone(),
            source,
        };
        writeln!(self.index, "{first}\n{second}").map_err(io)?;
        self.index.flush().map_err(io)?;
        if self.last_sync.elapsed() >= INDEX_SYNC_INTERVAL {
            self.index.get_ref().sync_data().map_err(io)?;
            self.last_sync = std::time::Instant::now();
        }
        self.frames += 1;
        Ok(())
    }

    /// Flushes and syncs INDEX.txt.
    pub fn finish(mut self) -> Result<usize, RecorderError> {
        let index = self.dir.join(INDEX_FILE);
        self.index.flush().map_err(|source| RecorderError::Io {
            path: index.clone(),
            source,
        })?;
        self.index
            .get_ref()
            .sync_all()
            .map_err(|source| RecorderError::Io {
                path: index,
                source,
            })?;
        Ok(self.frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::fakenect::FakenectSource;
    use crate::source::synthetic::{SyntheticConfig, SyntheticSource};
    use crate::source::{FrameSource, SourceKind};

    #[test]
    fn recording_replays_identically_and_is_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SyntheticConfig {
            width: 64,
            height: 48,
            frames: 4,
            ..SyntheticConfig::default()
        };
        let mut src = SyntheticSource::new(&cfg).unwrap();
        let mut w = FakenectWriter::create(dir.path()).unwrap();
        let mut originals = Vec::new();
        while let Some(f) = src.next_frame().unwrap() {
            w.write(&f).unwrap();
            originals.push(f);
        }
        assert_eq!(w.finish().unwrap(), 4);
        let mut replay = FakenectSource::open(dir.path(), SourceKind::Fakenect, 0.02).unwrap();
        for orig in &originals {
            let f = replay.next_frame().unwrap().unwrap();
            assert_eq!(f.depth, orig.depth);
            assert_eq!(f.rgb, orig.rgb);
            assert_eq!(f.depth_ticks, orig.depth_ticks);
            assert!((f.timestamp.0 - orig.timestamp.0).abs() < 1e-6);
        }
        assert!(replay.next_frame().unwrap().is_none());
        assert!(matches!(
            FakenectWriter::create(dir.path()),
            Err(RecorderError::Exists { .. })
        ));
        assert!(!std::fs::read_dir(dir.path()).unwrap().any(|e| e
            .unwrap()
            .path()
            .extension()
            .is_some_and(|x| x == "part")));
    }
}
