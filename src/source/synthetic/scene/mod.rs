//! A seeded indoor room: the walls, floor and ceiling of a box, furniture
//! (boxes turned about the vertical), pillars and balls. World frame: x east,
//! y north, z up, metres; the floor is z = 0.
//!
//! [`furnishing`] fills the room from a seed, [`hierarchy`] builds the
//! bounding volume hierarchy over what it placed and walks it for a ray,
//! [`intersection`] meets a ray with one shape.

mod furnishing;
mod hierarchy;
mod intersection;

use self::intersection::intersect_shape;
use nalgebra::{Point3, Vector3};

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

/// Surface appearance: a base colour and the seed of its texture.
#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub base: [f64; 3],
    pub seed: u32,
}

/// The whole scene.
#[derive(Debug, Clone)]
pub struct Scene {
    pub size: Vector3<f64>,
    room_material: usize,
    objects: Vec<Object>,
    nodes: Vec<hierarchy::Node>,
    /// Object indices in leaf order.
    order: Vec<usize>,
    pub materials: Vec<Material>,
    /// A point light under the ceiling.
    pub light: Point3<f64>,
}

/// Room dimensions, metres.
pub const ROOM_SIZE: [f64; 3] = [6.0, 5.0, 2.8];

impl Scene {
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
