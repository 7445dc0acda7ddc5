//! Keypoint orientation (Lowe 2004, §5): a 36-bin histogram of gradient
//! orientations within 3 × 1.5σ, weighted by magnitude and a Gaussian of
//! σ_w = 1.5σ, smoothed with [1 4 6 4 1]/16; every peak within 80 % of the
//! highest gives a keypoint, its angle interpolated by a parabola through
//! the peak and its neighbours (OpenCV's `calcOrientationHist`).

use super::gradient;
use super::scale_space::Plane;

pub const BINS: usize = 36;
const RADIUS_FACTOR: f32 = 3.0 * 1.5;
const SIGMA_FACTOR: f32 = 1.5;
const PEAK_RATIO: f32 = 0.8;

/// Reusable per-window buffers of [`orientations`].
#[derive(Default)]
pub struct Scratch {
    dx: Vec<f32>,
    dy: Vec<f32>,
    magnitude: Vec<f32>,
    orientation: Vec<f32>,
}

/// Orientations (degrees, [0, 360)) of a keypoint at `(x, y)` in a level's
/// pixels with scale `sigma` in the same pixels, with buffers kept between
/// keypoints. Each row of the window is one slice of the level: its
/// gradients are computed for the whole row in loops that vectorise, then
/// added to the histogram in the order of the per-pixel definition (so the
/// histogram is the same to the bit).
pub fn orientations(g: &Plane, x: f32, y: f32, sigma: f32, s: &mut Scratch) -> Vec<f32> {
    let (cx, cy) = (x.round() as isize, y.round() as isize);
    let radius = (RADIUS_FACTOR * sigma).round() as isize;
    let weight_scale = -1.0 / (2.0 * (SIGMA_FACTOR * sigma).powi(2));
    let mut hist = [0.0f32; BINS];
    let (w, h) = (g.width as isize, g.height as isize);
    // exp(−(dx² + dy²)/2σ_w²) = e(dx)·e(dy): one table, no exp per pixel.
    let table: Vec<f32> = (-radius..=radius)
        .map(|k| ((k * k) as f32 * weight_scale).exp())
        .collect();
    let (x0, x1) = ((-radius).max(1 - cx), radius.min(w - 2 - cx));
    if x1 >= x0 {
        let m = (x1 - x0 + 1) as usize;
        for v in [&mut s.dx, &mut s.dy, &mut s.magnitude, &mut s.orientation] {
            v.resize(m, 0.0);
        }
        let columns = &table[(x0 + radius) as usize..(x1 + radius) as usize + 1];
        for dy in -radius..=radius {
            let yy = cy + dy;
            if yy <= 0 || yy >= h - 1 {
                continue;
            }
            let wy = table[(dy + radius) as usize];
            let k0 = (yy * w + cx + x0) as usize;
            let gw = g.width;
            gradient::row_differences(
                &g.data[k0 - 1..k0 + m + 1],
                &g.data[k0 - gw..k0 - gw + m],
                &g.data[k0 + gw..k0 + gw + m],
                &mut s.dx,
                &mut s.dy,
            );
            gradient::magnitudes_and_orientations(
                &s.dx,
                &s.dy,
                &mut s.magnitude,
                &mut s.orientation,
            );
            for ((&mag, &ori), &wx) in s.magnitude.iter().zip(&s.orientation).zip(columns) {
                let weight = wy * wx;
                // ori ≥ 0: adding ½ and truncating rounds (no libm call).
                let bin = ((BINS as f32 / 360.0) * ori + 0.5) as usize % BINS;
                hist[bin] += weight * mag;
            }
        }
    }
    peaks(&hist)
}

/// The smoothed histogram's peaks within 80 % of the highest, interpolated.
fn peaks(hist: &[f32; BINS]) -> Vec<f32> {
    let smooth: Vec<f32> = (0..BINS)
        .map(|i| {
            let at = |k: isize| hist[(i as isize + k).rem_euclid(BINS as isize) as usize];
            (at(-2) + at(2)) * (1.0 / 16.0) + (at(-1) + at(1)) * (4.0 / 16.0) + at(0) * (6.0 / 16.0)
        })
        .collect();
    let max = smooth.iter().copied().fold(0.0f32, f32::max);
    if max <= 0.0 {
        return Vec::new();
    }
    let threshold = max * PEAK_RATIO;
    let mut out = Vec::new();
    for j in 0..BINS {
        let l = smooth[(j + BINS - 1) % BINS];
        let r = smooth[(j + 1) % BINS];
        let c = smooth[j];
        if c > l && c > r && c >= threshold {
            let mut bin = j as f32 + 0.5 * (l - r) / (l - 2.0 * c + r);
            if bin < 0.0 {
                bin += BINS as f32;
            } else if bin >= BINS as f32 {
                bin -= BINS as f32;
            }
            out.push(bin * (360.0 / BINS as f32));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ramp_points_along_its_gradient() {
        // Intensity rising along the direction 30° (y up): the gradient points there.
        let (w, h) = (64, 64);
        let mut img = Plane::new(w, h);
        let (c, s) = (30f32.to_radians().cos(), 30f32.to_radians().sin());
        for y in 0..h {
            for x in 0..w {
                img.data[y * w + x] = 0.01 * (c * x as f32 - s * y as f32);
            }
        }
        let o = orientations(&img, 32.0, 32.0, 3.0, &mut Scratch::default());
        assert_eq!(o.len(), 1, "{o:?}");
        assert!((o[0] - 30.0).abs() < 2.0, "{o:?}");
    }

    /// The histogram peaks by the per-pixel definition ([`gradient::at`]).
    fn by_definition(g: &Plane, x: f32, y: f32, sigma: f32) -> Vec<f32> {
        let (cx, cy) = (x.round() as isize, y.round() as isize);
        let radius = (RADIUS_FACTOR * sigma).round() as isize;
        let weight_scale = -1.0 / (2.0 * (SIGMA_FACTOR * sigma).powi(2));
        let table: Vec<f32> = (-radius..=radius)
            .map(|k| ((k * k) as f32 * weight_scale).exp())
            .collect();
        let mut hist = [0.0f32; BINS];
        let (w, h) = (g.width as isize, g.height as isize);
        for dy in -radius..=radius {
            let yy = cy + dy;
            if yy <= 0 || yy >= h - 1 {
                continue;
            }
            for dx in (-radius).max(1 - cx)..=radius.min(w - 2 - cx) {
                let (mag, ori) = gradient::at(g, (cx + dx) as usize, yy as usize);
                let weight = table[(dy + radius) as usize] * table[(dx + radius) as usize];
                hist[((BINS as f32 / 360.0) * ori + 0.5) as usize % BINS] += weight * mag;
            }
        }
        peaks(&hist)
    }

    #[test]
    fn the_row_wise_histogram_gives_the_peaks_of_the_definition() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (w, h) = (83, 61);
        let g = Plane {
            width: w,
            height: h,
            data: (0..w * h).map(|_| rng.random::<f32>()).collect(),
        };
        let mut scratch = Scratch::default();
        for _ in 0..300 {
            let (x, y) = (
                rng.random_range(0.0..w as f32),
                rng.random_range(0.0..h as f32),
            );
            let sigma = rng.random_range(1.0..6.0);
            assert_eq!(
                orientations(&g, x, y, sigma, &mut scratch),
                by_definition(&g, x, y, sigma)
            );
        }
    }
}
