//! The Gaussian scale space and its differences (Lowe 2004, §3): octaves of
//! `s + 3` Gaussian images, each blurred by a factor k = 2^(1/s) from the
//! previous, and the `s + 2` difference-of-Gaussian images between them.
//! Blurs are separable, in f32, with OpenCV's kernel size (radius 4σ) and
//! border rule (reflect-101), written so that the compiler vectorises them.

use multiversion::multiversion;

/// A single-channel f32 image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Plane {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// Makes this plane `width` × `height`, keeping its memory (the
    /// contents are then to be overwritten).
    pub fn reshape(&mut self, width: usize, height: usize) {
        self.width = width;
        self.height = height;
        self.data.resize(width * height, 0.0);
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    #[inline]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.width..(y + 1) * self.width]
    }

    /// Grey levels in [0, 1] from 8-bit RGB (ITU-R 601 luma, as OpenCV).
    pub fn from_rgb(width: usize, height: usize, rgb: &[u8]) -> Self {
        let data = rgb
            .chunks_exact(3)
            .map(|p| {
                (0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
                    * (1.0 / 255.0)
            })
            .collect();
        Self {
            width,
            height,
            data,
        }
    }

    /// Twice the size into `out`, bilinear (Lowe's doubled first octave), with pixel
    /// centres aligned (OpenCV's `INTER_LINEAR_EXACT`, edges replicated):
    /// output pixel 2x samples the input at x − ¼ and 2x + 1 at x + ¼, so
    /// the weights are ¼ and ¾ in each direction.
    pub fn upsample_into(&self, out: &mut Plane) {
        let (w, h) = (self.width, self.height);
        let (ow, oh) = (w * 2, h * 2);
        out.reshape(ow, oh);
        if w == 0 || h == 0 {
            return;
        }
        // Rows doubled horizontally.
        let wide: Vec<Vec<f32>> = (0..h)
            .map(|y| {
                let r = self.row(y);
                let mut o = vec![0.0f32; ow];
                for x in 0..w {
                    let left = r[x.saturating_sub(1)];
                    let right = r[(x + 1).min(w - 1)];
                    o[2 * x] = 0.25 * left + 0.75 * r[x];
                    o[2 * x + 1] = 0.75 * r[x] + 0.25 * right;
                }
                o
            })
            .collect();
        for y in 0..h {
            let (above, here, below) = (
                &wide[y.saturating_sub(1)],
                &wide[y],
                &wide[(y + 1).min(h - 1)],
            );
            let (top, bottom) = out.data[2 * y * ow..(2 * y + 2) * ow].split_at_mut(ow);
            blend_rows(top, above, here);
            blend_rows(bottom, below, here);
        }
    }

    /// Half the size, each pixel the mean of a 2 × 2 block (a first octave
    /// at +1), into an existing plane. Output pixel x covers input pixels
    /// 2x and 2x + 1: its centre is at 2x + ½ of the input.
    pub fn box_halve_into(&self, out: &mut Plane) {
        let (w, h) = (self.width / 2, self.height / 2);
        out.reshape(w, h);
        for y in 0..h {
            let (top, bottom) = (self.row(2 * y), self.row(2 * y + 1));
            for (x, d) in out.data[y * w..(y + 1) * w].iter_mut().enumerate() {
                *d = 0.25 * ((top[2 * x] + top[2 * x + 1]) + (bottom[2 * x] + bottom[2 * x + 1]));
            }
        }
    }

    /// Every second pixel (the next octave's base), into an existing plane.
    pub fn halve_into(&self, out: &mut Plane) {
        let (w, h) = (self.width / 2, self.height / 2);
        out.reshape(w, h);
        for y in 0..h {
            let src = self.row(2 * y);
            for (x, d) in out.data[y * w..(y + 1) * w].iter_mut().enumerate() {
                *d = src[2 * x];
            }
        }
    }
}

/// The 1D Gaussian kernel of OpenCV's `getGaussianKernel` for f32 images:
/// size `round(8σ + 1) | 1`, normalised.
pub fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let size = (((sigma * 8.0 + 1.0).round() as usize) | 1).max(3);
    let r = (size / 2) as isize;
    let scale = -0.5 / (sigma * sigma);
    let raw: Vec<f64> = (-r..=r).map(|i| ((i * i) as f64 * scale).exp()).collect();
    let sum: f64 = raw.iter().sum();
    raw.into_iter().map(|v| (v / sum) as f32).collect()
}

/// Index into [0, n) with OpenCV's reflect-101 border (… 2 1 | 0 1 2 … n−1 | n−2 …).
#[inline]
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let mut i = i;
    loop {
        if i < 0 {
            i = -i;
        } else if i >= n {
            i = 2 * n - 2 - i;
        } else {
            return i as usize;
        }
    }
}

/// Separable Gaussian blur of `src` into `dst` (same size). The kernel is
/// symmetric, so each pass adds the two samples a tap weighs alike before
/// multiplying; both passes run over whole rows so that they vectorise.
pub fn blur(src: &Plane, sigma: f64, dst: &mut Plane) {
    blur_and_difference(src, sigma, dst, None, 1);
}

/// [`blur`], also writing `dst − src` into `dog` row by row while both rows
/// are in cache (the difference of Gaussians costs no extra pass over
/// memory), on up to `threads` threads (rows are independent).
pub fn blur_and_difference(
    src: &Plane,
    sigma: f64,
    dst: &mut Plane,
    mut dog: Option<&mut Plane>,
    threads: usize,
) {
    let kernel = gaussian_kernel(sigma);
    let (w, h) = (src.width, src.height);
    for p in std::iter::once(&mut *dst).chain(dog.as_deref_mut()) {
        p.reshape(w, h);
    }
    if w == 0 || h == 0 {
        return;
    }
    // Small images are not worth a thread.
    let threads = if w * h >= 128 * 1024 {
        threads.clamp(1, 8)
    } else {
        1
    };
    let rows_per = h.div_ceil(threads);
    let dst_chunks = dst.data.chunks_mut(rows_per * w);
    match dog {
        Some(dog) if threads > 1 => std::thread::scope(|s| {
            for (i, (d, g)) in dst_chunks
                .zip(dog.data.chunks_mut(rows_per * w))
                .enumerate()
            {
                let kernel = &kernel;
                s.spawn(move || blur_rows(src, kernel, i * rows_per, d, Some(g)));
            }
        }),
        Some(dog) => blur_rows(src, &kernel, 0, &mut dst.data, Some(&mut dog.data)),
        None if threads > 1 => std::thread::scope(|s| {
            for (i, d) in dst_chunks.enumerate() {
                let kernel = &kernel;
                s.spawn(move || blur_rows(src, kernel, i * rows_per, d, None));
            }
        }),
        None => blur_rows(src, &kernel, 0, &mut dst.data, None),
    }
}

/// Blurs the rows of `src` starting at `y0` into `out` (whole rows).
fn blur_rows(src: &Plane, kernel: &[f32], y0: usize, out: &mut [f32], mut dog: Option<&mut [f32]>) {
    let r = kernel.len() / 2;
    let (k0, side) = (kernel[r], &kernel[r + 1..]);
    let (w, h) = (src.width, src.height);
    let mut padded = vec![0.0f32; w + 2 * r];
    let mut column = vec![0.0f32; w];
    let horizontal: Vec<(usize, usize)> = (1..=r).map(|d| (r - d, r + d)).collect();
    let mut vertical = Vec::with_capacity(r);
    for (dy, row_out) in out.chunks_mut(w).enumerate() {
        let y = y0 + dy;
        // Vertical pass for this row into `column`: the taps are whole rows of `src`.
        vertical.clear();
        vertical.extend((1..=r).map(|d| {
            (
                reflect(y as isize - d as isize, h) * w,
                reflect((y + d) as isize, h) * w,
            )
        }));
        symmetric_filter(&mut column, &src.data, y * w, &vertical, k0, side);
        // Horizontal pass: pad by reflection, then the taps are shifts of the padded row.
        padded[r..r + w].copy_from_slice(&column);
        for i in 0..r {
            padded[r - 1 - i] = column[reflect(-(i as isize) - 1, w)];
            padded[r + w + i] = column[reflect((w + i) as isize, w)];
        }
        symmetric_filter(row_out, &padded, r, &horizontal, k0, side);
        if let Some(dog) = dog.as_deref_mut() {
            difference(&mut dog[dy * w..(dy + 1) * w], src.row(y), row_out);
        }
    }
}

/// `out[x] = k0·data[centre + x] + Σⱼ kⱼ·(data[aⱼ + x] + data[bⱼ + x])` for a
/// symmetric kernel, taps `(aⱼ, bⱼ)` given as offsets into `data`. Blocks of
/// 32 outputs (four independent AVX accumulators) stay in registers while all taps are added (one store per
/// output instead of one per tap); the block loop vectorises, 8 wide where
/// the CPU has AVX (chosen at run time; the same arithmetic either way, so
/// the same results).
#[multiversion(targets("x86_64+avx2", "x86_64+avx"))]
fn symmetric_filter(
    out: &mut [f32],
    data: &[f32],
    centre: usize,
    taps: &[(usize, usize)],
    k0: f32,
    k: &[f32],
) {
    const L: usize = 32;
    let n = out.len();
    let mut x = 0;
    while x + L <= n {
        let mut acc = [0.0f32; L];
        let c = &data[centre + x..centre + x + L];
        for i in 0..L {
            acc[i] = k0 * c[i];
        }
        for (&(a, b), &kv) in taps.iter().zip(k) {
            let (a, b) = (&data[a + x..a + x + L], &data[b + x..b + x + L]);
            for i in 0..L {
                acc[i] += kv * (a[i] + b[i]);
            }
        }
        out[x..x + L].copy_from_slice(&acc);
        x += L;
    }
    for x in x..n {
        let mut acc = k0 * data[centre + x];
        for (&(a, b), &kv) in taps.iter().zip(k) {
            acc += kv * (data[a + x] + data[b + x]);
        }
        out[x] = acc;
    }
}

/// `out[x] = ¼·far[x] + ¾·near[x]`.
#[inline(never)]
fn blend_rows(out: &mut [f32], far: &[f32], near: &[f32]) {
    let n = out.len().min(far.len()).min(near.len());
    let (out, far, near) = (&mut out[..n], &far[..n], &near[..n]);
    for x in 0..n {
        out[x] = 0.25 * far[x] + 0.75 * near[x];
    }
}

/// `out[x] = b[x] − a[x]`.
#[multiversion(targets("x86_64+avx2", "x86_64+avx"))]
fn difference(out: &mut [f32], a: &[f32], b: &[f32]) {
    let n = out.len().min(a.len()).min(b.len());
    let (out, a, b) = (&mut out[..n], &a[..n], &b[..n]);
    for x in 0..n {
        out[x] = b[x] - a[x];
    }
}

/// One octave: `s + 3` Gaussian images and `s + 2` differences.
#[derive(Debug, Clone)]
pub struct Octave {
    pub gaussians: Vec<Plane>,
    pub dogs: Vec<Plane>,
}

/// The whole pyramid.
#[derive(Debug, Clone)]
pub struct ScaleSpace {
    pub octaves: Vec<Octave>,
    /// Where octave 0 sits in Lowe's numbering: −1 the input doubled, 0 the
    /// input, +1 the input halved (see [`ScaleSpace::to_input`]).
    pub first_octave: i32,
    pub layers: usize,
    pub sigma: f64,
    /// Threads the blurs may use.
    pub threads: usize,
}

impl ScaleSpace {
    /// Input pixels per pixel of octave 0: 2^first_octave.
    pub fn input_scale(&self) -> f32 {
        2f32.powi(self.first_octave)
    }

    /// Input-image position of octave 0's pixel (x, y): the pixel centres
    /// of a resampling by s = 2^first_octave sit at s·x + (s − 1)/2.
    pub fn to_input(&self, x: f32, y: f32) -> (f32, f32) {
        let s = self.input_scale();
        let offset = (s - 1.0) / 2.0;
        (s * x + offset, s * y + offset)
    }

    /// Builds the pyramid of a grey image (values in [0, 1]); the input is
    /// assumed blurred by σ = 0.5 already (the camera), as in Lowe.
    pub fn build(image: &Plane, layers: usize, sigma: f64, first_octave: i32) -> Self {
        let mut space = Self {
            octaves: Vec::new(),
            first_octave,
            layers,
            sigma,
            threads: 1,
        };
        space.rebuild(image, &mut Plane::new(0, 0));
        space
    }

    /// Rebuilds the pyramid for a new image of the same kind, reusing this
    /// pyramid's memory (a frame's pyramid is tens of megabytes: allocating
    /// it afresh costs more page faults than the blurs cost arithmetic).
    /// `scratch` holds the doubled or halved image between calls.
    pub fn rebuild(&mut self, image: &Plane, scratch: &mut Plane) {
        const INITIAL_SIGMA: f64 = 0.5;
        let (layers, sigma, threads) = (self.layers, self.sigma, self.threads);
        // The blur already in octave 0's base, in its own pixels.
        let initial = match self.first_octave {
            -1 => {
                image.upsample_into(scratch);
                2.0 * INITIAL_SIGMA
            }
            1 => {
                // The 2 × 2 mean adds a blur of σ = ½ input pixel (a
                // two-tap box has variance ¼) to the camera's ½: together
                // √½ input pixels, half that in the halved image's.
                image.box_halve_into(scratch);
                (2.0 * INITIAL_SIGMA * INITIAL_SIGMA).sqrt() / 2.0
            }
            _ => INITIAL_SIGMA,
        };
        let source = if self.first_octave == 0 {
            image
        } else {
            &*scratch
        };
        let min_side = source.width.min(source.height) as f64;
        let n_octaves = ((min_side.log2().round() as i64) - 2).max(1) as usize;
        // Incremental blurs: level i has total σ·k^i within its octave.
        let k = 2f64.powf(1.0 / layers as f64);
        let increments: Vec<f64> = (1..layers + 3)
            .map(|i| {
                let previous = sigma * k.powi(i as i32 - 1);
                let total = previous * k;
                (total * total - previous * previous).sqrt()
            })
            .collect();
        self.octaves.resize_with(n_octaves, || Octave {
            gaussians: (0..layers + 3).map(|_| Plane::new(0, 0)).collect(),
            dogs: (0..layers + 2).map(|_| Plane::new(0, 0)).collect(),
        });
        let mut built = 0;
        for o in 0..n_octaves {
            let (done, rest) = self.octaves.split_at_mut(o);
            let octave = &mut rest[0];
            if o == 0 {
                let diff = (sigma * sigma - initial * initial).max(0.01).sqrt();
                blur_and_difference(source, diff, &mut octave.gaussians[0], None, threads);
            } else {
                let previous = &done[o - 1].gaussians[layers];
                if previous.width < 8 || previous.height < 8 {
                    break;
                }
                previous.halve_into(&mut octave.gaussians[0]);
            }
            for (i, inc) in increments.iter().enumerate() {
                let (lower, upper) = octave.gaussians.split_at_mut(i + 1);
                blur_and_difference(
                    &lower[i],
                    *inc,
                    &mut upper[0],
                    Some(&mut octave.dogs[i]),
                    threads,
                );
            }
            built += 1;
        }
        self.octaves.truncate(built);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_matches_opencv_size_and_sums_to_one() {
        let k = gaussian_kernel(1.6);
        assert_eq!(k.len(), 15); // round(8·1.6 + 1) = 14 → 15
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(k[7] > k[6] && (k[6] - k[8]).abs() < 1e-9);
    }

    #[test]
    fn blur_keeps_a_constant_and_spreads_an_impulse_like_a_gaussian() {
        let mut img = Plane::new(41, 41);
        img.data.fill(0.5);
        let mut out = Plane::new(0, 0);
        blur(&img, 2.0, &mut out);
        assert!(out.data.iter().all(|v| (v - 0.5).abs() < 1e-5));
        let mut imp = Plane::new(41, 41);
        imp.data[20 * 41 + 20] = 1.0;
        blur(&imp, 2.0, &mut out);
        // Second moment of the blurred impulse along x = σ².
        let mut m2 = 0.0;
        for x in 0..41 {
            let col: f32 = (0..41).map(|y| out.at(x, y)).sum();
            m2 += f64::from(col) * ((x as f64) - 20.0).powi(2);
        }
        assert!((m2 - 4.0).abs() < 0.01, "variance {m2}");
    }

    #[test]
    fn pyramid_has_the_expected_shape() {
        let img = Plane::new(640, 480);
        let s = ScaleSpace::build(&img, 3, 1.6, 0);
        // round(log2(480)) − 2 = 7 octaves.
        assert_eq!(s.octaves.len(), 7);
        assert_eq!(s.octaves[0].gaussians.len(), 6);
        assert_eq!(s.octaves[0].dogs.len(), 5);
        assert_eq!(
            (
                s.octaves[1].gaussians[0].width,
                s.octaves[1].gaussians[0].height
            ),
            (320, 240)
        );
        let up = ScaleSpace::build(&img, 3, 1.6, -1);
        assert_eq!(up.octaves[0].gaussians[0].width, 1280);
        let down = ScaleSpace::build(&img, 3, 1.6, 1);
        assert_eq!(down.octaves.len(), 6);
        assert_eq!(down.octaves[0].gaussians[0].width, 320);
    }
}
