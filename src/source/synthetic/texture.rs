//! Procedural surface texture: value noise at three scales for a mottled
//! base, and a sprinkling of coloured discs (the kind of blob SIFT finds) at
//! several sizes. Everything is a pure function of the material seed and the
//! surface coordinates, so a surface looks the same from every viewpoint.
//! Disc edges are smoothed over the pixel footprint to avoid aliasing.

use super::scene::Material;

#[inline]
fn hash(seed: u32, x: i32, y: i32) -> u32 {
    let mut h = seed ^ (x as u32).wrapping_mul(0x8da6_b343) ^ (y as u32).wrapping_mul(0xd816_3841);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^ (h >> 15)
}

#[inline]
fn unit(h: u32) -> f64 {
    f64::from(h) / f64::from(u32::MAX)
}

/// Smooth value noise in [0, 1] at unit cell size.
fn value_noise(seed: u32, x: f64, y: f64) -> f64 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (xi, yi) = (xi as i32, yi as i32);
    let v00 = unit(hash(seed, xi, yi));
    let v10 = unit(hash(seed, xi + 1, yi));
    let v01 = unit(hash(seed, xi, yi + 1));
    let v11 = unit(hash(seed, xi + 1, yi + 1));
    let a = v00 + (v10 - v00) * sx;
    let b = v01 + (v11 - v01) * sx;
    a + (b - a) * sy
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Albedo in [0, 1]³ at surface point `uv` (metres); `footprint_m` is the
/// size of one pixel on the surface.
pub fn albedo(material: &Material, uv: [f64; 2], footprint_m: f64) -> [f64; 3] {
    let s = material.seed;
    let [u, v] = uv;
    let mottle = 0.5 * value_noise(s, u / 0.6, v / 0.6)
        + 0.3 * value_noise(s ^ 0x9e37, u / 0.17, v / 0.17)
        + 0.2 * value_noise(s ^ 0x7f4a, u / 0.05, v / 0.05);
    let shade = 0.65 + 0.55 * mottle;
    let mut color = [
        material.base[0] * shade,
        material.base[1] * shade,
        material.base[2] * shade,
    ];
    // Discs on three grids of decreasing cell size.
    for (level, cell) in [0.45f64, 0.22, 0.11].into_iter().enumerate() {
        let (gx, gy) = ((u / cell).floor() as i32, (v / cell).floor() as i32);
        let h = hash(s ^ (0x51ed_270b_u32.wrapping_mul(level as u32 + 1)), gx, gy);
        if h % 3 != 0 {
            continue;
        }
        let cx = (f64::from(gx) + 0.25 + 0.5 * unit(hash(h, 1, 0))) * cell;
        let cy = (f64::from(gy) + 0.25 + 0.5 * unit(hash(h, 0, 1))) * cell;
        let radius = cell * (0.12 + 0.12 * unit(hash(h, 2, 2)));
        let d = ((u - cx).powi(2) + (v - cy).powi(2)).sqrt();
        let w = 1.0 - smoothstep(radius - 0.5 * footprint_m, radius + 0.5 * footprint_m, d);
        if w <= 0.0 {
            continue;
        }
        let hue = hash(h, 3, 3);
        let disc = [
            unit(hue & 0xff_ffff) * 0.9,
            unit(hash(hue, 1, 1)) * 0.9,
            unit(hash(hue, 2, 1)) * 0.9,
        ];
        for k in 0..3 {
            color[k] = color[k] * (1.0 - w) + disc[k] * w;
        }
    }
    color
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn texture_is_deterministic_bounded_and_varied() {
        let m = Material {
            base: [0.8, 0.6, 0.4],
            seed: 42,
        };
        let mut min: f64 = 1.0;
        let mut max: f64 = 0.0;
        for i in 0..2000 {
            let uv = [f64::from(i) * 0.013, f64::from(i * 7 % 300) * 0.011];
            let a = albedo(&m, uv, 0.005);
            assert_eq!(a, albedo(&m, uv, 0.005));
            for c in a {
                assert!((0.0..=1.2).contains(&c));
                min = min.min(c);
                max = max.max(c);
            }
        }
        assert!(max - min > 0.5, "texture too flat: {min}..{max}");
    }
}
