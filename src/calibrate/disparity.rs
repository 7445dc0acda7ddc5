//! The disparity normalisation (eq. 14, Fig. 7): `1/Z = c2·d' + c3` fitted
//! from the board's plane, whose distance each view's IR pose gives, against
//! the raw disparity d' the sensor measured on it.
//!
//! Samples. For each view, the depth pixels that look at the board inside its
//! inner-corner rectangle (so never at its edge or the background): the ray of
//! the IR pixel the depth pixel corresponds to, met with the board's plane,
//! gives Z; the depth image gives d'.
//!
//! The fit. The measured quantity is d' (the plane's Z comes from the pose,
//! much more precise), so the regression is `d' = a·(1/Z) + b` by least
//! squares, then `c2 = 1/a`, `c3 = −b/a`, their σ carried through that map;
//! samples further than 4 σ from the line are dropped and the line fitted
//! again, until none is. σ of d' is the residuals' standard deviation (it
//! includes the sensor's rounding to whole disparity steps).
//!
//! The depth image's offset from the IR image. The Kinect's depth image is
//! shifted from the IR image by a few pixels (Smisek et al. 2011 measured
//! about (−4.8, −3.9)): depth pixel (u, v) sees what IR pixel (u + du, v + dv)
//! sees. A wrong offset moves every sample along its plane's slope in the
//! image, which tilted boards make visible, so (du, dv) is the one whose fit
//! leaves the smallest residuals: searched over whole pixels within ±8, then
//! adjusted with the line by least squares (Levenberg–Marquardt over a, b
//! and the offset), whose covariance carries the offset's uncertainty into
//! c2 and c3. The IR calibration's own error (its intrinsics and the board
//! poses) moves every sample of a view, or of all views, at once, which the
//! fit's σ cannot see: [`carried_sigma`] propagates it from the calibration's
//! covariance, and `kinectd calibrate` adds it in quadrature (on rendered
//! views the σ of c2, c3 then cover the errors; without it they were 5–18×
//! too small). The offset folds into the depth
//! camera's intrinsics: the depth image is the IR camera with its principal
//! point at `(cx − du, cy − dv)`.

use nalgebra::{DMatrix, DVector, Matrix2, Point3, Vector2, Vector3};

use super::lm::{levenberg_marquardt, Blocks};

use super::zhang::Board;
use crate::calibration::DisparityModel;
use crate::frame::RAW_DISPARITY_NO_DATA;
use crate::geometry::camera::Intrinsics;
use crate::geometry::Pose;

/// One view for the fit: the raw disparity image taken with the IR view,
/// and the board's pose in the IR camera from the calibration.
#[derive(Debug, Clone, Copy)]
pub struct DisparityView<'a> {
    pub ir_from_board: Pose,
    pub width: usize,
    pub height: usize,
    /// Raw 11-bit disparity, row-major; 2047 is no data.
    pub disparity: &'a [u16],
}

/// Why the normalisation could not be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DisparityError {
    #[error("view {view}: a {width}×{height} disparity image has {len} samples")]
    ImageSize {
        view: usize,
        width: usize,
        height: usize,
        len: usize,
    },
    #[error(
        "{samples} disparity samples on the board; the fit needs at least {MIN_SAMPLES} (is the \
         projector covered, or the board out of the depth range?)"
    )]
    TooFewSamples { samples: usize },
    #[error(
        "the board's distance varies by {range_m:.2} m over the views; the fit needs views at \
         distances at least {MIN_RANGE_M} m apart"
    )]
    OneDistance { range_m: f64 },
    #[error(
        "the disparity does not fall with distance (slope {slope}): not a Kinect's raw disparity"
    )]
    WrongSign { slope: f64 },
}

/// Fewest samples accepted, after outliers are dropped.
pub const MIN_SAMPLES: usize = 200;
/// Smallest spread of the board's distance over the views.
pub const MIN_RANGE_M: f64 = 0.5;

/// The result of [`fit_disparity`].
#[derive(Debug, Clone)]
pub struct DisparityFit {
    /// c2, c3 and σ of d' (the model's `sigma`).
    pub model: DisparityModel,
    pub c2_sigma: f64,
    pub c3_sigma: f64,
    /// Depth pixel (u, v) sees IR pixel (u + du, v + dv).
    pub depth_offset_px: [f64; 2],
    pub depth_offset_sigma_px: [f64; 2],
    /// Samples in the final fit, and those dropped as outliers.
    pub samples: usize,
    pub rejected: usize,
    /// RMS of d' residuals per view (`None` where a view gave no sample).
    pub view_rms: Vec<Option<f64>>,
    /// Nearest and farthest board distance sampled, metres.
    pub depth_range_m: [f64; 2],
    /// The pixels of the final fit, for [`carried_sigma`].
    inliers: Vec<Pixel>,
}

/// One sample: the raw disparity and the inverse depth of the plane there.
#[derive(Debug, Clone, Copy)]
struct Sample {
    view: usize,
    disparity: f64,
    inverse_depth: f64,
}

/// Fits eq. 14 and the depth image's offset from `views`; `ir` is the IR
/// camera's calibration, `board` the board the poses are of.
pub fn fit_disparity(
    board: &Board,
    ir: &Intrinsics,
    views: &[DisparityView],
) -> Result<DisparityFit, DisparityError> {
    for (view, v) in views.iter().enumerate() {
        if v.disparity.len() != v.width * v.height {
            return Err(DisparityError::ImageSize {
                view,
                width: v.width,
                height: v.height,
                len: v.disparity.len(),
            });
        }
    }
    // Whole pixels on every 4th pixel, each offset with the pixels that
    // look at the board through it; then eighths of a pixel within ±1 of
    // the best on every 3rd pixel, over one set of pixels (those of the
    // best whole offset, less its outliers), so that the costs differ only
    // by the offset.
    let mut best = ([0.0, 0.0], f64::INFINITY);
    for du in -8..=8 {
        for dv in -8..=8 {
            let o = [f64::from(du), f64::from(dv)];
            let c = robust_line(&samples_of(ir, views, &pixels(board, ir, views, o, 4), o))
                .map_or(f64::INFINITY, |l| l.mean_square);
            if c < best.1 {
                best = (o, c);
            }
        }
    }
    // Then the offset with the line by least squares, from the best whole
    // offset, on its pixels less their outliers: its covariance carries the
    // offset's uncertainty into c2 and c3.
    let centre = best.0;
    let fixed = pixels(board, ir, views, centre, 1);
    let all = samples_of(ir, views, &fixed, centre);
    let line = robust_line(&all).ok_or(DisparityError::TooFewSamples { samples: all.len() })?;
    let limit = 4.0 * line.mean_square.sqrt();
    let inliers: Vec<Pixel> = fixed
        .into_iter()
        .filter(|p| {
            sample(ir, views, p, centre)
                .is_some_and(|s| (s.disparity - (line.a * s.inverse_depth + line.b)).abs() <= limit)
        })
        .collect();
    if inliers.len() < MIN_SAMPLES {
        return Err(DisparityError::TooFewSamples {
            samples: inliers.len(),
        });
    }
    let problem = OffsetLine {
        ir,
        views,
        pixels: &inliers,
    };
    let start = DVector::from_vec(vec![line.a, line.b, centre[0], centre[1]]);
    let solution = levenberg_marquardt(&problem, start, 50);
    let x = &solution.x;
    let offset = [x[2], x[3]];
    let kept = samples_of(ir, views, &inliers, offset);
    let rss: f64 = problem.residuals(x).norm_squared();
    let cov4 = solution
        .covariance(rss)
        .unwrap_or_else(|| DMatrix::from_element(4, 4, f64::NAN));
    let (near, far) = kept.iter().fold((f64::INFINITY, 0.0f64), |(n, f), s| {
        let z = 1.0 / s.inverse_depth;
        (n.min(z), f.max(z))
    });
    if far - near < MIN_RANGE_M {
        return Err(DisparityError::OneDistance {
            range_m: far - near,
        });
    }
    let (a, b) = (x[0], x[1]);
    if a >= 0.0 {
        return Err(DisparityError::WrongSign { slope: a });
    }
    let c2 = 1.0 / a;
    let c3 = -b / a;
    // σ through c2 = 1/a, c3 = −b/a: from the adjustment's covariance, which
    // counts every pixel as independent, and by the jackknife over views,
    // which sees what a view shares (its pose's error, its board's
    // flatness); the larger of the two.
    let j = Matrix2::new(-1.0 / (a * a), 0.0, b / (a * a), -1.0 / a);
    let cov = j * cov4.fixed_view::<2, 2>(0, 0) * j.transpose();
    let (jack_c2, jack_c3) = jackknife(&kept, views.len());
    let variance = rss / solution.redundancy.max(1) as f64;
    let mut squares = vec![(0.0, 0usize); views.len()];
    for s in &kept {
        let r = s.disparity - (a * s.inverse_depth + b);
        squares[s.view].0 += r * r;
        squares[s.view].1 += 1;
    }
    Ok(DisparityFit {
        model: DisparityModel {
            c2,
            c3,
            sigma: variance.sqrt(),
        },
        c2_sigma: cov[(0, 0)].max(0.0).sqrt().max(jack_c2),
        c3_sigma: cov[(1, 1)].max(0.0).sqrt().max(jack_c3),
        depth_offset_px: offset,
        depth_offset_sigma_px: [cov4[(2, 2)].max(0.0).sqrt(), cov4[(3, 3)].max(0.0).sqrt()],
        samples: kept.len(),
        rejected: all.len() - inliers.len(),
        view_rms: squares
            .iter()
            .map(|&(s, n)| (n > 0).then(|| (s / n as f64).sqrt()))
            .collect(),
        depth_range_m: [near, far],
        inliers,
    })
}

/// The least-squares sums of `d' = a·w + b` (w = 1/Z).
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    n: f64,
    w: f64,
    d: f64,
    ww: f64,
    wd: f64,
}

impl Sums {
    fn add(&mut self, w: f64, d: f64) {
        self.n += 1.0;
        self.w += w;
        self.d += d;
        self.ww += w * w;
        self.wd += w * d;
    }

    fn plus(self, o: Sums) -> Sums {
        Sums {
            n: self.n + o.n,
            w: self.w + o.w,
            d: self.d + o.d,
            ww: self.ww + o.ww,
            wd: self.wd + o.wd,
        }
    }

    fn minus(self, o: Sums) -> Sums {
        self.plus(Sums {
            n: -o.n,
            w: -o.w,
            d: -o.d,
            ww: -o.ww,
            wd: -o.wd,
        })
    }

    /// c2 and c3 of the line.
    fn c2_c3(&self) -> Option<[f64; 2]> {
        let det = self.n * self.ww - self.w * self.w;
        if det.abs() < 1e-300 {
            return None;
        }
        let a = (self.n * self.wd - self.w * self.d) / det;
        let b = (self.d - a * self.w) / self.n;
        Some([1.0 / a, -b / a])
    }
}

/// σ of c2 and c3 that the IR camera's own uncertainty carries into the
/// fit: `u` holds the IR intrinsics and board poses the views were taken
/// with and their covariance, `pose_of_view[j]` the pose of `views[j]` in
/// it. The fit's σ count the disparity noise and, by the jackknife, what
/// each view shares; an error of the intrinsics (or of a pose) moves every
/// sample of the views at once and is not in them. First-order
/// propagation: the line refitted on the fit's pixels (every third, at its
/// offset) with each parameter moved by a hundredth of its σ, central
/// differences, then `J·C·Jᵀ`.
pub fn carried_sigma(
    views: &[DisparityView],
    fit: &DisparityFit,
    u: &super::zhang::Uncertainty,
    pose_of_view: &[usize],
) -> Option<[f64; 2]> {
    let pixels: Vec<&Pixel> = fit.inliers.iter().step_by(3).collect();
    let offset = fit.depth_offset_px;
    let base_values = &u.values;
    let (base_ir, base_poses) = u.model(base_values);
    let with_poses = |poses: &[Pose]| -> Vec<DisparityView> {
        views
            .iter()
            .zip(pose_of_view)
            .map(|(v, k)| DisparityView {
                ir_from_board: poses[*k],
                ..*v
            })
            .collect()
    };
    let per_view = |ir: &Intrinsics, views: &[DisparityView], only: Option<usize>| {
        let mut sums = vec![Sums::default(); views.len()];
        for p in pixels.iter().filter(|p| only.is_none_or(|o| o == p.view)) {
            if let Some((z, _, _)) = plane_hit(ir, &views[p.view], p, offset) {
                sums[p.view].add(1.0 / z, f64::from(p.disparity));
            }
        }
        sums
    };
    let base_views = with_poses(&base_poses);
    let base = per_view(&base_ir, &base_views, None);
    let total = base.iter().fold(Sums::default(), |a, s| a.plus(*s));
    // The parameters that reach the fit: the intrinsics and the views' poses.
    let mut params: Vec<usize> = (0..super::zhang::INTRINSIC_PARAMS).collect();
    let mut used: Vec<usize> = pose_of_view.to_vec();
    used.sort_unstable();
    used.dedup();
    for k in used {
        params.extend((0..6).map(|i| super::zhang::INTRINSIC_PARAMS + 6 * k + i));
    }
    let mut jacobian = DMatrix::zeros(2, params.len());
    for (col, &p) in params.iter().enumerate() {
        let h = 0.01 * u.covariance[(p, p)].max(0.0).sqrt();
        if h <= 0.0 || !h.is_finite() {
            continue;
        }
        let at = |sign: f64| -> Option<[f64; 2]> {
            let mut values = base_values.clone();
            values[p] += sign * h;
            let (ir, poses) = u.model(&values);
            if p < super::zhang::INTRINSIC_PARAMS {
                let sums = per_view(&ir, &with_poses(&poses), None);
                sums.iter().fold(Sums::default(), |a, s| a.plus(*s)).c2_c3()
            } else {
                // A pose reaches only its own views' samples.
                let k = (p - super::zhang::INTRINSIC_PARAMS) / 6;
                let moved = with_poses(&poses);
                let mut sums = total;
                for (j, _) in pose_of_view.iter().enumerate().filter(|(_, v)| **v == k) {
                    sums = sums.minus(base[j]).plus(per_view(&ir, &moved, Some(j))[j]);
                }
                sums.c2_c3()
            }
        };
        let (plus, minus) = (at(1.0)?, at(-1.0)?);
        for r in 0..2 {
            jacobian[(r, col)] = (plus[r] - minus[r]) / (2.0 * h);
        }
    }
    let sub = DMatrix::from_fn(params.len(), params.len(), |i, j| {
        u.covariance[(params[i], params[j])]
    });
    let cov = &jacobian * sub * jacobian.transpose();
    Some([cov[(0, 0)].max(0.0).sqrt(), cov[(1, 1)].max(0.0).sqrt()])
}

/// A depth pixel with a disparity.
#[derive(Debug, Clone, Copy)]
struct Pixel {
    view: usize,
    col: usize,
    row: usize,
    disparity: u16,
}

/// The depth pixels (every `stride`-th in both directions) that look at the
/// board inside its inner-corner rectangle through depth-to-IR `offset`.
fn pixels(
    board: &Board,
    ir: &Intrinsics,
    views: &[DisparityView],
    offset: [f64; 2],
    stride: usize,
) -> Vec<Pixel> {
    let extent = Vector2::new(
        (board.cols - 1) as f64 * board.square_m,
        (board.rows - 1) as f64 * board.square_m,
    );
    let mut out = Vec::new();
    for (view, v) in views.iter().enumerate() {
        let pose = v.ir_from_board;
        let board_from_ir = pose.inverse();
        // The board's bounding box in the depth image, to skip the rest.
        let mut lo = Vector2::repeat(f64::INFINITY);
        let mut hi = Vector2::repeat(f64::NEG_INFINITY);
        for corner in [
            [0.0, 0.0],
            [extent.x, 0.0],
            [0.0, extent.y],
            [extent.x, extent.y],
        ] {
            let p = pose * Point3::new(corner[0], corner[1], 0.0);
            if let Some((u, w)) = ir.project(&p) {
                lo = lo.inf(&Vector2::new(u - offset[0], w - offset[1]));
                hi = hi.sup(&Vector2::new(u - offset[0], w - offset[1]));
            }
        }
        if !(lo.x.is_finite() && hi.x.is_finite()) {
            continue;
        }
        let u0 = lo.x.floor().max(0.0) as usize;
        let v0 = lo.y.floor().max(0.0) as usize;
        let u1 = (hi.x.ceil().max(0.0) as usize).min(v.width.saturating_sub(1));
        let v1 = (hi.y.ceil().max(0.0) as usize).min(v.height.saturating_sub(1));
        for row in (v0..=v1).step_by(stride) {
            for col in (u0..=u1).step_by(stride) {
                let disparity = v.disparity[row * v.width + col];
                if disparity >= RAW_DISPARITY_NO_DATA {
                    continue;
                }
                let pixel = Pixel {
                    view,
                    col,
                    row,
                    disparity,
                };
                let Some((z, x, y)) = plane_hit(ir, v, &pixel, offset) else {
                    continue;
                };
                let on_board = board_from_ir * Point3::new(x * z, y * z, z);
                if (0.0..=extent.x).contains(&on_board.x) && (0.0..=extent.y).contains(&on_board.y)
                {
                    out.push(pixel);
                }
            }
        }
    }
    out
}

/// Where the ray of the IR pixel that depth pixel `p` sees through `offset`
/// meets the view's board plane: `(Z, x, y)` with the point `Z·(x, y, 1)`.
fn plane_hit(
    ir: &Intrinsics,
    view: &DisparityView,
    p: &Pixel,
    offset: [f64; 2],
) -> Option<(f64, f64, f64)> {
    let normal = view.ir_from_board.rotation * Vector3::z();
    let distance = normal.dot(&view.ir_from_board.translation.vector);
    let (x, y) = ir.unproject_normalized(p.col as f64 + offset[0], p.row as f64 + offset[1])?;
    let along = normal.dot(&Vector3::new(x, y, 1.0));
    if along.abs() < 1e-9 {
        return None;
    }
    let z = distance / along;
    (z > 0.0).then_some((z, x, y))
}

fn sample(ir: &Intrinsics, views: &[DisparityView], p: &Pixel, offset: [f64; 2]) -> Option<Sample> {
    let (z, _, _) = plane_hit(ir, &views[p.view], p, offset)?;
    Some(Sample {
        view: p.view,
        disparity: f64::from(p.disparity),
        inverse_depth: 1.0 / z,
    })
}

/// The samples of `pixels` through `offset`.
fn samples_of(
    ir: &Intrinsics,
    views: &[DisparityView],
    pixels: &[Pixel],
    offset: [f64; 2],
) -> Vec<Sample> {
    pixels
        .iter()
        .filter_map(|p| sample(ir, views, p, offset))
        .collect()
}

/// `d' − (a·w(du, dv) + b)` over fixed pixels, parameters `[a, b, du, dv]`.
struct OffsetLine<'a> {
    ir: &'a Intrinsics,
    views: &'a [DisparityView<'a>],
    pixels: &'a [Pixel],
}

impl Blocks for OffsetLine<'_> {
    fn blocks(&self) -> usize {
        1
    }

    fn block_len(&self, _: usize) -> usize {
        self.pixels.len()
    }

    fn affects(&self, _: usize, _: usize) -> bool {
        true
    }

    fn block_residuals(&self, x: &DVector<f64>, _: usize, out: &mut [f64]) {
        for (r, p) in out.iter_mut().zip(self.pixels) {
            *r = sample(self.ir, self.views, p, [x[2], x[3]])
                .map_or(0.0, |s| s.disparity - (x[0] * s.inverse_depth + x[1]));
        }
    }
}

/// Jackknife standard deviations of c2 and c3 over the views that gave
/// samples (0 with fewer than three).
fn jackknife(kept: &[Sample], views: usize) -> (f64, f64) {
    let estimates: Vec<(f64, f64)> = (0..views)
        .filter(|&v| kept.iter().any(|s| s.view == v))
        .filter_map(|v| {
            let rest: Vec<Sample> = kept.iter().filter(|s| s.view != v).copied().collect();
            let l = fit_line(&rest)?;
            Some((1.0 / l.a, -l.b / l.a))
        })
        .collect();
    let n = estimates.len() as f64;
    if estimates.len() < 3 {
        return (0.0, 0.0);
    }
    let (m2, m3) = estimates
        .iter()
        .fold((0.0, 0.0), |(a, b), e| (a + e.0 / n, b + e.1 / n));
    let (v2, v3) = estimates.iter().fold((0.0, 0.0), |(a, b), e| {
        (a + (e.0 - m2).powi(2), b + (e.1 - m3).powi(2))
    });
    let scale = (n - 1.0) / n;
    ((scale * v2).sqrt(), (scale * v3).sqrt())
}

/// `d' = a·w + b` by least squares.
struct Line {
    a: f64,
    b: f64,
    /// Residuals' variance (over the redundancy).
    mean_square: f64,
}

/// [`fit_line`] again without the samples beyond 4σ, until none is.
fn robust_line(samples: &[Sample]) -> Option<Line> {
    let mut kept: Vec<Sample> = samples.to_vec();
    loop {
        let line = fit_line(&kept)?;
        let limit = 4.0 * line.mean_square.sqrt();
        let before = kept.len();
        kept.retain(|s| (s.disparity - (line.a * s.inverse_depth + line.b)).abs() <= limit);
        if kept.len() == before {
            return Some(line);
        }
    }
}

fn fit_line(samples: &[Sample]) -> Option<Line> {
    let n = samples.len();
    if n < 3 {
        return None;
    }
    // Centred sums, for a well-conditioned fit.
    let mw = samples.iter().map(|s| s.inverse_depth).sum::<f64>() / n as f64;
    let md = samples.iter().map(|s| s.disparity).sum::<f64>() / n as f64;
    let (mut sww, mut swd) = (0.0, 0.0);
    for s in samples {
        let w = s.inverse_depth - mw;
        sww += w * w;
        swd += w * (s.disparity - md);
    }
    if sww <= 0.0 {
        return None;
    }
    let a = swd / sww;
    let b = md - a * mw;
    let rss: f64 = samples
        .iter()
        .map(|s| (s.disparity - (a * s.inverse_depth + b)).powi(2))
        .sum();
    Some(Line {
        a,
        b,
        mean_square: rss / (n - 2) as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::super::render::Truth;
    use super::super::testkit::{ir_camera, BOARD};
    use super::*;
    use nalgebra::UnitQuaternion;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// The rendered sensor's eq. 14 (not the built-in default, so that a
    /// fit that returned it would fail).
    fn truth() -> DisparityModel {
        Truth::kinect_like().disparity
    }

    /// The offset the sensor has between its depth and IR images.
    fn offset() -> [f64; 2] {
        Truth::kinect_like().depth_offset_px
    }

    /// The raw disparity of `n` board poses 0.6–2.6 m away with a wall
    /// behind at 3.5 m, d' noise σ and rounded as the sensor does.
    fn views(n: usize, seed: u64) -> Vec<(Pose, Vec<u16>)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let model = truth();
        let offset = offset();
        let noise = Normal::new(0.0, model.sigma).unwrap();
        let camera = ir_camera();
        // A board printed with a square's margin around the inner corners.
        let margin = BOARD.square_m;
        let extent = [8.0 * BOARD.square_m, 5.0 * BOARD.square_m];
        (0..n)
            .map(|k| {
                let z = 0.6 + 2.0 * k as f64 / (n - 1) as f64;
                let tilt = Vector3::new(
                    rng.random_range(-0.6..0.6),
                    rng.random_range(-0.6..0.6),
                    rng.random_range(-0.3..0.3),
                );
                let r = UnitQuaternion::from_scaled_axis(tilt);
                let centre = Vector3::new(extent[0] / 2.0, extent[1] / 2.0, 0.0);
                let at = Vector3::new(
                    rng.random_range(-0.15..0.15) * z,
                    rng.random_range(-0.1..0.1) * z,
                    z,
                );
                let pose = Pose::from_parts((at - r * centre).into(), r);
                let normal = pose.rotation * Vector3::z();
                let distance = normal.dot(&pose.translation.vector);
                let inverse = pose.inverse();
                let mut image = vec![RAW_DISPARITY_NO_DATA; 640 * 480];
                for row in 0..480 {
                    for col in 0..640 {
                        let (u, v) = (col as f64 + offset[0], row as f64 + offset[1]);
                        let Some((x, y)) = camera.unproject_normalized(u, v) else {
                            continue;
                        };
                        let ray = Vector3::new(x, y, 1.0);
                        let zb = distance / normal.dot(&ray);
                        let p = inverse * Point3::from(ray * zb);
                        let on_board = zb > 0.0
                            && (-margin..=extent[0] + margin).contains(&p.x)
                            && (-margin..=extent[1] + margin).contains(&p.y);
                        let depth = if on_board { zb } else { 3.5 };
                        let d = model.disparity_of_depth(depth) + noise.sample(&mut rng);
                        image[row * 640 + col] = d.round().clamp(0.0, 2046.0) as u16;
                    }
                }
                (pose, image)
            })
            .collect()
    }

    fn fit(data: &[(Pose, Vec<u16>)]) -> Result<DisparityFit, DisparityError> {
        let views: Vec<DisparityView> = data
            .iter()
            .map(|(pose, image)| DisparityView {
                ir_from_board: *pose,
                width: 640,
                height: 480,
                disparity: image,
            })
            .collect();
        fit_disparity(&BOARD, &ir_camera(), &views)
    }

    #[test]
    fn c2_c3_and_the_depth_offset_come_back() {
        let fit = fit(&views(8, 5)).unwrap();
        let m = fit.model;
        let t = truth();
        // Depth from the fitted model within 1 cm at 2 m (and 2 mm at 1 m).
        for (z, tolerance) in [(2.0, 0.01), (1.0, 0.002)] {
            let raw = t.disparity_of_depth(z);
            let back = 1.0 / (m.c2 * raw + m.c3);
            assert!(
                (back - z).abs() < tolerance,
                "{z} m comes back as {back} m: {m:?}"
            );
        }
        assert!(
            (m.c2 - t.c2).abs() < 4.0 * fit.c2_sigma,
            "{m:?} ± {}",
            fit.c2_sigma
        );
        assert!(
            (m.c3 - t.c3).abs() < 4.0 * fit.c3_sigma,
            "{m:?} ± {}",
            fit.c3_sigma
        );
        // σ of d': the noise and the rounding, √(0.5² + 1/12).
        let expected = (0.25f64 + 1.0 / 12.0).sqrt();
        assert!(
            (m.sigma / expected - 1.0).abs() < 0.1,
            "σ {} against {expected}",
            m.sigma
        );
        let offset = offset();
        for (got, truth) in fit.depth_offset_px.iter().zip(offset) {
            assert!(
                (got - truth).abs() <= 0.1,
                "offset {:?} against {offset:?}",
                fit.depth_offset_px
            );
        }
        assert!(
            fit.depth_range_m[0] < 0.8 && fit.depth_range_m[1] > 2.4,
            "{:?}",
            fit.depth_range_m
        );
    }

    #[test]
    fn one_distance_or_no_disparity_is_refused() {
        let data = views(8, 6);
        let e = fit(&data[..1]).unwrap_err();
        assert!(matches!(e, DisparityError::OneDistance { .. }), "{e}");
        let blank: Vec<(Pose, Vec<u16>)> = data
            .iter()
            .map(|(p, _)| (*p, vec![RAW_DISPARITY_NO_DATA; 640 * 480]))
            .collect();
        let e = fit(&blank).unwrap_err();
        assert!(matches!(e, DisparityError::TooFewSamples { .. }), "{e}");
        let short = DisparityView {
            ir_from_board: data[0].0,
            width: 640,
            height: 480,
            disparity: &data[0].1[..1000],
        };
        let e = fit_disparity(&BOARD, &ir_camera(), &[short]).unwrap_err();
        assert!(e.to_string().contains("640×480"), "{e}");
    }
}
