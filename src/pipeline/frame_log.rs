//! The per-frame lines of `report.json`, streamed to disk as frames come.
//!
//! A session of any length keeps none of its per-frame lines in memory:
//! each frame's line is checked ([`crate::io::json::check`]), serialised and
//! appended to `report.frames.jsonl` in the output directory, one JSON
//! object a line, in one `write` (so a `kill -9` leaves whole lines only).
//! `report.json` is then written from that file ([`LoggedFrames`] streams
//! it into the report's `frames` array, line by line, verbatim), and the
//! file is removed. If the process dies before, the file stays, and
//! `kinectd adjust` puts its whole lines into the recovered report.
//!
//! A line that cannot be logged (a number JSON cannot hold, a write that
//! fails) does not stop the session: the recording, the trajectory and the
//! map matter more than the report. The first such error is kept and fails
//! the report when it is written, naming the frame.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use serde::ser::{Error as _, SerializeSeq};
use serde::{Serialize, Serializer};

use super::frame_report::FrameReport;

/// The writer of `report.frames.jsonl`.
pub struct FrameLog {
    path: PathBuf,
    file: Option<std::fs::File>,
    lines: usize,
    /// The first line that could not be logged; later lines are not written.
    error: Option<String>,
    line: Vec<u8>,
}

impl FrameLog {
    /// Creates (or empties) the log at `path`.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let file = std::fs::File::create(path)?;
        Ok(Self {
            path: path.to_owned(),
            file: Some(file),
            lines: 0,
            error: None,
            line: Vec::with_capacity(4096),
        })
    }

    /// Appends frame `report`'s line.
    pub fn push(&mut self, report: &FrameReport) {
        let n = self.lines;
        self.lines += 1;
        if self.error.is_some() {
            return;
        }
        if let Err(e) = crate::io::json::check(report) {
            self.error = Some(match e {
                crate::io::json::NotFinite::Number { path, value } => {
                    format!("frames[{n}].{path} is {value}, which JSON cannot hold")
                }
                other => format!("frames[{n}]: {other}"),
            });
            return;
        }
        self.line.clear();
        if let Err(e) = serde_json::to_writer(&mut self.line, report) {
            self.error = Some(format!("frames[{n}]: {e}"));
            return;
        }
        self.line.push(b'\n');
        if let Some(f) = self.file.as_mut() {
            if let Err(e) = f.write_all(&self.line) {
                self.error = Some(format!("frames[{n}] could not be written: {e}"));
                self.file = None;
            }
        }
    }

    /// The frames pushed so far.
    pub fn len(&self) -> usize {
        self.lines
    }

    pub fn is_empty(&self) -> bool {
        self.lines == 0
    }

    /// Closes the file; what `report.json` needs to take its lines.
    pub fn finish(mut self) -> LoggedFrames {
        self.file = None;
        LoggedFrames {
            path: Some(self.path),
            error: self.error,
        }
    }
}

/// Removes the log at `path`, if there is one: once `report.json` holds
/// its lines.
pub fn remove_log(path: &Path) -> std::io::Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
        _ => Ok(()),
    }
}

/// The frames a [`FrameLog`] wrote, serialised as a JSON array by reading
/// the file back line by line: the report's `frames`.
#[derive(Debug, Clone)]
pub struct LoggedFrames {
    /// None: no log (a session that did not register).
    path: Option<PathBuf>,
    error: Option<String>,
}

impl LoggedFrames {
    /// The log of an earlier process at `path` (a session `kinectd adjust`
    /// finishes): its whole lines, up to the first that is torn or not a
    /// JSON object. Absent when there is no such file.
    pub fn recovered(path: &Path) -> Option<Self> {
        path.is_file().then(|| Self {
            path: Some(path.to_owned()),
            error: None,
        })
    }

    /// A log that holds no frames (a session that did not register).
    pub fn none() -> Self {
        Self {
            path: None,
            error: None,
        }
    }

    /// Why a line is missing from the log, if one is.
    pub fn error(&self) -> Option<&str> {
        self.error.as_deref()
    }

    /// Removes the file, once `report.json` holds its lines.
    pub fn remove(&self) -> std::io::Result<()> {
        self.path.as_deref().map_or(Ok(()), remove_log)
    }

    /// Calls `each` with every whole line, in order.
    fn for_each_line(
        &self,
        mut each: impl FnMut(Box<serde_json::value::RawValue>) -> Result<(), String>,
    ) -> Result<(), String> {
        let Some(path) = &self.path else {
            return Ok(());
        };
        let what = |e: std::io::Error| format!("{}: {e}", path.display());
        let file = std::fs::File::open(path).map_err(what)?;
        let mut reader = std::io::BufReader::with_capacity(1 << 16, file);
        let mut line = Vec::new();
        loop {
            line.clear();
            if reader.read_until(b'\n', &mut line).map_err(what)? == 0 {
                return Ok(());
            }
            // A line without its newline is one a crash cut off.
            let Some(body) = line.strip_suffix(b"\n") else {
                return Ok(());
            };
            let Ok(text) = std::str::from_utf8(body) else {
                return Ok(());
            };
            match serde_json::value::RawValue::from_string(text.to_owned()) {
                Ok(raw) if text.starts_with('{') => each(raw)?,
                // What a power cut can leave: the rest is not trusted.
                _ => return Ok(()),
            }
        }
    }
}

impl Serialize for LoggedFrames {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if let Some(e) = &self.error {
            return Err(S::Error::custom(e));
        }
        let mut seq = s.serialize_seq(None)?;
        let mut failed = None;
        self.for_each_line(|raw| {
            seq.serialize_element(&raw).map_err(|e| {
                let text = e.to_string();
                failed = Some(e);
                text
            })
        })
        .map_err(|text| failed.take().unwrap_or_else(|| S::Error::custom(text)))?;
        seq.end()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::{Method, StageTimings};

    fn frame(index: usize, t: f64) -> FrameReport {
        FrameReport {
            index,
            timestamp: t,
            method: Method::Coarse,
            depth_only: false,
            reference: index.checked_sub(1),
            points: 1000 + index,
            centroids: 10,
            coarse: None,
            icp: None,
            failure: None,
            relative_pose: Some([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            covariance: None,
            sigma_rotation_rad: None,
            sigma_translation_m: None,
            timings_ms: StageTimings::default(),
            relocalisation: None,
        }
    }

    /// A fresh log in a directory of its own (kept while the directory lives).
    fn new_log() -> (tempfile::TempDir, PathBuf, FrameLog) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.jsonl");
        let log = FrameLog::create(&path).unwrap();
        (dir, path, log)
    }

    fn frames_of(log: &LoggedFrames) -> Result<Vec<serde_json::Value>, String> {
        let text = serde_json::to_string_pretty(log).map_err(|e| e.to_string())?;
        serde_json::from_str(&text).map_err(|e| e.to_string())
    }

    #[test]
    fn frames_round_trip_through_the_log_with_their_numbers_exact() {
        let (_dir, path, mut log) = new_log();
        // Timestamps whose digits a reparse could change.
        let stamps = [1305031102.175304, 1305031102.211342, 0.1 + 0.2];
        for (i, t) in stamps.iter().enumerate() {
            log.push(&frame(i, *t));
        }
        assert_eq!(log.len(), 3);
        let logged = log.finish();
        let frames = frames_of(&logged).unwrap();
        assert_eq!(frames.len(), 3);
        for (i, (f, t)) in frames.iter().zip(stamps).enumerate() {
            assert_eq!(f["index"], i);
            assert_eq!(f["timestamp"].as_f64(), Some(t));
            assert_eq!(f["points"], 1000 + i);
        }
        // Streamed verbatim: the report holds each line's text as written.
        let text = serde_json::to_string(&logged).unwrap();
        assert!(text.contains("0.30000000000000004"), "{text}");
        logged.remove().unwrap();
        assert!(!path.exists());
        logged.remove().unwrap();
    }

    #[test]
    fn a_torn_or_garbled_tail_is_left_out() {
        let (dir, path, mut log) = new_log();
        for i in 0..4 {
            log.push(&frame(i, i as f64));
        }
        drop(log);
        let mut bytes = std::fs::read(&path).unwrap();
        // A kill mid-line: the last line has no newline.
        let cut = bytes.len() - 20;
        bytes.truncate(cut);
        std::fs::write(&path, &bytes).unwrap();
        let logged = LoggedFrames::recovered(&path).unwrap();
        assert_eq!(frames_of(&logged).unwrap().len(), 3);
        // A power cut: zeros where the second line was.
        let mut bytes = std::fs::read(&path).unwrap();
        let first = bytes.iter().position(|&b| b == b'\n').unwrap() + 1;
        for b in &mut bytes[first..first + 30] {
            *b = 0;
        }
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(frames_of(&logged).unwrap().len(), 1);
        assert!(LoggedFrames::recovered(&dir.path().join("absent")).is_none());
        assert_eq!(frames_of(&LoggedFrames::none()).unwrap().len(), 0);
    }

    #[test]
    fn a_number_json_cannot_hold_fails_the_report_naming_the_frame() {
        let (_dir, _path, mut log) = new_log();
        log.push(&frame(0, 0.0));
        log.push(&frame(1, f64::NAN));
        log.push(&frame(2, 2.0));
        assert_eq!(log.len(), 3);
        let logged = log.finish();
        let e = frames_of(&logged).unwrap_err();
        assert!(e.contains("frames[1].timestamp is NaN"), "{e}");
        assert_eq!(
            logged.error(),
            Some("frames[1].timestamp is NaN, which JSON cannot hold")
        );
    }

    #[test]
    fn a_log_whose_file_went_away_is_an_error_naming_it() {
        let (_dir, path, mut log) = new_log();
        log.push(&frame(0, 0.0));
        let logged = log.finish();
        std::fs::remove_file(&path).unwrap();
        let e = frames_of(&logged).unwrap_err();
        assert!(e.contains("log.jsonl"), "{e}");
    }
}
