//! Checkerboard detection: the board's inner corners in an image, to a
//! fraction of a pixel, in the order of [`Board::corners`], or a reason why
//! not. A board not found completely is never guessed at.
//!
//! The method, after the corner detectors that work on blurred and noisy
//! images (Geiger et al. 2012; Bennett & Lasenby's ChESS, 2014):
//!
//! 1. **Candidates.** The image is stretched to its 1st–99th percentiles
//!    (the Kinect's IR images are dim) and blurred with a Gaussian of σ. An
//!    inner corner of a checkerboard is a saddle of the intensity, where the
//!    Hessian's determinant is most negative: candidates are the local maxima
//!    of `Ixy² − Ixx·Iyy`.
//! 2. **The ring test.** Around a true corner, a circle crosses the two lines
//!    through it: the intensity on it changes sign exactly four times, at
//!    opposite angles in pairs, with clear contrast. That test removes edges,
//!    blobs and texture, and gives each corner its two line directions.
//! 3. **Sub-pixel position**, as OpenCV's `cornerSubPix` (Förstner 1987):
//!    the corner is the point every image gradient in a window points away
//!    from orthogonally, `Σ g·gᵀ (q − c) = 0`, solved iteratively with
//!    bilinear sampling, the window a little over half the grid's spacing.
//! 4. **The grid.** From a seed corner with a neighbour along each of its
//!    four line directions, the grid grows a whole row or column at a time,
//!    each corner predicted from the two before it (perspective leaves that
//!    within a third of a step) and taken when a candidate lies near the
//!    prediction. A row with any corner missing ends the growth on that side.
//! 5. **Accepting.** The grid must have exactly the board's size, and no
//!    refined corner may lie more than a quarter of a square off the grid its
//!    neighbours make. Its order:
//!    corner 0 to corner 1 runs along the board's `cols`; rows follow so that
//!    the board is seen from its printed side; and of the two orders left
//!    (180° apart), the one where the squares diagonal to corner 0 are dark
//!    (the print of [`super::render`]). On a board whose two sides add to an
//!    even number the colours cannot tell them apart, and corner 0 is the one
//!    nearer the image's top-left. A square board would also be ambiguous by
//!    90°, so `cols` and `rows` must differ.
//!
//! Several blur scales are tried, finest first (speckled IR needs the
//! coarser ones), and the first complete grid is kept.

use nalgebra::{Matrix2, Vector2};

use super::zhang::Board;

/// A grey image, any range of values.
#[derive(Debug, Clone, PartialEq)]
pub struct Grey {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Grey {
    /// From 8- or 16-bit samples.
    pub fn from_samples<T: Copy + Into<f32>>(width: usize, height: usize, data: &[T]) -> Self {
        Self {
            width,
            height,
            data: data.iter().map(|v| (*v).into()).collect(),
        }
    }

    /// From interleaved RGB: the luma of BT.601.
    pub fn from_rgb(width: usize, height: usize, rgb: &[u8]) -> Self {
        Self {
            width,
            height,
            data: rgb
                .chunks_exact(3)
                .map(|p| {
                    0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])
                })
                .collect(),
        }
    }

    #[inline]
    fn at(&self, u: usize, v: usize) -> f32 {
        self.data[v * self.width + u]
    }

    /// Bilinear sample; `None` outside the image.
    #[inline]
    fn sample(&self, x: f64, y: f64) -> Option<f64> {
        if x.is_nan() || y.is_nan() || x < 0.0 || y < 0.0 {
            return None;
        }
        let (u, v) = (x.floor() as usize, y.floor() as usize);
        if u + 1 >= self.width || v + 1 >= self.height {
            return None;
        }
        let (a, b) = (x - u as f64, y - v as f64);
        let top = f64::from(self.at(u, v)) * (1.0 - a) + f64::from(self.at(u + 1, v)) * a;
        let bottom =
            f64::from(self.at(u, v + 1)) * (1.0 - a) + f64::from(self.at(u + 1, v + 1)) * a;
        Some(top * (1.0 - b) + bottom * b)
    }

    /// Stretched so that its 1st and 99th percentiles become 0 and 1.
    fn normalised(&self) -> Grey {
        let mut sample: Vec<f32> = self.data.iter().step_by(7).copied().collect();
        sample.sort_by(f32::total_cmp);
        let lo = sample.get(sample.len() / 100).copied().unwrap_or(0.0);
        let hi = sample.get(sample.len() * 99 / 100).copied().unwrap_or(1.0);
        let scale = if hi > lo { 1.0 / (hi - lo) } else { 1.0 };
        Grey {
            width: self.width,
            height: self.height,
            data: self.data.iter().map(|v| (v - lo) * scale).collect(),
        }
    }

    /// A separable Gaussian blur, edges clamped.
    pub(crate) fn blurred(&self, sigma: f64) -> Grey {
        let radius = (3.0 * sigma).ceil() as isize;
        let kernel: Vec<f32> = (-radius..=radius)
            .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let total: f32 = kernel.iter().sum();
        let (w, h) = (self.width as isize, self.height as isize);
        let pass = |src: &[f32], dx: isize, dy: isize| -> Vec<f32> {
            let mut out = vec![0.0; src.len()];
            for v in 0..h {
                for u in 0..w {
                    let mut acc = 0.0;
                    for (k, c) in kernel.iter().enumerate() {
                        let o = k as isize - radius;
                        let uu = (u + o * dx).clamp(0, w - 1);
                        let vv = (v + o * dy).clamp(0, h - 1);
                        acc += c * src[(vv * w + uu) as usize];
                    }
                    out[(v * w + u) as usize] = acc / total;
                }
            }
            out
        };
        Grey {
            width: self.width,
            height: self.height,
            data: pass(&pass(&self.data, 1, 0), 0, 1),
        }
    }
}

/// Why a board was not found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NotFound {
    #[error("a {width}×{height} image is too small for a board")]
    TooSmall { width: usize, height: usize },
    #[error("no checkerboard corners in the image")]
    NoCorners,
    #[error(
        "found {found_cols}×{found_rows} of the board's {cols}×{rows} inner corners (the board is \
         not wholly in view, or not sharp enough)"
    )]
    Partial {
        found_cols: usize,
        found_rows: usize,
        cols: usize,
        rows: usize,
    },
    #[error(
        "corner {corner} lies {off_px:.1} px off the grid its neighbours make (blur, glare or \
         something over the board, or the board seen too obliquely?)"
    )]
    OffGrid { corner: usize, off_px: f64 },
    #[error(
        "found a {found_cols}×{found_rows} grid of corners, more than the board's {cols}×{rows}: \
         is --board right?"
    )]
    Larger {
        found_cols: usize,
        found_rows: usize,
        cols: usize,
        rows: usize,
    },
}

/// A corner candidate that passed the ring test.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    at: Vector2<f64>,
    /// The two line directions through it (unit, as lines: ±).
    lines: [Vector2<f64>; 2],
}

/// Blur scales tried, finest first.
const SCALES: [f64; 3] = [1.0, 1.8, 2.8];

/// Finds `board`'s inner corners in `image`, in [`Board::corners`]' order.
pub fn find_corners(image: &Grey, board: &Board) -> Result<Vec<Vector2<f64>>, NotFound> {
    if image.width < 32 || image.height < 32 || image.data.len() != image.width * image.height {
        return Err(NotFound::TooSmall {
            width: image.width,
            height: image.height,
        });
    }
    let normalised = image.normalised();
    let fine = normalised.blurred(0.8);
    let (gx, gy) = gradients(&fine);
    let mut best: Option<NotFound> = None;
    for sigma in SCALES {
        let scale = Scale::new(&normalised, sigma, &gx, &gy);
        let error = match scale.grid(board) {
            Ok((mut rows, candidates)) => {
                orient(&mut rows, board, &candidates, &fine);
                let corners = refined(&rows, &candidates, &gx, &gy);
                match off_grid(&corners, board.cols, board.rows) {
                    None => return Ok(corners),
                    Some((corner, off_px)) => NotFound::OffGrid { corner, off_px },
                }
            }
            Err(e) => e,
        };
        let rank = |e: &NotFound| match e {
            NotFound::Partial {
                found_cols,
                found_rows,
                ..
            } => found_cols * found_rows,
            NotFound::OffGrid { .. } => usize::MAX - 1,
            NotFound::Larger { .. } => usize::MAX,
            _ => 0,
        };
        if best.as_ref().is_none_or(|b| rank(&error) > rank(b)) {
            best = Some(error);
        }
    }
    Err(best.unwrap_or(NotFound::NoCorners))
}

/// The grid's corners refined once more, each with a window sized by its
/// grid neighbours.
fn refined(
    rows: &[Vec<usize>],
    candidates: &[Candidate],
    gx: &Grey,
    gy: &Grey,
) -> Vec<Vector2<f64>> {
    let (nr, nc) = (rows.len(), rows[0].len());
    let at = |r: usize, c: usize| candidates[rows[r][c]].at;
    let mut corners = Vec::with_capacity(nr * nc);
    for r in 0..nr {
        for c in 0..nc {
            let p = at(r, c);
            let mut spacing = f64::INFINITY;
            if r > 0 {
                spacing = spacing.min((at(r - 1, c) - p).norm());
            }
            if r + 1 < nr {
                spacing = spacing.min((at(r + 1, c) - p).norm());
            }
            if c > 0 {
                spacing = spacing.min((at(r, c - 1) - p).norm());
            }
            if c + 1 < nc {
                spacing = spacing.min((at(r, c + 1) - p).norm());
            }
            corners.push(refine(gx, gy, p, window(spacing)).unwrap_or(p));
        }
    }
    corners
}

/// The corner farthest off the grid its neighbours make, when it is more
/// than a quarter of the local spacing off: each corner against the
/// midpoint of its two neighbours along its row and its column, or (at an
/// edge) the line through the next two. A corner the refinement pulled
/// onto something else (glare, the board's outer edge) is caught here.
fn off_grid(corners: &[Vector2<f64>], cols: usize, rows: usize) -> Option<(usize, f64)> {
    let at = |r: usize, c: usize| corners[r * cols + c];
    let predict = |prev: Option<Vector2<f64>>,
                   next: Option<Vector2<f64>>,
                   next2: Option<Vector2<f64>>,
                   prev2: Option<Vector2<f64>>| match (prev, next) {
        (Some(a), Some(b)) => Some(((a + b) / 2.0, (b - a).norm() / 2.0)),
        (None, Some(b)) => next2.map(|b2| (2.0 * b - b2, (b2 - b).norm())),
        (Some(a), None) => prev2.map(|a2| (2.0 * a - a2, (a - a2).norm())),
        (None, None) => None,
    };
    let mut worst: Option<(usize, f64)> = None;
    for r in 0..rows {
        for c in 0..cols {
            let p = at(r, c);
            let get = |rr: isize, cc: isize| {
                (rr >= 0 && cc >= 0 && (rr as usize) < rows && (cc as usize) < cols)
                    .then(|| at(rr as usize, cc as usize))
            };
            let (ri, ci) = (r as isize, c as isize);
            for (prev, next, next2, prev2) in [
                (
                    get(ri, ci - 1),
                    get(ri, ci + 1),
                    get(ri, ci + 2),
                    get(ri, ci - 2),
                ),
                (
                    get(ri - 1, ci),
                    get(ri + 1, ci),
                    get(ri + 2, ci),
                    get(ri - 2, ci),
                ),
            ] {
                let Some((expected, spacing)) = predict(prev, next, next2, prev2) else {
                    continue;
                };
                let off = (p - expected).norm();
                if off > 0.25 * spacing && worst.is_none_or(|w| off > w.1) {
                    worst = Some((r * cols + c, off));
                }
            }
        }
    }
    worst
}

/// Half-size of the sub-pixel window for a grid spacing.
fn window(spacing: f64) -> isize {
    (0.6 * spacing).floor().clamp(2.0, 12.0) as isize
}

/// Central-difference gradients.
fn gradients(image: &Grey) -> (Grey, Grey) {
    let (w, h) = (image.width, image.height);
    let mut gx = vec![0.0; w * h];
    let mut gy = vec![0.0; w * h];
    for v in 1..h - 1 {
        for u in 1..w - 1 {
            gx[v * w + u] = 0.5 * (image.at(u + 1, v) - image.at(u - 1, v));
            gy[v * w + u] = 0.5 * (image.at(u, v + 1) - image.at(u, v - 1));
        }
    }
    let g = |data| Grey {
        width: w,
        height: h,
        data,
    };
    (g(gx), g(gy))
}

/// The images of one blur scale.
struct Scale<'a> {
    blurred: Grey,
    /// The saddle response `Ixy² − Ixx·Iyy` of `blurred`.
    response: Vec<f32>,
    gx: &'a Grey,
    gy: &'a Grey,
    /// Radius of the ring test, pixels.
    ring: f64,
    /// Half-size of the non-maximum suppression.
    suppress: usize,
    /// Pixels from the image's edge where no corner is looked for.
    margin: usize,
}

impl<'a> Scale<'a> {
    fn new(normalised: &Grey, sigma: f64, gx: &'a Grey, gy: &'a Grey) -> Self {
        let blurred = normalised.blurred(sigma);
        let (w, h) = (blurred.width, blurred.height);
        let mut response = vec![0.0f32; w * h];
        for v in 1..h - 1 {
            for u in 1..w - 1 {
                let c = blurred.at(u, v);
                let ixx = blurred.at(u + 1, v) - 2.0 * c + blurred.at(u - 1, v);
                let iyy = blurred.at(u, v + 1) - 2.0 * c + blurred.at(u, v - 1);
                let ixy = 0.25
                    * (blurred.at(u + 1, v + 1)
                        - blurred.at(u + 1, v - 1)
                        - blurred.at(u - 1, v + 1)
                        + blurred.at(u - 1, v - 1));
                response[v * w + u] = ixy * ixy - ixx * iyy;
            }
        }
        let ring = (2.5 * sigma).max(3.5);
        let suppress = ((2.0 * sigma).ceil() as usize).max(2);
        Self {
            blurred,
            response,
            gx,
            gy,
            ring,
            suppress,
            margin: (ring.ceil() as usize + 2).max(suppress),
        }
    }

    fn inside(&self, u: usize, v: usize) -> bool {
        u >= self.margin
            && v >= self.margin
            && u + self.margin < self.blurred.width
            && v + self.margin < self.blurred.height
    }

    /// Saddle maxima that pass the ring test, refined.
    fn candidates(&self, board: &Board) -> Vec<Candidate> {
        let (w, h) = (self.blurred.width, self.blurred.height);
        let r = self.suppress;
        let mut maxima = Vec::new();
        for v in self.margin..h.saturating_sub(self.margin) {
            for u in self.margin..w.saturating_sub(self.margin) {
                let value = self.response[v * w + u];
                if value <= 0.0 {
                    continue;
                }
                let mut is_max = true;
                'window: for vv in v - r..=v + r {
                    for uu in u - r..=u + r {
                        let o = self.response[vv * w + uu];
                        if o > value || (o == value && (vv, uu) < (v, u)) {
                            is_max = false;
                            break 'window;
                        }
                    }
                }
                if is_max {
                    maxima.push((value, u, v));
                }
            }
        }
        maxima.sort_by(|a, b| b.0.total_cmp(&a.0));
        maxima.truncate(3 * board.cols * board.rows + 100);
        // Saddles far weaker than the strongest are noise.
        let floor = maxima.first().map_or(0.0, |m| m.0 * 0.02);
        let mut found: Vec<Candidate> = maxima
            .iter()
            .filter(|m| m.0 >= floor)
            .filter_map(|&(_, u, v)| {
                let at = Vector2::new(u as f64, v as f64);
                Some(Candidate {
                    at,
                    lines: ring_test(&self.blurred, at, self.ring)?,
                })
            })
            .collect();
        // Each refined with a window sized by its nearest fellow.
        let positions: Vec<Vector2<f64>> = found.iter().map(|c| c.at).collect();
        for c in &mut found {
            let nearest = positions
                .iter()
                .map(|p| (p - c.at).norm())
                .filter(|d| *d > 0.5)
                .fold(f64::INFINITY, f64::min);
            if let Some(p) = refine(self.gx, self.gy, c.at, window(nearest.min(24.0))) {
                c.at = p;
            }
        }
        found
    }

    /// A corner near `p` that the candidates missed (a speckle's saddle
    /// can outshine a true corner's): the point the sub-pixel refinement
    /// settles on from `p`, with a window for a grid `spacing`, if it stays
    /// within `radius` and passes the ring test.
    fn probe(&self, p: Vector2<f64>, radius: f64, spacing: f64) -> Option<Candidate> {
        let at = refine(self.gx, self.gy, p, window(spacing))?;
        if (at - p).norm() > radius || !self.inside(at.x as usize, at.y as usize) {
            return None;
        }
        let lines = ring_test(&self.blurred, at, self.ring)?;
        Some(Candidate { at, lines })
    }

    /// The grid of candidate indices (rows of equal length) and the
    /// candidates, or why no grid fits.
    fn grid(&self, board: &Board) -> Result<(Vec<Vec<usize>>, Vec<Candidate>), NotFound> {
        let candidates = self.candidates(board);
        if candidates.len() < 9 {
            return Err(NotFound::NoCorners);
        }
        let mut largest = (0, 0);
        for seed in 0..candidates.len().min(40) {
            let mut grown = candidates.clone();
            let Some(rows) = self.grow(&mut grown, seed) else {
                continue;
            };
            let (nr, nc) = (rows.len(), rows[0].len());
            let (long, short) = (nc.max(nr), nc.min(nr));
            if long == board.cols.max(board.rows) && short == board.cols.min(board.rows) {
                return Ok((rows, grown));
            }
            if long > board.cols.max(board.rows) || short > board.cols.min(board.rows) {
                return Err(NotFound::Larger {
                    found_cols: long,
                    found_rows: short,
                    cols: board.cols,
                    rows: board.rows,
                });
            }
            if long * short > largest.0 * largest.1 {
                largest = (long, short);
            }
        }
        if largest.0 == 0 {
            return Err(NotFound::NoCorners);
        }
        Err(NotFound::Partial {
            found_cols: largest.0,
            found_rows: largest.1,
            cols: board.cols,
            rows: board.rows,
        })
    }

    /// The unused candidate nearest `p` within `radius`, else one probed
    /// for there (and added to `candidates`).
    fn take(
        &self,
        candidates: &mut Vec<Candidate>,
        used: &mut Vec<bool>,
        p: Vector2<f64>,
        radius: f64,
        spacing: f64,
    ) -> Option<usize> {
        let near = candidates
            .iter()
            .enumerate()
            .filter(|(i, c)| !used[*i] && (c.at - p).norm() < radius)
            .min_by(|a, b| (a.1.at - p).norm().total_cmp(&(b.1.at - p).norm()))
            .map(|(i, _)| i);
        let i = match near {
            Some(i) => i,
            None => {
                let c = self.probe(p, radius, spacing)?;
                // A probe that found a used corner found nothing new.
                if candidates
                    .iter()
                    .zip(used.iter())
                    .any(|(o, u)| *u && (o.at - c.at).norm() < 1.0)
                {
                    return None;
                }
                candidates.push(c);
                used.push(false);
                candidates.len() - 1
            }
        };
        used[i] = true;
        Some(i)
    }

    /// The grid grown from candidate `seed`, at least 3 × 3.
    fn grow(&self, candidates: &mut Vec<Candidate>, seed: usize) -> Option<Vec<Vec<usize>>> {
        let mut used = vec![false; candidates.len()];
        used[seed] = true;
        let s = candidates[seed];
        // The nearest unused candidate along each of the seed's four arms
        // (within 15° of its lines).
        let mut arms = [0usize; 4];
        for (k, d) in [s.lines[0], -s.lines[0], s.lines[1], -s.lines[1]]
            .iter()
            .enumerate()
        {
            arms[k] = candidates
                .iter()
                .enumerate()
                .filter(|(i, c)| {
                    let e = c.at - s.at;
                    let n = e.norm();
                    !used[*i] && n > 3.0 && e.dot(d) > n * 0.966
                })
                .min_by(|a, b| (a.1.at - s.at).norm().total_cmp(&(b.1.at - s.at).norm()))
                .map(|(i, _)| i)?;
            used[arms[k]] = true;
        }
        let [e, w, n, so] = arms;
        let steps = arms.map(|a| candidates[a].at - s.at);
        let lengths = steps.map(|v| v.norm());
        let balanced = |a: f64, b: f64| a / b <= 2.0 && b / a <= 2.0;
        if !balanced(lengths[0], lengths[1]) || !balanced(lengths[2], lengths[3]) {
            return None;
        }
        let shortest = lengths.iter().copied().fold(f64::INFINITY, f64::min);
        let mut rows = vec![vec![usize::MAX; 3]; 3];
        rows[1] = vec![w, seed, e];
        rows[0][1] = n;
        rows[2][1] = so;
        for (r, c, from, step) in [
            (0, 0, n, steps[1]),
            (0, 2, n, steps[0]),
            (2, 0, so, steps[1]),
            (2, 2, so, steps[0]),
        ] {
            let p = candidates[from].at + step;
            rows[r][c] = self.take(candidates, &mut used, p, 0.35 * shortest, shortest)?;
        }
        // Grow a side at a time while a whole row or column is found, each
        // corner predicted from the two before it.
        let mut open = [true; 4];
        while open.iter().any(|o| *o) {
            for (side, is_open) in open.iter_mut().enumerate() {
                if !*is_open {
                    continue;
                }
                let (nr, nc) = (rows.len(), rows[0].len());
                let (edge, inner): (Vec<usize>, Vec<usize>) = match side {
                    0 => (rows[0].clone(), rows[1].clone()),
                    1 => (rows[nr - 1].clone(), rows[nr - 2].clone()),
                    2 => (
                        rows.iter().map(|r| r[0]).collect(),
                        rows.iter().map(|r| r[1]).collect(),
                    ),
                    _ => (
                        rows.iter().map(|r| r[nc - 1]).collect(),
                        rows.iter().map(|r| r[nc - 2]).collect(),
                    ),
                };
                let mut line = Vec::with_capacity(edge.len());
                let mut taken = Vec::new();
                for (a, b) in edge.iter().zip(&inner) {
                    let step = candidates[*a].at - candidates[*b].at;
                    let p = candidates[*a].at + step;
                    let len = step.norm();
                    match self.take(candidates, &mut used, p, 0.35 * len, len) {
                        Some(i) => {
                            line.push(i);
                            taken.push(i);
                        }
                        None => break,
                    }
                }
                if line.len() < edge.len() {
                    // Give back what this incomplete line took.
                    for i in taken {
                        used[i] = false;
                    }
                    *is_open = false;
                    continue;
                }
                match side {
                    0 => rows.insert(0, line),
                    1 => rows.push(line),
                    2 => {
                        for (r, i) in rows.iter_mut().zip(line) {
                            r.insert(0, i);
                        }
                    }
                    _ => {
                        for (r, i) in rows.iter_mut().zip(line) {
                            r.push(i);
                        }
                    }
                }
            }
        }
        Some(rows)
    }
}

/// The ring test: on a ring of `radius` (± 1 px) around `at`, the intensity
/// changes between clearly high and clearly low (a dead band of a fifth of
/// the contrast either side of the mean, so that noise does not count)
/// exactly four times, the changes opposite in pairs; the two lines'
/// directions.
fn ring_test(image: &Grey, at: Vector2<f64>, radius: f64) -> Option<[Vector2<f64>; 2]> {
    const N: usize = 48;
    let tau = std::f64::consts::TAU;
    let pi = std::f64::consts::PI;
    // Each sample the mean over a pixel either side along the radius.
    let mut values = [0.0; N];
    for (k, value) in values.iter_mut().enumerate() {
        let a = tau * k as f64 / N as f64;
        let (c, s) = (a.cos(), a.sin());
        for r in [radius - 1.0, radius, radius + 1.0] {
            *value += image.sample(at.x + r * c, at.y + r * s)? / 3.0;
        }
    }
    let mean = values.iter().sum::<f64>() / N as f64;
    let (mut high, mut low, mut nh, mut nl) = (0.0, 0.0, 0u32, 0u32);
    for v in values {
        if v > mean {
            high += v;
            nh += 1;
        } else {
            low += v;
            nl += 1;
        }
    }
    if nh == 0 || nl == 0 {
        return None;
    }
    let contrast = high / f64::from(nh) - low / f64::from(nl);
    if contrast < 0.15 {
        return None;
    }
    let band = 0.2 * contrast;
    let state = |v: f64| {
        if v > mean + band {
            1
        } else if v < mean - band {
            -1
        } else {
            0
        }
    };
    let start = (0..N).find(|k| state(values[*k]) != 0)?;
    // Walk once around from a clear sample; at each change of clear state,
    // the crossing of the mean between the two clear samples.
    let mut crossings = Vec::with_capacity(4);
    let (mut last, mut last_state) = (start, state(values[start]));
    for step in 1..=N {
        let k = (start + step) % N;
        let s = state(values[k]);
        if s == 0 {
            continue;
        }
        if s != last_state {
            if crossings.len() == 4 {
                return None;
            }
            let mut j = last;
            let crossing = loop {
                let next = (j + 1) % N;
                let (a, b) = (values[j] - mean, values[next] - mean);
                if (a > 0.0) != (b > 0.0) {
                    break (j as f64 + a / (a - b)) * tau / N as f64;
                }
                j = next;
            };
            crossings.push(crossing);
            last_state = s;
        }
        last = k;
    }
    if crossings.len() != 4 {
        return None;
    }
    crossings.sort_by(f64::total_cmp);
    for k in 0..4 {
        let arc = (crossings[(k + 1) % 4] - crossings[k]).rem_euclid(tau);
        if arc < 0.3 {
            return None;
        }
    }
    let mut lines = [Vector2::zeros(); 2];
    for (k, line) in lines.iter_mut().enumerate() {
        let (a, b) = (crossings[k], crossings[k + 2]);
        if ((b - a) - pi).abs() > 0.35 {
            return None;
        }
        let m = 0.5 * (a + b - pi);
        *line = Vector2::new(m.cos(), m.sin());
    }
    Some(lines)
}

/// `cornerSubPix`: the point `c` with `Σ w·g·gᵀ (q − c) = 0` over a window
/// of half-size `half` around it, iterated from `start`; `None` when it
/// does not settle within the window.
fn refine(gx: &Grey, gy: &Grey, start: Vector2<f64>, half: isize) -> Option<Vector2<f64>> {
    let mut c = start;
    let s2 = (half as f64 * 0.6).powi(2) * 2.0;
    for _ in 0..40 {
        let mut a = Matrix2::zeros();
        let mut b = Vector2::zeros();
        for dv in -half..=half {
            for du in -half..=half {
                let q = c + Vector2::new(du as f64, dv as f64);
                let (Some(x), Some(y)) = (gx.sample(q.x, q.y), gy.sample(q.x, q.y)) else {
                    return None;
                };
                let weight = (-((du * du + dv * dv) as f64) / s2).exp();
                let g = Vector2::new(x, y);
                let ggt = g * g.transpose() * weight;
                a += ggt;
                b += ggt * q;
            }
        }
        let next = a.try_inverse()? * b;
        let step = (next - c).norm();
        c = next;
        if (c - start).norm() > half as f64 {
            return None;
        }
        if step < 0.001 {
            break;
        }
    }
    Some(c)
}

/// Puts `rows` in [`Board::corners`]' order (module docs, step 5).
fn orient(rows: &mut Vec<Vec<usize>>, board: &Board, candidates: &[Candidate], image: &Grey) {
    let at = |i: usize| candidates[i].at;
    if rows[0].len() != board.cols {
        let transposed: Vec<Vec<usize>> = (0..rows[0].len())
            .map(|c| rows.iter().map(|r| r[c]).collect())
            .collect();
        *rows = transposed;
    }
    let (nr, nc) = (rows.len(), rows[0].len());
    // Seen from the printed side: the column step turns clockwise (image y
    // down) into the row step.
    let col_step = at(rows[0][nc - 1]) - at(rows[0][0]);
    let row_step = at(rows[nr - 1][0]) - at(rows[0][0]);
    if col_step.x * row_step.y - col_step.y * row_step.x < 0.0 {
        rows.reverse();
    }
    let half_turn = |rows: &mut Vec<Vec<usize>>| {
        rows.reverse();
        for r in rows.iter_mut() {
            r.reverse();
        }
    };
    if (board.cols + board.rows) % 2 == 1 {
        // At corner (r, c) the squares along the diagonal through the
        // column and row steps are dark when r + c is even.
        let mut vote = 0.0;
        for r in 0..nr {
            for c in 0..nc {
                let p = at(rows[r][c]);
                let u = if c + 1 < nc {
                    at(rows[r][c + 1]) - p
                } else {
                    p - at(rows[r][c - 1])
                };
                let v = if r + 1 < nr {
                    at(rows[r + 1][c]) - p
                } else {
                    p - at(rows[r - 1][c])
                };
                let mean = |d: Vector2<f64>| {
                    let a = image.sample(p.x + 0.5 * d.x, p.y + 0.5 * d.y);
                    let b = image.sample(p.x - 0.5 * d.x, p.y - 0.5 * d.y);
                    a.zip(b).map(|(a, b)| a + b)
                };
                if let (Some(main), Some(anti)) = (mean(u + v), mean(u - v)) {
                    let sign = if (r + c) % 2 == 0 { 1.0 } else { -1.0 };
                    vote += sign * (anti - main);
                }
            }
        }
        if vote < 0.0 {
            half_turn(rows);
        }
    } else {
        let first = at(rows[0][0]);
        let last = at(rows[nr - 1][nc - 1]);
        if last.x + last.y < first.x + first.y {
            half_turn(rows);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::render::{Renderer, Truth, IR_SIZE};
    use super::super::testkit::BOARD;
    use super::*;
    use crate::geometry::Pose;

    fn errors(found: &[Vector2<f64>], truth: &[[f64; 2]]) -> (f64, f64) {
        assert_eq!(found.len(), truth.len());
        let e: Vec<f64> = found
            .iter()
            .zip(truth)
            .map(|(f, t)| (f - Vector2::new(t[0], t[1])).norm())
            .collect();
        let rms = (e.iter().map(|e| e * e).sum::<f64>() / e.len() as f64).sqrt();
        (rms, e.iter().copied().fold(0.0, f64::max))
    }

    #[test]
    fn finds_the_corners_in_colour_and_speckled_ir_in_order() {
        let renderer = Renderer::new(Truth::kinect_like(), BOARD);
        let truth = renderer.truth;
        let mut poses = renderer.random_poses(8, (0.6, 1.6), 3);
        // One board upside down: its print, not the image, orders the corners.
        let centre = nalgebra::Vector3::new(4.0 * BOARD.square_m, 2.5 * BOARD.square_m, 0.0);
        let half_turn = Pose::from_parts(
            (centre + centre).into(),
            nalgebra::UnitQuaternion::from_axis_angle(
                &nalgebra::Vector3::z_axis(),
                std::f64::consts::PI,
            ),
        );
        poses.push(poses[2] * half_turn);
        let (mut worst_color, mut worst_ir) = (0.0f64, 0.0f64);
        for (k, pose) in poses.iter().enumerate() {
            let view = renderer.view(pose, k as u64);
            let color = Grey::from_rgb(640, 480, &view.color.data);
            let found =
                find_corners(&color, &BOARD).unwrap_or_else(|e| panic!("view {k} colour: {e}"));
            let expected = Renderer::corners(&truth.color, &BOARD, &(truth.color_from_ir * pose));
            let (rms, max) = errors(&found, &expected);
            assert!(max < 0.5, "view {k} colour: rms {rms:.3} max {max:.3} px");
            worst_color = worst_color.max(rms);

            let ir = Grey::from_samples(IR_SIZE.0, IR_SIZE.1, &view.ir);
            let found = find_corners(&ir, &BOARD).unwrap_or_else(|e| panic!("view {k} IR: {e}"));
            let expected = Renderer::corners(&truth.ir, &BOARD, pose);
            let (rms, max) = errors(&found, &expected);
            assert!(max < 1.5, "view {k} IR: rms {rms:.3} max {max:.3} px");
            worst_ir = worst_ir.max(rms);
        }
        assert!(
            worst_color < 0.15,
            "colour corner rms up to {worst_color:.3} px"
        );
        // The lamp's speckle makes IR corners several times noisier.
        assert!(worst_ir < 0.45, "IR corner rms up to {worst_ir:.3} px");
    }

    #[test]
    fn a_board_partly_out_of_view_is_reported_not_guessed() {
        let renderer = Renderer::new(Truth::kinect_like(), BOARD);
        let pose = renderer.random_poses(1, (0.7, 0.7), 9)[0];
        let view = renderer.view(&pose, 1);
        let mut color = Grey::from_rgb(640, 480, &view.color.data);
        // Cover the right part of the image where the board is.
        let expected = Renderer::corners(
            &renderer.truth.color,
            &BOARD,
            &(renderer.truth.color_from_ir * pose),
        );
        let cut = expected.iter().map(|p| p[0]).sum::<f64>() / expected.len() as f64;
        for v in 0..480 {
            for u in cut as usize..640 {
                color.data[v * 640 + u] = 120.0;
            }
        }
        match find_corners(&color, &BOARD) {
            Err(NotFound::Partial {
                found_cols,
                found_rows,
                ..
            }) => {
                assert!(found_cols * found_rows < 54, "{found_cols}×{found_rows}");
            }
            other => panic!("expected a partial board, got {other:?}"),
        }
        let wrong = Board {
            cols: 7,
            rows: 5,
            ..BOARD
        };
        let whole = Grey::from_rgb(640, 480, &view.color.data);
        assert!(matches!(
            find_corners(&whole, &wrong),
            Err(NotFound::Larger { .. })
        ));
        let blank = Grey::from_samples(640, 480, &vec![90u8; 640 * 480]);
        assert_eq!(find_corners(&blank, &BOARD), Err(NotFound::NoCorners));
    }
}
