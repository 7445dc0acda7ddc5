//! Scale-space extrema of the difference of Gaussians (Lowe 2004, §3–4):
//! 26-neighbour maxima and minima, refined to sub-pixel and sub-scale
//! position by fitting a 3D quadratic (up to five steps), then rejected
//! for low contrast (|D(x̂)| below `contrast / s`) and along edges (ratio of
//! principal curvatures above `edge_ratio`). Conventions follow OpenCV's
//! `findScaleSpaceExtrema` / `adjustLocalExtrema`, with images in [0, 1].

use super::scale_space::{Plane, ScaleSpace};

/// Pixels this close to an octave's border are not searched (as OpenCV).
pub const BORDER: usize = 5;
const MAX_STEPS: usize = 5;

/// A refined extremum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extremum {
    pub octave: usize,
    /// DoG layer (1..=s) after refinement.
    pub layer: usize,
    /// Sub-layer offset in (−0.5, 0.5].
    pub layer_offset: f32,
    /// Position in the octave's pixels.
    pub x: f32,
    pub y: f32,
    /// |D(x̂)|.
    pub response: f32,
}

#[inline]
fn is_extremum(dogs: &[Plane], layer: usize, x: usize, y: usize, v: f32) -> bool {
    let w = dogs[layer].width;
    let i = y * w + x;
    let offsets = [
        i - w - 1,
        i - w,
        i - w + 1,
        i - 1,
        i + 1,
        i + w - 1,
        i + w,
        i + w + 1,
    ];
    let same = &dogs[layer].data;
    if v > 0.0 {
        if offsets.iter().any(|&j| same[j] > v) {
            return false;
        }
        for l in [layer - 1, layer + 1] {
            let d = &dogs[l].data;
            if d[i] > v || offsets.iter().any(|&j| d[j] > v) {
                return false;
            }
        }
    } else {
        if offsets.iter().any(|&j| same[j] < v) {
            return false;
        }
        for l in [layer - 1, layer + 1] {
            let d = &dogs[l].data;
            if d[i] < v || offsets.iter().any(|&j| d[j] < v) {
                return false;
            }
        }
    }
    true
}

/// Gradient and Hessian of D at (x, y, layer) by central differences.
fn derivatives(dogs: &[Plane], layer: usize, x: usize, y: usize) -> ([f32; 3], [[f32; 3]; 3], f32) {
    let w = dogs[layer].width;
    let i = y * w + x;
    let (prev, cur, next) = (
        &dogs[layer - 1].data,
        &dogs[layer].data,
        &dogs[layer + 1].data,
    );
    let v = cur[i];
    let dx = (cur[i + 1] - cur[i - 1]) * 0.5;
    let dy = (cur[i + w] - cur[i - w]) * 0.5;
    let ds = (next[i] - prev[i]) * 0.5;
    let dxx = cur[i + 1] + cur[i - 1] - 2.0 * v;
    let dyy = cur[i + w] + cur[i - w] - 2.0 * v;
    let dss = next[i] + prev[i] - 2.0 * v;
    let dxy = (cur[i + w + 1] - cur[i + w - 1] - cur[i - w + 1] + cur[i - w - 1]) * 0.25;
    let dxs = (next[i + 1] - next[i - 1] - prev[i + 1] + prev[i - 1]) * 0.25;
    let dys = (next[i + w] - next[i - w] - prev[i + w] + prev[i - w]) * 0.25;
    (
        [dx, dy, ds],
        [[dxx, dxy, dxs], [dxy, dyy, dys], [dxs, dys, dss]],
        v,
    )
}

/// Solves the 3×3 system `h·x = b`; `None` when singular.
fn solve3(h: &[[f32; 3]; 3], b: &[f32; 3]) -> Option<[f32; 3]> {
    let m = nalgebra::Matrix3::new(
        f64::from(h[0][0]),
        f64::from(h[0][1]),
        f64::from(h[0][2]),
        f64::from(h[1][0]),
        f64::from(h[1][1]),
        f64::from(h[1][2]),
        f64::from(h[2][0]),
        f64::from(h[2][1]),
        f64::from(h[2][2]),
    );
    let x = m.lu().solve(&nalgebra::Vector3::new(
        f64::from(b[0]),
        f64::from(b[1]),
        f64::from(b[2]),
    ))?;
    Some([x[0] as f32, x[1] as f32, x[2] as f32])
}

/// Refines a candidate; `None` when it drifts away, has low contrast or lies on an edge.
fn refine(
    dogs: &[Plane],
    layers: usize,
    octave: usize,
    (x, y, layer): (usize, usize, usize),
    contrast: f32,
    edge_ratio: f32,
) -> Option<Extremum> {
    let (w, h) = (dogs[0].width, dogs[0].height);
    let (mut x, mut y, mut layer) = (x as isize, y as isize, layer as isize);
    let mut offset = [0.0f32; 3];
    let mut converged = false;
    for _ in 0..MAX_STEPS {
        let (g, hess, _) = derivatives(dogs, layer as usize, x as usize, y as usize);
        let step = solve3(&hess, &g)?;
        offset = [-step[0], -step[1], -step[2]];
        if offset.iter().all(|o| o.abs() < 0.5) {
            converged = true;
            break;
        }
        if offset.iter().any(|o| !o.is_finite() || o.abs() > 1e6) {
            return None;
        }
        x += offset[0].round() as isize;
        y += offset[1].round() as isize;
        layer += offset[2].round() as isize;
        if layer < 1
            || layer > layers as isize
            || x < BORDER as isize
            || x >= (w - BORDER) as isize
            || y < BORDER as isize
            || y >= (h - BORDER) as isize
        {
            return None;
        }
    }
    if !converged {
        return None;
    }
    let (g, hess, v) = derivatives(dogs, layer as usize, x as usize, y as usize);
    let contr = v + 0.5 * (g[0] * offset[0] + g[1] * offset[1] + g[2] * offset[2]);
    if contr.abs() * (layers as f32) < contrast {
        return None;
    }
    let (dxx, dyy, dxy) = (hess[0][0], hess[1][1], hess[0][1]);
    let tr = dxx + dyy;
    let det = dxx * dyy - dxy * dxy;
    if det <= 0.0 || tr * tr * edge_ratio >= (edge_ratio + 1.0) * (edge_ratio + 1.0) * det {
        return None;
    }
    Some(Extremum {
        octave,
        layer: layer as usize,
        layer_offset: offset[2],
        x: x as f32 + offset[0],
        y: y as f32 + offset[1],
        response: contr.abs(),
    })
}

/// Lanes of the in-layer prefilter.
const LANES: usize = 16;

/// Which of the `LANES` pixels from `x` in row `y` of `d` (width `w`) are
/// above `t` in magnitude and extrema of their own 3 × 3 neighbourhood in
/// the layer (ties allowed, as in [`is_extremum`]): a bit per pixel. Most
/// pixels fail this, so the scalar 26-neighbour test runs on few; written
/// over fixed-size lanes without branches so that it vectorises.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+avx"))]
fn in_layer_candidates(d: &[f32], w: usize, x: usize, y: usize, t: f32) -> u32 {
    let row = |dy: usize| -> &[f32; LANES + 2] {
        let start = (y + dy - 1) * w + x - 1;
        d[start..start + LANES + 2]
            .try_into()
            .expect("a slice of LANES + 2")
    };
    let (top, mid, bottom) = (row(0), row(1), row(2));
    let max = |a: f32, b: f32| if a > b { a } else { b };
    let min = |a: f32, b: f32| if a < b { a } else { b };
    let mut keep = [0u8; LANES];
    for i in 0..LANES {
        let v = mid[i + 1];
        let hi = max(
            max(max(top[i], top[i + 1]), max(top[i + 2], mid[i])),
            max(
                max(mid[i + 2], bottom[i]),
                max(bottom[i + 1], bottom[i + 2]),
            ),
        );
        let lo = min(
            min(min(top[i], top[i + 1]), min(top[i + 2], mid[i])),
            min(
                min(mid[i + 2], bottom[i]),
                min(bottom[i + 1], bottom[i + 2]),
            ),
        );
        let is_max = (v > t) & (v >= hi);
        let is_min = (v < -t) & (v <= lo);
        keep[i] = u8::from(is_max | is_min);
    }
    if u128::from_ne_bytes(keep) == 0 {
        return 0;
    }
    keep.iter()
        .enumerate()
        .fold(0u32, |m, (i, &k)| m | (u32::from(k) << i))
}

/// All refined extrema of the pyramid. `contrast` is Lowe's threshold for
/// the whole octave (0.04); candidates need |D| above half of `contrast / s`.
pub fn find(space: &ScaleSpace, contrast: f32, edge_ratio: f32) -> Vec<Extremum> {
    let layers = space.layers;
    let threshold = 0.5 * contrast / layers as f32;
    let mut out = Vec::new();
    for (o, octave) in space.octaves.iter().enumerate() {
        let dogs = &octave.dogs;
        let (w, h) = (dogs[0].width, dogs[0].height);
        if w <= 2 * BORDER || h <= 2 * BORDER {
            continue;
        }
        for layer in 1..=layers {
            let d = &dogs[layer].data;
            let end = w - BORDER;
            for y in BORDER..h - BORDER {
                let row = &d[y * w..(y + 1) * w];
                let mut x = BORDER;
                while x < end {
                    // LANES pixels at a time through the in-layer prefilter
                    // (it reads one pixel either side: BORDER ≥ 1 keeps that inside).
                    let mask = if x + LANES <= end {
                        in_layer_candidates(d, w, x, y, threshold)
                    } else {
                        u32::MAX >> (32 - (end - x))
                    };
                    let mut bits = mask;
                    while bits != 0 {
                        let xi = x + bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        let v = row[xi];
                        if v.abs() > threshold && is_extremum(dogs, layer, xi, y, v) {
                            if let Some(e) =
                                refine(dogs, layers, o, (xi, y, layer), contrast, edge_ratio)
                            {
                                out.push(e);
                            }
                        }
                    }
                    x += LANES;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gaussian_blob_is_found_at_its_centre_and_scale() {
        // A dark-on-bright blob at (64.3, 70.6) with σ = 4 px.
        let (w, h) = (160, 160);
        let mut img = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let r2 = (x as f32 - 64.3).powi(2) + (y as f32 - 70.6).powi(2);
                img.data[y * w + x] = 0.8 - 0.6 * (-r2 / (2.0 * 16.0)).exp();
            }
        }
        let space = ScaleSpace::build(&img, 3, 1.6, 0);
        let found = find(&space, 0.04, 10.0);
        let best = found
            .iter()
            .max_by(|a, b| a.response.total_cmp(&b.response))
            .expect("the blob is found");
        let scale = (1 << best.octave) as f32;
        assert!(
            (best.x * scale - 64.3).abs() < 0.3 && (best.y * scale - 70.6).abs() < 0.3,
            "{best:?}"
        );
        // The scale-normalised DoG of a Gaussian blob peaks near σ = σ_b = 4 px.
        let sigma = 1.6 * 2f32.powf((best.layer as f32 + best.layer_offset) / 3.0) * scale;
        assert!((3.5..9.0).contains(&sigma), "σ = {sigma}");
    }

    #[test]
    fn the_prefilter_keeps_every_extremum_the_full_test_finds() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (w, h) = (70, 9);
        // Coarse values so that ties (equal neighbours) occur.
        let dogs: Vec<Plane> = (0..3)
            .map(|_| Plane {
                width: w,
                height: h,
                data: (0..w * h)
                    .map(|_| f32::from(rng.random_range(-8i8..=8)) / 100.0)
                    .collect(),
            })
            .collect();
        let t = 0.02;
        let (mut found, mut candidates) = (0, 0);
        for y in 1..h - 1 {
            let mut x = 1;
            while x + LANES < w {
                let mask = in_layer_candidates(&dogs[1].data, w, x, y, t);
                for i in 0..LANES {
                    let v = dogs[1].at(x + i, y);
                    let full = v.abs() > t && is_extremum(&dogs, 1, x + i, y, v);
                    let pre = mask >> i & 1 == 1;
                    assert!(
                        !full || pre,
                        "({}, {y}) is an extremum the prefilter dropped",
                        x + i
                    );
                    found += usize::from(full);
                    candidates += usize::from(pre);
                }
                x += LANES;
            }
        }
        // It must also filter: far fewer candidates than pixels.
        assert!(
            found > 0 && candidates < (w - 2) * (h - 2) / 3,
            "{found} {candidates}"
        );
    }

    #[test]
    fn a_straight_edge_gives_no_keypoint() {
        let (w, h) = (96, 96);
        let mut img = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                img.data[y * w + x] = if x < 48 { 0.2 } else { 0.8 };
            }
        }
        let space = ScaleSpace::build(&img, 3, 1.6, 0);
        assert!(find(&space, 0.04, 10.0).is_empty());
    }
}
