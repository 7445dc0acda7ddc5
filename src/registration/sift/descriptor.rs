//! The 128-number keypoint descriptor (Lowe 2004, §6): gradients in a
//! 4 × 4 grid of cells of 3σ around the keypoint, rotated to its
//! orientation, each cell an 8-bin orientation histogram; every sample is
//! weighted by its magnitude and a Gaussian of half the window and shared
//! among the 2 × 2 × 2 nearest bins (trilinear interpolation). The vector is
//! normalised, clipped at 0.2, normalised again and stored as bytes (× 512,
//! as OpenCV), so that distances compare with OpenCV's.
//!
//! As OpenCV does, the window is processed in three passes: gather the
//! samples inside the rotated grid, compute their gradients in one
//! vectorisable loop, then distribute them into the histogram.

use super::gradient::{magnitudes_and_orientations, row_differences};
use super::scale_space::Plane;

pub const D: usize = 4;
pub const N: usize = 8;
pub const LEN: usize = D * D * N;
const SCALE_FACTOR: f32 = 3.0;
const CLIP: f32 = 0.2;
const ROW: usize = N + 2;
const PLANE: usize = (D + 2) * ROW;
/// The histogram, with a bin of margin on each side of every axis.
const HIST: usize = (D + 2) * PLANE;
/// The largest lowest-bin index a sample can have.
const MAX_BASE: usize = HIST - 1 - (PLANE + ROW + 1);

/// Reusable per-window buffers.
#[derive(Default)]
pub struct Scratch {
    dx: Vec<f32>,
    dy: Vec<f32>,
    rbin: Vec<f32>,
    cbin: Vec<f32>,
    weight: Vec<f32>,
    weight_table: Vec<f32>,
    magnitude: Vec<f32>,
    orientation: Vec<f32>,
    base: Vec<u32>,
    shares: [Vec<f32>; 8],
}

/// The descriptor of a keypoint at `(x, y)` (level pixels) with scale
/// `sigma` and orientation `orientation_deg` (gradient frame, y up).
pub fn describe(
    g: &Plane,
    x: f32,
    y: f32,
    sigma: f32,
    orientation_deg: f32,
    s: &mut Scratch,
) -> [u8; LEN] {
    gather(g, x, y, sigma, orientation_deg, s);
    distribute(orientation_deg, s)
}

/// The window of a keypoint: its pixel, the half-side of the bounding box
/// of the rotated (d+1)-cell square (only it can contribute), and the
/// rotation scaled to cells.
struct Window {
    px: isize,
    py: isize,
    radius: isize,
    cos_t: f32,
    sin_t: f32,
    hist_width: f32,
}

impl Window {
    fn new(x: f32, y: f32, sigma: f32, orientation_deg: f32) -> Self {
        let (sin_o, cos_o) = orientation_deg.to_radians().sin_cos();
        let hist_width = SCALE_FACTOR * sigma;
        let half = (D as f32 + 1.0) * 0.5;
        Self {
            px: x.round() as isize,
            py: y.round() as isize,
            radius: (hist_width * half * (cos_o.abs() + sin_o.abs())).ceil() as isize,
            cos_t: cos_o / hist_width,
            sin_t: sin_o / hist_width,
            hist_width,
        }
    }

    /// Whether the sample at offset (i, j) falls in the grid (its bins
    /// overlap the histogram).
    #[inline(always)]
    fn inside(&self, i: f32, j: f32) -> bool {
        let (rbin, cbin) = bins(i, j, self.cos_t, self.sin_t);
        !(rbin <= -1.0 || rbin >= D as f32 || cbin <= -1.0 || cbin >= D as f32)
    }

    /// The Gaussian weight exp(−(c² + r²)/(d²/2)) in rotated bin units is
    /// separable in the unrotated offsets (rotation keeps lengths): one
    /// table for both axes, indexed by offset + radius, no exp per sample.
    fn weight_table(&self, table: &mut Vec<f32>) {
        let exp_scale = -1.0 / (D as f32 * D as f32 * 0.5);
        let unit = exp_scale / (self.hist_width * self.hist_width);
        table.clear();
        table.extend((-self.radius..=self.radius).map(|k| ((k * k) as f32 * unit).exp()));
    }
}

impl Scratch {
    /// Empties the sample arrays and fills the weight table for `win`.
    fn begin(&mut self, win: &Window) {
        for v in [
            &mut self.dx,
            &mut self.dy,
            &mut self.rbin,
            &mut self.cbin,
            &mut self.weight,
        ] {
            v.clear();
        }
        win.weight_table(&mut self.weight_table);
    }
}

/// Pass 1: the samples of the window inside the grid, with their gradient
/// components, bin coordinates and weights, into `s`.
fn gather(g: &Plane, x: f32, y: f32, sigma: f32, orientation_deg: f32, s: &mut Scratch) {
    let win = Window::new(x, y, sigma, orientation_deg);
    let Window {
        px,
        py,
        radius,
        cos_t,
        sin_t,
        ..
    } = win;
    let (w, h) = (g.width as isize, g.height as isize);
    let data = &g.data;
    s.begin(&win);
    let limit = D as f32 / 2.0 + 0.5;
    // Pass 1: the samples inside the grid, with their bin coordinates. The
    // bin coordinates are monotonic in j along a row, so the columns inside
    // the rotated square form an interval: bracketed from the square's
    // edges (widened by a pixel), its ends found by the exact test, and its
    // samples then written as whole slices (no per-sample test or push).
    for i in (-radius).max(1 - py)..=radius.min(h - 2 - py) {
        let r = py + i;
        let if_ = i as f32;
        let (mut lo, mut hi) = (-radius as f32, radius as f32);
        // |j·sin_t + i·cos_t| < limit and |j·cos_t − i·sin_t| < limit.
        for (a, b) in [(sin_t, if_ * cos_t), (cos_t, -if_ * sin_t)] {
            if a.abs() > 1e-6 {
                let (e0, e1) = ((-limit - b) / a, (limit - b) / a);
                lo = lo.max(e0.min(e1));
                hi = hi.min(e0.max(e1));
            } else if b.abs() >= limit {
                hi = lo - 1.0;
            }
        }
        if hi < lo {
            continue;
        }
        let mut j0 = ((lo.floor() as isize) - 1).max(-radius).max(1 - px);
        let mut j1 = ((hi.ceil() as isize) + 1).min(radius).min(w - 2 - px);
        while j0 <= j1 && !win.inside(if_, j0 as f32) {
            j0 += 1;
        }
        while j1 >= j0 && !win.inside(if_, j1 as f32) {
            j1 -= 1;
        }
        if j1 < j0 {
            continue;
        }
        let (start, m) = (s.dx.len(), (j1 - j0 + 1) as usize);
        for v in [
            &mut s.dx,
            &mut s.dy,
            &mut s.rbin,
            &mut s.cbin,
            &mut s.weight,
        ] {
            v.resize(start + m, 0.0);
        }
        let k0 = (r * w + px + j0) as usize;
        let wi = s.weight_table[(i + radius) as usize];
        row_samples(
            RowSamples {
                here: &data[k0 - 1..k0 + m + 1],
                above: &data[k0 - g.width..k0 - g.width + m],
                below: &data[k0 + g.width..k0 + g.width + m],
                weights: &s.weight_table[(j0 + radius) as usize..(j1 + radius) as usize + 1],
                row_weight: wi,
                i: if_,
                j0,
                cos_t,
                sin_t,
            },
            &mut s.dx[start..],
            &mut s.dy[start..],
            &mut s.rbin[start..],
            &mut s.cbin[start..],
            &mut s.weight[start..],
        );
    }
}

/// Passes 2 and 3: gradients of the gathered samples, their trilinear
/// distribution into the histogram, and the finished vector.
fn distribute(orientation_deg: f32, s: &mut Scratch) -> [u8; LEN] {
    // Pass 2: gradients, one loop the compiler can vectorise.
    let n = s.dx.len();
    s.magnitude.resize(n, 0.0);
    s.orientation.resize(n, 0.0);
    magnitudes_and_orientations(&s.dx, &s.dy, &mut s.magnitude, &mut s.orientation);
    // Pass 3: trilinear distribution, its arithmetic in one vectorisable
    // loop, then the scatter into the histogram.
    s.base.resize(n, 0);
    for v in &mut s.shares {
        v.resize(n, 0.0);
    }
    shares(
        SampleBins {
            magnitude: &s.magnitude,
            weight: &s.weight,
            orientation: &s.orientation,
            rbin: &s.rbin,
            cbin: &s.cbin,
            orientation_deg,
        },
        &mut s.base,
        &mut s.shares,
    );
    let mut hist = [0.0f32; HIST];
    let [v0, v1, v2, v3, v4, v5, v6, v7] = &s.shares;
    let (v0, v1, v2, v3) = (&v0[..n], &v1[..n], &v2[..n], &v3[..n]);
    let (v4, v5, v6, v7) = (&v4[..n], &v5[..n], &v6[..n], &v7[..n]);
    for (k, &base) in s.base[..n].iter().enumerate() {
        // Always so (rbin, cbin < D); the clamp lets the compiler drop the bounds checks.
        let base = (base as usize).min(MAX_BASE);
        hist[base] += v0[k];
        hist[base + 1] += v1[k];
        hist[base + ROW] += v2[k];
        hist[base + ROW + 1] += v3[k];
        hist[base + PLANE] += v4[k];
        hist[base + PLANE + 1] += v5[k];
        hist[base + PLANE + ROW] += v6[k];
        hist[base + PLANE + ROW + 1] += v7[k];
    }
    finish(&mut hist)
}

/// A window's samples, for [`shares`].
struct SampleBins<'a> {
    magnitude: &'a [f32],
    weight: &'a [f32],
    orientation: &'a [f32],
    rbin: &'a [f32],
    cbin: &'a [f32],
    orientation_deg: f32,
}

/// For each sample, the histogram index of its lowest bin and its weighted
/// magnitude shared among the 2 × 2 × 2 bins from there (row, column,
/// orientation; each split by the fractional bin coordinate), in the order
/// the scatter adds them: `out[b][k]` is sample k's share of bin b.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+avx"))]
fn shares(samples: SampleBins, base: &mut [u32], out: &mut [Vec<f32>; 8]) {
    let n = base.len().min(samples.magnitude.len());
    let (magnitude, weight, orientation, rbin, cbin) = (
        &samples.magnitude[..n],
        &samples.weight[..n],
        &samples.orientation[..n],
        &samples.rbin[..n],
        &samples.cbin[..n],
    );
    let base = &mut base[..n];
    let [o0, o1, o2, o3, o4, o5, o6, o7] = out;
    let (o0, o1, o2, o3) = (&mut o0[..n], &mut o1[..n], &mut o2[..n], &mut o3[..n]);
    let (o4, o5, o6, o7) = (&mut o4[..n], &mut o5[..n], &mut o6[..n], &mut o7[..n]);
    let bins_per_deg = N as f32 / 360.0;
    // An integer-valued f32 in [0, 2²³) plus 2²³ has the integer in its
    // mantissa: a conversion that vectorises (f32 → int casts saturate, and
    // do not).
    const MAGIC: f32 = 8_388_608.0;
    for k in 0..n {
        let mag = magnitude[k] * weight[k];
        let obin = (orientation[k] - samples.orientation_deg) * bins_per_deg;
        // rbin, cbin > −1 and obin > −N here.
        let (rb, cb, ob) = (rbin[k] + 1.0, cbin[k] + 1.0, obin + N as f32);
        let (r1, c1, o1_) = (rb.floor(), cb.floor(), ob.floor());
        let (fr, fc, fo) = (rb - r1, cb - c1, ob - o1_);
        let o_wrapped = if o1_ >= N as f32 { o1_ - N as f32 } else { o1_ };
        let b = r1 * PLANE as f32 + c1 * ROW as f32 + o_wrapped;
        base[k] = (b + MAGIC).to_bits() - MAGIC.to_bits();
        let v_r1 = mag * fr;
        let v_r0 = mag - v_r1;
        let v_rc11 = v_r1 * fc;
        let v_rc10 = v_r1 - v_rc11;
        let v_rc01 = v_r0 * fc;
        let v_rc00 = v_r0 - v_rc01;
        let v_rco111 = v_rc11 * fo;
        let v_rco101 = v_rc10 * fo;
        let v_rco011 = v_rc01 * fo;
        let v_rco001 = v_rc00 * fo;
        o0[k] = v_rc00 - v_rco001;
        o1[k] = v_rco001;
        o2[k] = v_rc01 - v_rco011;
        o3[k] = v_rco011;
        o4[k] = v_rc10 - v_rco101;
        o5[k] = v_rco101;
        o6[k] = v_rc11 - v_rco111;
        o7[k] = v_rco111;
    }
}

/// Row and column bin coordinates of the sample at offset (i, j) from the
/// keypoint: the offset rotated to the keypoint's orientation, in cells,
/// with cell 0 starting at the grid's corner.
#[inline(always)]
fn bins(i: f32, j: f32, cos_t: f32, sin_t: f32) -> (f32, f32) {
    let c_rot = j * cos_t - i * sin_t;
    let r_rot = j * sin_t + i * cos_t;
    (r_rot + D as f32 / 2.0 - 0.5, c_rot + D as f32 / 2.0 - 0.5)
}

/// One row of a descriptor window: the level's pixels around it and the
/// Gaussian weights of its columns.
struct RowSamples<'a> {
    /// The row from one pixel before the first sample to one after the last.
    here: &'a [f32],
    above: &'a [f32],
    below: &'a [f32],
    weights: &'a [f32],
    row_weight: f32,
    i: f32,
    j0: isize,
    cos_t: f32,
    sin_t: f32,
}

/// Gradient components, bin coordinates and weights of a row's samples.
fn row_samples(
    row: RowSamples,
    dx: &mut [f32],
    dy: &mut [f32],
    rbin: &mut [f32],
    cbin: &mut [f32],
    weight: &mut [f32],
) {
    let m = row.weights.len();
    row_differences(row.here, row.above, row.below, &mut dx[..m], &mut dy[..m]);
    row_bins(&row, &mut rbin[..m], &mut cbin[..m], &mut weight[..m]);
}

/// Bin coordinates and weights of a row's samples.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+avx"))]
fn row_bins(row: &RowSamples, rbin: &mut [f32], cbin: &mut [f32], weight: &mut [f32]) {
    let m = row.weights.len();
    let (rbin, cbin, weight) = (&mut rbin[..m], &mut cbin[..m], &mut weight[..m]);
    for k in 0..m {
        let (r, c) = bins(row.i, (row.j0 + k as isize) as f32, row.cos_t, row.sin_t);
        rbin[k] = r;
        cbin[k] = c;
        weight[k] = row.row_weight * row.weights[k];
    }
}

/// Wraps the orientation bins, normalises, clips at 0.2, normalises, to bytes.
fn finish(hist: &mut [f32; HIST]) -> [u8; LEN] {
    let mut v = [0.0f32; LEN];
    for i in 0..D {
        for j in 0..D {
            let idx = (i + 1) * PLANE + (j + 1) * ROW;
            hist[idx] += hist[idx + N];
            hist[idx + 1] += hist[idx + N + 1];
            v[(i * D + j) * N..(i * D + j + 1) * N].copy_from_slice(&hist[idx..idx + N]);
        }
    }
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let clip = norm * CLIP;
    for x in &mut v {
        *x = x.min(clip);
    }
    let norm = v
        .iter()
        .map(|x| x * x)
        .sum::<f32>()
        .sqrt()
        .max(f32::EPSILON);
    let scale = 512.0 / norm;
    let mut out = [0u8; LEN];
    for (o, x) in out.iter_mut().zip(v) {
        *o = (x * scale).round().clamp(0.0, 255.0) as u8;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Pass 1 by its definition: every pixel of the bounding box that is
    /// interior to the level, kept when the exact test says it is inside.
    fn gather_by_definition(g: &Plane, win: &Window, s: &mut Scratch) {
        s.begin(win);
        let (w, h) = (g.width as isize, g.height as isize);
        for i in -win.radius..=win.radius {
            for j in -win.radius..=win.radius {
                let (x, y) = (win.px + j, win.py + i);
                if x < 1 || y < 1 || x > w - 2 || y > h - 2 || !win.inside(i as f32, j as f32) {
                    continue;
                }
                let (rbin, cbin) = bins(i as f32, j as f32, win.cos_t, win.sin_t);
                let k = (y * w + x) as usize;
                s.dx.push(g.data[k + 1] - g.data[k - 1]);
                s.dy.push(g.data[k - g.width] - g.data[k + g.width]);
                s.rbin.push(rbin);
                s.cbin.push(cbin);
                s.weight.push(
                    s.weight_table[(i + win.radius) as usize]
                        * s.weight_table[(j + win.radius) as usize],
                );
            }
        }
    }

    #[test]
    fn the_row_intervals_gather_exactly_the_samples_of_the_definition() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (w, h) = (97, 71);
        let g = Plane {
            width: w,
            height: h,
            data: (0..w * h).map(|_| rng.random::<f32>()).collect(),
        };
        let (mut fast, mut slow) = (Scratch::default(), Scratch::default());
        let mut samples = 0;
        for n in 0..400 {
            // Keypoints anywhere, windows often cut by the border; the
            // axis-aligned orientations (where a rotation term vanishes) included.
            let (x, y) = (
                rng.random_range(0.0..w as f32),
                rng.random_range(0.0..h as f32),
            );
            let sigma = rng.random_range(1.0..5.0);
            let orientation = if n % 10 == 0 {
                (n / 10 % 4) as f32 * 90.0
            } else {
                rng.random_range(0.0..360.0)
            };
            gather(&g, x, y, sigma, orientation, &mut fast);
            gather_by_definition(&g, &Window::new(x, y, sigma, orientation), &mut slow);
            assert_eq!(fast.dx, slow.dx, "keypoint {n}");
            assert_eq!(fast.dy, slow.dy);
            assert_eq!(fast.rbin, slow.rbin);
            assert_eq!(fast.cbin, slow.cbin);
            assert_eq!(fast.weight, slow.weight);
            samples += fast.dx.len();
        }
        assert!(samples > 400 * 100, "{samples} samples");
    }
}
