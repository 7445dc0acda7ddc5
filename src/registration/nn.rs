//! Nearest-neighbour search in a point cloud (§2.2.2.2): kiddo's k-d tree
//! for the pipeline, and a brute-force reference that the tests hold it to.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A nearest-neighbour index over a fixed set of points.
pub trait NearestNeighbour {
    /// Index and squared distance of the point nearest `query`, `None` when empty.
    fn nearest(&self, query: &[f32; 3]) -> Option<(usize, f32)>;
    /// Indices and squared distances of the `k` points nearest `query`, nearest first.
    fn nearest_k(&self, query: &[f32; 3], k: usize) -> Vec<(usize, f32)>;
    /// The same, among the points within squared distance `max_sq` only
    /// (fewer than `k` when fewer are that near). A bounded search costs
    /// little for a query far from every point, where an unbounded one
    /// visits much of the tree.
    fn nearest_k_within(&self, query: &[f32; 3], k: usize, max_sq: f32) -> Vec<(usize, f32)> {
        let mut near = self.nearest_k(query, k);
        near.retain(|&(_, d)| d <= max_sq);
        near
    }
    fn point(&self, index: usize) -> [f32; 3];
    /// True when point `index` lies on the border of what the sensor saw.
    fn is_edge(&self, _index: usize) -> bool {
        false
    }
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// kiddo's immutable k-d tree (v6) over the points it owns.
pub struct KdIndex {
    tree: Option<ImmutableKdTree<f32, 3>>,
    points: Vec<[f32; 3]>,
    edges: Vec<bool>,
}

impl KdIndex {
    /// An index whose points carry edge flags (see [`crate::cloud::Cloud::edges`]).
    pub fn with_edges(points: Vec<[f32; 3]>, edges: Vec<bool>) -> Self {
        let mut index = Self::new(points);
        if edges.len() == index.points.len() {
            index.edges = edges;
        }
        index
    }

    pub fn new(points: Vec<[f32; 3]>) -> Self {
        // Construction only fails for an empty slice or more than u32::MAX points
        // (a frame has at most a few hundred thousand); both leave `tree` None.
        let tree = if points.is_empty() || points.len() >= u32::MAX as usize {
            None
        } else {
            ImmutableKdTree::new_from_slice(&points).ok()
        };
        Self {
            tree,
            points,
            edges: Vec::new(),
        }
    }
}

impl NearestNeighbour for KdIndex {
    #[inline]
    fn nearest(&self, query: &[f32; 3]) -> Option<(usize, f32)> {
        let tree = self.tree.as_ref()?;
        let r = tree
            .query(query)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        Some((r.item as usize, r.distance))
    }

    fn nearest_k(&self, query: &[f32; 3], k: usize) -> Vec<(usize, f32)> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), std::num::NonZeroUsize::new(k)) else {
            return Vec::new();
        };
        tree.query(query)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }

    fn nearest_k_within(&self, query: &[f32; 3], k: usize, max_sq: f32) -> Vec<(usize, f32)> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), std::num::NonZeroUsize::new(k)) else {
            return Vec::new();
        };
        tree.query(query)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .within(max_sq)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }

    fn point(&self, index: usize) -> [f32; 3] {
        self.points[index]
    }

    fn is_edge(&self, index: usize) -> bool {
        self.edges.get(index).copied().unwrap_or(false)
    }

    fn len(&self) -> usize {
        self.points.len()
    }
}

/// Linear scan: the reference for tests.
pub struct BruteForce {
    pub points: Vec<[f32; 3]>,
}

impl NearestNeighbour for BruteForce {
    fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
        self.points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                (
                    i,
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2),
                )
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    fn nearest_k(&self, q: &[f32; 3], k: usize) -> Vec<(usize, f32)> {
        let mut all: Vec<(usize, f32)> = (0..self.points.len())
            .map(|i| {
                let p = self.points[i];
                (
                    i,
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2),
                )
            })
            .collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }

    fn point(&self, index: usize) -> [f32; 3] {
        self.points[index]
    }

    fn len(&self) -> usize {
        self.points.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn kd_tree_agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let points: Vec<[f32; 3]> = (0..5000)
            .map(|_| {
                [
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-1.5..1.5),
                    rng.random_range(0.5..5.0),
                ]
            })
            .collect();
        let kd = KdIndex::new(points.clone());
        let bf = BruteForce { points };
        for _ in 0..500 {
            let q = [
                rng.random_range(-2.5..2.5),
                rng.random_range(-2.0..2.0),
                rng.random_range(0.0..6.0),
            ];
            let (i, d) = kd.nearest(&q).unwrap();
            let (j, e) = bf.nearest(&q).unwrap();
            // Ties are possible in principle; the distance must agree exactly.
            assert_eq!(d, e, "query {q:?}: kd {i} at {d}, brute force {j} at {e}");
            let a: Vec<f32> = kd.nearest_k(&q, 8).into_iter().map(|x| x.1).collect();
            let b: Vec<f32> = bf.nearest_k(&q, 8).into_iter().map(|x| x.1).collect();
            let limit = b[3];
            let c: Vec<f32> = kd
                .nearest_k_within(&q, 8, limit)
                .into_iter()
                .map(|x| x.1)
                .collect();
            assert_eq!(c.len(), b.iter().filter(|&&d| d <= limit).count());
            assert!(c.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6));
            assert_eq!(a, b);
        }
        assert!(KdIndex::new(Vec::new()).nearest(&[0.0; 3]).is_none());
    }
}
