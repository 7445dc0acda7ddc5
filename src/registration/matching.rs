//! Descriptor matching (§2.2.1.1): for every keypoint of the current frame
//! the nearest and second-nearest descriptors of the reference frame, kept
//! when the nearest is closer than `ratio` times the second (Lowe's ratio
//! test, 0.8), optionally only when the two keypoints choose each other
//! (mutual check). Distances are Euclidean on the byte descriptors, computed
//! for all pairs at once as one matrix product, |a|² + |b|² − 2a·b, which is
//! exact in f32 for byte vectors (every partial sum is an integer below 2²⁴).

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::sift::descriptor::LEN;

/// Matching settings (`[registration.coarse.matching]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatchConfig {
    pub ratio: f64,
    pub mutual: bool,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            mutual: false,
        }
    }
}

impl MatchConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return Err(format!(
                "registration.coarse.matching.ratio = {} must be in (0, 1]",
                self.ratio
            ));
        }
        Ok(())
    }
}

/// A match from `query` (current frame) to `train` (reference frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub query: usize,
    pub train: usize,
    /// Euclidean descriptor distance.
    pub distance: f32,
}

fn to_matrix(d: &[[u8; LEN]]) -> DMatrix<f32> {
    DMatrix::from_fn(d.len(), LEN, |i, j| f32::from(d[i][j]))
}

/// Ratio-test matches of `query` against `train`.
pub fn match_descriptors(
    query: &[[u8; LEN]],
    train: &[[u8; LEN]],
    config: &MatchConfig,
) -> Vec<Match> {
    if query.is_empty() || train.len() < 2 {
        return Vec::new();
    }
    let q = to_matrix(query);
    let t = to_matrix(train);
    let dots = &q * t.transpose();
    let qn: Vec<f32> = query
        .iter()
        .map(|d| d.iter().map(|&v| f32::from(v) * f32::from(v)).sum())
        .collect();
    let tn: Vec<f32> = train
        .iter()
        .map(|d| d.iter().map(|&v| f32::from(v) * f32::from(v)).sum())
        .collect();
    let ratio2 = (config.ratio * config.ratio) as f32;
    // Best two per query row, and best per train column for the mutual check.
    let mut best_of_train = vec![(f32::INFINITY, usize::MAX); train.len()];
    let mut candidates = Vec::with_capacity(query.len());
    for i in 0..query.len() {
        let (mut d1, mut j1, mut d2) = (f32::INFINITY, usize::MAX, f32::INFINITY);
        for j in 0..train.len() {
            let d = (qn[i] + tn[j] - 2.0 * dots[(i, j)]).max(0.0);
            if d < d1 {
                d2 = d1;
                d1 = d;
                j1 = j;
            } else if d < d2 {
                d2 = d;
            }
            if d < best_of_train[j].0 {
                best_of_train[j] = (d, i);
            }
        }
        if d1 < ratio2 * d2 {
            candidates.push(Match {
                query: i,
                train: j1,
                distance: d1.sqrt(),
            });
        }
    }
    if config.mutual {
        candidates.retain(|m| best_of_train[m.train].1 == m.query);
    }
    candidates
}

/// The squared Euclidean distance between two descriptors, exact in
/// integers.
pub fn distance_sq(a: &[u8; LEN], b: &[u8; LEN]) -> u32 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (i32::from(x) - i32::from(y)).pow(2) as u32)
        .sum()
}

/// The same by direct integer distances: the reference the tests hold
/// [`match_descriptors`] to.
pub fn match_brute_force(
    query: &[[u8; LEN]],
    train: &[[u8; LEN]],
    config: &MatchConfig,
) -> Vec<Match> {
    let mut out = Vec::new();
    for (i, q) in query.iter().enumerate() {
        let mut d: Vec<(u32, usize)> = train
            .iter()
            .enumerate()
            .map(|(j, t)| (distance_sq(q, t), j))
            .collect();
        d.sort_unstable();
        if d.len() < 2 {
            continue;
        }
        let ratio2 = config.ratio * config.ratio;
        if f64::from(d[0].0) < ratio2 * f64::from(d[1].0) {
            let mutual_ok = !config.mutual || {
                let best = query
                    .iter()
                    .enumerate()
                    .map(|(k, qq)| (distance_sq(qq, &train[d[0].1]), k))
                    .min()
                    .map(|x| x.1);
                best == Some(i)
            };
            if mutual_ok {
                out.push(Match {
                    query: i,
                    train: d[0].1,
                    distance: (d[0].0 as f32).sqrt(),
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_descriptors(rng: &mut ChaCha8Rng, n: usize) -> Vec<[u8; LEN]> {
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.random_range(0..120u8)))
            .collect()
    }

    #[test]
    fn fast_matching_agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let train = random_descriptors(&mut rng, 300);
        // Queries: noisy copies of some train descriptors, plus unrelated ones.
        let mut query: Vec<[u8; LEN]> = train
            .iter()
            .take(150)
            .map(|d| std::array::from_fn(|k| d[k].saturating_add(rng.random_range(0..6))))
            .collect();
        query.extend(random_descriptors(&mut rng, 100));
        for mutual in [false, true] {
            let cfg = MatchConfig { ratio: 0.8, mutual };
            let fast = match_descriptors(&query, &train, &cfg);
            let slow = match_brute_force(&query, &train, &cfg);
            assert_eq!(fast.len(), slow.len(), "mutual {mutual}");
            for (a, b) in fast.iter().zip(&slow) {
                assert_eq!((a.query, a.train), (b.query, b.train));
                assert!((a.distance - b.distance).abs() < 1e-3);
            }
            // The noisy copies find their originals.
            assert!(
                fast.iter()
                    .filter(|m| m.query < 150 && m.train == m.query)
                    .count()
                    >= 145
            );
        }
    }
}
