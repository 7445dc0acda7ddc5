//! Recordings in libfreenect's fakenect layout: a directory with `INDEX.txt`
//! listing, one per line in arrival order, files named
//! `r-HOSTTIME-TICKS.ppm` (RGB), `d-HOSTTIME-TICKS.pgm` (raw 11-bit depth,
//! little-endian samples) and `a-HOSTTIME-TICKS.dump` (accelerometer state,
//! skipped here). HOSTTIME is seconds (`%f`), TICKS the device's 60 MHz clock.
//!
//! RGB and depth are paired by time (see [`super::pairing`]): by the device
//! clock when the recording carries one (unwrapped across the 32-bit wrap),
//! by host time otherwise (converted datasets write 0 ticks). A depth image
//! far from every RGB image is a depth-only frame ([`super::pairing::frames`]):
//! kinectd records one as a lone `d-` file.

use std::path::{Path, PathBuf};

use tracing::warn;

use super::pairing::{unwrap_ticks, DEPTH_ONLY_AFTER_S};
use super::{FrameSource, SourceError, SourceInfo, SourceKind};
use crate::frame::pnm::{self, ByteOrder};
use crate::frame::{DeviceTicks, Frame, Timestamp};

pub const INDEX_FILE: &str = "INDEX.txt";

/// What an INDEX line names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntryKind {
    Rgb,
    Depth,
    Accel,
}

/// One line of `INDEX.txt`.
#[derive(Debug, Clone, PartialEq)]
pub struct IndexEntry {
    pub kind: EntryKind,
    pub host_time_s: f64,
    pub ticks: u32,
    pub file: String,
    /// 1-based line number in INDEX.txt.
    pub line: usize,
}

/// The file name fakenect-record gives an entry.
pub fn entry_file_name(kind: EntryKind, host_time_s: f64, ticks: u32) -> String {
    let (c, ext) = match kind {
        EntryKind::Rgb => ('r', "ppm"),
        EntryKind::Depth => ('d', "pgm"),
        EntryKind::Accel => ('a', "dump"),
    };
    format!("{c}-{host_time_s:.6}-{ticks}.{ext}")
}

const EXPECTED_LINE: &str =
    "a file name like `d-1294591127.011405-1920153600.pgm` (r-…ppm, d-…pgm or a-…dump)";

/// Whether `text` is a well-formed INDEX.txt entry.
pub fn is_entry(text: &str) -> bool {
    parse_entry(text, 0).is_some()
}

fn parse_entry(text: &str, line: usize) -> Option<IndexEntry> {
    let mut chars = text.chars();
    let kind = match (chars.next()?, chars.next()?) {
        ('r', '-') => EntryKind::Rgb,
        ('d', '-') => EntryKind::Depth,
        ('a', '-') => EntryKind::Accel,
        _ => return None,
    };
    let rest = &text[2..];
    let (time, tail) = rest.split_once('-')?;
    let (ticks, ext) = tail.split_once('.')?;
    let expected_ext = match kind {
        EntryKind::Rgb => "ppm",
        EntryKind::Depth => "pgm",
        EntryKind::Accel => "dump",
    };
    if ext != expected_ext
        || time.is_empty()
        || !time.bytes().all(|b| b.is_ascii_digit() || b == b'.')
    {
        return None;
    }
    let host_time_s: f64 = time.parse().ok()?;
    let ticks: u32 = ticks.parse().ok()?;
    Some(IndexEntry {
        kind,
        host_time_s,
        ticks,
        file: text.to_owned(),
        line,
    })
}

/// Parses `dir/INDEX.txt`. Every line must be a well-formed entry (a
/// truncated last line is an error, naming the line), and every RGB and depth
/// file it names must exist.
pub fn parse_index(dir: &Path) -> Result<Vec<IndexEntry>, SourceError> {
    let path = dir.join(INDEX_FILE);
    let bytes = std::fs::read(&path).map_err(|source| SourceError::Io {
        path: path.clone(),
        source,
    })?;
    parse_index_bytes(&bytes, dir)
}

/// Parses the bytes of `dir/INDEX.txt` (see [`parse_index`]).
pub fn parse_index_bytes(bytes: &[u8], dir: &Path) -> Result<Vec<IndexEntry>, SourceError> {
    let path = dir.join(INDEX_FILE);
    let lines: Vec<&[u8]> = bytes.split(|&b| b == b'\n').collect();
    // The piece after the last newline, if any, is a line without one.
    let torn = !bytes.is_empty() && !bytes.ends_with(b"\n");
    let mut entries = Vec::new();
    for (i, raw) in lines.iter().enumerate() {
        let line = i + 1;
        let text = String::from_utf8_lossy(raw);
        let trimmed = text.trim();
        if trimmed.is_empty() {
            continue;
        }
        let entry = std::str::from_utf8(raw)
            .ok()
            .and_then(|t| parse_entry(t.trim(), line))
            .ok_or_else(|| SourceError::Index {
                path: path.clone(),
                line,
                expected: if torn && i + 1 == lines.len() {
                    format!(
                        "{EXPECTED_LINE} (the last line has no newline: the file may be truncated)"
                    )
                } else {
                    EXPECTED_LINE.to_owned()
                },
                found: trimmed.to_owned(),
            })?;
        if entry.kind != EntryKind::Accel && !dir.join(&entry.file).is_file() {
            return Err(SourceError::MissingFile {
                index: path,
                line,
                file: dir.join(&entry.file),
            });
        }
        entries.push(entry);
    }
    Ok(entries)
}

/// Replays a fakenect recording (or a kinectd session, which is one).
pub struct FakenectSource {
    dir: PathBuf,
    info: SourceInfo,
    /// The frames' (depth, rgb) entries in depth-time order; no RGB entry
    /// for a depth-only frame.
    pairs: Vec<(IndexEntry, Option<IndexEntry>)>,
    next: usize,
    warned_big_endian: std::sync::atomic::AtomicBool,
}

impl FakenectSource {
    /// Opens `dir`, pairing RGB and depth within `tolerance_s`.
    pub fn open(dir: &Path, kind: SourceKind, tolerance_s: f64) -> Result<Self, SourceError> {
        let entries = parse_index(dir)?;
        let frames: Vec<&IndexEntry> = entries
            .iter()
            .filter(|e| e.kind != EntryKind::Accel)
            .collect();
        let distinct = |k: EntryKind| {
            let mut t: Vec<u32> = frames
                .iter()
                .filter(|e| e.kind == k)
                .map(|e| e.ticks)
                .collect();
            t.sort_unstable();
            t.dedup();
            t.len()
        };
        let use_ticks = distinct(EntryKind::Depth) > 1 && distinct(EntryKind::Rgb) > 1;
        let times: Vec<f64> = if use_ticks {
            unwrap_ticks(frames.iter().map(|e| e.ticks))
                .into_iter()
                .map(|t| t as f64 / DeviceTicks::HZ)
                .collect()
        } else {
            frames.iter().map(|e| e.host_time_s).collect()
        };
        let mut depth: Vec<(f64, &IndexEntry)> = Vec::new();
        let mut rgb: Vec<(f64, &IndexEntry)> = Vec::new();
        for (e, t) in frames.iter().zip(times) {
            match e.kind {
                EntryKind::Depth => depth.push((t, e)),
                EntryKind::Rgb => rgb.push((t, e)),
                EntryKind::Accel => {}
            }
        }
        depth.sort_by(|a, b| a.0.total_cmp(&b.0));
        rgb.sort_by(|a, b| a.0.total_cmp(&b.0));
        let dt: Vec<f64> = depth.iter().map(|d| d.0).collect();
        let rt: Vec<f64> = rgb.iter().map(|r| r.0).collect();
        let pairs: Vec<(IndexEntry, Option<IndexEntry>)> =
            super::pairing::frames(&dt, &rt, tolerance_s)
                .into_iter()
                .map(|(d, r)| (depth[d].1.clone(), r.map(|r| rgb[r].1.clone())))
                .collect();
        if pairs.is_empty() {
            return Err(SourceError::NotARecording {
                path: dir.to_owned(),
                reason: format!(
                    "{INDEX_FILE} lists {} depth and {} RGB images, and no depth image has an \
                     RGB image within {:.0} ms of it (nor is one {:.0} ms from every RGB image, \
                     which would make it a depth-only frame)",
                    depth.len(),
                    rgb.len(),
                    tolerance_s * 1e3,
                    DEPTH_ONLY_AFTER_S * 1e3
                ),
            });
        }
        let paired = pairs.iter().filter(|p| p.1.is_some()).count();
        let groundtruth = Some(dir.join("groundtruth.txt")).filter(|p| p.is_file());
        let info = SourceInfo {
            kind,
            path: Some(dir.to_owned()),
            frames: Some(pairs.len()),
            unpaired_rgb: rgb.len() - paired,
            unpaired_depth: depth.len() - pairs.len(),
            depth_only: pairs.len() - paired,
            groundtruth,
            live: false,
            device_serial: None,
        };
        Ok(Self {
            dir: dir.to_owned(),
            info,
            pairs,
            next: 0,
            warned_big_endian: std::sync::atomic::AtomicBool::new(false),
        })
    }

    fn read_pair(&self, index: usize) -> Result<Frame, String> {
        let (d, r) = &self.pairs[index];
        let (depth, order) =
            pnm::read_disparity_pgm(&self.dir.join(&d.file)).map_err(|e| e.to_string())?;
        if order == ByteOrder::Big
            && !self
                .warned_big_endian
                .swap(true, std::sync::atomic::Ordering::Relaxed)
        {
            warn!(file = %d.file, "depth PGM samples are big-endian (fakenect writes little-endian); reading them as big-endian");
        }
        let rgb = match r {
            Some(r) => Some(pnm::read_ppm(&self.dir.join(&r.file)).map_err(|e| e.to_string())?),
            None => None,
        };
        Ok(Frame {
            index,
            timestamp: Timestamp(d.host_time_s),
            depth_ticks: Some(DeviceTicks(d.ticks)),
            rgb_ticks: r.as_ref().map(|r| DeviceTicks(r.ticks)),
            rgb_timestamp: Timestamp(r.as_ref().map_or(d.host_time_s, |r| r.host_time_s)),
            rgb,
            depth,
        })
    }
}

impl super::FrameReader for FakenectSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn timestamp(&self, index: usize) -> f64 {
        self.pairs[index].0.host_time_s
    }

    fn read(&self, index: usize) -> Result<Frame, SourceError> {
        self.read_pair(index)
            .map_err(|reason| SourceError::BadFrame { index, reason })
    }
}

impl FrameSource for FakenectSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let len = self.pairs.len();
        let mut next = self.next;
        let frame = super::next_indexed(&mut next, len, |i| self.read_pair(i));
        self.next = next;
        frame
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{DepthImage, DepthUnits, RgbImage};

    fn write_frame(dir: &Path, t: f64, ticks: u32, index: &mut String) {
        let d = DepthImage {
            width: 4,
            height: 2,
            data: vec![700; 8].into(),
            units: DepthUnits::RawDisparity,
        };
        let r = RgbImage {
            width: 4,
            height: 2,
            data: vec![9; 24].into(),
        };
        let dn = entry_file_name(EntryKind::Depth, t, ticks);
        let rn = entry_file_name(EntryKind::Rgb, t + 0.001, ticks.wrapping_add(60_000));
        std::fs::write(dir.join(&dn), pnm::encode_disparity_pgm(&d)).unwrap();
        std::fs::write(dir.join(&rn), pnm::encode_ppm(&r)).unwrap();
        // RGB listed before depth on purpose: order must not matter.
        index.push_str(&format!("{rn}\n{dn}\na-{t:.6}-{ticks}.dump\n"));
    }

    #[test]
    fn pairs_across_tick_wrap_and_skips_accel() {
        let dir = tempfile::tempdir().unwrap();
        let mut index = String::new();
        let start = u32::MAX - 3 * 2_000_000;
        for k in 0..6u32 {
            write_frame(
                dir.path(),
                100.0 + f64::from(k) / 30.0,
                start.wrapping_add(k * 2_000_000),
                &mut index,
            );
        }
        std::fs::write(dir.path().join(INDEX_FILE), index).unwrap();
        let mut src = FakenectSource::open(dir.path(), SourceKind::Fakenect, 0.02).unwrap();
        assert_eq!(src.info().frames, Some(6));
        let mut n = 0;
        let mut last = f64::MIN;
        while let Some(f) = src.next_frame().unwrap() {
            assert!(f.timestamp.0 > last);
            assert!((f.rgb_timestamp.0 - f.timestamp.0 - 0.001).abs() < 1e-9);
            last = f.timestamp.0;
            n += 1;
        }
        assert_eq!(n, 6);
    }

    #[test]
    fn truncated_index_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let mut index = String::new();
        write_frame(dir.path(), 1.0, 0, &mut index);
        index.push_str("d-1.0333");
        std::fs::write(dir.path().join(INDEX_FILE), index).unwrap();
        let err = FakenectSource::open(dir.path(), SourceKind::Fakenect, 0.02)
            .err()
            .unwrap();
        let msg = err.to_string();
        assert!(
            msg.contains("INDEX.txt, line 4") && msg.contains("truncated"),
            "{msg}"
        );
    }

    #[test]
    fn missing_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut index = String::new();
        write_frame(dir.path(), 1.0, 0, &mut index);
        index.push_str("d-2.000000-0.pgm\n");
        std::fs::write(dir.path().join(INDEX_FILE), index).unwrap();
        let msg = FakenectSource::open(dir.path(), SourceKind::Fakenect, 0.02)
            .err()
            .unwrap()
            .to_string();
        assert!(
            msg.contains("line 4")
                && msg.contains("d-2.000000-0.pgm")
                && msg.contains("does not exist"),
            "{msg}"
        );
    }

    #[test]
    fn corrupt_frame_is_recoverable_and_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut index = String::new();
        write_frame(dir.path(), 1.0, 0, &mut index);
        write_frame(dir.path(), 2.0, 0, &mut index);
        std::fs::write(dir.path().join(INDEX_FILE), index).unwrap();
        std::fs::write(
            dir.path().join(entry_file_name(EntryKind::Depth, 1.0, 0)),
            b"P5 4 2 65535\n\x01",
        )
        .unwrap();
        let mut src = FakenectSource::open(dir.path(), SourceKind::Fakenect, 0.02).unwrap();
        let err = src.next_frame().unwrap_err();
        assert!(err.is_recoverable());
        assert!(err.to_string().contains("d-1.000000-0.pgm"), "{err}");
        assert_eq!(src.next_frame().unwrap().unwrap().index, 1);
        assert!(src.next_frame().unwrap().is_none());
    }

    #[test]
    fn no_index_is_an_io_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let msg = FakenectSource::open(dir.path(), SourceKind::Fakenect, 0.02)
            .err()
            .unwrap()
            .to_string();
        assert!(msg.contains("INDEX.txt"), "{msg}");
    }
}
