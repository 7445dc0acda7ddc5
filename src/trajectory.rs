//! Trajectories in the TUM format: one line per pose,
//! `timestamp tx ty tz qx qy qz qw` (`world_from_camera`, metres), `#` comments.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::geometry::se3::{pose_from_tum, tum_from_pose};
use crate::geometry::Pose;
use crate::io::{write_atomically_with, WriteError};

/// A timed pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped {
    pub timestamp: f64,
    pub pose: Pose,
}

/// Timestamps within this of each other are the same frame's: file
/// names carry microseconds, and frames are at least 16 ms apart.
pub const SAME_FRAME_S: f64 = 1e-4;

/// The TUM benchmark's largest time difference for pairing (`associate.py`'s
/// default, 20 ms): RGB with depth images, and poses with the ground truth.
pub const BENCHMARK_MAX_DT_S: f64 = 0.02;

/// The position of the item of `items` (sorted by `time`) that is at time
/// `t` within [`SAME_FRAME_S`], if any.
pub fn at_time<T>(items: &[T], time: impl Fn(&T) -> f64, t: f64) -> Option<usize> {
    let k = items.partition_point(|x| time(x) < t - SAME_FRAME_S);
    (k < items.len() && (time(&items[k]) - t).abs() <= SAME_FRAME_S).then_some(k)
}

/// Index pairs `(a, b)` associated within `tolerance_s` by the TUM
/// benchmark's `associate.py` rule: every pair whose times differ by at
/// most the tolerance is a candidate, taken greedily from the smallest
/// difference up, each index used at most once; sorted by `a`. Both inputs
/// must be sorted ascending.
pub fn associate(a_times: &[f64], b_times: &[f64], tolerance_s: f64) -> Vec<(usize, usize)> {
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    let mut lo = 0;
    for (ai, &t) in a_times.iter().enumerate() {
        while lo < b_times.len() && b_times[lo] < t - tolerance_s {
            lo += 1;
        }
        let mut bi = lo;
        while bi < b_times.len() && b_times[bi] <= t + tolerance_s {
            candidates.push(((b_times[bi] - t).abs(), ai, bi));
            bi += 1;
        }
    }
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut a_used = vec![false; a_times.len()];
    let mut b_used = vec![false; b_times.len()];
    let mut pairs = Vec::new();
    for (_, ai, bi) in candidates {
        if !a_used[ai] && !b_used[bi] {
            a_used[ai] = true;
            b_used[bi] = true;
            pairs.push((ai, bi));
        }
    }
    pairs.sort_unstable();
    pairs
}

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("cannot read trajectory {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("{}, line {line}: expected `timestamp tx ty tz qx qy qz qw` (8 numbers, non-zero quaternion), found {found:?}", path.display())]
    Format {
        path: PathBuf,
        line: usize,
        found: String,
    },
    #[error("trajectory {} has no poses", path.display())]
    Empty { path: PathBuf },
}

/// Reads a TUM trajectory, sorted by time.
pub fn read_tum(path: &Path) -> Result<Vec<Stamped>, TrajectoryError> {
    let bytes = std::fs::read(path).map_err(|source| TrajectoryError::Read {
        path: path.to_owned(),
        source,
    })?;
    parse_tum(&bytes, path)
}

/// Parses the bytes of a TUM trajectory read from `path` (named in errors,
/// with the line), sorted by time. A line that is not UTF-8 is an error on
/// that line, like any other that is not 8 numbers.
pub fn parse_tum(bytes: &[u8], path: &Path) -> Result<Vec<Stamped>, TrajectoryError> {
    let mut out = Vec::new();
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let bad = || TrajectoryError::Format {
            path: path.to_owned(),
            line: i + 1,
            found: String::from_utf8_lossy(raw).trim().to_owned(),
        };
        let text = std::str::from_utf8(raw).map_err(|_| bad())?.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        out.push(parse_tum_line(text).ok_or_else(bad)?);
    }
    if out.is_empty() {
        return Err(TrajectoryError::Empty {
            path: path.to_owned(),
        });
    }
    out.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp));
    Ok(out)
}

/// One pose line (`timestamp tx ty tz qx qy qz qw`, trimmed), if it is
/// eight finite numbers with a non-zero quaternion.
fn parse_tum_line(text: &str) -> Option<Stamped> {
    let values: Vec<f64> = text
        .split_whitespace()
        .filter_map(|v| v.parse().ok())
        .collect();
    if values.len() != 8
        || text.split_whitespace().count() != 8
        || values.iter().any(|v| !v.is_finite())
    {
        return None;
    }
    let pose = pose_from_tum(&[
        values[1], values[2], values[3], values[4], values[5], values[6], values[7],
    ])?;
    Some(Stamped {
        timestamp: values[0],
        pose,
    })
}

/// One TUM line.
pub fn tum_line(s: &Stamped) -> String {
    let v = tum_from_pose(&s.pose);
    format!(
        "{:.6} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}",
        s.timestamp, v[0], v[1], v[2], v[3], v[4], v[5], v[6]
    )
}

/// Appends poses to a TUM file as they come, flushing each line so a crash
/// loses nothing already written.
pub struct TumWriter {
    path: PathBuf,
    out: BufWriter<std::fs::File>,
    /// Lines in the file so far.
    lines: usize,
}

impl TumWriter {
    pub fn create(path: &Path, comment: &str) -> Result<Self, TrajectoryError> {
        let err = |source| WriteError {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::create(path).map_err(err)?;
        let mut out = BufWriter::new(file);
        write_header(&mut out, comment).map_err(err)?;
        Ok(Self {
            path: path.to_owned(),
            out,
            lines: comment.lines().count().max(1) + 1,
        })
    }

    /// Appends `s`; the pose as the file now holds it (six decimals for
    /// the position, nine for the quaternion), read back by the reader
    /// [`read_tum`] uses, so that a stage given it in memory computes what
    /// one reading the file computes. An error when the line does not
    /// read back (a non-finite pose), as [`read_tum`] would refuse it.
    pub fn push(&mut self, s: &Stamped) -> Result<Stamped, TrajectoryError> {
        let err = |source| WriteError {
            path: self.path.clone(),
            source,
        };
        let line = tum_line(s);
        writeln!(self.out, "{line}").map_err(err)?;
        self.out.flush().map_err(err)?;
        self.lines += 1;
        parse_tum_line(&line).ok_or_else(|| TrajectoryError::Format {
            path: self.path.clone(),
            line: self.lines,
            found: line,
        })
    }

    pub fn finish(mut self) -> Result<(), TrajectoryError> {
        let path = self.path.clone();
        self.out.flush().map_err(|source| WriteError {
            path: path.clone(),
            source,
        })?;
        Ok(self
            .out
            .get_ref()
            .sync_all()
            .map_err(|source| WriteError { path, source })?)
    }
}

/// A TUM file's two comment lines: what it is, and its columns.
fn write_header(w: &mut dyn Write, comment: &str) -> std::io::Result<()> {
    writeln!(w, "# {comment}")?;
    writeln!(w, "# timestamp tx ty tz qx qy qz qw")
}

/// Writes a whole trajectory atomically: killed at any instant, `path`
/// holds the old trajectory or the new one (`kinectd adjust` rewrites
/// odometry.tum, which holds the only copy of the live registration).
pub fn write_tum(path: &Path, comment: &str, poses: &[Stamped]) -> Result<(), TrajectoryError> {
    write_atomically_with(path, |w| {
        write_header(w, comment)?;
        for p in poses {
            writeln!(w, "{}", tum_line(p))?;
        }
        Ok(())
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se3::pose_from_params;

    #[test]
    fn write_read_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tum");
        let poses: Vec<Stamped> = (0..5)
            .map(|k| Stamped {
                timestamp: 1_700_000_000.0 + f64::from(k) / 30.0,
                pose: pose_from_params(&[0.1 * f64::from(k), -0.05, 0.2, f64::from(k), 0.5, -1.0]),
            })
            .collect();
        write_tum(&path, "test", &poses).unwrap();
        let back = read_tum(&path).unwrap();
        assert_eq!(back.len(), 5);
        for (a, b) in poses.iter().zip(&back) {
            assert!((a.timestamp - b.timestamp).abs() < 1e-6);
            assert!((a.pose.inverse() * b.pose).translation.vector.norm() < 2e-6);
            assert!((a.pose.inverse() * b.pose).rotation.angle() < 1e-8);
        }
    }

    #[test]
    fn malformed_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gt.txt");
        std::fs::write(&path, "# gt\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n").unwrap();
        let msg = read_tum(&path).unwrap_err().to_string();
        assert!(msg.contains("gt.txt, line 3"), "{msg}");
        std::fs::write(&path, "1.0 0 0 0 0 0 0 0\n").unwrap();
        assert!(read_tum(&path).unwrap_err().to_string().contains("line 1"));
        std::fs::write(&path, "# nothing\n").unwrap();
        assert!(matches!(
            read_tum(&path),
            Err(TrajectoryError::Empty { .. })
        ));
    }
}
