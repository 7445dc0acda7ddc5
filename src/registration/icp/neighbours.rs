//! ICP's correspondences: each reference centroid's nearest neighbours in
//! the search cloud, warm-started from the last iteration, and the
//! distance and angle tests that keep a pair.

use super::*;

/// How far, in distance thresholds, the k nearest search points of a
/// centroid are looked for. A centroid within the threshold of a surface
/// has its k nearest within √(threshold² + spread²), the spread of k points
/// on the surface being under a centimetre at Kinect ranges while the
/// threshold is at least `min_distance_threshold_m`; beyond this ball the
/// pair would be rejected anyway. Bounding the search is what keeps a
/// centroid outside the other view's overlap (most of them, for a loop
/// pair seen from afar) from visiting much of the tree.
pub(super) const NEIGHBOURHOOD_THRESHOLDS: f64 = 3.0;

/// What the last iteration found for each cell, so that this one's search
/// is cheap (Greenspan & Yurick 2003 use the same idea for ICP: the
/// correspondences of one iteration seed the next).
///
/// - **Skipped search.** A cell keeps the K = k + [`WARM_EXTRA`] nearest
///   search points of its centroid at q₀, and `margin`, the distance of
///   its (K+1)-th (the nearest point not kept). Every point not kept is at
///   least `margin − |q − q₀|` from the new position q; so when the k
///   nearest of the kept, measured from q, are all within less than that,
///   they are q's k nearest, and no search is needed. Keeping more than k
///   is what makes this apply: on a surface sampled every 2 mm the
///   (k+1)-th nearest is a few tenths of a millimetre beyond the k-th, the
///   (2k+1)-th over a millimetre, and ICP moves most centroids by less
///   than that after its first iterations.
/// - **Bounded search.** Otherwise the farthest of the K kept, measured
///   from q, bounds the new K-th distance: searching within it finds the
///   same points as a search without it, and prunes the tree from the
///   start; when it finds only K, nothing else is within the bound, which
///   is then the margin.
///
/// Either way the neighbours are those of a fresh search (a test checks).
pub(super) struct WarmStart {
    /// Neighbours kept per cell: k + [`WARM_EXTRA`] (0: not used).
    kept: usize,
    indices: Vec<u32>,
    cells: Vec<WarmCell>,
}

#[derive(Debug, Clone, Copy, Default)]
pub(super) struct WarmCell {
    /// How many of the cell's `kept` slots hold its nearest, nearest first.
    count: u8,
    /// Where the centroid was when they were found or last confirmed.
    at: [f32; 3],
    /// A lower bound on the distance from `at` of every point not among
    /// the kept (0: unknown).
    margin: f32,
}

/// Candidates a cell keeps beyond the k it needs (see [`WarmStart`]).
pub(super) const WARM_EXTRA: usize = 8;

impl WarmStart {
    pub(super) fn new(cells: usize, k: usize) -> Self {
        // Only for a k the counts can hold.
        let kept = if (2..usize::from(u8::MAX) - WARM_EXTRA).contains(&k) {
            k + WARM_EXTRA
        } else {
            0
        };
        Self {
            kept,
            indices: vec![0; cells * kept],
            cells: vec![WarmCell::default(); if kept > 0 { cells } else { 0 }],
        }
    }

    pub(super) fn cell(&mut self, c: usize) -> Option<(&mut [u32], &mut WarmCell)> {
        (self.kept > 0).then(|| {
            (
                &mut self.indices[c * self.kept..(c + 1) * self.kept],
                &mut self.cells[c],
            )
        })
    }
}

/// Relative slack on the distance comparisons of [`WarmStart`], far above
/// f32 rounding: a bound that is looser by it is as exact.
pub(super) const WARM_SLACK: f32 = 1e-5;

/// The k nearest search points of `q` within `bound` (squared), nearest
/// first, into `near`, using and updating the cell's [`WarmStart`] state.
pub(super) fn warm_nearest(
    search: &dyn NearestNeighbour,
    q: &[f32; 3],
    k: usize,
    bound: f32,
    near: &mut Vec<(usize, f32)>,
    (kept, cell): (&mut [u32], &mut WarmCell),
) {
    let count = usize::from(cell.count);
    let capacity = kept.len();
    if count >= k {
        // The kept, measured from q, nearest first (a stable sort: ties
        // keep the order a search gave them).
        near.clear();
        near.extend(
            kept[..count]
                .iter()
                .map(|&i| (i as usize, distance_sq(&search.point(i as usize), q))),
        );
        near.sort_by(|a, b| a.1.total_cmp(&b.1));
        if cell.margin > 0.0 {
            let moved = distance_sq(q, &cell.at).sqrt();
            let kth = near[k - 1].1;
            let others = (cell.margin - moved) * (1.0 - WARM_SLACK);
            if kth <= bound && kth.sqrt() * (1.0 + WARM_SLACK) < others {
                for (slot, (i, _)) in kept.iter_mut().zip(near.iter()) {
                    *slot = *i as u32;
                }
                cell.at = *q;
                cell.margin = others;
                near.truncate(k);
                return;
            }
        }
    }
    let mut bound = bound;
    if count == capacity {
        let farthest = near[count - 1].1;
        bound = bound.min(farthest * (1.0 + WARM_SLACK) + f32::MIN_POSITIVE);
    }
    search.nearest_k_within_into(q, capacity + 1, bound, near);
    let found = near.len().min(capacity);
    cell.count = found as u8;
    cell.at = *q;
    for (slot, (i, _)) in kept.iter_mut().zip(near.iter()) {
        *slot = *i as u32;
    }
    cell.margin = if near.len() > capacity {
        // The (K+1)-th is the nearest of the others.
        near[capacity].1.sqrt()
    } else if found >= k {
        // Nothing else within the bound.
        bound.sqrt() * (1.0 - WARM_SLACK)
    } else {
        0.0
    };
    near.truncate(k);
}

/// The search point a centroid (already in the search frame) pairs with:
/// the nearest point, or the mean of the k nearest within
/// [`NEIGHBOURHOOD_THRESHOLDS`] × `threshold`; `None` when there is none or
/// the neighbourhood touches the border of the search view. `warm` is the
/// centroid's [`WarmStart`] state.
#[inline]
pub(super) fn correspondent(
    search: &dyn NearestNeighbour,
    q: &[f32; 3],
    config: &IcpConfig,
    threshold: f64,
    near: &mut Vec<(usize, f32)>,
    warm: Option<(&mut [u32], &mut WarmCell)>,
) -> Option<Vector3<f64>> {
    let as_vec = |p: [f32; 3]| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    let k = config.correspondent_neighbours;
    if k <= 1 {
        let (i, _) = search.nearest(q)?;
        return (!(config.reject_edges && search.is_edge(i))).then(|| as_vec(search.point(i)));
    }
    let radius = NEIGHBOURHOOD_THRESHOLDS * threshold;
    let bound = (radius * radius) as f32;
    match warm {
        Some(cell) => warm_nearest(search, q, k, bound, near, cell),
        None => search.nearest_k_within_into(q, k, bound, near),
    }
    if near.is_empty() || (config.reject_edges && near.iter().any(|(i, _)| search.is_edge(*i))) {
        return None;
    }
    let sum: Vector3<f64> = near.iter().map(|(i, _)| as_vec(search.point(*i))).sum();
    Some(sum / near.len() as f64)
}

/// The angular criterion (see the module docs); returns how many pairs it removed.
pub(super) fn angular_filter(
    pairs: &mut Pairs,
    residuals: &[Vector3<f64>],
    cos_max: f64,
    config: &IcpConfig,
) -> usize {
    if !config.angular_test || residuals.is_empty() {
        return 0;
    }
    let n = residuals.len() as f64;
    let mean = residuals.iter().sum::<Vector3<f64>>() / n;
    let rms = (residuals
        .iter()
        .map(nalgebra::Matrix::norm_squared)
        .sum::<f64>()
        / n)
        .sqrt();
    let mean_norm = mean.norm();
    if mean_norm < 0.5 * rms || mean_norm == 0.0 {
        return 0;
    }
    let direction = mean / mean_norm;
    let floor = config.min_distance_threshold_m;
    let keep: Vec<bool> = residuals
        .iter()
        .map(|r| {
            let len = r.norm();
            len <= floor || r.dot(&direction) >= cos_max * len
        })
        .collect();
    let before = pairs.len();
    pairs.retain(&keep);
    before - pairs.len()
}
