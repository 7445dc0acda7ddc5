//! `kinectd eval`: the TUM RGB-D benchmark's error measures
//! (Sturm et al., IROS 2012; `evaluate_ate.py`, `evaluate_rpe.py`).
//!
//! - Association: estimated and true poses are paired by timestamp, each at
//!   most once, closest first, within 20 ms (the benchmark's `associate.py`).
//! - ATE: the estimated positions are aligned to the true ones by the
//!   closed-form rigid transform (Horn 1987; Umeyama without scale) and the
//!   RMSE of the remaining position differences is reported.
//! - RPE: for every associated pose pair i and the pair Δ later, the error
//!   `E = (Q_i⁻¹ Q_{i+Δ})⁻¹ (P_i⁻¹ P_{i+Δ})` (Q true, P estimated); the
//!   translational error is |t(E)| and the rotational error the angle of
//!   R(E). Reported as RMSE for Δ = 1 frame and for Δ = 1 s.

use std::path::Path;

use nalgebra::{Point3, Vector3};

use crate::geometry::rigid::kabsch;
use crate::trajectory::{associate, read_tum, Stamped, TrajectoryError};

/// Error statistics of one measure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub max: f64,
    pub count: usize,
}

impl Stats {
    fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let median = if sorted.len() % 2 == 1 {
            sorted[sorted.len() / 2]
        } else {
            0.5 * (sorted[sorted.len() / 2 - 1] + sorted[sorted.len() / 2])
        };
        Some(Self {
            rmse: (values.iter().map(|v| v * v).sum::<f64>() / n).sqrt(),
            mean: values.iter().sum::<f64>() / n,
            median,
            max: sorted[sorted.len() - 1],
            count: values.len(),
        })
    }
}

/// RPE over one interval: translation in metres, rotation in degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rpe {
    pub translation_m: Stats,
    pub rotation_deg: Stats,
}

/// The evaluation of one estimated trajectory.
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub pairs: usize,
    pub estimated: usize,
    pub truth: usize,
    pub ate_m: Stats,
    /// The ATE's alignment: the rigid transform taking the estimated
    /// positions onto the true ones.
    pub gt_from_est: crate::geometry::Pose,
    pub rpe_frame: Option<Rpe>,
    pub rpe_second: Option<Rpe>,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error("only {pairs} poses of {} have a ground-truth pose within {max_dt_ms} ms; at least 2 are needed (do the timestamps use the same clock?)", est.display())]
    TooFewPairs {
        pairs: usize,
        est: std::path::PathBuf,
        max_dt_ms: f64,
    },
}

/// Associated (estimate, truth) pairs, in time order.
pub fn associate_poses<'a>(
    est: &'a [Stamped],
    gt: &'a [Stamped],
    max_dt_s: f64,
) -> Vec<(&'a Stamped, &'a Stamped)> {
    let et: Vec<f64> = est.iter().map(|s| s.timestamp).collect();
    let gtt: Vec<f64> = gt.iter().map(|s| s.timestamp).collect();
    associate(&et, &gtt, max_dt_s)
        .into_iter()
        .map(|(e, g)| (&est[e], &gt[g]))
        .collect()
}

fn rpe(pairs: &[(&Stamped, &Stamped)], next: impl Fn(usize) -> Option<usize>) -> Option<Rpe> {
    let mut trans = Vec::new();
    let mut rot = Vec::new();
    for i in 0..pairs.len() {
        let Some(j) = next(i) else { continue };
        let (ei, gi) = pairs[i];
        let (ej, gj) = pairs[j];
        let est_rel = ei.pose.inverse() * ej.pose;
        let gt_rel = gi.pose.inverse() * gj.pose;
        let e = gt_rel.inverse() * est_rel;
        trans.push(e.translation.vector.norm());
        rot.push(e.rotation.angle().to_degrees());
    }
    Some(Rpe {
        translation_m: Stats::of(&trans)?,
        rotation_deg: Stats::of(&rot)?,
    })
}

/// Evaluates `est` against `gt`.
pub fn evaluate(est: &[Stamped], gt: &[Stamped], max_dt_s: f64) -> Option<Evaluation> {
    let pairs = associate_poses(est, gt, max_dt_s);
    if pairs.len() < 2 {
        return None;
    }
    let e: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|(e, _)| e.pose.translation.vector)
        .collect();
    let g: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|(_, g)| g.pose.translation.vector)
        .collect();
    let gt_from_est = kabsch(&g, &e, None);
    let ate: Vec<f64> = e
        .iter()
        .zip(&g)
        .map(|(e, g)| ((gt_from_est * Point3::from(*e)).coords - g).norm())
        .collect();
    let rpe_frame = rpe(&pairs, |i| (i + 1 < pairs.len()).then_some(i + 1));
    let rpe_second = rpe(&pairs, |i| {
        let target = pairs[i].0.timestamp + 1.0;
        (i + 1..pairs.len()).find(|&j| pairs[j].0.timestamp >= target - 1e-6)
    });
    Some(Evaluation {
        pairs: pairs.len(),
        estimated: est.len(),
        truth: gt.len(),
        ate_m: Stats::of(&ate)?,
        gt_from_est,
        rpe_frame,
        rpe_second,
    })
}

/// Reads both files and evaluates.
pub fn evaluate_files(
    gt_path: &Path,
    est_path: &Path,
    max_dt_s: f64,
) -> Result<Evaluation, EvalError> {
    let gt = read_tum(gt_path)?;
    let est = read_tum(est_path)?;
    evaluate(&est, &gt, max_dt_s).ok_or_else(|| EvalError::TooFewPairs {
        pairs: associate_poses(&est, &gt, max_dt_s).len(),
        est: est_path.to_owned(),
        max_dt_ms: max_dt_s * 1e3,
    })
}

impl Evaluation {
    /// The report `kinectd eval` prints; the last line is machine readable.
    pub fn render(&self) -> String {
        let mut s = format!(
            "associated {} of {} estimated poses with {} true poses\nate: rmse {:.4} m, mean {:.4} m, median {:.4} m, max {:.4} m\n",
            self.pairs, self.estimated, self.truth, self.ate_m.rmse, self.ate_m.mean, self.ate_m.median, self.ate_m.max
        );
        for (name, r) in [("1 frame", &self.rpe_frame), ("1 s", &self.rpe_second)] {
            match r {
                Some(r) => s.push_str(&format!(
                    "rpe over {name}: translation rmse {:.2} mm (median {:.2}), rotation rmse {:.3}° (median {:.3}), {} pairs\n",
                    r.translation_m.rmse * 1e3,
                    r.translation_m.median * 1e3,
                    r.rotation_deg.rmse,
                    r.rotation_deg.median,
                    r.translation_m.count
                )),
                None => s.push_str(&format!("rpe over {name}: trajectory too short\n")),
            }
        }
        s.push_str(&self.summary_line());
        s
    }

    /// `ate_rmse_m=… rpe_trans_mm=… rpe_rot_deg=…` (RPE over one frame).
    pub fn summary_line(&self) -> String {
        let (t, r) = self.rpe_frame.map_or((f64::NAN, f64::NAN), |r| {
            (r.translation_m.rmse * 1e3, r.rotation_deg.rmse)
        });
        format!(
            "ate_rmse_m={:.6} rpe_trans_mm={:.3} rpe_rot_deg={:.4}",
            self.ate_m.rmse, t, r
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se3::pose_from_params;
    use crate::geometry::Pose;

    const SQUARE: [[f64; 2]; 4] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];

    fn stamped(k: usize, pose: Pose) -> Stamped {
        Stamped {
            timestamp: 100.0 + k as f64 * 0.5,
            pose,
        }
    }

    #[test]
    fn hand_computed_scaled_square() {
        // Truth: a unit square walked corner to corner, no rotation.
        // Estimate: the square scaled by 1.2 about its centre, then moved by an
        // arbitrary rigid transform (which the alignment must remove).
        // By symmetry the best rigid fit is the identity about the centre, so
        // every corner is off by 0.2·|(±0.5, ±0.5)| = 0.1·√2 m: ATE = 0.141421 m.
        // Each 1 m step is estimated as 1.2 m: RPE = 200 mm, 0°.
        let moved = pose_from_params(&[0.0, 0.0, std::f64::consts::FRAC_PI_2, 5.0, -2.0, 1.0]);
        let gt: Vec<_> = SQUARE
            .iter()
            .enumerate()
            .map(|(k, p)| stamped(k, Pose::translation(p[0], p[1], 0.0)))
            .collect();
        let est: Vec<_> = SQUARE
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let q = [0.5 + 1.2 * (p[0] - 0.5), 0.5 + 1.2 * (p[1] - 0.5)];
                Stamped {
                    timestamp: 100.0 + k as f64 * 0.5 + 0.004,
                    pose: moved * Pose::translation(q[0], q[1], 0.0),
                }
            })
            .collect();
        let ev = evaluate(&est, &gt, 0.02).unwrap();
        assert_eq!(ev.pairs, 4);
        assert!(
            (ev.ate_m.rmse - 0.1 * 2f64.sqrt()).abs() < 1e-9,
            "{}",
            ev.ate_m.rmse
        );
        let rpe = ev.rpe_frame.unwrap();
        assert_eq!(rpe.translation_m.count, 3);
        assert!((rpe.translation_m.rmse - 0.2).abs() < 1e-9);
        assert!(rpe.rotation_deg.rmse < 1e-9);
        // Poses are 0.5 s apart, so Δ = 1 s spans two edges, e.g. (1, 1):
        // |1.2·(1, 1) − (1, 1)| = 0.2·√2 m, for the pairs (0, 2) and (1, 3).
        let rpe_s = ev.rpe_second.unwrap();
        assert_eq!(rpe_s.translation_m.count, 2);
        assert!((rpe_s.translation_m.rmse - 0.2 * 2f64.sqrt()).abs() < 1e-9);
        assert!(
            ev.summary_line()
                .starts_with("ate_rmse_m=0.141421 rpe_trans_mm=200.000 rpe_rot_deg=0.0000"),
            "{}",
            ev.summary_line()
        );
    }

    #[test]
    fn hand_computed_rotation_drift() {
        // Positions exact; estimated heading drifts by 1° per pose about z.
        // ATE = 0. RPE rotation = 1° per step. RPE translation of step i→i+1:
        // est_rel = (Rz(1°), Rz(−i°)·d), gt_rel = (I, d) with |d| = 1, so
        // t(E) = Rz(−i°)d − d, |t(E)| = 2 sin(i°/2) for i = 0, 1, 2.
        let gt: Vec<_> = SQUARE
            .iter()
            .enumerate()
            .map(|(k, p)| stamped(k, Pose::translation(p[0], p[1], 0.0)))
            .collect();
        let est: Vec<_> = SQUARE
            .iter()
            .enumerate()
            .map(|(k, p)| {
                stamped(
                    k,
                    pose_from_params(&[0.0, 0.0, (k as f64).to_radians(), p[0], p[1], 0.0]),
                )
            })
            .collect();
        let ev = evaluate(&est, &gt, 0.02).unwrap();
        assert!(ev.ate_m.rmse < 1e-12);
        let rpe = ev.rpe_frame.unwrap();
        assert!((rpe.rotation_deg.rmse - 1.0).abs() < 1e-9);
        let t: Vec<f64> = (0..3)
            .map(|i| 2.0 * (f64::from(i) * 0.5f64.to_radians()).sin())
            .collect();
        let expected = (t.iter().map(|x| x * x).sum::<f64>() / 3.0).sqrt();
        assert!((rpe.translation_m.rmse - expected).abs() < 1e-12);
    }

    #[test]
    fn unassociated_timestamps_are_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let gt = dir.path().join("gt.txt");
        let est = dir.path().join("est.tum");
        std::fs::write(&gt, "1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n").unwrap();
        std::fs::write(&est, "1.5 0 0 0 0 0 0 1\n2.5 0 0 0 0 0 0 1\n").unwrap();
        let msg = evaluate_files(&gt, &est, 0.02).unwrap_err().to_string();
        assert!(msg.contains("est.tum") && msg.contains("0 poses"), "{msg}");
    }
}
