//! A ray against one shape: the room from inside, a turned box, a
//! pillar, a ball; the hit's normal faces the ray, its uv is on the surface.

use nalgebra::{Point3, Vector3};

use super::{Hit, Shape};

pub(super) fn intersect_shape(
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
