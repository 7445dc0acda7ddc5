//! Nearest-neighbour search in a point cloud (§2.2.2.2): [`ImageIndex`],
//! a bounding-volume tree over the depth image's pixel grid, for the
//! pipeline; kiddo's k-d tree for clouds without a pixel grid; and a
//! brute-force reference that the tests hold both to.
//!
//! Why not the k-d tree for the pipeline: built over the 60,000–75,000
//! points of a frame it took 9–17 ms a frame, and its 8-nearest queries
//! (a sorted `Vec` each) most of ICP's time. A frame's points come from an
//! image, so neighbours in space are almost always neighbours in the
//! image: blocks of 4 × 4 grid points with their bounding boxes, grouped
//! by halving the image, make a tree in one pass over the points, and the
//! search is exact all the same (a block is skipped only when its box is
//! farther than the k-th nearest found so far; a depth discontinuity just
//! makes a box longer).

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
    /// [`Self::nearest_k_within`] into `out` (cleared first), for callers
    /// that query in a loop and keep the buffer.
    fn nearest_k_within_into(
        &self,
        query: &[f32; 3],
        k: usize,
        max_sq: f32,
        out: &mut Vec<(usize, f32)>,
    ) {
        out.clear();
        out.extend(self.nearest_k_within(query, k, max_sq));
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

/// Grid points per side of a leaf block.
const BLOCK: usize = 4;
/// Widest and highest grid of blocks an index is built for (a depth image
/// is far smaller). The tree is then at most 30 levels deep, and a search
/// never holds more than 31 nodes on its stack.
const MAX_BLOCKS_PER_SIDE: usize = 1 << 15;
const STACK: usize = 32;

#[derive(Debug, Clone, Copy)]
struct Node {
    lo: [f32; 3],
    hi: [f32; 3],
    /// The side planes of the node's viewing frustum, through the camera
    /// centre: unit normals `(n, n_z)` of the planes `x/z = min` (pointing
    /// −x), `x/z = max` (+x), and the same for y; every point of the node
    /// lies on the inner side of all four.
    sides: [[f32; 2]; 4],
    /// Leaf: the range `a..b` of the block-ordered points; otherwise the
    /// two children.
    a: u32,
    b: u32,
    /// Leaf: its block.
    block: u32,
    leaf: bool,
}

/// An exact nearest-neighbour index over a cloud taken from a depth image
/// (see the module docs): built in time linear in the points.
pub struct ImageIndex {
    /// The points in block order, by coordinate.
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Each block-ordered point's index in the cloud.
    order: Vec<u32>,
    points: Vec<[f32; 3]>,
    edges: Vec<bool>,
    nodes: Vec<Node>,
    /// The tree's root, `None` without points.
    root: Option<u32>,
    /// Block `b`'s points are `block_start[b]..block_start[b + 1]`.
    block_start: Vec<u32>,
    blocks_wide: usize,
    blocks_high: usize,
    /// Grid column ≈ `column.0 · x/z + column.1`, row ≈ `row.0 · y/z + row.1`:
    /// a pinhole fitted to the points, which says where a search starts
    /// (it need not be exact: the search is exact anyway).
    column: (f32, f32),
    row: (f32, f32),
}

/// The squared distance [`ImageIndex`] compares: callers that bound a
/// search by a distance they computed ([`crate::registration::icp`]'s warm
/// start) compute it with this, so that the point it came from is inside.
#[inline]
pub fn distance_sq(p: &[f32; 3], q: &[f32; 3]) -> f32 {
    let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
    dx * dx + dy * dy + dz * dz
}

/// Least-squares line `y ≈ a·x + b`.
fn fit_line(pairs: impl Iterator<Item = (f64, f64)>) -> (f32, f32) {
    let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (x, y) in pairs {
        n += 1.0;
        sx += x;
        sy += y;
        sxx += x * x;
        sxy += x * y;
    }
    let det = n * sxx - sx * sx;
    if n < 2.0 || det.abs() < 1e-12 {
        return (0.0, 0.0);
    }
    let a = (n * sxy - sx * sy) / det;
    (a as f32, ((sy - a * sx) / n) as f32)
}

/// The k nearest found so far, nearest first, in the caller's buffer.
struct Nearest<'a> {
    found: &'a mut Vec<(usize, f32)>,
    k: usize,
    max_sq: f32,
}

impl Nearest<'_> {
    /// Squared distance a candidate must not exceed to be offered.
    #[inline]
    fn bound(&self) -> f32 {
        if self.found.len() < self.k {
            self.max_sq
        } else {
            self.found[self.k - 1].1
        }
    }

    /// Takes a candidate within [`Self::bound`]: moved into place by hand
    /// (k is 8 for a correspondent; a `Vec::insert` per candidate was a
    /// tenth of ICP's time).
    #[inline]
    fn offer(&mut self, index: u32, d: f32) {
        let found = &mut *self.found;
        if found.len() == self.k {
            if d >= found[self.k - 1].1 {
                return;
            }
            found.pop();
        }
        found.push((index as usize, d));
        let mut j = found.len() - 1;
        while j > 0 && found[j - 1].1 > d {
            found.swap(j, j - 1);
            j -= 1;
        }
    }
}

/// A lower bound on the squared distance from `q` to any point of the
/// node: the larger of the distance to its box and to the outside of its
/// frustum's side planes (points of an image region sit in a frustum much
/// thinner than their box when the region spans depths).
#[inline]
fn node_distance_sq(q: &[f32; 3], n: &Node) -> f32 {
    // Plain comparisons, not f32::max: its NaN rule costs instructions, and
    // node bounds and queries are finite.
    let max = |a: f32, b: f32| if a > b { a } else { b };
    let mut d = 0.0;
    for ((lo, hi), c) in n.lo.iter().zip(&n.hi).zip(q) {
        let e = max(max(lo - c, c - hi), 0.0);
        d += e * e;
    }
    let side = |k: usize, c: f32| n.sides[k][0] * c + n.sides[k][1] * q[2];
    let e = max(
        max(
            max(side(0, q[0]), side(1, q[0])),
            max(side(2, q[1]), side(3, q[1])),
        ),
        0.0,
    );
    max(d, e * e)
}

/// The side planes of the union of two frustums: the wider of each pair
/// (for a plane through the centre with unit normal (±1, −a)·c, the
/// frustum is wider when the plane's slope `a` is further out). Zero
/// normals (no frustum) stay zero, which bounds nothing.
fn union_sides(a: &[[f32; 2]; 4], b: &[[f32; 2]; 4]) -> [[f32; 2]; 4] {
    let mut out = [[0.0; 2]; 4];
    for k in 0..4 {
        let (p, q) = (a[k], b[k]);
        if p == [0.0; 2] || q == [0.0; 2] {
            continue;
        }
        // Slope of the plane: the ray coordinate x/z on it is −n_z/n.
        let (sp, sq) = (-p[1] / p[0], -q[1] / q[0]);
        // Lower sides (k even) take the smaller slope, upper the larger.
        out[k] = if (k % 2 == 0) == (sp <= sq) { p } else { q };
    }
    out
}

/// The unit normals of the side planes of the frustum `x/z ∈ [x0, x1]`,
/// `y/z ∈ [y0, y1]`, pointing out.
fn frustum_sides(x: (f32, f32), y: (f32, f32)) -> [[f32; 2]; 4] {
    // Outside of x/z = x1 is x − x1·z > 0: normal (1, −x1) normalised.
    let unit = |a: f32, b: f32| {
        let l = (a * a + b * b).sqrt();
        [a / l, b / l]
    };
    [
        unit(-1.0, x.0),
        unit(1.0, -x.1),
        unit(-1.0, y.0),
        unit(1.0, -y.1),
    ]
}

impl ImageIndex {
    /// The index of `cloud`, whose points must carry their pixels and the
    /// image width and stride ([`crate::cloud::Cloud::width`]); the cloud
    /// back when they do not.
    pub fn new(cloud: crate::cloud::Cloud) -> Result<Self, crate::cloud::Cloud> {
        let (w, stride) = (cloud.width, cloud.stride);
        let n = cloud.points.len();
        if w == 0 || stride == 0 || cloud.pixels.len() != n || n >= u32::MAX as usize {
            return Err(cloud);
        }
        let grid_w = w.div_ceil(stride);
        // Grid row and column are pixel row and column ÷ stride, and a
        // block's are theirs ÷ BLOCK; ⌊⌊a/s⌋/B⌋ = ⌊a/(sB)⌋. 32-bit
        // divisions, each point's block computed once (divisions were most
        // of this function's time).
        let (w32, span) = (w as u32, (stride * BLOCK) as u32);
        let rows = cloud
            .pixels
            .iter()
            .max()
            .map_or(0, |&p| p as usize / w / stride + 1);
        let (bw, bh) = (grid_w.div_ceil(BLOCK), rows.div_ceil(BLOCK));
        if bw > MAX_BLOCKS_PER_SIDE || bh > MAX_BLOCKS_PER_SIDE {
            return Err(cloud);
        }
        let blocks: Vec<u32> = cloud
            .pixels
            .iter()
            .map(|&p| {
                let row = p / w32;
                let column = p - row * w32;
                (row / span) * bw as u32 + column / span
            })
            .collect();
        // Counting sort of the points by block.
        let mut start = vec![0u32; bw * bh + 1];
        for &b in &blocks {
            start[b as usize + 1] += 1;
        }
        for b in 0..bw * bh {
            start[b + 1] += start[b];
        }
        let mut next = start.clone();
        let mut order = vec![0u32; n];
        for (i, &b) in blocks.iter().enumerate() {
            order[next[b as usize] as usize] = i as u32;
            next[b as usize] += 1;
        }
        let pick =
            |k: usize| -> Vec<f32> { order.iter().map(|&i| cloud.points[i as usize][k]).collect() };
        let (xs, ys, zs) = (pick(0), pick(1), pick(2));
        let sample = |axis: usize| {
            let points = &cloud.points;
            let pixels = &cloud.pixels;
            fit_line((0..n).step_by(7).filter_map(move |i| {
                let p = points[i];
                let pixel = pixels[i] as usize;
                let grid = if axis == 0 {
                    pixel % w / stride
                } else {
                    pixel / w / stride
                };
                (p[2] > 0.0).then(|| (f64::from(p[axis] / p[2]), grid as f64))
            }))
        };
        let (column, row) = (sample(0), sample(1));
        let mut index = Self {
            xs,
            ys,
            zs,
            order,
            edges: if cloud.edges.len() == n {
                cloud.edges
            } else {
                Vec::new()
            },
            points: cloud.points,
            nodes: Vec::with_capacity(2 * bw * bh),
            root: None,
            block_start: Vec::new(),
            blocks_wide: bw,
            blocks_high: bh,
            column,
            row,
        };
        index.root = index.build(&start, bw, (0, 0, bw, bh));
        index.block_start = start;
        Ok(index)
    }

    /// The subtree over blocks `x0..x1` × `y0..y1`, halving the longer
    /// side; `None` when it holds no points.
    fn build(
        &mut self,
        start: &[u32],
        bw: usize,
        rect: (usize, usize, usize, usize),
    ) -> Option<u32> {
        let (x0, y0, x1, y1) = rect;
        if x1 <= x0 || y1 <= y0 {
            return None;
        }
        if x1 - x0 == 1 && y1 - y0 == 1 {
            let b = y0 * bw + x0;
            let (a, e) = (start[b], start[b + 1]);
            if a == e {
                return None;
            }
            let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
            let (mut rx, mut ry) = (
                (f32::INFINITY, f32::NEG_INFINITY),
                (f32::INFINITY, f32::NEG_INFINITY),
            );
            for j in a as usize..e as usize {
                for (k, c) in [&self.xs, &self.ys, &self.zs].into_iter().enumerate() {
                    lo[k] = lo[k].min(c[j]);
                    hi[k] = hi[k].max(c[j]);
                }
                let (x, y) = (self.xs[j] / self.zs[j], self.ys[j] / self.zs[j]);
                rx = (rx.0.min(x), rx.1.max(x));
                ry = (ry.0.min(y), ry.1.max(y));
            }
            let sides = if lo[2] > 0.0
                && rx.0.is_finite()
                && rx.1.is_finite()
                && ry.0.is_finite()
                && ry.1.is_finite()
            {
                frustum_sides(rx, ry)
            } else {
                [[0.0; 2]; 4]
            };
            self.nodes.push(Node {
                lo,
                hi,
                sides,
                a,
                b: e,
                block: b as u32,
                leaf: true,
            });
            return Some((self.nodes.len() - 1) as u32);
        }
        let (first, second) = if x1 - x0 >= y1 - y0 {
            let m = (x0 + x1) / 2;
            ((x0, y0, m, y1), (m, y0, x1, y1))
        } else {
            let m = (y0 + y1) / 2;
            ((x0, y0, x1, m), (x0, m, x1, y1))
        };
        let a = self.build(start, bw, first);
        let b = self.build(start, bw, second);
        match (a, b) {
            (Some(a), Some(b)) => {
                let (na, nb) = (self.nodes[a as usize], self.nodes[b as usize]);
                let mut node = Node {
                    lo: na.lo,
                    hi: na.hi,
                    sides: union_sides(&na.sides, &nb.sides),
                    a,
                    b,
                    block: 0,
                    leaf: false,
                };
                for k in 0..3 {
                    node.lo[k] = node.lo[k].min(nb.lo[k]);
                    node.hi[k] = node.hi[k].max(nb.hi[k]);
                }
                self.nodes.push(node);
                Some((self.nodes.len() - 1) as u32)
            }
            (one, None) | (None, one) => one,
        }
    }

    /// The block (column, row) a point projects to by the fitted pinhole,
    /// clamped to the grid; `None` behind the camera.
    #[inline]
    fn block_of(&self, q: &[f32; 3]) -> Option<(usize, usize)> {
        if q[2] <= 0.0 {
            return None;
        }
        let u = self.column.0 * q[0] / q[2] + self.column.1;
        let v = self.row.0 * q[1] / q[2] + self.row.1;
        (u.is_finite() && v.is_finite()).then(|| {
            (
                (u.max(0.0) as usize / BLOCK).min(self.blocks_wide - 1),
                (v.max(0.0) as usize / BLOCK).min(self.blocks_high - 1),
            )
        })
    }

    /// Offers the points `a..b` (block order).
    #[inline]
    fn scan_range(&self, q: &[f32; 3], a: usize, b: usize, nearest: &mut Nearest<'_>) {
        let (xs, ys, zs) = (&self.xs[a..b], &self.ys[a..b], &self.zs[a..b]);
        for (j, ((&x, &y), &z)) in xs.iter().zip(ys).zip(zs).enumerate() {
            let d = distance_sq(&[x, y, z], q);
            if d <= nearest.bound() {
                nearest.offer(self.order[a + j], d);
            }
        }
    }

    fn search(&self, q: &[f32; 3], nearest: &mut Nearest<'_>) {
        let Some(root) = self.root else {
            return;
        };
        // First the block where the query projects: its points are most
        // likely among the nearest, and the bound they give prunes the rest
        // of the tree. (Seeding with the 3 × 3 blocks around it scanned
        // 123 points a query on tum-fr1-rpy and was slower.)
        let seed = self.block_of(q).map(|(bu, bv)| {
            let block = bv * self.blocks_wide + bu;
            let (a, b) = (self.block_start[block], self.block_start[block + 1]);
            self.scan_range(q, a as usize, b as usize, nearest);
            block as u32
        });
        let mut stack = [0u32; STACK];
        stack[0] = root;
        let mut depth = 1;
        while depth > 0 {
            depth -= 1;
            let node = &self.nodes[stack[depth] as usize];
            if node.leaf {
                if seed != Some(node.block) && node_distance_sq(q, node) <= nearest.bound() {
                    self.scan_range(q, node.a as usize, node.b as usize, nearest);
                }
                continue;
            }
            // The nearer child on top of the stack, so it is searched first;
            // a child farther than the k-th nearest found is not pushed.
            let (a, b) = (node.a, node.b);
            let (da, db) = (
                node_distance_sq(q, &self.nodes[a as usize]),
                node_distance_sq(q, &self.nodes[b as usize]),
            );
            let ((near, dn), (far, df)) = if da <= db {
                ((a, da), (b, db))
            } else {
                ((b, db), (a, da))
            };
            let bound = nearest.bound();
            if df <= bound {
                stack[depth] = far;
                depth += 1;
            }
            if dn <= bound {
                stack[depth] = near;
                depth += 1;
            }
        }
    }
}

impl NearestNeighbour for ImageIndex {
    fn nearest(&self, query: &[f32; 3]) -> Option<(usize, f32)> {
        let mut found = Vec::with_capacity(1);
        self.nearest_k_within_into(query, 1, f32::INFINITY, &mut found);
        found.first().copied()
    }

    fn nearest_k(&self, query: &[f32; 3], k: usize) -> Vec<(usize, f32)> {
        self.nearest_k_within(query, k, f32::INFINITY)
    }

    fn nearest_k_within(&self, query: &[f32; 3], k: usize, max_sq: f32) -> Vec<(usize, f32)> {
        let mut found = Vec::with_capacity(k.min(64) + 1);
        self.nearest_k_within_into(query, k, max_sq, &mut found);
        found
    }

    fn nearest_k_within_into(
        &self,
        query: &[f32; 3],
        k: usize,
        max_sq: f32,
        out: &mut Vec<(usize, f32)>,
    ) {
        out.clear();
        if k == 0 {
            return;
        }
        self.search(
            query,
            &mut Nearest {
                found: out,
                k,
                max_sq,
            },
        );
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

    /// A depth image of two planes at 1.2 m and 2.5 m meeting at a step,
    /// with a hole and speckle: the cloud a frame gives.
    fn image_cloud(stride: usize) -> crate::cloud::Cloud {
        use crate::calibration::Calibration;
        use crate::cloud::BackProjector;
        use crate::frame::{DepthImage, DepthUnits};
        let (w, h) = (160, 120);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let data: Vec<u16> = (0..w * h)
            .map(|i| {
                let (u, v) = (i % w, i / w);
                if (40..60).contains(&u) && (30..50).contains(&v) || rng.random_range(0..30) == 0 {
                    0
                } else if u + v / 2 < 90 {
                    1200 + (u as u16) * 2 + rng.random_range(0..4)
                } else {
                    2500 - (v as u16) * 3 + rng.random_range(0..4)
                }
            })
            .collect();
        let depth = DepthImage {
            width: w,
            height: h,
            data: data.into(),
            units: DepthUnits::Scaled { per_metre: 1000.0 },
        };
        BackProjector::new(&Calibration::kinect_default(), w, h)
            .smoothed_cloud(&depth, stride, 0.4, 6.0, 1)
    }

    #[test]
    fn image_index_agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for stride in [1, 2, 3] {
            let cloud = image_cloud(stride);
            assert!(cloud.len() > 1000, "{}", cloud.len());
            let bf = BruteForce {
                points: cloud.points.clone(),
            };
            let index = ImageIndex::new(cloud.clone()).expect("a cloud with its grid");
            assert_eq!(index.len(), cloud.len());
            let mut found = Vec::new();
            for t in 0..400 {
                // Near a point of the cloud (as ICP asks), or anywhere.
                let q = if t % 4 == 0 {
                    [
                        rng.random_range(-2.0..2.0),
                        rng.random_range(-2.0..2.0),
                        rng.random_range(0.0..4.0),
                    ]
                } else {
                    let p = cloud.points[rng.random_range(0..cloud.len())];
                    let s = [0.002, 0.02, 0.1][t % 3];
                    [
                        p[0] + rng.random_range(-s..s),
                        p[1] + rng.random_range(-s..s),
                        p[2] + rng.random_range(-s..s),
                    ]
                };
                let (_, d) = index.nearest(&q).unwrap();
                assert_eq!(d, bf.nearest(&q).unwrap().1, "query {q:?}");
                for k in [1, 8, 20] {
                    let truth = bf.nearest_k(&q, k);
                    let got = index.nearest_k(&q, k);
                    let d: Vec<f32> = got.iter().map(|x| x.1).collect();
                    let e: Vec<f32> = truth.iter().map(|x| x.1).collect();
                    assert_eq!(d, e, "query {q:?}, k {k}");
                    for (i, d) in &got {
                        let p = index.point(*i);
                        let e =
                            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                        assert_eq!(*d, e);
                        assert_eq!(index.is_edge(*i), cloud.edges[*i]);
                    }
                    let limit = e[e.len() / 2];
                    index.nearest_k_within_into(&q, k, limit, &mut found);
                    let within: Vec<f32> = found.iter().map(|x| x.1).collect();
                    let expected: Vec<f32> = e.iter().copied().filter(|&d| d <= limit).collect();
                    assert_eq!(within, expected, "query {q:?}, k {k}, within {limit}");
                }
            }
        }
        let mut empty = image_cloud(2);
        empty.points.clear();
        empty.pixels.clear();
        empty.edges.clear();
        let index = ImageIndex::new(empty).unwrap();
        assert!(index.nearest(&[0.0; 3]).is_none());
        let mut no_grid = image_cloud(2);
        no_grid.width = 0;
        assert!(ImageIndex::new(no_grid).is_err());
    }
}
