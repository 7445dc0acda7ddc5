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

use super::gradient::atan2_deg;
use super::scale_space::Plane;

pub const D: usize = 4;
pub const N: usize = 8;
pub const LEN: usize = D * D * N;
const SCALE_FACTOR: f32 = 3.0;
const CLIP: f32 = 0.2;
const ROW: usize = N + 2;
const PLANE: usize = (D + 2) * ROW;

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
    let (px, py) = (x.round() as isize, y.round() as isize);
    let (sin_o, cos_o) = orientation_deg.to_radians().sin_cos();
    let hist_width = SCALE_FACTOR * sigma;
    let half = (D as f32 + 1.0) * 0.5;
    // Bounding box of the rotated (d+1)-cell square: only it can contribute.
    let radius = (hist_width * half * (cos_o.abs() + sin_o.abs())).ceil() as isize;
    let (cos_t, sin_t) = (cos_o / hist_width, sin_o / hist_width);
    let exp_scale = -1.0 / (D as f32 * D as f32 * 0.5);
    let (w, h) = (g.width as isize, g.height as isize);
    let data = &g.data;
    for v in [
        &mut s.dx,
        &mut s.dy,
        &mut s.rbin,
        &mut s.cbin,
        &mut s.weight,
    ] {
        v.clear();
    }
    // The Gaussian weight exp(−(c² + r²)/(d²/2)) in rotated bin units is
    // separable in the unrotated offsets (rotation keeps lengths): one
    // table for both axes, no exp per sample.
    s.weight_table.clear();
    let unit = exp_scale / (hist_width * hist_width);
    s.weight_table
        .extend((-radius..=radius).map(|k| ((k * k) as f32 * unit).exp()));
    let limit = D as f32 / 2.0 + 0.5;
    // Pass 1: the samples inside the grid, with their bin coordinates. Per
    // row, the columns inside the rotated square form an interval: only it
    // (widened by a pixel, the exact test kept) is visited.
    for i in (-radius).max(1 - py)..=radius.min(h - 2 - py) {
        let r = py + i;
        let row = (r * w) as usize;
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
        let j0 = ((lo.floor() as isize) - 1).max(-radius).max(1 - px);
        let j1 = ((hi.ceil() as isize) + 1).min(radius).min(w - 2 - px);
        let wi = s.weight_table[(i + radius) as usize];
        for j in j0..=j1 {
            let jf = j as f32;
            let c_rot = jf * cos_t - if_ * sin_t;
            let r_rot = jf * sin_t + if_ * cos_t;
            let rbin = r_rot + D as f32 / 2.0 - 0.5;
            let cbin = c_rot + D as f32 / 2.0 - 0.5;
            if rbin <= -1.0 || rbin >= D as f32 || cbin <= -1.0 || cbin >= D as f32 {
                continue;
            }
            let k = row + (px + j) as usize;
            s.dx.push(data[k + 1] - data[k - 1]);
            s.dy.push(data[k - g.width] - data[k + g.width]);
            s.rbin.push(rbin);
            s.cbin.push(cbin);
            s.weight.push(wi * s.weight_table[(j + radius) as usize]);
        }
    }
    // Pass 2: gradients, one loop the compiler can vectorise.
    let n = s.dx.len();
    s.magnitude.resize(n, 0.0);
    s.orientation.resize(n, 0.0);
    gradients(&s.dx, &s.dy, &mut s.magnitude, &mut s.orientation);
    // Pass 3: trilinear distribution.
    let bins_per_deg = N as f32 / 360.0;
    let mut hist = [0.0f32; (D + 2) * (D + 2) * (N + 2)];
    for k in 0..n {
        let mag = s.magnitude[k] * s.weight[k];
        let obin = (s.orientation[k] - orientation_deg) * bins_per_deg;
        // floor by truncation: rbin, cbin > −1 and obin > −N here.
        let (rb, cb) = (s.rbin[k] + 1.0, s.cbin[k] + 1.0);
        let (r1, c1) = (rb as usize, cb as usize);
        let o_shift = (obin + N as f32) as usize;
        let (fr, fc, fo) = (
            rb - r1 as f32,
            cb - c1 as f32,
            obin + N as f32 - o_shift as f32,
        );
        let base = r1 * PLANE + c1 * ROW + o_shift % N;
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
        hist[base] += v_rc00 - v_rco001;
        hist[base + 1] += v_rco001;
        hist[base + ROW] += v_rc01 - v_rco011;
        hist[base + ROW + 1] += v_rco011;
        hist[base + PLANE] += v_rc10 - v_rco101;
        hist[base + PLANE + 1] += v_rco101;
        hist[base + PLANE + ROW] += v_rc11 - v_rco111;
        hist[base + PLANE + ROW + 1] += v_rco111;
    }
    finish(&mut hist)
}

/// Magnitudes and orientations of gradient samples.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+avx"))]
fn gradients(dx: &[f32], dy: &[f32], magnitude: &mut [f32], orientation: &mut [f32]) {
    let n = dx
        .len()
        .min(dy.len())
        .min(magnitude.len())
        .min(orientation.len());
    let (dx, dy, m, o) = (
        &dx[..n],
        &dy[..n],
        &mut magnitude[..n],
        &mut orientation[..n],
    );
    for k in 0..n {
        m[k] = (dx[k] * dx[k] + dy[k] * dy[k]).sqrt();
        o[k] = atan2_deg(dy[k], dx[k]);
    }
}

/// Wraps the orientation bins, normalises, clips at 0.2, normalises, to bytes.
fn finish(hist: &mut [f32; (D + 2) * (D + 2) * (N + 2)]) -> [u8; LEN] {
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
