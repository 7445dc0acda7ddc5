//! A seeded indoor room: the walls, floor and ceiling of a box, furniture
//! (boxes turned about the vertical), pillars and balls. World frame: x east,
//! y north, z up, metres; the floor is z = 0.

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The result of a ray hitting the scene.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Distance along the (unit) ray.
    pub t: f64,
    /// Unit surface normal, facing the ray's origin.
    pub normal: Vector3<f64>,
    /// Which surface: an index into the scene's materials.
    pub material: usize,
    /// 2D coordinates on the surface, metres, for the texture.
    pub uv: [f64; 2],
}

#[derive(Debug, Clone)]
enum Shape {
    /// The room, seen from inside: walls 0..6 get materials `material + face`.
    Room {
        size: Vector3<f64>,
    },
    /// A box turned by `yaw` about the vertical through `center`.
    Block {
        center: Point3<f64>,
        half: Vector3<f64>,
        cos: f64,
        sin: f64,
    },
    /// A vertical cylinder with caps.
    Pillar {
        x: f64,
        y: f64,
        radius: f64,
        z0: f64,
        z1: f64,
    },
    Ball {
        center: Point3<f64>,
        radius: f64,
    },
}

#[derive(Debug, Clone)]
struct Object {
    shape: Shape,
    material: usize,
    /// Axis-aligned bounds, for the bounding volume hierarchy.
    lo: Point3<f64>,
    hi: Point3<f64>,
}

/// A node of the bounding volume hierarchy over the objects.
#[derive(Debug, Clone)]
struct Node {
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

/// Surface appearance: a base colour and the seed of its texture.
#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub base: [f64; 3],
    pub seed: u32,
}

/// The deepest node of the bounding volume hierarchy.
const MAX_DEPTH: usize = 48;

/// The whole scene.
#[derive(Debug, Clone)]
pub struct Scene {
    pub size: Vector3<f64>,
    room_material: usize,
    objects: Vec<Object>,
    nodes: Vec<Node>,
    /// Object indices in leaf order.
    order: Vec<usize>,
    pub materials: Vec<Material>,
    /// A point light under the ceiling.
    pub light: Point3<f64>,
}

/// Room dimensions, metres.
pub const ROOM_SIZE: [f64; 3] = [6.0, 5.0, 2.8];

/// Builds furniture from primitives.
struct Builder {
    rng: ChaCha8Rng,
    size: Vector3<f64>,
    objects: Vec<Object>,
    materials: Vec<Material>,
    /// Occupied floor footprints: centre and radius.
    footprints: Vec<(f64, f64, f64)>,
    keep_clear: (f64, f64, f64),
}

impl Builder {
    fn material(&mut self) -> usize {
        let hue: f64 = self.rng.random_range(0.0..1.0);
        let base = hsv(
            hue,
            self.rng.random_range(0.25..0.7),
            self.rng.random_range(0.55..0.95),
        );
        self.materials.push(Material {
            base,
            seed: self.rng.random(),
        });
        self.materials.len() - 1
    }

    fn push(&mut self, shape: Shape, material: usize) {
        let (lo, hi) = bounds(&shape);
        self.objects.push(Object {
            shape,
            material,
            lo,
            hi,
        });
    }

    /// A box with its centre at `c` in the frame of a piece turned by `yaw`
    /// about the vertical through `origin`.
    fn block(
        &mut self,
        origin: (f64, f64),
        yaw: f64,
        c: Vector3<f64>,
        half: Vector3<f64>,
        material: usize,
    ) {
        let (sin, cos) = yaw.sin_cos();
        let center = Point3::new(
            origin.0 + cos * c.x - sin * c.y,
            origin.1 + sin * c.x + cos * c.y,
            c.z,
        );
        self.push(
            Shape::Block {
                center,
                half,
                cos,
                sin,
            },
            material,
        );
    }

    fn local(&self, origin: (f64, f64), yaw: f64, x: f64, y: f64) -> (f64, f64) {
        let (sin, cos) = yaw.sin_cos();
        (origin.0 + cos * x - sin * y, origin.1 + sin * x + cos * y)
    }

    /// Small things standing on a surface at height `z` over the local
    /// rectangle `±hx, ±hy` of a piece.
    fn clutter(&mut self, origin: (f64, f64), yaw: f64, hx: f64, hy: f64, z: f64, count: usize) {
        for _ in 0..count {
            let x = self.rng.random_range(-0.8..0.8) * hx;
            let y = self.rng.random_range(-0.6..0.6) * hy;
            let m = self.material();
            let r = self
                .rng
                .random_range(0.04..0.12f64)
                .min(0.8 * hy)
                .min(0.8 * hx);
            match self.rng.random_range(0..3) {
                0 => {
                    let h = self.rng.random_range(0.04..0.2);
                    let a = self.rng.random_range(-0.6..0.6);
                    self.block(
                        origin,
                        yaw + a,
                        Vector3::new(x, y, z + h),
                        Vector3::new(r, 0.7 * r, h),
                        m,
                    );
                }
                1 => {
                    let c = self.local(origin, yaw, x, y);
                    self.push(
                        Shape::Ball {
                            center: Point3::new(c.0, c.1, z + r),
                            radius: r,
                        },
                        m,
                    );
                }
                _ => {
                    let c = self.local(origin, yaw, x, y);
                    let h = self.rng.random_range(0.1..0.35);
                    self.push(
                        Shape::Pillar {
                            x: c.0,
                            y: c.1,
                            radius: 0.6 * r,
                            z0: z,
                            z1: z + h,
                        },
                        m,
                    );
                }
            }
        }
    }

    /// Tries to place a piece of footprint `width × depth` against a wall;
    /// returns its origin (centre of the footprint) and yaw.
    fn place_against_wall(&mut self, width: f64, depth: f64) -> Option<((f64, f64), f64)> {
        let (w, d) = (self.size.x, self.size.y);
        for _ in 0..50 {
            let wall = self.rng.random_range(0..4);
            let along_len = if wall < 2 { w } else { d };
            if width + 0.2 > along_len {
                continue;
            }
            let a = self
                .rng
                .random_range(0.1 + width / 2.0..along_len - 0.1 - width / 2.0);
            let gap = self.rng.random_range(0.0..0.1);
            let off = gap + depth / 2.0;
            // Local x runs along the wall, local y away from it.
            let (origin, yaw) = wall_frame(&self.size, wall, a, off);
            let radius = 0.5 * (width * width + depth * depth).sqrt();
            let (cx, cy, clear) = self.keep_clear;
            if ((origin.0 - cx).powi(2) + (origin.1 - cy).powi(2)).sqrt() < clear + radius {
                continue;
            }
            if self.footprints.iter().any(|(x, y, r)| {
                ((x - origin.0).powi(2) + (y - origin.1).powi(2)).sqrt() < 0.9 * (r + radius)
            }) {
                continue;
            }
            self.footprints.push((origin.0, origin.1, radius));
            return Some((origin, yaw + self.rng.random_range(-0.06..0.06)));
        }
        None
    }

    fn cabinet(&mut self) {
        let (wd, dp, h) = (
            self.rng.random_range(0.4..1.2),
            self.rng.random_range(0.3..0.6),
            self.rng.random_range(0.4..1.1),
        );
        let Some((o, yaw)) = self.place_against_wall(wd, dp) else {
            return;
        };
        let m = self.material();
        self.block(
            o,
            yaw,
            Vector3::new(0.0, 0.0, h / 2.0),
            Vector3::new(wd / 2.0, dp / 2.0, h / 2.0),
            m,
        );
        // A drawer front or two, proud of the face by 2 cm.
        for k in 0..self.rng.random_range(0..3) {
            let z = h * (0.3 + 0.35 * f64::from(k));
            self.block(
                o,
                yaw,
                Vector3::new(0.0, dp / 2.0 + 0.01, z),
                Vector3::new(wd * 0.4, 0.01, 0.05),
                m,
            );
        }
        let n = self.rng.random_range(0..4);
        self.clutter(o, yaw, wd / 2.0, dp / 2.0, h, n);
    }

    fn table(&mut self) {
        let (wd, dp, h) = (
            self.rng.random_range(0.7..1.4),
            self.rng.random_range(0.5..0.8),
            self.rng.random_range(0.65..0.8),
        );
        let Some((o, yaw)) = self.place_against_wall(wd, dp) else {
            return;
        };
        let m = self.material();
        self.block(
            o,
            yaw,
            Vector3::new(0.0, 0.0, h - 0.02),
            Vector3::new(wd / 2.0, dp / 2.0, 0.02),
            m,
        );
        for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let c = Vector3::new(
                sx * (wd / 2.0 - 0.05),
                sy * (dp / 2.0 - 0.05),
                (h - 0.04) / 2.0,
            );
            self.block(o, yaw, c, Vector3::new(0.025, 0.025, (h - 0.04) / 2.0), m);
        }
        let n = self.rng.random_range(1..5);
        self.clutter(o, yaw, wd / 2.0, dp / 2.0, h, n);
    }

    fn shelf(&mut self) {
        let (wd, dp, h) = (
            self.rng.random_range(0.6..1.2),
            self.rng.random_range(0.25..0.4),
            self.rng.random_range(1.2..2.0),
        );
        let Some((o, yaw)) = self.place_against_wall(wd, dp) else {
            return;
        };
        let m = self.material();
        for sx in [-1.0, 1.0] {
            self.block(
                o,
                yaw,
                Vector3::new(sx * (wd / 2.0 - 0.01), 0.0, h / 2.0),
                Vector3::new(0.01, dp / 2.0, h / 2.0),
                m,
            );
        }
        self.block(
            o,
            yaw,
            Vector3::new(0.0, -dp / 2.0 + 0.005, h / 2.0),
            Vector3::new(wd / 2.0, 0.005, h / 2.0),
            m,
        );
        let boards = self.rng.random_range(3..6);
        for k in 0..boards {
            let z = 0.05 + (h - 0.07) * f64::from(k) / f64::from(boards - 1);
            self.block(
                o,
                yaw,
                Vector3::new(0.0, 0.0, z),
                Vector3::new(wd / 2.0 - 0.02, dp / 2.0, 0.012),
                m,
            );
            if k + 1 < boards {
                let n = self.rng.random_range(0..3);
                self.clutter(o, yaw, wd / 2.0 - 0.05, dp / 2.0, z + 0.012, n);
            }
        }
    }

    fn stack(&mut self) {
        let wd = self.rng.random_range(0.3..0.7);
        let Some((o, yaw)) = self.place_against_wall(wd * 1.3, wd * 1.3) else {
            return;
        };
        let mut z = 0.0;
        for _ in 0..self.rng.random_range(1..4) {
            let m = self.material();
            let h = self.rng.random_range(0.1..0.35);
            let half = Vector3::new(
                wd / 2.0 * self.rng.random_range(0.6..1.0),
                wd / 2.0 * self.rng.random_range(0.6..1.0),
                h,
            );
            let a = self.rng.random_range(-0.4..0.4);
            self.block(o, yaw + a, Vector3::new(0.0, 0.0, z + h), half, m);
            z += 2.0 * h;
        }
    }

    /// Thin things on the walls: skirting boards all round, frames, a door.
    fn wall_relief(&mut self) {
        let (w, d) = (self.size.x, self.size.y);
        let skirting = self.material();
        for (o, yaw, len) in [
            ((w / 2.0, 0.0), 0.0, w),
            ((w / 2.0, d), std::f64::consts::PI, w),
            ((0.0, d / 2.0), -std::f64::consts::FRAC_PI_2, d),
            ((w, d / 2.0), std::f64::consts::FRAC_PI_2, d),
        ] {
            self.block(
                o,
                yaw,
                Vector3::new(0.0, 0.008, 0.04),
                Vector3::new(len / 2.0 - 0.001, 0.008, 0.04),
                skirting,
            );
        }
        for i in 0..self.rng.random_range(6..11) {
            let wall = i % 4;
            let along_len = if wall < 2 { w } else { d };
            let fw = self.rng.random_range(0.25..0.9);
            let fh = self.rng.random_range(0.25..0.7);
            let a = self
                .rng
                .random_range(fw / 2.0 + 0.1..along_len - fw / 2.0 - 0.1);
            let z = self.rng.random_range(1.0..2.2);
            let depth = self.rng.random_range(0.015..0.05);
            let (o, yaw) = wall_frame(&self.size, wall, a, 0.0);
            let m = self.material();
            self.block(
                o,
                yaw,
                Vector3::new(0.0, depth / 2.0, z),
                Vector3::new(fw / 2.0, depth / 2.0, fh / 2.0),
                m,
            );
        }
    }

    /// Pillars and things on the floor away from the walls and the path.
    fn open_floor(&mut self) {
        let (w, d) = (self.size.x, self.size.y);
        let mut placed = 0;
        for _ in 0..200 {
            if placed >= 4 {
                break;
            }
            let (x, y) = (
                self.rng.random_range(0.5..w - 0.5),
                self.rng.random_range(0.5..d - 0.5),
            );
            let r = self.rng.random_range(0.08..0.25);
            let (cx, cy, clear) = self.keep_clear;
            if ((x - cx).powi(2) + (y - cy).powi(2)).sqrt() < clear + r + 0.2 {
                continue;
            }
            if self
                .footprints
                .iter()
                .any(|(a, b, rr)| ((a - x).powi(2) + (b - y).powi(2)).sqrt() < rr + r + 0.1)
            {
                continue;
            }
            self.footprints.push((x, y, r));
            let m = self.material();
            if placed % 2 == 0 {
                let z1 = self.rng.random_range(0.8..self.size.z);
                self.push(
                    Shape::Pillar {
                        x,
                        y,
                        radius: r,
                        z0: 0.0,
                        z1,
                    },
                    m,
                );
            } else {
                self.push(
                    Shape::Ball {
                        center: Point3::new(x, y, r),
                        radius: r,
                    },
                    m,
                );
            }
            placed += 1;
        }
    }
}

/// The floor point `along` metres along wall `wall` (0 south, 1 north,
/// 2 west, 3 east) and `off` metres into the room, and the yaw of a frame
/// whose x runs along the wall and whose y points into the room.
fn wall_frame(size: &Vector3<f64>, wall: usize, along: f64, off: f64) -> ((f64, f64), f64) {
    use std::f64::consts::{FRAC_PI_2, PI};
    match wall {
        0 => ((along, off), 0.0),
        1 => ((along, size.y - off), PI),
        2 => ((off, along), -FRAC_PI_2),
        _ => ((size.x - off, along), FRAC_PI_2),
    }
}

fn bounds(shape: &Shape) -> (Point3<f64>, Point3<f64>) {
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
    /// A furnished room from `seed`: cabinets, tables, shelves and stacks of
    /// boxes against the walls with small things on them, frames and
    /// skirting boards on the walls, pillars and balls on the floor. Nothing
    /// stands within `keep_clear = (x, y, radius)`, where the camera walks.
    pub fn furnished(seed: u64, keep_clear: (f64, f64, f64)) -> Self {
        let size = Vector3::new(ROOM_SIZE[0], ROOM_SIZE[1], ROOM_SIZE[2]);
        let mut b = Builder {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5ce7e),
            size,
            objects: Vec::new(),
            materials: Vec::new(),
            footprints: Vec::new(),
            keep_clear,
        };
        let room_material = b.material();
        for _ in 1..6 {
            b.material();
        }
        b.wall_relief();
        for i in 0..12 {
            match i % 4 {
                0 => b.shelf(),
                1 => b.table(),
                2 => b.cabinet(),
                _ => b.stack(),
            }
        }
        b.open_floor();
        let light = Point3::new(size.x * 0.45, size.y * 0.55, size.z - 0.1);
        let mut scene = Self {
            size,
            room_material,
            objects: b.objects,
            nodes: Vec::new(),
            order: Vec::new(),
            materials: b.materials,
            light,
        };
        scene.build_hierarchy();
        scene
    }

    fn build_hierarchy(&mut self) {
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

    /// The nearest hit of the ray `origin + t·dir` (`dir` unit) with
    /// `t_min < t < t_max`.
    pub fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t_min: f64,
        t_max: f64,
    ) -> Option<Hit> {
        let room = Shape::Room { size: self.size };
        let mut best = intersect_shape(&room, self.room_material, origin, dir, t_min, t_max);
        let mut limit = best.map_or(t_max, |h| h.t);
        self.visit_leaves(origin, dir, t_min, &mut limit, |o, limit| {
            if let Some(h) = intersect_shape(&o.shape, o.material, origin, dir, t_min, *limit) {
                *limit = h.t;
                best = Some(h);
            }
            false
        });
        best
    }

    /// Whether anything in the scene (the room's walls aside) lies on the ray
    /// `origin + t·dir` with `t_min < t < t_max`: the projector's shadow test.
    /// It stops at the first object found rather than the nearest.
    pub fn occluded(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t_min: f64,
        t_max: f64,
    ) -> bool {
        let room = Shape::Room { size: self.size };
        if intersect_shape(&room, self.room_material, origin, dir, t_min, t_max).is_some() {
            return true;
        }
        let mut limit = t_max;
        self.visit_leaves(origin, dir, t_min, &mut limit, |o, limit| {
            intersect_shape(&o.shape, o.material, origin, dir, t_min, *limit).is_some()
        })
    }

    /// Walks the hierarchy front to back: the nearer child first, so that a
    /// hit shortens `limit` before the farther one is tested, and a node
    /// entered beyond `limit` is skipped. `visit` is given each object of a
    /// leaf the ray enters before `limit`, may shorten `limit`, and ends the
    /// walk by returning true (then so does this).
    fn visit_leaves(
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

fn hsv(h: f64, s: f64, v: f64) -> [f64; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - f * s), v * (1.0 - (1.0 - f) * s));
    match i as i32 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

fn intersect_shape(
    shape: &Shape,
    material: usize,
    o: &Point3<f64>,
    d: &Vector3<f64>,
    t_min: f64,
    t_max: f64,
) -> Option<Hit> {
    match shape {
        Shape::Room { size } => {
            // Exit point of the box [0, size]: the smallest positive far-plane t.
            let mut best: Option<(f64, usize)> = None;
            for axis in 0..3 {
                if d[axis].abs() < 1e-15 {
                    continue;
                }
                let wall = if d[axis] > 0.0 { size[axis] } else { 0.0 };
                let t = (wall - o[axis]) / d[axis];
                if t > t_min && t < t_max && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, axis * 2 + usize::from(d[axis] > 0.0)));
                }
            }
            let (t, face) = best?;
            let axis = face / 2;
            let mut normal = Vector3::zeros();
            normal[axis] = if face % 2 == 1 { -1.0 } else { 1.0 };
            let p = o + d * t;
            let uv = match axis {
                0 => [p.y, p.z],
                1 => [p.x, p.z],
                _ => [p.x, p.y],
            };
            Some(Hit {
                t,
                normal,
                material: material + face,
                uv,
            })
        }
        Shape::Block {
            center,
            half,
            cos,
            sin,
        } => {
            // Into the block's frame (rotation by −yaw about z).
            let rel = o - center;
            let lo = Vector3::new(cos * rel.x + sin * rel.y, -sin * rel.x + cos * rel.y, rel.z);
            let ld = Vector3::new(cos * d.x + sin * d.y, -sin * d.x + cos * d.y, d.z);
            let (mut t0, mut t1) = (t_min, t_max);
            let mut axis0 = usize::MAX;
            for a in 0..3 {
                if ld[a].abs() < 1e-15 {
                    if lo[a].abs() > half[a] {
                        return None;
                    }
                    continue;
                }
                let inv = 1.0 / ld[a];
                let (mut ta, mut tb) = ((-half[a] - lo[a]) * inv, (half[a] - lo[a]) * inv);
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                if ta > t0 {
                    t0 = ta;
                    axis0 = a;
                }
                t1 = t1.min(tb);
                if t0 > t1 {
                    return None;
                }
            }
            if axis0 == usize::MAX {
                return None; // origin inside the block
            }
            let lp = lo + ld * t0;
            let mut ln = Vector3::zeros();
            ln[axis0] = if ld[axis0] > 0.0 { -1.0 } else { 1.0 };
            let normal = Vector3::new(cos * ln.x - sin * ln.y, sin * ln.x + cos * ln.y, ln.z);
            let uv = match axis0 {
                0 => [lp.y, lp.z],
                1 => [lp.x, lp.z],
                _ => [lp.x, lp.y],
            };
            Some(Hit {
                t: t0,
                normal,
                material,
                uv: [uv[0] + 3.0 * axis0 as f64, uv[1]],
            })
        }
        Shape::Pillar {
            x,
            y,
            radius,
            z0,
            z1,
        } => {
            let (ox, oy) = (o.x - x, o.y - y);
            let a = d.x * d.x + d.y * d.y;
            let mut best: Option<Hit> = None;
            if a > 1e-15 {
                let b = ox * d.x + oy * d.y;
                let c = ox * ox + oy * oy - radius * radius;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    let z = o.z + t * d.z;
                    if t > t_min && t < t_max && z >= *z0 && z <= *z1 {
                        let (px, py) = (ox + t * d.x, oy + t * d.y);
                        let normal = Vector3::new(px / radius, py / radius, 0.0);
                        let angle = py.atan2(px);
                        best = Some(Hit {
                            t,
                            normal,
                            material,
                            uv: [angle * radius, z],
                        });
                    }
                }
            }
            if d.z.abs() > 1e-15 {
                let zc = if d.z < 0.0 { *z1 } else { *z0 };
                let t = (zc - o.z) / d.z;
                let (px, py) = (ox + t * d.x, oy + t * d.y);
                if t > t_min
                    && t < t_max
                    && px * px + py * py <= radius * radius
                    && best.is_none_or(|h| t < h.t)
                {
                    let normal = Vector3::new(0.0, 0.0, if d.z < 0.0 { 1.0 } else { -1.0 });
                    best = Some(Hit {
                        t,
                        normal,
                        material,
                        uv: [px + 7.0, py],
                    });
                }
            }
            best
        }
        Shape::Ball { center, radius } => {
            let oc = o - center;
            let b = oc.dot(d);
            let c = oc.norm_squared() - radius * radius;
            let disc = b * b - c;
            if disc < 0.0 {
                return None;
            }
            let t = -b - disc.sqrt();
            if t <= t_min || t >= t_max {
                return None;
            }
            let n = (oc + d * t) / *radius;
            let uv = [n.y.atan2(n.x) * radius, n.z.asin() * radius];
            Some(Hit {
                t,
                normal: n,
                material,
                uv,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn empty_room() -> Scene {
        let mut scene = Scene {
            size: Vector3::new(6.0, 5.0, 2.8),
            room_material: 0,
            objects: Vec::new(),
            nodes: Vec::new(),
            order: Vec::new(),
            materials: Vec::new(),
            light: Point3::origin(),
        };
        scene.build_hierarchy();
        scene
    }

    #[test]
    fn ray_from_centre_hits_the_wall_it_points_at() {
        let scene = empty_room();
        let o = Point3::new(3.0, 2.5, 1.4);
        let h = scene.intersect(&o, &Vector3::x(), 0.0, 100.0).unwrap();
        assert!((h.t - 3.0).abs() < 1e-12);
        assert_eq!(h.normal, -Vector3::x());
        let h = scene.intersect(&o, &-Vector3::z(), 0.0, 100.0).unwrap();
        assert!((h.t - 1.4).abs() < 1e-12);
    }

    #[test]
    fn block_ball_and_pillar_hits_are_on_their_surfaces() {
        let shapes = [
            Shape::Block {
                center: Point3::new(5.0, 0.0, 0.0),
                half: Vector3::new(0.5, 0.5, 0.5),
                cos: 1.0,
                sin: 0.0,
            },
            Shape::Ball {
                center: Point3::new(5.0, 0.0, 0.0),
                radius: 0.5,
            },
            Shape::Pillar {
                x: 5.0,
                y: 0.0,
                radius: 0.5,
                z0: -1.0,
                z1: 1.0,
            },
        ];
        for s in &shapes {
            let h = intersect_shape(s, 0, &Point3::origin(), &Vector3::x(), 0.0, 100.0).unwrap();
            assert!((h.t - 4.5).abs() < 1e-12, "{s:?}");
            assert!((h.normal + Vector3::x()).norm() < 1e-12);
        }
        let turned = Shape::Block {
            center: Point3::new(5.0, 0.0, 0.0),
            half: Vector3::new(0.5, 0.5, 0.5),
            cos: std::f64::consts::FRAC_1_SQRT_2,
            sin: std::f64::consts::FRAC_1_SQRT_2,
        };
        let h = intersect_shape(&turned, 0, &Point3::origin(), &Vector3::x(), 0.0, 100.0).unwrap();
        assert!((h.t - (5.0 - 0.5 * 2f64.sqrt())).abs() < 1e-12);
    }

    #[test]
    fn hierarchy_agrees_with_testing_every_object() {
        let scene = Scene::furnished(5, (3.0, 2.5, 1.2));
        assert!(scene.objects.len() > 40, "{} objects", scene.objects.len());
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut occluded = 0;
        for _ in 0..2000 {
            let o = Point3::new(
                rng.random_range(2.0..4.0),
                rng.random_range(1.5..3.5),
                rng.random_range(0.5..2.0),
            );
            let d = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize();
            let fast = scene.intersect(&o, &d, 0.0, 100.0).map(|h| h.t);
            let mut slow =
                intersect_shape(&Shape::Room { size: scene.size }, 0, &o, &d, 0.0, 100.0)
                    .map(|h| h.t);
            for obj in &scene.objects {
                if let Some(h) =
                    intersect_shape(&obj.shape, obj.material, &o, &d, 0.0, slow.unwrap_or(100.0))
                {
                    slow = Some(h.t);
                }
            }
            assert_eq!(fast, slow);
            // The shadow test over a segment of the ray: blocked exactly when
            // the nearest hit lies inside it.
            let t_max = rng.random_range(0.1..4.0);
            let blocked = scene.occluded(&o, &d, 0.0, t_max);
            assert_eq!(blocked, slow.is_some_and(|t| t < t_max), "{o} {d} {t_max}");
            occluded += usize::from(blocked);
        }
        assert!(
            (200..1800).contains(&occluded),
            "{occluded} of 2000 blocked"
        );
    }

    #[test]
    fn furnishing_is_deterministic_and_keeps_the_path_clear() {
        let a = Scene::furnished(3, (3.0, 2.5, 1.2));
        let b = Scene::furnished(3, (3.0, 2.5, 1.2));
        assert_eq!(a.objects.len(), b.objects.len());
        for k in 0..32 {
            let a_ = f64::from(k) / 32.0 * std::f64::consts::TAU;
            let o = Point3::new(3.0 + 0.8 * a_.cos(), 2.5 + 0.8 * a_.sin(), 1.4);
            let h = a.intersect(&o, &Vector3::new(a_.cos(), a_.sin(), 0.0), 0.0, 0.3);
            assert!(h.is_none());
        }
    }
}
