//! The bounding volume hierarchy over the scene's objects: built once,
//! walked front to back for each ray.

use nalgebra::{Point3, Vector3};

use super::{Object, Scene, Shape};

/// A node of the bounding volume hierarchy over the objects.
#[derive(Debug, Clone)]
pub(super) struct Node {
    lo: Point3<f64>,
    hi: Point3<f64>,
    /// Children (internal node) or a range of `order` (leaf).
    kind: NodeKind,
}

#[derive(Debug, Clone)]
enum NodeKind {
    Inner(usize, usize),
    Leaf(usize, usize),
}

/// The deepest node of the bounding volume hierarchy.
const MAX_DEPTH: usize = 48;

pub(super) fn bounds(shape: &Shape) -> (Point3<f64>, Point3<f64>) {
    match shape {
        Shape::Room { size } => (Point3::origin(), Point3::from(*size)),
        Shape::Block {
            center,
            half,
            cos,
            sin,
        } => {
            let ex = cos.abs() * half.x + sin.abs() * half.y;
            let ey = sin.abs() * half.x + cos.abs() * half.y;
            let e = Vector3::new(ex, ey, half.z);
            (center - e, center + e)
        }
        Shape::Pillar {
            x,
            y,
            radius,
            z0,
            z1,
        } => (
            Point3::new(x - radius, y - radius, *z0),
            Point3::new(x + radius, y + radius, *z1),
        ),
        Shape::Ball { center, radius } => (
            center - Vector3::repeat(*radius),
            center + Vector3::repeat(*radius),
        ),
    }
}

/// Slab test of a ray against an axis-aligned box: where it enters the box
/// (at `t_min` when it starts inside), if before `t_max`.
#[inline]
fn box_entry(
    lo: &Point3<f64>,
    hi: &Point3<f64>,
    o: &Point3<f64>,
    inv: &Vector3<f64>,
    t_min: f64,
    t_max: f64,
) -> Option<f64> {
    let mut t0 = t_min;
    let mut t1 = t_max;
    for a in 0..3 {
        let (mut ta, mut tb) = ((lo[a] - o[a]) * inv[a], (hi[a] - o[a]) * inv[a]);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}

impl Scene {
    pub(super) fn build_hierarchy(&mut self) {
        self.order = (0..self.objects.len()).collect();
        self.nodes.clear();
        if !self.order.is_empty() {
            let n = self.order.len();
            self.build_node(0, n, 0);
        }
    }

    /// Builds the node over `order[start..end]` at `depth` below the root.
    /// Nodes at [`MAX_DEPTH`] are leaves, so a walk's stack never overflows.
    fn build_node(&mut self, start: usize, end: usize, depth: usize) -> usize {
        let mut lo = Point3::from(Vector3::repeat(f64::INFINITY));
        let mut hi = Point3::from(Vector3::repeat(f64::NEG_INFINITY));
        for &i in &self.order[start..end] {
            lo = lo.inf(&self.objects[i].lo);
            hi = hi.sup(&self.objects[i].hi);
        }
        let id = self.nodes.len();
        self.nodes.push(Node {
            lo,
            hi,
            kind: NodeKind::Leaf(start, end),
        });
        // The surface-area heuristic (MacDonald & Booth 1990): of the splits
        // of the objects sorted by their centres along each axis, the one
        // whose children a ray through this box is expected to test the
        // fewest objects and boxes of; a leaf when no split beats testing
        // every object here. Costs: a box test 1, an object test 1.5.
        const BOX_COST: f64 = 1.0;
        const OBJECT_COST: f64 = 1.5;
        let n = end - start;
        let area = |lo: &Point3<f64>, hi: &Point3<f64>| {
            let e = (hi - lo).map(|x| x.max(0.0));
            e.x * e.y + e.y * e.z + e.z * e.x
        };
        let parent_area = area(&lo, &hi).max(1e-12);
        let mut best: Option<(f64, usize, usize)> = None; // (cost, axis, split)
        let objects = &self.objects;
        for axis in 0..3 {
            let mut idx = self.order[start..end].to_vec();
            idx.sort_by(|&a, &b| {
                (objects[a].lo[axis] + objects[a].hi[axis])
                    .total_cmp(&(objects[b].lo[axis] + objects[b].hi[axis]))
            });
            // Areas of the boxes around the first k objects and the rest.
            let mut left = vec![0.0; n + 1];
            let (mut l, mut h) = (
                Point3::from(Vector3::repeat(f64::INFINITY)),
                Point3::from(Vector3::repeat(f64::NEG_INFINITY)),
            );
            for (k, &i) in idx.iter().enumerate() {
                l = l.inf(&objects[i].lo);
                h = h.sup(&objects[i].hi);
                left[k + 1] = area(&l, &h);
            }
            let (mut l, mut h) = (
                Point3::from(Vector3::repeat(f64::INFINITY)),
                Point3::from(Vector3::repeat(f64::NEG_INFINITY)),
            );
            for k in (1..n).rev() {
                l = l.inf(&objects[idx[k]].lo);
                h = h.sup(&objects[idx[k]].hi);
                let cost = 2.0 * BOX_COST
                    + OBJECT_COST * (left[k] * k as f64 + area(&l, &h) * (n - k) as f64)
                        / parent_area;
                if best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, axis, k));
                }
            }
        }
        let Some((cost, axis, split)) = best else {
            return id;
        };
        if cost >= OBJECT_COST * n as f64 || depth >= MAX_DEPTH {
            return id;
        }
        let objects = &self.objects;
        self.order[start..end].sort_by(|&a, &b| {
            (objects[a].lo[axis] + objects[a].hi[axis])
                .total_cmp(&(objects[b].lo[axis] + objects[b].hi[axis]))
        });
        let mid = start + split;
        let left = self.build_node(start, mid, depth + 1);
        let right = self.build_node(mid, end, depth + 1);
        self.nodes[id].kind = NodeKind::Inner(left, right);
        id
    }

    /// Walks the hierarchy front to back: the nearer child first, so that a
    /// hit shortens `limit` before the farther one is tested, and a node
    /// entered beyond `limit` is skipped. `visit` is given each object of a
    /// leaf the ray enters before `limit`, may shorten `limit`, and ends the
    /// walk by returning true (then so does this).
    pub(super) fn visit_leaves(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t_min: f64,
        limit: &mut f64,
        mut visit: impl FnMut(&Object, &mut f64) -> bool,
    ) -> bool {
        let Some(root) = self.nodes.first() else {
            return false;
        };
        let inv = dir.map(|d| if d.abs() < 1e-300 { 1e300 } else { 1.0 / d });
        let Some(t_root) = box_entry(&root.lo, &root.hi, origin, &inv, t_min, *limit) else {
            return false;
        };
        // (node, where the ray enters it). Each step pops one node and pushes
        // at most its two children, so the stack never holds more than the
        // tree's depth plus one.
        let mut stack = [(0usize, 0.0f64); MAX_DEPTH + 2];
        stack[0] = (0, t_root);
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let (id, entry) = stack[top];
            if entry >= *limit {
                continue;
            }
            match self.nodes[id].kind {
                NodeKind::Inner(a, b) => {
                    let enter = |k: usize| {
                        let n = &self.nodes[k];
                        box_entry(&n.lo, &n.hi, origin, &inv, t_min, *limit).map(|t| (k, t))
                    };
                    let (near, far) = match (enter(a), enter(b)) {
                        (Some(x), Some(y)) if y.1 < x.1 => (Some(y), Some(x)),
                        (x, y) => (x.or(y), x.and(y)),
                    };
                    for child in [far, near].into_iter().flatten() {
                        stack[top] = child;
                        top += 1;
                    }
                }
                NodeKind::Leaf(s, e) => {
                    for &i in &self.order[s..e] {
                        if visit(&self.objects[i], limit) {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }
}
