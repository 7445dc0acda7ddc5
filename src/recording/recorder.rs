//! The recorder: writes frames losslessly in the fakenect layout, so that
//! libfreenect's `fakenect` and kinectd's replay both read the result.
//!
//! Crash safety. Each image is written to a `.part` file and renamed into
//! place before its line is appended to `INDEX.txt`, and each line reaches
//! the operating system (one `write` per frame) before the next frame is
//! taken: after `kill -9` every frame INDEX.txt lists is whole on disk, and
//! the line being written is either all there or not at all.
//!
//! A power cut is what [`Fsync`] (`storage.fsync`) decides:
//! - `frame`: each image is synced before its rename, the directory after
//!   it, and INDEX.txt after the frame's lines: a power cut loses at most
//!   the frame being written.
//! - `interval` (the default): each image is synced before its rename; the
//!   directory and INDEX.txt every `storage.fsync_interval_s`. A power cut
//!   loses the frames of at most that long, and a listed image is whole or
//!   absent, never partial (kinectd's reader of an unfinished session stops
//!   at the first absent one).
//! - `none`: nothing is synced until the recording ends. The fastest; a
//!   power cut can lose the last ~30 s (the kernel's writeback) and leave
//!   listed images partial.
//!
//! Disk space: before each frame the free space of the recording's file
//! system is read; a frame that would leave less than `storage.min_free_mb`
//! is not written, and the recording ends there ([`RecorderError::is_fatal`]),
//! as it does when a write finds the disk full.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::layout::INDEX_FILE;
use crate::frame::pnm;
use crate::frame::Frame;
use crate::io::{self, WriteError};
use crate::source::fakenect::{entry_file_name, EntryKind};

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
    Image(#[from] WriteError),
    #[error("only {free_mb} MB free in {}, under storage.min_free_mb = {reserve_mb}: recording stopped after {frames} frames", dir.display())]
    Reserve {
        dir: PathBuf,
        free_mb: u64,
        reserve_mb: u64,
        frames: usize,
    },
    #[error("{} is full: recording stopped after {frames} frames ({source})", dir.display())]
    DiskFull {
        dir: PathBuf,
        frames: usize,
        source: std::io::Error,
    },
}

impl RecorderError {
    /// Errors after which no further frame can be recorded (the disk is
    /// full, or would be): the recording ends with the frames written.
    pub fn is_fatal(&self) -> bool {
        matches!(self, Self::Reserve { .. } | Self::DiskFull { .. })
    }
}

/// `storage.fsync`: when a recording is synced to disk (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fsync {
    Frame,
    Interval,
    None,
}

/// `[storage]`: where the service's sessions go, and how every recording
/// (the service's, `capture`'s, `demo`'s) is kept safe on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StorageConfig {
    /// The service's sessions.
    pub dir: PathBuf,
    /// A recording stops when a frame would leave less free space than
    /// this on its file system (and the service starts no session), so the
    /// session's outputs still fit.
    pub min_free_mb: u64,
    /// When a recording is synced to disk: see the module docs.
    pub fsync: Fsync,
    /// `fsync = "interval"`: at most this long between syncs.
    pub fsync_interval_s: f64,
}

impl Default for StorageConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("/var/lib/kinectd/sessions"),
            min_free_mb: 1024,
            fsync: Fsync::Interval,
            fsync_interval_s: 1.0,
        }
    }
}

impl StorageConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.dir.as_os_str().is_empty() {
            return Err("storage.dir must name a directory".into());
        }
        if !(self.fsync_interval_s.is_finite()
            && self.fsync_interval_s > 0.0
            && self.fsync_interval_s <= 60.0)
        {
            return Err(format!(
                "storage.fsync_interval_s = {} must be in (0, 60]",
                self.fsync_interval_s
            ));
        }
        if self.min_free_mb > u64::MAX / 1_000_000 {
            return Err(format!(
                "storage.min_free_mb = {} is larger than any disk",
                self.min_free_mb
            ));
        }
        Ok(())
    }

    /// What the recorder does with these settings.
    pub fn recording_policy(&self) -> RecordingPolicy {
        RecordingPolicy {
            fsync: self.fsync,
            interval: std::time::Duration::from_secs_f64(self.fsync_interval_s),
            min_free_bytes: self.min_free_mb * 1_000_000,
        }
    }
}

/// How a recording is made durable and how much disk it leaves free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordingPolicy {
    pub fsync: Fsync,
    /// `Fsync::Interval`: how often the directory and INDEX.txt are synced.
    pub interval: Duration,
    /// A frame that would leave less free space than this is not written.
    pub min_free_bytes: u64,
}

impl Default for RecordingPolicy {
    /// What `[storage]` defaults to.
    fn default() -> Self {
        StorageConfig::default().recording_policy()
    }
}

/// Where a session's frames are recorded, on the recorder thread.
pub trait FrameRecorder: Send {
    /// Writes one frame. An error that [`RecorderError::is_fatal`] ends the
    /// recording; any other loses that frame only (counted and logged by
    /// the caller), and the recording goes on.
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
    /// The directory itself, opened to sync its entries (the renames).
    dir_handle: File,
    /// `dir/INDEX.txt`, and the file.
    index_path: PathBuf,
    index: BufWriter<File>,
    frames: usize,
    policy: RecordingPolicy,
    last_sync: Instant,
}

/// The error of an I/O operation on `path`.
fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecorderError {
    let path = path.to_owned();
    move |source| RecorderError::Io { path, source }
}

fn is_disk_full(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    )
}

impl FakenectWriter {
    /// Starts a recording in `dir` (created if needed) with the default
    /// [`RecordingPolicy`]. Refuses a directory that already has an INDEX.txt.
    pub fn create(dir: &Path) -> Result<Self, RecorderError> {
        Self::create_with(dir, RecordingPolicy::default())
    }

    /// [`FakenectWriter::create`] with `policy`.
    pub fn create_with(dir: &Path, policy: RecordingPolicy) -> Result<Self, RecorderError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let dir_handle = File::open(dir).map_err(io(dir))?;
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
            dir_handle,
            index_path: path,
            index: BufWriter::new(file),
            frames: 0,
            policy,
            last_sync: Instant::now(),
        })
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Refuses a frame of `bytes` that would leave less than the reserve.
    fn check_reserve(&self, bytes: u64) -> Result<(), RecorderError> {
        if self.policy.min_free_bytes == 0 {
            return Ok(());
        }
        let free = crate::io::disk::free_bytes(&self.dir).map_err(|source| RecorderError::Io {
            path: self.dir.clone(),
            source,
        })?;
        if free.saturating_sub(bytes) < self.policy.min_free_bytes {
            return Err(RecorderError::Reserve {
                dir: self.dir.clone(),
                free_mb: free / 1_000_000,
                reserve_mb: self.policy.min_free_bytes / 1_000_000,
                frames: self.frames,
            });
        }
        Ok(())
    }

    /// An error writing into the recording: a full disk ends it.
    fn failed(&self, e: RecorderError) -> RecorderError {
        match e {
            RecorderError::Io { source, .. } | RecorderError::Image(WriteError { source, .. })
                if is_disk_full(&source) =>
            {
                RecorderError::DiskFull {
                    dir: self.dir.clone(),
                    frames: self.frames,
                    source,
                }
            }
            e => e,
        }
    }

    /// Writes one frame: its depth PGM and RGB PPM, then their INDEX lines.
    /// A depth-only frame is its depth PGM alone, which replay reads back
    /// as one (no RGB image near it: [`crate::source::pairing::frames`]).
    pub fn write(&mut self, frame: &Frame) -> Result<(), RecorderError> {
        let rgb_bytes = frame.rgb.as_ref().map_or(0, |rgb| rgb.data.len());
        let bytes = 2 * frame.depth.data.len() + rgb_bytes + 128;
        self.check_reserve(bytes as u64)?;
        self.write_frame(frame).map_err(|e| self.failed(e))?;
        self.frames += 1;
        Ok(())
    }

    fn write_frame(&mut self, frame: &Frame) -> Result<(), RecorderError> {
        let depth_ticks = frame.depth_ticks.map_or(0, |t| t.0);
        let rgb_ticks = frame.rgb_ticks.map_or(0, |t| t.0);
        let depth_name = entry_file_name(EntryKind::Depth, frame.timestamp.0, depth_ticks);
        let sync_images = match self.policy.fsync {
            Fsync::None => io::Sync::Later,
            Fsync::Frame | Fsync::Interval => io::Sync::Data,
        };
        pnm::write_disparity_pgm_with(&self.dir.join(&depth_name), &frame.depth, sync_images)?;
        let rgb_name = match &frame.rgb {
            Some(rgb) => {
                let name = entry_file_name(EntryKind::Rgb, frame.rgb_timestamp.0, rgb_ticks);
                pnm::write_ppm_with(&self.dir.join(&name), rgb, sync_images)?;
                Some(name)
            }
            None => None,
        };
        let sync_now = match self.policy.fsync {
            Fsync::Frame => true,
            Fsync::Interval => self.last_sync.elapsed() >= self.policy.interval,
            Fsync::None => false,
        };
        let index = &self.index_path;
        if sync_now {
            // The renames before the lines that name them.
            self.dir_handle.sync_all().map_err(io(&self.dir))?;
        }
        // One write: the frame's lines reach the file together.
        match rgb_name {
            Some(rgb_name) if frame.rgb_timestamp.0 < frame.timestamp.0 => {
                writeln!(self.index, "{rgb_name}\n{depth_name}")
            }
            Some(rgb_name) => writeln!(self.index, "{depth_name}\n{rgb_name}"),
            None => writeln!(self.index, "{depth_name}"),
        }
        .map_err(io(index))?;
        self.index.flush().map_err(io(index))?;
        if sync_now {
            self.index.get_ref().sync_data().map_err(io(index))?;
            self.last_sync = Instant::now();
        }
        Ok(())
    }

    /// Flushes INDEX.txt and syncs the recording (with `Fsync::None`, the
    /// whole file system, since its images were not synced one by one).
    pub fn finish(mut self) -> Result<usize, RecorderError> {
        let index = self.index_path.clone();
        self.index.flush().map_err(io(&index))?;
        if self.policy.fsync == Fsync::None {
            nix::unistd::syncfs(&self.dir_handle).map_err(|e| RecorderError::Io {
                path: self.dir.clone(),
                source: e.into(),
            })?;
        }
        self.dir_handle.sync_all().map_err(io(&self.dir))?;
        self.index.get_ref().sync_all().map_err(io(&index))?;
        Ok(self.frames)
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::fakenect::FakenectSource;
    use crate::source::synthetic::{SyntheticConfig, SyntheticSource};
    use crate::source::{FrameSource, SourceKind};

    /// A directory, a writer into it, and a small synthetic walk of `frames`.
    fn recording(frames: usize) -> (tempfile::TempDir, FakenectWriter, SyntheticSource) {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SyntheticConfig {
            width: 64,
            height: 48,
            frames,
            ..SyntheticConfig::default()
        };
        let w = FakenectWriter::create(dir.path()).unwrap();
        (dir, w, SyntheticSource::new(&cfg).unwrap())
    }

    #[test]
    fn recording_replays_identically_and_is_never_overwritten() {
        let (dir, mut w, mut src) = recording(4);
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

    #[test]
    fn a_depth_only_frame_is_recorded_alone_and_replays_as_one() {
        let (dir, mut w, mut src) = recording(10);
        let mut written = Vec::new();
        // Colour missing for frames 3..=7, as live pairing gives it: 3, 4,
        // 6 and 7 are within 90 ms of a colour image (dropped), 5 is not.
        while let Some(mut f) = src.next_frame().unwrap() {
            if (3..=7).contains(&f.index) {
                if f.index != 5 {
                    continue;
                }
                f.rgb = None;
                f.rgb_ticks = None;
                f.rgb_timestamp = f.timestamp;
            }
            w.write(&f).unwrap();
            written.push(f);
        }
        assert_eq!(w.finish().unwrap(), 6);
        let index = std::fs::read_to_string(dir.path().join(INDEX_FILE)).unwrap();
        assert_eq!(index.lines().count(), 11, "{index}");
        let mut replay = FakenectSource::open(dir.path(), SourceKind::Fakenect, 0.02).unwrap();
        assert_eq!(replay.info().depth_only, 1);
        assert_eq!(replay.info().unpaired_depth, 0);
        for orig in &written {
            let f = replay.next_frame().unwrap().unwrap();
            assert_eq!((&f.depth, &f.rgb), (&orig.depth, &orig.rgb));
            assert!((f.timestamp.0 - orig.timestamp.0).abs() < 1e-6);
        }
        assert!(replay.next_frame().unwrap().is_none());
    }
}
