//! One camera's calibration from views of a planar checkerboard: Zhang's
//! method (Zhang 2000; the paper's §2.1, eqs. 1–2).
//!
//! 1. Per view, the homography from the board plane to the image (eq. 1):
//!    the normalised DLT (Hartley & Zisserman, alg. 4.2), then refined on
//!    the geometric error in the image by Levenberg–Marquardt.
//! 2. The closed-form intrinsics from the homographies (Zhang's §3.1, the
//!    image of the absolute conic `B = K⁻ᵀK⁻¹`), with zero skew imposed as
//!    one more equation (`B12 = 0`), as the Kinect's cameras have square
//!    pixel grids; so two views already determine it, three or more are
//!    asked for.
//! 3. Each view's board pose from its homography and the intrinsics, the
//!    rotation made orthonormal by SVD (Zhang's appendix C).
//! 4. Levenberg–Marquardt over everything (eq. 2): fx, fy, cx, cy, Brown
//!    distortion k1 k2 p1 p2 k3 (OpenCV's model, see
//!    [`crate::geometry::camera`]) and six pose parameters per view,
//!    starting from zero distortion.
//!
//! Uncertainty: the parameters' covariance is `s²·(JᵀJ)⁻¹` at the optimum,
//! with `s²` the residuals' variance (sum of squares over the redundancy
//! `m − n`): the corners are taken as equally precise and independent, as
//! in eq. 1.
//!
//! The least-squares solver is `lm.rs`'s, the Jacobian by central
//! differences per view.

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Point3, Rotation3, SMatrix, Vector2, Vector3};

use super::lm::{levenberg_marquardt, Blocks};
use crate::geometry::camera::{Distortion, Intrinsics};
use crate::geometry::Pose;

/// Number of intrinsic parameters: fx, fy, cx, cy, k1, k2, p1, p2, k3.
pub const INTRINSIC_PARAMS: usize = 9;

/// The intrinsic parameters' names, in [`CameraFit::sigma`]'s order.
pub const INTRINSIC_NAMES: [&str; INTRINSIC_PARAMS] =
    ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"];

/// A checkerboard: `cols × rows` inner corners, `square_m` apart.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    pub cols: usize,
    pub rows: usize,
    pub square_m: f64,
}

impl Board {
    /// The inner corners in the board's frame (metres, z = 0), row by row:
    /// corner `r·cols + c` at `(c·square, r·square)`.
    pub fn corners(&self) -> Vec<Point2<f64>> {
        (0..self.rows)
            .flat_map(|r| {
                (0..self.cols)
                    .map(move |c| Point2::new(c as f64 * self.square_m, r as f64 * self.square_m))
            })
            .collect()
    }
}

/// Why a calibration could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("{views} usable views of the board; Zhang's method needs at least {MIN_VIEWS}")]
    TooFewViews { views: usize },
    #[error("view {view} has {found} corners; the {cols}×{rows} board has {expected}")]
    CornerCount {
        view: usize,
        found: usize,
        expected: usize,
        cols: usize,
        rows: usize,
    },
    #[error("view {view}: no homography (the corners are degenerate: collinear or coincident)")]
    Homography { view: usize },
    #[error(
        "the views do not determine the intrinsics (the closed form gave no real focal length): \
         tilt the board differently between views"
    )]
    Degenerate,
    #[error("the adjustment did not converge to finite values")]
    Diverged,
}

/// Fewest views accepted.
pub const MIN_VIEWS: usize = 3;

/// The result of [`calibrate_camera`].
#[derive(Debug, Clone)]
pub struct CameraFit {
    pub intrinsics: Intrinsics,
    /// Standard deviations of fx, fy, cx, cy, k1, k2, p1, p2, k3
    /// ([`INTRINSIC_NAMES`]).
    pub sigma: [f64; INTRINSIC_PARAMS],
    /// `camera_from_board` of each view.
    pub board_poses: Vec<Pose>,
    /// Reprojection RMS over all corners, pixels (per coordinate pair:
    /// `sqrt(Σ|e|² / corners)`, as OpenCV reports it).
    pub rms_px: f64,
    /// The same per view.
    pub view_rms_px: Vec<f64>,
    /// Levenberg–Marquardt iterations of the final adjustment.
    pub iterations: usize,
    /// The adjusted parameters with their covariance, `None` when the
    /// adjustment left them undetermined.
    pub uncertainty: Option<Uncertainty>,
}

/// A camera's adjusted parameters with their covariance: its intrinsics
/// (fx fy cx cy k1 k2 p1 p2 k3), then one `camera_from_board` pose per view
/// (rotation vector, translation), as the adjustment held them; for carrying
/// their uncertainty into fits that use them (eq. 14's c2, c3).
#[derive(Debug, Clone)]
pub struct Uncertainty {
    pub values: DVector<f64>,
    pub covariance: DMatrix<f64>,
}

impl Uncertainty {
    /// The intrinsics and poses that parameter vector `values` holds.
    pub fn model(&self, values: &DVector<f64>) -> (Intrinsics, Vec<Pose>) {
        let views = (values.len() - INTRINSIC_PARAMS) / 6;
        (
            intrinsics_of(values, 0),
            (0..views)
                .map(|k| pose_of(values, INTRINSIC_PARAMS + 6 * k))
                .collect(),
        )
    }
}

/// Calibrates one camera from `views`, each the board's corners in pixels
/// in [`Board::corners`]' order.
pub fn calibrate_camera(board: &Board, views: &[Vec<Vector2<f64>>]) -> Result<CameraFit, FitError> {
    let object = board.corners();
    if views.len() < MIN_VIEWS {
        return Err(FitError::TooFewViews { views: views.len() });
    }
    for (view, v) in views.iter().enumerate() {
        if v.len() != object.len() {
            return Err(FitError::CornerCount {
                view,
                found: v.len(),
                expected: object.len(),
                cols: board.cols,
                rows: board.rows,
            });
        }
    }
    let homographies = views
        .iter()
        .enumerate()
        .map(|(view, v)| homography(&object, v).ok_or(FitError::Homography { view }))
        .collect::<Result<Vec<_>, _>>()?;
    let (fx, fy, cx, cy) = closed_form_intrinsics(&homographies).ok_or(FitError::Degenerate)?;
    let k = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
    let poses: Vec<Pose> = homographies
        .iter()
        .map(|h| pose_from_homography(&k, h).ok_or(FitError::Degenerate))
        .collect::<Result<_, _>>()?;

    let mut x = DVector::zeros(INTRINSIC_PARAMS + 6 * views.len());
    x.as_mut_slice()[..4].copy_from_slice(&[fx, fy, cx, cy]);
    for (i, pose) in poses.iter().enumerate() {
        put_pose(&mut x, INTRINSIC_PARAMS + 6 * i, pose);
    }
    let problem = Reprojection {
        object: &object,
        views,
    };
    let solution = levenberg_marquardt(&problem, x, 200);
    let x = &solution.x;
    if !x.iter().all(|v| v.is_finite()) {
        return Err(FitError::Diverged);
    }
    let squares = problem.block_squares(x);
    let total: f64 = squares.iter().sum();
    let covariance = solution.covariance(total);
    let mut sigma = [f64::NAN; INTRINSIC_PARAMS];
    if let Some(c) = &covariance {
        for (j, s) in sigma.iter_mut().enumerate() {
            *s = c[(j, j)].max(0.0).sqrt();
        }
    }
    Ok(CameraFit {
        intrinsics: intrinsics_of(x, 0),
        sigma,
        board_poses: (0..views.len())
            .map(|i| pose_of(x, INTRINSIC_PARAMS + 6 * i))
            .collect(),
        rms_px: (total / (views.len() * object.len()) as f64).sqrt(),
        view_rms_px: squares
            .iter()
            .map(|s| (s / object.len() as f64).sqrt())
            .collect(),
        iterations: solution.iterations,
        uncertainty: covariance.map(|covariance| Uncertainty {
            values: x.clone(),
            covariance,
        }),
    })
}

/// The intrinsics in `x[at..at + 9]`: fx fy cx cy k1 k2 p1 p2 k3.
pub(crate) fn intrinsics_of(x: &DVector<f64>, at: usize) -> Intrinsics {
    let p = &x.as_slice()[at..at + INTRINSIC_PARAMS];
    Intrinsics {
        fx: p[0],
        fy: p[1],
        cx: p[2],
        cy: p[3],
        distortion: Distortion::from_opencv([p[4], p[5], p[6], p[7], p[8]]),
    }
}

/// Writes `camera` into `x[at..at + 9]` ([`intrinsics_of`]'s order).
pub(crate) fn put_intrinsics(x: &mut DVector<f64>, at: usize, camera: &Intrinsics) {
    let d = camera.distortion.to_opencv();
    x.as_mut_slice()[at..at + INTRINSIC_PARAMS].copy_from_slice(&[
        camera.fx, camera.fy, camera.cx, camera.cy, d[0], d[1], d[2], d[3], d[4],
    ]);
}

/// The pose in `x[at..at + 6]`: rotation vector, then translation.
pub(crate) fn pose_of(x: &DVector<f64>, at: usize) -> Pose {
    let p = &x.as_slice()[at..at + 6];
    Pose::new(
        Vector3::new(p[3], p[4], p[5]),
        Vector3::new(p[0], p[1], p[2]),
    )
}

/// Writes `pose` into `x[at..at + 6]` ([`pose_of`]'s order).
pub(crate) fn put_pose(x: &mut DVector<f64>, at: usize, pose: &Pose) {
    let r = pose.rotation.scaled_axis();
    let t = pose.translation.vector;
    x.as_mut_slice()[at..at + 6].copy_from_slice(&[r.x, r.y, r.z, t.x, t.y, t.z]);
}

/// The reprojection error of eq. 2 over all views, a block per view.
struct Reprojection<'a> {
    object: &'a [Point2<f64>],
    views: &'a [Vec<Vector2<f64>>],
}

impl Blocks for Reprojection<'_> {
    fn blocks(&self) -> usize {
        self.views.len()
    }

    fn block_len(&self, _: usize) -> usize {
        2 * self.object.len()
    }

    fn affects(&self, param: usize, view: usize) -> bool {
        param < INTRINSIC_PARAMS || (param - INTRINSIC_PARAMS) / 6 == view
    }

    fn block_residuals(&self, x: &DVector<f64>, view: usize, out: &mut [f64]) {
        reproject(
            &intrinsics_of(x, 0),
            &pose_of(x, INTRINSIC_PARAMS + 6 * view),
            self.object,
            &self.views[view],
            out,
        );
    }
}

/// Residuals (projected − measured, u then v per corner) of the board
/// corners `object` seen at `camera_from_board` as `measured`.
pub(crate) fn reproject(
    camera: &Intrinsics,
    camera_from_board: &Pose,
    object: &[Point2<f64>],
    measured: &[Vector2<f64>],
    out: &mut [f64],
) {
    for (k, (p, m)) in object.iter().zip(measured).enumerate() {
        let c = camera_from_board * Point3::new(p.x, p.y, 0.0);
        // A corner behind the camera costs as much as one far off the image.
        let (u, v) = camera.project(&c).unwrap_or((1e6, 1e6));
        out[2 * k] = u - m.x;
        out[2 * k + 1] = v - m.y;
    }
}

/// The homography `H` with `image ~ H·(X, Y, 1)` for board points `object`
/// (eq. 1): normalised DLT, then the geometric error in the image refined.
/// `None` when the points do not determine one.
pub fn homography(object: &[Point2<f64>], image: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if object.len() < 4 || object.len() != image.len() {
        return None;
    }
    let to_2d: Vec<Vector2<f64>> = object.iter().map(|p| p.coords).collect();
    let (t_obj, t_img) = (normalizing(&to_2d)?, normalizing(image)?);
    let mut a = DMatrix::zeros(2 * object.len(), 9);
    for (k, (p, q)) in to_2d.iter().zip(image).enumerate() {
        let p = t_obj * p.push(1.0);
        let q = t_img * q.push(1.0);
        let (x, y, u, v) = (p.x, p.y, q.x / q.z, q.y / q.z);
        let rows = [
            [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u],
            [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v],
        ];
        for (i, row) in rows.iter().enumerate() {
            for (c, value) in row.iter().enumerate() {
                a[(2 * k + i, c)] = *value;
            }
        }
    }
    // The right singular vector of the smallest singular value; through the
    // 9×9 AᵀA, whose eigenvectors are A's right singular vectors.
    let ata = a.transpose() * &a;
    let eigen = ata.symmetric_eigen();
    let (min_index, _) = eigen
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = eigen.eigenvectors.column(min_index);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let h = t_img.try_inverse()? * hn * t_obj;
    if h[(2, 2)].abs() < 1e-300 || !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    let h = h / h[(2, 2)];
    let refined = levenberg_marquardt(
        &HomographyError {
            object: &to_2d,
            image,
        },
        DVector::from_iterator(8, h.iter().take(8).copied()),
        50,
    );
    let mut m = Matrix3::identity();
    for (k, v) in refined.x.iter().enumerate() {
        m[k] = *v;
    }
    // nalgebra is column-major: the 8 entries went in column by column, as
    // they came out.
    m[(2, 2)] = 1.0;
    m.iter().all(|v| v.is_finite()).then_some(m)
}

/// Hartley's normalisation: centroid to the origin, mean distance √2.
fn normalizing(points: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    let n = points.len() as f64;
    let c = points.iter().sum::<Vector2<f64>>() / n;
    let mean = points.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
    if mean < 1e-12 {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / mean;
    Some(Matrix3::new(
        s,
        0.0,
        -s * c.x,
        0.0,
        s,
        -s * c.y,
        0.0,
        0.0,
        1.0,
    ))
}

/// The homography's image error, its 8 free entries in column order.
struct HomographyError<'a> {
    object: &'a [Vector2<f64>],
    image: &'a [Vector2<f64>],
}

impl HomographyError<'_> {
    fn matrix(x: &DVector<f64>) -> Matrix3<f64> {
        let mut m = Matrix3::identity();
        for k in 0..8 {
            m[k] = x[k];
        }
        m[(2, 2)] = 1.0;
        m
    }
}

impl Blocks for HomographyError<'_> {
    fn blocks(&self) -> usize {
        1
    }

    fn block_len(&self, _: usize) -> usize {
        2 * self.object.len()
    }

    fn affects(&self, _: usize, _: usize) -> bool {
        true
    }

    fn block_residuals(&self, x: &DVector<f64>, _: usize, out: &mut [f64]) {
        let h = Self::matrix(x);
        for (k, (p, q)) in self.object.iter().zip(self.image).enumerate() {
            let w = h * p.push(1.0);
            out[2 * k] = w.x / w.z - q.x;
            out[2 * k + 1] = w.y / w.z - q.y;
        }
    }
}

/// Zhang's closed form (his §3.1 and appendix B) with zero skew: `(fx, fy,
/// cx, cy)`, or `None` when the views do not determine them.
pub fn closed_form_intrinsics(homographies: &[Matrix3<f64>]) -> Option<(f64, f64, f64, f64)> {
    // v_ij of h_i, h_j (columns of H): b·v_ij = h_iᵀ B h_j with
    // b = (B11, B12, B22, B13, B23, B33).
    let v = |h: &Matrix3<f64>, i: usize, j: usize| {
        let (hi, hj) = (h.column(i), h.column(j));
        SMatrix::<f64, 1, 6>::new(
            hi[0] * hj[0],
            hi[0] * hj[1] + hi[1] * hj[0],
            hi[1] * hj[1],
            hi[2] * hj[0] + hi[0] * hj[2],
            hi[2] * hj[1] + hi[1] * hj[2],
            hi[2] * hj[2],
        )
    };
    let mut rows: Vec<SMatrix<f64, 1, 6>> = Vec::new();
    for h in homographies {
        // Scale each homography so that the equations weigh alike.
        let h = h / h.norm();
        rows.push(v(&h, 0, 1));
        rows.push(v(&h, 0, 0) - v(&h, 1, 1));
    }
    // Zero skew: B12 = 0, weighted like one view's equations.
    let weight = rows.iter().map(nalgebra::Matrix::norm).sum::<f64>() / rows.len() as f64;
    rows.push(SMatrix::<f64, 1, 6>::new(0.0, weight, 0.0, 0.0, 0.0, 0.0));
    let mut vtv = SMatrix::<f64, 6, 6>::zeros();
    for r in &rows {
        vtv += r.transpose() * r;
    }
    let eigen = vtv.symmetric_eigen();
    let mut order: Vec<usize> = (0..6).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[a].total_cmp(&eigen.eigenvalues[b]));
    // b is the null vector; a second (near-)null direction means the views
    // leave the intrinsics undetermined (too few distinct board tilts).
    if eigen.eigenvalues[order[1]] <= 1e-9 * eigen.eigenvalues[order[5]] {
        return None;
    }
    let mut b = eigen.eigenvectors.column(order[0]).into_owned();
    if b[0] < 0.0 {
        b = -b;
    }
    let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
    let den = b11 * b22 - b12 * b12;
    if b11 <= 0.0 || den <= 0.0 {
        return None;
    }
    let cy = (b12 * b13 - b11 * b23) / den;
    let lambda = b33 - (b13 * b13 + cy * (b12 * b13 - b11 * b23)) / b11;
    if lambda / b11 <= 0.0 {
        return None;
    }
    let fx = (lambda / b11).sqrt();
    let fy = (lambda * b11 / den).sqrt();
    let skew = -b12 * fx * fx * fy / lambda;
    let cx = skew * cy / fy - b13 * fx * fx / lambda;
    [fx, fy, cx, cy]
        .iter()
        .all(|v| v.is_finite())
        .then_some((fx, fy, cx, cy))
}

/// `camera_from_board` from a view's homography and the intrinsics `k`
/// (Zhang's §3.1), its rotation the nearest orthonormal one; the board in
/// front of the camera.
pub fn pose_from_homography(k: &Matrix3<f64>, h: &Matrix3<f64>) -> Option<Pose> {
    let m = k.try_inverse()? * h;
    let (c1, c2, c3) = (m.column(0), m.column(1), m.column(2));
    let scale = 1.0 / c1.norm();
    // The board is in front: t.z > 0.
    let scale = if c3.z * scale < 0.0 { -scale } else { scale };
    let r1 = c1 * scale;
    let r2 = c2 * scale;
    let r3 = r1.cross(&r2);
    let q = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = q.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        r = -r;
    }
    let rotation = Rotation3::from_matrix_unchecked(r);
    let t = c3 * scale;
    Some(Pose::from_parts(
        t.into(),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
    ))
}

#[cfg(test)]
mod tests {
    use super::super::testkit::{board_pose, color_camera, seen, BOARD};
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::Normal;

    /// `n` board poses 0.5–1.2 m away, tilted up to 40°, the whole board in
    /// the image; and its corners seen from each with `noise_px` Gaussian
    /// noise.
    fn views(
        camera: &Intrinsics,
        n: usize,
        noise_px: f64,
        seed: u64,
    ) -> (Vec<Pose>, Vec<Vec<Vector2<f64>>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, noise_px).unwrap();
        let mut poses = Vec::new();
        let mut all = Vec::new();
        while poses.len() < n {
            let pose = board_pose(&mut rng, (0.35, 0.25));
            let corners = seen(camera, &pose, 480.0, &noise, &mut rng);
            if let Some(c) = corners {
                poses.push(pose);
                all.push(c);
            }
        }
        (poses, all)
    }

    #[test]
    fn homography_maps_the_board_exactly_without_noise() {
        let camera = Intrinsics {
            distortion: Distortion::default(),
            ..color_camera()
        };
        let (_, views) = views(&camera, 1, 0.0, 3);
        let object = BOARD.corners();
        let h = homography(&object, &views[0]).unwrap();
        for (p, q) in object.iter().zip(&views[0]) {
            let w = h * p.coords.push(1.0);
            assert!((w.xy() / w.z - q).norm() < 1e-8, "{w} vs {q}");
        }
    }

    #[test]
    fn noise_free_views_give_back_the_camera() {
        let camera = color_camera();
        let (poses, views) = views(&camera, 8, 0.0, 1);
        let fit = calibrate_camera(&BOARD, &views).unwrap();
        let k = fit.intrinsics;
        assert!(
            (k.fx - camera.fx).abs() < 1e-4 && (k.fy - camera.fy).abs() < 1e-4,
            "{k:?}"
        );
        assert!(
            (k.cx - camera.cx).abs() < 1e-4 && (k.cy - camera.cy).abs() < 1e-4,
            "{k:?}"
        );
        for (a, b) in k
            .distortion
            .to_opencv()
            .iter()
            .zip(camera.distortion.to_opencv())
        {
            assert!((a - b).abs() < 1e-5, "{:?}", k.distortion);
        }
        assert!(fit.rms_px < 1e-6, "{}", fit.rms_px);
        for (a, b) in fit.board_poses.iter().zip(&poses) {
            let d = a.inverse() * b;
            assert!(d.translation.vector.norm() < 1e-7 && d.rotation.angle() < 1e-7);
        }
    }

    #[test]
    fn noisy_views_come_back_within_tolerance_and_honest_sigma() {
        // 20 seeds of 25 views with 0.1 px corner noise: fx, fy within 0.3 %,
        // cx, cy within 1.5 px; the errors over seeds scaled by the reported σ
        // have a mean square near 1 and nearly all lie within 3σ.
        let camera = color_camera();
        let noise = 0.1;
        let truth_values = [camera.fx, camera.fy, camera.cx, camera.cy];
        let seeds = 20;
        let mut z2 = [0.0; 4];
        let mut within = 0;
        for seed in 0..seeds {
            let (_, views) = views(&camera, 25, noise, 100 + seed);
            let fit = calibrate_camera(&BOARD, &views).unwrap();
            let k = fit.intrinsics;
            let got = [k.fx, k.fy, k.cx, k.cy];
            let err: Vec<f64> = got.iter().zip(truth_values).map(|(g, t)| g - t).collect();
            assert!(
                err[0].abs() < 0.003 * camera.fx && err[1].abs() < 0.003 * camera.fy,
                "seed {seed}: {k:?}"
            );
            assert!(
                err[2].abs() < 1.5 && err[3].abs() < 1.5,
                "seed {seed}: {k:?}"
            );
            // The fit's RMS is the noise's (per corner, 2D: √2·σ).
            let expected_rms = noise * std::f64::consts::SQRT_2;
            assert!(
                (fit.rms_px / expected_rms - 1.0).abs() < 0.15,
                "seed {seed}: rms {} against {expected_rms}",
                fit.rms_px
            );
            for i in 0..4 {
                let z = err[i] / fit.sigma[i];
                z2[i] += z * z / seeds as f64;
                within += usize::from(z.abs() < 3.0);
            }
        }
        for (i, z) in z2.iter().enumerate() {
            assert!(
                (0.3..3.0).contains(z),
                "{}: mean squared error/σ {z:.2}",
                INTRINSIC_NAMES[i]
            );
        }
        let all = 4 * seeds as usize;
        assert!(within >= all * 95 / 100, "{within} of {all} within 3σ");
    }

    #[test]
    fn too_few_views_or_a_wrong_corner_count_is_refused() {
        let (_, mut views) = views(&color_camera(), 3, 0.1, 7);
        assert_eq!(
            calibrate_camera(&BOARD, &views[..2]).unwrap_err(),
            FitError::TooFewViews { views: 2 }
        );
        views[1].pop();
        let e = calibrate_camera(&BOARD, &views).unwrap_err();
        assert!(
            matches!(
                e,
                FitError::CornerCount {
                    view: 1,
                    found: 53,
                    expected: 54,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("9×6"), "{e}");
    }

    #[test]
    fn one_pose_seen_three_times_is_degenerate_not_a_guess() {
        let (_, views) = views(&color_camera(), 1, 0.0, 11);
        let same = vec![views[0].clone(), views[0].clone(), views[0].clone()];
        assert_eq!(
            calibrate_camera(&BOARD, &same).unwrap_err(),
            FitError::Degenerate
        );
    }
}
