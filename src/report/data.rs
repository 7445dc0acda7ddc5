//! What the page is drawn from, read back from an output directory alone:
//! `report.json` (through the types that wrote it, [`super::json`]),
//! `odometry.tum`, `trajectory.tum`, the ground truth when there is one,
//! `map.ply` and `mesh.ply`.

use std::path::{Path, PathBuf};

use crate::eval::{self, Evaluation};
use crate::export::ply::Ply;
use crate::pipeline::frame_report::FrameReport;
use crate::recording::layout::OutputDir;
use crate::trajectory::{at_time, read_tum, Stamped, BENCHMARK_MAX_DT_S as MAX_DT_S};
use nalgebra::{Point3, Vector3};

use super::json::{self, ReadReport};
use super::ReportError;

/// One frame's line of `report.json`.
pub type Frame = FrameReport;

/// A trajectory and where it came from.
#[derive(Debug, Clone)]
pub struct Track {
    pub path: PathBuf,
    pub poses: Vec<Stamped>,
}

/// The ground truth, its evaluation against the trajectory, and its
/// positions brought into the trajectory's frame by the ATE's alignment.
#[derive(Debug, Clone)]
pub struct Truth {
    pub path: PathBuf,
    pub evaluation: Evaluation,
    /// `(timestamp, position)` in the trajectory's world frame.
    pub aligned: Vec<(f64, Vector3<f64>)>,
}

/// The fused map as written to `map.ply`: its points (no triangles).
pub type MapCloud = Ply;

/// Everything one page is drawn from.
#[derive(Debug, Clone)]
pub struct SessionData {
    pub dir: PathBuf,
    pub report: ReadReport,
    pub odometry: Option<Track>,
    pub trajectory: Option<Track>,
    pub truth: Option<Truth>,
    pub map: Option<MapCloud>,
    pub mesh: Option<Ply>,
    /// Why a part is missing, one line each, shown on the page.
    pub notes: Vec<String>,
}

fn read_track(path: &Path, notes: &mut Vec<String>) -> Option<Track> {
    if !path.is_file() {
        return None;
    }
    match read_tum(path) {
        Ok(poses) => Some(Track {
            path: path.to_owned(),
            poses,
        }),
        Err(e) => {
            notes.push(format!("not drawn: {e}"));
            None
        }
    }
}

/// The ground-truth file of this directory: its own `groundtruth.txt`, else
/// the one the input named.
fn groundtruth_path(out: &OutputDir, input: &serde_json::Value) -> Option<PathBuf> {
    if out.groundtruth().is_file() {
        return Some(out.groundtruth());
    }
    input["groundtruth"]
        .as_str()
        .map(PathBuf::from)
        .filter(|p| p.is_file())
}

fn align_truth(est: &[Stamped], gt_path: &Path, notes: &mut Vec<String>) -> Option<Truth> {
    let gt = match read_tum(gt_path) {
        Ok(gt) => gt,
        Err(e) => {
            notes.push(format!("ground truth not used: {e}"));
            return None;
        }
    };
    let Some(evaluation) = eval::evaluate(est, &gt, MAX_DT_S) else {
        notes.push(format!(
            "ground truth not used: fewer than 2 poses of the trajectory have a pose of {} within {} ms",
            gt_path.display(),
            MAX_DT_S * 1e3
        ));
        return None;
    };
    // The ATE's alignment, inverted: the truth drawn in the trajectory's frame.
    let est_from_gt = evaluation.gt_from_est.inverse();
    // Only the truth over the trajectory's own time span (a ground truth
    // often runs on before and after the recording).
    let (t0, t1) = (
        est[0].timestamp - MAX_DT_S,
        est[est.len() - 1].timestamp + MAX_DT_S,
    );
    let aligned = gt
        .iter()
        .filter(|s| (t0..=t1).contains(&s.timestamp))
        .map(|s| {
            (
                s.timestamp,
                (est_from_gt * Point3::from(s.pose.translation.vector)).coords,
            )
        })
        .collect();
    Some(Truth {
        path: gt_path.to_owned(),
        evaluation,
        aligned,
    })
}

/// Reads a `map.ply` as kinectd writes it (binary little-endian, float x y z,
/// uchar red green blue: [`crate::export::ply`]); any other layout is an
/// error naming the file.
pub fn read_map(path: &Path) -> Result<MapCloud, ReportError> {
    crate::export::ply::read(path).map_err(|e| ReportError::Map {
        path: e.path,
        problem: e.problem,
    })
}

impl SessionData {
    /// Reads what `dir` holds. Only `report.json` is required; a missing or
    /// unreadable trajectory, ground truth or map leaves its figure out,
    /// with a note saying why.
    pub fn load(dir: &Path) -> Result<Self, ReportError> {
        let out = OutputDir::new(dir);
        let report = json::read(&out.report()).map_err(|e| {
            if e.is_missing() {
                ReportError::NoReport {
                    dir: dir.to_owned(),
                }
            } else {
                ReportError::Read(e)
            }
        })?;
        let mut notes = Vec::new();
        let odometry = read_track(&out.odometry(), &mut notes);
        let trajectory = read_track(&out.trajectory(), &mut notes);
        let truth = match (
            trajectory.as_ref().or(odometry.as_ref()),
            groundtruth_path(&out, &report.input),
        ) {
            (Some(est), Some(gt)) => align_truth(&est.poses, &gt, &mut notes),
            _ => None,
        };
        let map = if out.map().is_file() {
            match read_map(&out.map()) {
                Ok(m) => Some(m),
                Err(e) => {
                    notes.push(format!("map not drawn: {e}"));
                    None
                }
            }
        } else {
            None
        };
        let mesh = if out.mesh().is_file() {
            match crate::export::ply::read(&out.mesh()) {
                Ok(m) if !m.triangles.is_empty() => Some(m),
                Ok(_) => {
                    notes.push(format!(
                        "mesh not drawn: {} has no triangles",
                        out.mesh().display()
                    ));
                    None
                }
                Err(e) => {
                    notes.push(format!("mesh not drawn: {e}"));
                    None
                }
            }
        } else {
            None
        };
        Ok(Self {
            dir: dir.to_owned(),
            report,
            odometry,
            trajectory,
            truth,
            map,
            mesh,
            notes,
        })
    }

    /// True when `track` has one pose per recorded frame, in frame order
    /// (the adjusted trajectory, and the odometry after the post-session
    /// stage); otherwise its poses are matched to frames by timestamp.
    fn one_pose_per_frame(&self, track: &Track) -> bool {
        self.report.post_session.as_ref().map(|p| p.frames) == Some(track.poses.len())
    }

    /// The position of recorded frame `k` on `track`.
    pub fn position_of(&self, track: &Track, k: usize) -> Option<Vector3<f64>> {
        if self.one_pose_per_frame(track) {
            return track.poses.get(k).map(|s| s.pose.translation.vector);
        }
        let frames = &self.report.frames;
        let f = frames.get(frames.partition_point(|f| f.index < k))?;
        let t = (f.index == k).then_some(f.timestamp)?;
        let i = at_time(&track.poses, |s| s.timestamp, t)?;
        Some(track.poses[i].pose.translation.vector)
    }

    /// The frame index of the `i`-th pose of `track`.
    pub fn frame_of_pose(&self, track: &Track, i: usize) -> Option<usize> {
        if self.one_pose_per_frame(track) {
            return Some(i);
        }
        let t = track.poses.get(i)?.timestamp;
        let frames = &self.report.frames;
        at_time(frames, |f| f.timestamp, t).map(|i| frames[i].index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &Path, bytes: &[u8]) {
        std::fs::write(path, bytes).unwrap();
    }

    fn ply(points: &[([f32; 3], [u8; 3])]) -> Vec<u8> {
        crate::export::ply::tests::ply_bytes(points, None)
    }

    #[test]
    fn the_map_reads_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ply");
        let pts = [
            ([1.0, -2.0, 3.5], [10, 20, 30]),
            ([0.0, 0.5, 1.0], [255, 0, 7]),
        ];
        write(&path, &ply(&pts));
        let m = read_map(&path).unwrap();
        assert_eq!(m.positions, vec![pts[0].0, pts[1].0]);
        assert_eq!(m.colors, vec![pts[0].1, pts[1].1]);
        assert_eq!(m.voxel_m, Some(0.01));
    }

    #[test]
    fn a_truncated_or_foreign_map_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ply");
        let mut b = ply(&[([1.0, 2.0, 3.0], [1, 2, 3])]);
        b.pop();
        write(&path, &b);
        let e = read_map(&path).unwrap_err().to_string();
        assert!(e.contains("map.ply") && e.contains("14 bytes"), "{e}");
        write(&path, b"ply\nformat ascii 1.0\nend_header\n");
        let e = read_map(&path).unwrap_err().to_string();
        assert!(e.contains("ascii"), "{e}");
        write(&path, b"not a ply at all");
        assert!(read_map(&path).is_err());
    }

    #[test]
    fn a_directory_without_report_json_says_so() {
        let dir = tempfile::tempdir().unwrap();
        let e = SessionData::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("report.json"), "{e}");
        write(&dir.path().join("report.json"), b"{\"totals\": [");
        let e = SessionData::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
    }
}
