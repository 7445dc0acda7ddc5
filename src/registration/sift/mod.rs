//! SIFT keypoints and descriptors on the RGB image (§2.2.1.1; Lowe 2004),
//! one module per step: [`scale_space`] (Gaussian pyramid and DoG),
//! [`extrema`] (detection, quadratic refinement, contrast and edge tests),
//! [`gradient`], [`orientation`] (histogram, multiple peaks) and
//! [`descriptor`] (4×4×8, trilinear, 0.2 clip). Defaults are Lowe's and
//! OpenCV's: 3 scales per octave, σ = 1.6, contrast 0.04 (0.04/3 per layer),
//! edge ratio 10. `first_octave` (VLFeat's name) says where the pyramid
//! starts: −1 doubles the image (Lowe, OpenCV), 0 (the default) starts at
//! the image, +1 at the image halved by 2 × 2 means (see [`SiftConfig`]).
//! Deterministic: the same image gives the same features.
//!
//! Keypoint positions are in the input image's pixels, (0, 0) the centre of
//! the top-left pixel. (OpenCV reports positions from its doubled first
//! octave halved without the quarter-pixel shift of its resampling; ours
//! apply it, so they sit 0.25 px up-left of OpenCV's there.)

pub mod descriptor;
pub mod extrema;
pub mod gradient;
pub mod orientation;
pub mod scale_space;

use serde::{Deserialize, Serialize};

use self::scale_space::{Plane, ScaleSpace};

/// SIFT settings (`[registration.coarse.sift]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SiftConfig {
    /// Scales per octave (s).
    pub layers: usize,
    /// σ of the first level of each octave.
    pub sigma: f64,
    /// Contrast threshold for a whole octave (per layer: contrast / s).
    pub contrast: f64,
    /// Largest ratio of principal curvatures (edge rejection).
    pub edge_ratio: f64,
    /// The first octave in Lowe's numbering: −1 doubles the image (Lowe,
    /// OpenCV: more and finer keypoints, about 2.5× the work of 0), 0 starts
    /// at the image, +1 at the image halved (2 × 2 means): about a third of
    /// the work of 0 and 0.4× the keypoints. On tum-fr1-rpy, 7-Scenes and
    /// SUN3D (four RANSAC seeds each) +1 made registration about 30 %
    /// faster and frame-to-frame error up to 12 % larger (7-Scenes: 2.74
    /// → 3.08 mm), so the default is 0; +1 is for a machine that cannot
    /// keep up live.
    pub first_octave: i32,
    /// Keep at most this many keypoints, the strongest (0: all).
    pub max_keypoints: usize,
    /// Threads for the pyramid and the descriptors. 1 by default: in the
    /// pipeline SIFT runs on one of two stages that keep both cores busy,
    /// and its own second thread only took time from the other stage
    /// (replays of tum-fr1-rpy, 7-Scenes, SUN3D and the synthetic walk,
    /// interleaved: registration 5–12 % faster with 1).
    pub threads: usize,
}

impl Default for SiftConfig {
    fn default() -> Self {
        Self {
            layers: 3,
            sigma: 1.6,
            contrast: 0.04,
            edge_ratio: 10.0,
            first_octave: 0,
            max_keypoints: 0,
            threads: 1,
        }
    }
}

impl SiftConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.layers == 0 || self.layers > 10 {
            return Err(format!(
                "registration.coarse.sift.layers = {} must be 1..=10",
                self.layers
            ));
        }
        if !(self.sigma > 0.5 && self.sigma < 10.0) {
            return Err(format!(
                "registration.coarse.sift.sigma = {} must be in (0.5, 10)",
                self.sigma
            ));
        }
        if !(self.contrast > 0.0 && self.contrast < 1.0) {
            return Err(format!(
                "registration.coarse.sift.contrast = {} must be in (0, 1)",
                self.contrast
            ));
        }
        if !(-1..=1).contains(&self.first_octave) {
            return Err(format!(
                "registration.coarse.sift.first_octave = {} must be -1 (doubled), 0 or 1 (halved)",
                self.first_octave
            ));
        }
        if self.threads == 0 || self.threads > 16 {
            return Err(format!(
                "registration.coarse.sift.threads = {} must be 1..=16",
                self.threads
            ));
        }
        if !(self.edge_ratio > 1.0 && self.edge_ratio.is_finite()) {
            return Err(format!(
                "registration.coarse.sift.edge_ratio = {} must be above 1",
                self.edge_ratio
            ));
        }
        Ok(())
    }
}

/// A keypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Position in the input image, pixels.
    pub x: f32,
    pub y: f32,
    /// Scale σ in the input image's pixels.
    pub sigma: f32,
    /// Gradient orientation, degrees in [0, 360), image y axis pointing up.
    pub orientation_deg: f32,
    /// |D(x̂)|, contrast of the extremum.
    pub response: f32,
    /// Index of its octave in the pyramid (0: the first built, whatever
    /// `first_octave` says it is in Lowe's numbering).
    pub octave: usize,
}

/// Keypoints and their descriptors, index for index.
#[derive(Debug, Clone, Default)]
pub struct Features {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Vec<[u8; descriptor::LEN]>,
    /// The pyramid's first octave (`SiftConfig::first_octave`) they were found from.
    pub first_octave: i32,
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// A SIFT detector that keeps its pyramid and gradient memory between
/// images (see [`ScaleSpace::rebuild`]).
pub struct Sift {
    config: SiftConfig,
    space: ScaleSpace,
    scratch: Plane,
}

impl Sift {
    pub fn new(config: SiftConfig) -> Self {
        let space = ScaleSpace {
            octaves: Vec::new(),
            first_octave: config.first_octave,
            layers: config.layers,
            sigma: config.sigma,
            threads: config.threads.max(1),
        };
        Self {
            config,
            space,
            scratch: Plane::new(0, 0),
        }
    }

    /// Detects and describes SIFT features in a grey image (values in [0, 1]).
    pub fn detect(&mut self, image: &Plane) -> Features {
        let config = &self.config;
        self.space.rebuild(image, &mut self.scratch);
        let space = &self.space;
        let mut extrema = extrema::find(space, config.contrast as f32, config.edge_ratio as f32);
        if config.max_keypoints > 0 && extrema.len() > config.max_keypoints {
            extrema.sort_by(|a, b| {
                b.response
                    .total_cmp(&a.response)
                    .then(a.octave.cmp(&b.octave))
            });
            extrema.truncate(config.max_keypoints);
        }
        let input_scale = space.input_scale();
        let describe_range = |range: &[extrema::Extremum]| {
            let mut out = Features::default();
            let mut scratch = descriptor::Scratch::default();
            let mut around = orientation::Scratch::default();
            for e in range {
                let g = &space.octaves[e.octave].gaussians[e.layer];
                // σ of the keypoint in its level's pixels (OpenCV: size/2 at the octave).
                let sigma_level = (config.sigma
                    * 2f64
                        .powf((e.layer as f64 + f64::from(e.layer_offset)) / config.layers as f64))
                    as f32;
                let octave_scale = (1usize << e.octave) as f32;
                for orientation in orientation::orientations(g, e.x, e.y, sigma_level, &mut around)
                {
                    let d =
                        descriptor::describe(g, e.x, e.y, sigma_level, orientation, &mut scratch);
                    let (x, y) = space.to_input(e.x * octave_scale, e.y * octave_scale);
                    out.keypoints.push(Keypoint {
                        x,
                        y,
                        sigma: sigma_level * octave_scale * input_scale,
                        orientation_deg: orientation,
                        response: e.response,
                        octave: e.octave,
                    });
                    out.descriptors.push(d);
                }
            }
            out
        };
        let threads = config
            .threads
            .clamp(1, 16)
            .min(extrema.len().div_ceil(64).max(1));
        let mut out = if threads == 1 {
            describe_range(&extrema)
        } else {
            // Keypoints are independent: describe slices in parallel, keep the order.
            let per = extrema.len().div_ceil(threads);
            let parts: Vec<Features> = std::thread::scope(|s| {
                let handles: Vec<_> = extrema
                    .chunks(per)
                    .map(|c| s.spawn(move || describe_range(c)))
                    .collect();
                // A worker's panic goes on in this thread, whose stage then
                // reports it: never an empty part in its place.
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                    .collect()
            });
            let mut out = Features::default();
            for p in parts {
                out.keypoints.extend(p.keypoints);
                out.descriptors.extend(p.descriptors);
            }
            out
        };
        out.first_octave = config.first_octave;
        out
    }
}

/// Detects and describes SIFT features in a grey image (values in [0, 1]),
/// with a detector used once.
pub fn detect(image: &Plane, config: &SiftConfig) -> Features {
    Sift::new(config.clone()).detect(image)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A textured scene in continuous coordinates (units of the small
    /// image's pixels): Gaussian blobs of random size, place and contrast.
    fn scene(seed: u64, n: usize, w: f64, h: f64) -> Vec<(f64, f64, f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                (
                    rng.random_range(0.0..w),
                    rng.random_range(0.0..h),
                    rng.random_range(1.5..6.0),
                    rng.random_range(-0.35..0.35),
                )
            })
            .collect()
    }

    /// The scene rendered at `scale` pixels per unit, each pixel the mean
    /// of 2 × 2 samples (blobs end at 4σ).
    fn render(blobs: &[(f64, f64, f64, f64)], w: usize, h: usize, scale: f64) -> Plane {
        let mut acc = vec![0.0f64; w * h];
        for &(bx, by, s, a) in blobs {
            let r = 4.0 * s * scale;
            let (x0, x1) = (
                ((bx * scale - r).max(0.0)) as usize,
                ((bx * scale + r) as usize).min(w - 1),
            );
            let (y0, y1) = (
                ((by * scale - r).max(0.0)) as usize,
                ((by * scale + r) as usize).min(h - 1),
            );
            for y in y0..=y1 {
                for x in x0..=x1 {
                    for (sx, sy) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                        let (u, t) = ((x as f64 + sx) / scale, (y as f64 + sy) / scale);
                        acc[y * w + x] += a
                            * (-((u - bx).powi(2) + (t - by).powi(2)) / (2.0 * s * s)).exp()
                            / 4.0;
                    }
                }
            }
        }
        Plane {
            width: w,
            height: h,
            data: acc
                .into_iter()
                .map(|v| (0.5 + v).clamp(0.0, 1.0) as f32)
                .collect(),
        }
    }

    /// Every 2 × 2 block averaged: `big` is then an exact 2× copy of the result.
    fn halved(big: &Plane) -> Plane {
        let (w, h) = (big.width / 2, big.height / 2);
        let mut p = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let at = |dx, dy| big.at(2 * x + dx, 2 * y + dy);
                p.data[y * w + x] = (at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1)) * 0.25;
            }
        }
        p
    }

    /// Rotated 90° clockwise: pixel (x, y) goes to (h − 1 − y, x).
    fn rotated(p: &Plane) -> Plane {
        let (w, h) = (p.width, p.height);
        let mut r = Plane::new(h, w);
        for y in 0..h {
            for x in 0..w {
                r.data[x * h + (h - 1 - y)] = p.at(x, y);
            }
        }
        r
    }

    /// Fraction of `a`'s keypoints that `b` has within `tolerance` px (in
    /// `a`'s pixels) after `map` and at a scale within 20 % of `scale`× theirs.
    fn repeated(
        a: &Features,
        b: &Features,
        map: impl Fn(f32, f32) -> (f32, f32),
        scale: f32,
        tolerance: f32,
    ) -> f64 {
        let found = a
            .keypoints
            .iter()
            .filter(|k| {
                let (x, y) = map(k.x, k.y);
                b.keypoints.iter().any(|q| {
                    let d = ((q.x - x).powi(2) + (q.y - y).powi(2)).sqrt() / scale;
                    let s = q.sigma / (k.sigma * scale);
                    d <= tolerance && (0.8..1.25).contains(&s)
                })
            })
            .count();
        found as f64 / a.len().max(1) as f64
    }

    fn textured() -> Plane {
        let blobs = scene(11, 900, 320.0, 240.0);
        halved(&render(&blobs, 640, 480, 2.0))
    }

    #[test]
    fn deterministic_and_plenty_of_keypoints() {
        let image = textured();
        let a = detect(
            &image,
            &SiftConfig {
                threads: 2,
                ..SiftConfig::default()
            },
        );
        let b = detect(
            &image,
            &SiftConfig {
                threads: 1,
                ..SiftConfig::default()
            },
        );
        assert!(a.len() > 200, "{} keypoints", a.len());
        assert_eq!(a.keypoints, b.keypoints);
        assert_eq!(a.descriptors, b.descriptors);
    }

    #[test]
    fn a_90_degree_rotation_gives_the_same_keypoints() {
        let image = textured();
        let turned = rotated(&image);
        let h = image.height as f32;
        for first_octave in [-1, 0, 1] {
            let config = SiftConfig {
                first_octave,
                ..SiftConfig::default()
            };
            let a = detect(&image, &config);
            let b = detect(&turned, &config);
            let rate = repeated(&a, &b, |x, y| (h - 1.0 - y, x), 1.0, 0.5);
            // Measured 0.92 (0.94 doubled): the octaves above the first
            // sample the turned image on a grid shifted by half a pixel.
            assert!(
                rate > 0.85,
                "rotation, first octave {first_octave}: {rate:.3} of {} keypoints",
                a.len()
            );
        }
    }

    #[test]
    fn a_2x_copy_gives_the_same_keypoints() {
        let blobs = scene(11, 900, 320.0, 240.0);
        let big = render(&blobs, 640, 480, 2.0);
        let small = halved(&big);
        // Small pixel x covers big pixels 2x and 2x + 1: centre 2x + ½.
        let to_big = |x: f32, y: f32| (2.0 * x + 0.5, 2.0 * y + 0.5);
        let at = |first_octave| SiftConfig {
            first_octave,
            ..SiftConfig::default()
        };
        for first_octave in [-1, 0, 1] {
            let a = detect(&small, &at(first_octave));
            let b = detect(&big, &at(first_octave));
            let rate = repeated(&a, &b, to_big, 2.0, 0.5);
            // Measured 0.87 (0.94 doubled), positions in the small image's pixels.
            assert!(
                rate > 0.8,
                "2×, first octave {first_octave}: {rate:.3} of {} keypoints ({} in the copy)",
                a.len(),
                b.len()
            );
        }
        // The big image halved by 2 × 2 means is the small one: starting
        // its pyramid one octave up finds the small image's keypoints at
        // the small image's scale, placed in the big image's pixels.
        let (a, b) = (detect(&small, &at(0)), detect(&big, &at(1)));
        let rate = repeated(&a, &b, to_big, 2.0, 0.25);
        assert!(
            rate > 0.9,
            "halved first octave: {rate:.3} of {} keypoints ({} found)",
            a.len(),
            b.len()
        );
    }
}
