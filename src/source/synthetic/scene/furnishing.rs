//! Furnishing the room from a seed: cabinets, tables, shelves and stacks
//! of boxes against the walls with small things on them, frames and
//! skirting boards on the walls, pillars and balls on the floor.

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::hierarchy::bounds;
use super::{Material, Object, Scene, Shape, ROOM_SIZE};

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
}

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
