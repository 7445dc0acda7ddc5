//! The three weightings of the coarse step compared on the same pairs
//! (paper, Figs. 11–13), built frame by frame as registrations come.

use serde::{Deserialize, Serialize};

use crate::geometry::Pose;
use crate::registration::weights::Weighting;
use crate::registration::FrameRegistration;

/// One weighting's solution of one pair.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModeResult {
    pub weights: Weighting,
    /// Unweighted RMS of the keypoint discrepancies under this solution, m (Fig. 11).
    pub rmse_m: f64,
    /// |Δt| and the rotation angle between this solution and the unweighted one (Fig. 13).
    pub closure_distance_m: f64,
    pub closure_angle_deg: f64,
}

/// One pair of the comparison.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WeightingRow {
    pub index: usize,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub reference: Option<usize>,
    /// RANSAC inliers (Fig. 12) and those with depth in both frames.
    pub ransac_inliers: usize,
    pub correspondences: usize,
    pub modes: Vec<ModeResult>,
}

/// One weighting over the whole run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModeSummary {
    pub weights: Weighting,
    pub mean_rmse_m: f64,
    pub mean_closure_distance_m: f64,
    pub max_closure_distance_m: f64,
    pub mean_closure_angle_deg: f64,
    pub max_closure_angle_deg: f64,
    /// The pairs' solutions chained over the run, compared with the chained
    /// unweighted ones at the last pair: how far the weighting moves the end.
    pub chained_distance_m: f64,
    pub chained_angle_deg: f64,
}

/// The comparison of the weightings, built from every frame whose coarse
/// step solved (the trajectory itself uses `used`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WeightingTable {
    #[serde(deserialize_with = "crate::io::json::required")]
    pub used: Option<Weighting>,
    pub pairs: usize,
    pub summary: Vec<ModeSummary>,
    pub rows: Vec<WeightingRow>,
}

fn difference(a: &Pose, b: &Pose) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        (a.rotation * b.rotation.inverse()).angle().to_degrees(),
    )
}

/// Builds a [`WeightingTable`] frame by frame, as registrations come.
#[derive(Default)]
pub struct WeightingTableBuilder {
    rows: Vec<WeightingRow>,
    chains: Vec<(Weighting, Pose)>,
    used: Option<Weighting>,
}

impl WeightingTableBuilder {
    /// Takes frame `r`'s comparison, if it carries one.
    pub fn offer(&mut self, r: &FrameRegistration) {
        let Some(cmp) = &r.weighting else { return };
        let Some(none) = cmp.solutions.iter().find(|s| s.weights == Weighting::None) else {
            return;
        };
        self.used = self
            .used
            .or(r.coarse.as_ref().and_then(|c| c.stats.weights));
        let modes = cmp
            .solutions
            .iter()
            .map(|s| {
                let (closure_distance_m, closure_angle_deg) =
                    difference(&s.ref_from_cur, &none.ref_from_cur);
                ModeResult {
                    weights: s.weights,
                    rmse_m: s.rmse_m,
                    closure_distance_m,
                    closure_angle_deg,
                }
            })
            .collect();
        // Chain only pairs every weighting solved, so the chains stay comparable.
        for s in cmp.solutions.iter().filter(|_| cmp.solutions.len() == 3) {
            match self.chains.iter_mut().find(|c| c.0 == s.weights) {
                Some(c) => c.1 *= s.ref_from_cur,
                None => self.chains.push((s.weights, s.ref_from_cur)),
            }
        }
        self.rows.push(WeightingRow {
            index: r.index,
            reference: r.reference,
            ransac_inliers: r.coarse.as_ref().map_or(0, |c| c.stats.ransac_inliers),
            correspondences: cmp.correspondences,
            modes,
        });
    }

    /// `None` when no frame carried a comparison (`compare_weightings` off or no coarse result).
    pub fn finish(self) -> Option<WeightingTable> {
        let Self { rows, chains, used } = self;
        if rows.is_empty() {
            return None;
        }
        let chained_none = chains
            .iter()
            .find(|c| c.0 == Weighting::None)
            .map(|c| c.1)
            .unwrap_or_else(Pose::identity);
        let summary = [Weighting::None, Weighting::Z, Weighting::Xyz]
            .into_iter()
            .filter_map(|mode| {
                let results: Vec<&ModeResult> = rows
                    .iter()
                    .flat_map(|r| r.modes.iter().filter(|m| m.weights == mode))
                    .collect();
                if results.is_empty() {
                    return None;
                }
                let n = results.len() as f64;
                let mean =
                    |f: &dyn Fn(&ModeResult) -> f64| results.iter().map(|m| f(m)).sum::<f64>() / n;
                let max = |f: &dyn Fn(&ModeResult) -> f64| {
                    results.iter().map(|m| f(m)).fold(0.0, f64::max)
                };
                let (chained_distance_m, chained_angle_deg) = chains
                    .iter()
                    .find(|c| c.0 == mode)
                    .map_or((0.0, 0.0), |c| difference(&c.1, &chained_none));
                Some(ModeSummary {
                    weights: mode,
                    mean_rmse_m: mean(&|m| m.rmse_m),
                    mean_closure_distance_m: mean(&|m| m.closure_distance_m),
                    max_closure_distance_m: max(&|m| m.closure_distance_m),
                    mean_closure_angle_deg: mean(&|m| m.closure_angle_deg),
                    max_closure_angle_deg: max(&|m| m.closure_angle_deg),
                    chained_distance_m,
                    chained_angle_deg,
                })
            })
            .collect();
        Some(WeightingTable {
            used,
            pairs: rows.len(),
            summary,
            rows,
        })
    }
}
