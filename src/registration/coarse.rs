//! The coarse registration of §2.2.1, end to end: SIFT features of both
//! frames ([`super::sift`]), ratio-test matches ([`super::matching`]),
//! outliers removed by the fundamental matrix and the 45° test
//! ([`super::ransac`]), the surviving keypoints' 3D points
//! ([`super::association`]), their weights ([`super::weights`]) and the
//! rigid body by weighted least squares (eq. 15, [`super::wls`]).

use nalgebra::{Matrix6, Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::matching::{self, MatchConfig};
use super::ransac::{self, RansacConfig};
use super::sift::{Features, SiftConfig};
use super::weights::{WeightModel, Weighting};
use super::wls::{self, RigidConfig, RigidError};
use crate::geometry::Pose;

/// Which pose a frame keeps when both the coarse step and ICP succeed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Refinement {
    /// Always the ICP refinement (the paper).
    Icp,
    /// Whichever of the two explains both kinds of data better (ICP is not
    /// automatically an improvement on real data: on 7-Scenes, plain ICP
    /// after SIFT + weighted Kabsch made the ATE 1.9–2.8× worse). Each pose is
    /// judged by the data the other was fitted to, relative to its own fit:
    /// ICP is kept when `rms_kp(icp) / rms_kp(coarse)`, how much worse ICP
    /// explains the keypoint pairs, is at most `acceptance_ratio ×
    /// rms_geo(coarse) / rms_geo(icp)`, how much worse the coarse pose
    /// explains ICP's final point-to-plane pairs. (Judging by the keypoints
    /// alone, the obvious test, is biased: WLS minimises exactly that
    /// RMS, so the coarse pose wins precisely where the keypoints are poor —
    /// measured on 7-Scenes, where the frames it kept had three times the
    /// usual variance factor and up to 0.8° of rotation error while ICP's
    /// were 0.05–0.14°.)
    KeepBetter,
    /// The coarse pose; ICP only where the coarse step fails.
    Coarse,
    /// ICP that also fits the keypoint pairs, each term by its own variance
    /// (see `icp::register_with`).
    Joint,
}

/// Coarse registration settings (`[registration.coarse]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoarseConfig {
    /// Run the coarse step (false: ICP alone from the motion prediction).
    pub enabled: bool,
    pub weights: Weighting,
    /// σ of keypoint positions, pixels (μ of eqs. 27–28).
    pub keypoint_sigma_px: f64,
    /// Fewer 3D correspondences than this: ICP alone (the paper: 3).
    pub min_correspondences: usize,
    /// Data snooping: a pair whose standardised 3D residual exceeds this
    /// many robust σ is a gross error and is dropped (see `robust_solve`).
    pub outlier_threshold: f64,
    pub refinement: Refinement,
    /// `keep_better`: the factor by which ICP's relative loss on the
    /// keypoints may exceed the coarse pose's relative loss on the geometry
    /// (1: a fair comparison; larger favours ICP).
    pub acceptance_ratio: f64,
    /// `joint`: weight of the keypoint term relative to the geometry.
    pub joint_strength: f64,
    /// Also solve with the other two weightings on every pair, for the
    /// comparison table in report.json.
    pub compare_weightings: bool,
    pub sift: SiftConfig,
    pub matching: MatchConfig,
    pub ransac: RansacConfig,
}

impl Default for CoarseConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            weights: Weighting::Z,
            keypoint_sigma_px: 0.5,
            min_correspondences: 3,
            outlier_threshold: 3.0,
            refinement: Refinement::KeepBetter,
            acceptance_ratio: 1.0,
            joint_strength: 1.0,
            compare_weightings: true,
            sift: SiftConfig::default(),
            matching: MatchConfig::default(),
            ransac: RansacConfig::default(),
        }
    }
}

impl CoarseConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.min_correspondences < 3 {
            return Err(format!(
                "registration.coarse.min_correspondences = {} must be at least 3",
                self.min_correspondences
            ));
        }
        if !(self.keypoint_sigma_px > 0.0 && self.keypoint_sigma_px < 10.0) {
            return Err(format!(
                "registration.coarse.keypoint_sigma_px = {} must be in (0, 10)",
                self.keypoint_sigma_px
            ));
        }
        if !(self.outlier_threshold >= 2.0 && self.outlier_threshold.is_finite()) {
            return Err(format!(
                "registration.coarse.outlier_threshold = {} must be at least 2",
                self.outlier_threshold
            ));
        }
        if !(self.acceptance_ratio >= 1.0 && self.acceptance_ratio.is_finite()) {
            return Err(format!(
                "registration.coarse.acceptance_ratio = {} must be at least 1",
                self.acceptance_ratio
            ));
        }
        self.sift.validate()?;
        self.matching.validate()?;
        self.ransac.validate()
    }
}

/// A frame's features for the coarse step.
#[derive(Debug, Clone, Default)]
pub struct FrameFeatures {
    pub features: Features,
    /// The 3D point (depth camera frame) behind each keypoint, if any.
    pub points: Vec<Option<[f32; 3]>>,
    /// The colour image's pixel at each keypoint (the landmarks' colour).
    pub colors: Vec<[u8; 3]>,
}

impl FrameFeatures {
    /// The memory the features hold, approximately: keypoints, descriptors
    /// and their 3D points.
    pub fn heap_bytes(&self) -> usize {
        self.features.len()
            * (std::mem::size_of::<crate::registration::sift::Keypoint>()
                + crate::registration::sift::descriptor::LEN
                + std::mem::size_of::<Option<[f32; 3]>>()
                + 3)
    }
}

/// How the coarse step went, for the report.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CoarseStats {
    pub keypoints: usize,
    /// The first octave of the frame's SIFT pyramid: the configured one, or
    /// one up for a live frame that caught up (`[pipeline] catch_up`).
    pub sift_first_octave: i32,
    pub keypoints_with_depth: usize,
    pub matches: usize,
    pub ransac_inliers: usize,
    pub ransac_iterations: usize,
    pub angle_rejections: usize,
    /// Inlier pairs with a 3D point in both frames: the WLS correspondences.
    pub correspondences: usize,
    /// Of those, dropped as gross errors in 3D (data snooping).
    pub rejected_3d: usize,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub weights: Option<Weighting>,
    /// Weighted RMS of the pairs' residuals at the solution, metres.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub rmse_m: Option<f64>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub variance_factor: Option<f64>,
}

/// Why the coarse step gave no pose.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum CoarseFailure {
    #[error("{found} matches, at least 8 are needed for the fundamental matrix")]
    TooFewMatches { found: usize },
    #[error("RANSAC found no fundamental matrix")]
    NoModel,
    #[error("{found} inlier matches with depth in both frames, at least {needed} needed")]
    TooFewCorrespondences { found: usize, needed: usize },
    /// `condition`: the normal matrix's condition number, the string
    /// `"inf"` in report.json when the matrix is singular (the
    /// correspondences fix fewer than six parameters: too few, all on a
    /// line, or all the same point).
    #[error("the correspondences do not fix the rigid body (condition {condition:.1e})")]
    Degenerate {
        #[serde(with = "crate::io::json::unbounded")]
        condition: f64,
    },
    #[error(
        "the keypoints fit the coarse pose to {rmse_m:.3} m RMS, beyond {limit_m} m: \
         RANSAC kept matches that do not agree in 3D"
    )]
    PoorFit { rmse_m: f64, limit_m: f64 },
    #[error(
        "the coarse pose moves {translation_m:.3} m and {rotation_deg:.1}° over {frames} \
         frame interval(s), beyond the per-frame limits"
    )]
    MotionTooLarge {
        translation_m: f64,
        rotation_deg: f64,
        frames: usize,
    },
}

/// The pairs the WLS used, kept to judge other poses by.
#[derive(Debug, Clone)]
pub struct Pairs {
    pub targets: Vec<Vector3<f64>>,
    pub sources: Vec<Vector3<f64>>,
    pub weights: Vec<Vector3<f64>>,
    /// Each pair's keypoints: (in the reference, in the current frame), so
    /// that the verified matches can be followed across frames (the
    /// landmarks of the bundle adjustment).
    pub keypoints: Vec<(u32, u32)>,
}

impl Pairs {
    /// Unweighted RMS of the discrepancies `target − pose·source`, metres
    /// (comparable between weightings: the paper's Fig. 11).
    pub fn plain_rms(&self, ref_from_cur: &Pose) -> f64 {
        let n = self.targets.len().max(1) as f64;
        let sum: f64 = self
            .targets
            .iter()
            .zip(&self.sources)
            .map(|(t, s)| ((ref_from_cur * Point3::from(*s)).coords - t).norm_squared())
            .sum();
        (sum / n).sqrt()
    }

    /// Weighted RMS of `target − pose·source`, metres: `√(Σ vᵀWv / Σ tr W / 3)`.
    pub fn rms(&self, ref_from_cur: &Pose) -> f64 {
        let (mut num, mut den) = (0.0, 0.0);
        for ((t, s), w) in self.targets.iter().zip(&self.sources).zip(&self.weights) {
            let v = (ref_from_cur * Point3::from(*s)).coords - t;
            num += w.x * v.x * v.x + w.y * v.y * v.y + w.z * v.z * v.z;
            den += (w.x + w.y + w.z) / 3.0;
        }
        if den > 0.0 {
            (num / den / 3.0).sqrt()
        } else {
            f64::INFINITY
        }
    }
}

/// One weighting's solution of a pair (`compare_weightings`).
#[derive(Debug, Clone, Copy)]
pub struct WeightingSolution {
    pub weights: Weighting,
    pub ref_from_cur: Pose,
    /// Unweighted RMS of the keypoint discrepancies under it, metres (Fig. 11).
    pub rmse_m: f64,
}

/// A coarse registration.
#[derive(Debug, Clone)]
pub struct CoarseResult {
    pub ref_from_cur: Pose,
    /// Covariance of (ω, φ, κ, tx, ty, tz).
    pub covariance: Matrix6<f64>,
    /// The WLS's a-posteriori variance factor of unit weight, `Σ vᵀWv / (3n − 6)`.
    pub variance_factor: f64,
    pub pairs: Pairs,
    /// With `compare_weightings`: the solution under each weighting and the
    /// unweighted RMS of its discrepancies, metres.
    pub alternatives: Vec<WeightingSolution>,
}

/// Registers `current` to `reference`: `ref_from_cur`.
pub fn register(
    reference: &FrameFeatures,
    current: &FrameFeatures,
    config: &CoarseConfig,
    model_for: &dyn Fn(Weighting) -> WeightModel,
    stats: &mut CoarseStats,
    timings: &mut super::StageTimings,
) -> Result<CoarseResult, CoarseFailure> {
    let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3;
    let t = std::time::Instant::now();
    stats.keypoints = current.features.len();
    stats.sift_first_octave = current.features.first_octave;
    stats.keypoints_with_depth = current.points.iter().filter(|p| p.is_some()).count();
    let matches = matching::match_descriptors(
        &current.features.descriptors,
        &reference.features.descriptors,
        &config.matching,
    );
    stats.matches = matches.len();
    timings.match_ms = ms(t);
    if matches.len() < 8 {
        return Err(CoarseFailure::TooFewMatches {
            found: matches.len(),
        });
    }
    let kp = |f: &Features, i: usize| [f64::from(f.keypoints[i].x), f64::from(f.keypoints[i].y)];
    let x: Vec<[f64; 2]> = matches
        .iter()
        .map(|m| kp(&reference.features, m.train))
        .collect();
    let x2: Vec<[f64; 2]> = matches
        .iter()
        .map(|m| kp(&current.features, m.query))
        .collect();
    let t = std::time::Instant::now();
    let ransac = ransac::estimate(&x, &x2, &config.ransac);
    timings.ransac_ms = ms(t);
    let ransac = ransac.ok_or(CoarseFailure::NoModel)?;
    stats.ransac_inliers = ransac.inlier_count();
    stats.ransac_iterations = ransac.iterations;
    stats.angle_rejections = ransac.angle_rejections;
    let as_vec = |p: [f32; 3]| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    type Points = (Vec<Vector3<f64>>, Vec<Vector3<f64>>);
    let ((targets, sources), keypoints): (Points, Vec<(u32, u32)>) = matches
        .iter()
        .zip(&ransac.inliers)
        .filter(|(_, inlier)| **inlier)
        .filter_map(|(m, _)| {
            Some((
                (
                    as_vec(reference.points[m.train]?),
                    as_vec(current.points[m.query]?),
                ),
                (m.train as u32, m.query as u32),
            ))
        })
        .unzip();
    stats.correspondences = targets.len();
    if targets.len() < config.min_correspondences {
        return Err(CoarseFailure::TooFewCorrespondences {
            found: targets.len(),
            needed: config.min_correspondences,
        });
    }
    let t = std::time::Instant::now();
    let solve = |mode: Weighting| {
        robust_solve(
            &targets,
            &sources,
            &model_for(mode),
            config.outlier_threshold,
        )
    };
    let Robust {
        solution,
        weights,
        kept,
    } = solve(config.weights).map_err(|e| match e {
        RigidError::Degenerate { condition } => CoarseFailure::Degenerate { condition },
        RigidError::TooFewPairs { found } => CoarseFailure::TooFewCorrespondences {
            found,
            needed: config.min_correspondences,
        },
    })?;
    stats.rejected_3d = targets.len() - kept.iter().filter(|k| **k).count();
    let keep = |v: &[Vector3<f64>]| {
        v.iter()
            .zip(&kept)
            .filter(|(_, k)| **k)
            .map(|(p, _)| *p)
            .collect::<Vec<_>>()
    };
    let (targets, sources, weights) = (keep(&targets), keep(&sources), keep(&weights));
    let keypoints = keypoints
        .iter()
        .zip(&kept)
        .filter(|(_, k)| **k)
        .map(|(p, _)| *p)
        .collect();
    let pairs = Pairs {
        targets,
        sources,
        weights,
        keypoints,
    };
    stats.weights = Some(config.weights);
    stats.rmse_m = Some(pairs.rms(&solution.target_from_source));
    stats.variance_factor = Some(solution.variance_factor);
    let alternatives = if config.compare_weightings {
        [Weighting::None, Weighting::Z, Weighting::Xyz]
            .into_iter()
            .filter_map(|mode| {
                let pose = if mode == config.weights {
                    solution.target_from_source
                } else {
                    solve(mode).ok()?.solution.target_from_source
                };
                Some(WeightingSolution {
                    weights: mode,
                    ref_from_cur: pose,
                    rmse_m: pairs.plain_rms(&pose),
                })
            })
            .collect()
    } else {
        Vec::new()
    };
    timings.wls_ms = ms(t);
    Ok(CoarseResult {
        ref_from_cur: solution.target_from_source,
        covariance: solution.covariance,
        variance_factor: solution.variance_factor,
        pairs,
        alternatives,
    })
}

/// A solution without its gross errors.
struct Robust {
    solution: wls::RigidSolution,
    /// Every pair's weights, and whether the solution kept it.
    weights: Vec<Vector3<f64>>,
    kept: Vec<bool>,
}

/// Weighted least squares with gross errors removed by iterated data
/// snooping (Baarda): after each solution the pair with the largest
/// standardised residual goes when that residual exceeds `threshold`, and
/// the rest is solved again. Keypoints on depth discontinuities take the
/// background in one frame and the foreground in the other; the epipolar
/// test cannot see that, the 3D residual can. The residual of pair i is
/// `√(vᵢᵀWᵢvᵢ / 3)` over the robust scale of all of them (1.4826 × median),
/// since the weights are relative (Ψ = 1) and the a-priori variance factor
/// is unknown. Returns the solution, the weights and which pairs it kept.
fn robust_solve(
    targets: &[Vector3<f64>],
    sources: &[Vector3<f64>],
    model: &WeightModel,
    threshold: f64,
) -> Result<Robust, RigidError> {
    let weights: Vec<Vector3<f64>> = targets
        .iter()
        .zip(sources)
        .map(|(t, s)| model.weight(t, s))
        .collect();
    let mut kept = vec![true; targets.len()];
    loop {
        let idx: Vec<usize> = (0..targets.len()).filter(|&i| kept[i]).collect();
        let pick = |v: &[Vector3<f64>]| idx.iter().map(|&i| v[i]).collect::<Vec<_>>();
        let solution = wls::solve(
            &pick(targets),
            &pick(sources),
            Some(&pick(&weights)),
            &RigidConfig::default(),
        )?;
        let pose = solution.target_from_source;
        let residual = |i: usize| {
            let v = (pose * Point3::from(sources[i])).coords - targets[i];
            let w = weights[i];
            ((w.x * v.x * v.x + w.y * v.y * v.y + w.z * v.z * v.z) / 3.0).sqrt()
        };
        let mut r: Vec<f64> = idx.iter().map(|&i| residual(i)).collect();
        let worst = idx
            .iter()
            .zip(&r)
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(&i, &v)| (i, v));
        r.sort_unstable_by(f64::total_cmp);
        let scale = 1.4826 * r[r.len() / 2];
        match worst {
            Some((i, v)) if idx.len() > 3 && scale > 0.0 && v > threshold * scale => {
                kept[i] = false;
            }
            _ => {
                return Ok(Robust {
                    solution,
                    weights,
                    kept,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A degenerate coarse step, as a frame's report line carries it: an
    /// infinite condition number is written (as `"inf"`), passes the check
    /// and reads back as infinite, where it used to stop report.json.
    #[test]
    fn an_infinite_condition_number_is_written_as_inf_and_read_back() {
        for condition in [f64::INFINITY, 3.5e13] {
            let failure = CoarseFailure::Degenerate { condition };
            assert_eq!(crate::io::json::check(&failure), Ok(()));
            let text = serde_json::to_string(&failure).unwrap();
            let back: CoarseFailure = serde_json::from_str(&text).unwrap();
            assert_eq!(back, failure, "{text}");
        }
        let text = serde_json::to_string(&CoarseFailure::Degenerate {
            condition: f64::INFINITY,
        })
        .unwrap();
        assert_eq!(text, r#"{"reason":"degenerate","condition":"inf"}"#);
        let wrong =
            serde_json::from_str::<CoarseFailure>(r#"{"reason":"degenerate","condition":"huge"}"#);
        assert!(wrong.is_err());
        assert!(matches!(
            serde_json::from_str::<CoarseFailure>(r#"{"reason":"degenerate","condition":"nan"}"#),
            Ok(CoarseFailure::Degenerate { condition }) if condition.is_nan()
        ));
    }
}
