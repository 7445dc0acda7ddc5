//! The stereo calibration of the IR (depth) and colour cameras (§2.1): the
//! paper's dω, dφ, dκ, dx, dy, dz as `color_from_depth`, refined jointly
//! with both cameras' intrinsics over every view.
//!
//! Each camera is first calibrated alone by Zhang's method on all the views
//! it saw ([`super::zhang`]); `color_from_depth` starts as the mean over the
//! views both saw of `color_from_board · board_from_ir`. Then one
//! Levenberg–Marquardt adjusts the reprojection error of every corner in both
//! cameras (eq. 2 for the pair): the two sets of intrinsics, `color_from_depth`
//! and one board pose per view in the IR camera's frame, so that a view seen
//! by one camera only still constrains that camera's intrinsics. This is
//! OpenCV's `stereoCalibrate` without `CALIB_FIX_INTRINSIC`, with the views
//! of one camera added.
//!
//! The two cameras' corners are not equally precise (a dim, speckled IR
//! image gives corners several times noisier than the colour image's), so
//! each camera's residuals are weighted by the inverse of the noise its own
//! calibration left, `σ̂ = sqrt(Σe² / redundancy)`: the covariance
//! `s²·(JᵀJ)⁻¹` of the weighted problem (s² near 1) is then honest for both
//! cameras, as one common `s²` would not be. The uncertainty of ω, φ, κ is carried from the rotation vector's through
//! the Jacobian of the angles.

use nalgebra::{DMatrix, DVector, Point2, Rotation3, UnitQuaternion, Vector2, Vector3};

use super::lm::{levenberg_marquardt, Blocks};
use super::zhang::{
    calibrate_camera, intrinsics_of, pose_of, put_intrinsics, put_pose, reproject, Board,
    CameraFit, FitError, Uncertainty, INTRINSIC_PARAMS,
};
use crate::geometry::camera::Intrinsics;
use crate::geometry::se3::opk_from_rotation;
use crate::geometry::Pose;

/// One board pose: its corners as each camera saw them, where it did.
#[derive(Debug, Clone, Default)]
pub struct StereoView {
    pub color: Option<Vec<Vector2<f64>>>,
    pub ir: Option<Vec<Vector2<f64>>>,
}

/// Which camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Camera {
    Color,
    Ir,
}

impl std::fmt::Display for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Camera::Color => "colour",
            Camera::Ir => "IR",
        })
    }
}

/// Why a stereo calibration could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StereoError {
    #[error("the {camera} camera: {source}")]
    Camera { camera: Camera, source: FitError },
    #[error("no view has the board in both cameras: the stereo pair needs at least one")]
    NoPairs,
    #[error("the joint adjustment did not converge to finite values")]
    Diverged,
}

/// The result of [`calibrate_stereo`].
#[derive(Debug, Clone)]
pub struct StereoFit {
    /// Each camera calibrated alone, the start of the joint adjustment.
    pub color_alone: CameraFit,
    pub ir_alone: CameraFit,
    /// The jointly adjusted intrinsics and their standard deviations
    /// ([`super::zhang::INTRINSIC_NAMES`]' order).
    pub color: Intrinsics,
    pub color_sigma: [f64; INTRINSIC_PARAMS],
    pub ir: Intrinsics,
    pub ir_sigma: [f64; INTRINSIC_PARAMS],
    /// `X_color = color_from_depth · X_ir`.
    pub color_from_depth: Pose,
    /// Standard deviations of ω, φ, κ (radians; `R = Rz(κ)·Ry(φ)·Rx(ω)`) and
    /// of the translation's x, y, z (metres).
    pub color_from_depth_sigma: [f64; 6],
    /// Views with the board in both cameras.
    pub pairs: usize,
    /// Reprojection RMS of every corner of the joint adjustment, pixels.
    pub rms_px: f64,
    /// The same per camera: colour, IR.
    pub camera_rms_px: [f64; 2],
    /// The board's pose in the IR camera in each view (`ir_from_board`).
    pub ir_from_board: Vec<Pose>,
    /// The IR intrinsics and those poses with their joint covariance.
    pub ir_uncertainty: Option<Uncertainty>,
    /// The same per view and camera, `None` where a camera did not see it.
    pub view_rms_px: Vec<[Option<f64>; 2]>,
    pub iterations: usize,
}

/// Where the parameters sit in the joint adjustment's vector.
const COLOR_AT: usize = 0;
const IR_AT: usize = INTRINSIC_PARAMS;
const EXTRINSIC_AT: usize = 2 * INTRINSIC_PARAMS;
const POSES_AT: usize = EXTRINSIC_AT + 6;

/// Calibrates both cameras and the pair from `views`.
pub fn calibrate_stereo(board: &Board, views: &[StereoView]) -> Result<StereoFit, StereoError> {
    let alone = |camera: Camera| {
        let seen: Vec<Vec<Vector2<f64>>> = views
            .iter()
            .filter_map(|v| match camera {
                Camera::Color => v.color.clone(),
                Camera::Ir => v.ir.clone(),
            })
            .collect();
        calibrate_camera(board, &seen).map_err(|source| StereoError::Camera { camera, source })
    };
    let color_alone = alone(Camera::Color)?;
    let ir_alone = alone(Camera::Ir)?;

    // Each camera's board poses, by view.
    let mut color_poses = vec![None; views.len()];
    let mut ir_poses = vec![None; views.len()];
    let (mut c, mut i) = (0, 0);
    for (k, v) in views.iter().enumerate() {
        if v.color.is_some() {
            color_poses[k] = Some(color_alone.board_poses[c]);
            c += 1;
        }
        if v.ir.is_some() {
            ir_poses[k] = Some(ir_alone.board_poses[i]);
            i += 1;
        }
    }
    let estimates: Vec<Pose> = color_poses
        .iter()
        .zip(&ir_poses)
        .filter_map(|(c, i)| Some(c.as_ref()? * i.as_ref()?.inverse()))
        .collect();
    if estimates.is_empty() {
        return Err(StereoError::NoPairs);
    }
    let color_from_depth = mean_pose(&estimates);

    let mut x = DVector::zeros(POSES_AT + 6 * views.len());
    put_intrinsics(&mut x, COLOR_AT, &color_alone.intrinsics);
    put_intrinsics(&mut x, IR_AT, &ir_alone.intrinsics);
    put_pose(&mut x, EXTRINSIC_AT, &color_from_depth);
    for k in 0..views.len() {
        let ir_from_board = match (&ir_poses[k], &color_poses[k]) {
            (Some(p), _) => *p,
            (None, Some(p)) => color_from_depth.inverse() * p,
            (None, None) => Pose::identity(),
        };
        put_pose(&mut x, POSES_AT + 6 * k, &ir_from_board);
    }
    let object = board.corners();
    let observations: Vec<Observation> = views
        .iter()
        .enumerate()
        .flat_map(|(view, v)| {
            let c = v.color.as_ref().map(|corners| Observation {
                view,
                camera: Camera::Color,
                corners,
            });
            let i = v.ir.as_ref().map(|corners| Observation {
                view,
                camera: Camera::Ir,
                corners,
            });
            c.into_iter().chain(i)
        })
        .collect();
    let noise = |fit: &CameraFit| {
        let corners = fit.view_rms_px.len() * object.len();
        let redundancy = (2 * corners).saturating_sub(INTRINSIC_PARAMS + 6 * fit.view_rms_px.len());
        let sum = fit.rms_px * fit.rms_px * corners as f64;
        (sum / redundancy.max(1) as f64).sqrt().max(1e-6)
    };
    let problem = Joint {
        object: &object,
        observations: &observations,
        weight: [1.0 / noise(&color_alone), 1.0 / noise(&ir_alone)],
    };
    let solution = levenberg_marquardt(&problem, x, 200);
    let x = &solution.x;
    if !x.iter().all(|v| v.is_finite()) {
        return Err(StereoError::Diverged);
    }
    let squares = problem.block_squares(x);
    let total: f64 = squares.iter().sum();
    let covariance = solution.covariance(total);
    let sigma_at = |at: usize| {
        let mut s = [f64::NAN; INTRINSIC_PARAMS];
        if let Some(c) = &covariance {
            for (j, v) in s.iter_mut().enumerate() {
                *v = c[(at + j, at + j)].max(0.0).sqrt();
            }
        }
        s
    };
    let color_from_depth = pose_of(x, EXTRINSIC_AT);
    let mut extrinsic_sigma = [f64::NAN; 6];
    if let Some(c) = &covariance {
        // ω φ κ from the rotation vector: Σ_opk = J·Σ_rv·Jᵀ.
        let rv = Vector3::new(x[EXTRINSIC_AT], x[EXTRINSIC_AT + 1], x[EXTRINSIC_AT + 2]);
        let opk =
            |v: &Vector3<f64>| Vector3::from(opk_from_rotation(&Rotation3::from_scaled_axis(*v)));
        let mut j = nalgebra::Matrix3::zeros();
        for col in 0..3 {
            let mut e = Vector3::zeros();
            e[col] = 1e-7;
            j.set_column(col, &((opk(&(rv + e)) - opk(&(rv - e))) / 2e-7));
        }
        let rv_cov = c
            .fixed_view::<3, 3>(EXTRINSIC_AT, EXTRINSIC_AT)
            .into_owned();
        let opk_cov = j * rv_cov * j.transpose();
        for k in 0..3 {
            extrinsic_sigma[k] = opk_cov[(k, k)].max(0.0).sqrt();
            let t = EXTRINSIC_AT + 3 + k;
            extrinsic_sigma[3 + k] = c[(t, t)].max(0.0).sqrt();
        }
    }
    // Reprojection errors in pixels: the weights taken back out.
    let mut view_rms_px = vec![[None, None]; views.len()];
    let mut camera_sum = [0.0; 2];
    let mut camera_count = [0usize; 2];
    for (o, s) in observations.iter().zip(&squares) {
        let slot = usize::from(o.camera == Camera::Ir);
        let pixels = s / (problem.weight[slot] * problem.weight[slot]);
        view_rms_px[o.view][slot] = Some((pixels / object.len() as f64).sqrt());
        camera_sum[slot] += pixels;
        camera_count[slot] += object.len();
    }
    let camera_rms_px = [0, 1].map(|k| (camera_sum[k] / camera_count[k].max(1) as f64).sqrt());
    let ir_from_board = (0..views.len())
        .map(|k| pose_of(x, POSES_AT + 6 * k))
        .collect();
    let ir_uncertainty = covariance.as_ref().map(|c| {
        let index: Vec<usize> = (IR_AT..IR_AT + INTRINSIC_PARAMS)
            .chain(POSES_AT..POSES_AT + 6 * views.len())
            .collect();
        Uncertainty {
            values: DVector::from_iterator(index.len(), index.iter().map(|i| x[*i])),
            covariance: DMatrix::from_fn(index.len(), index.len(), |i, j| c[(index[i], index[j])]),
        }
    });
    Ok(StereoFit {
        color: intrinsics_of(x, COLOR_AT),
        color_sigma: sigma_at(COLOR_AT),
        ir: intrinsics_of(x, IR_AT),
        ir_sigma: sigma_at(IR_AT),
        color_from_depth,
        color_from_depth_sigma: extrinsic_sigma,
        pairs: estimates.len(),
        rms_px: ((camera_sum[0] + camera_sum[1]) / (observations.len() * object.len()) as f64)
            .sqrt(),
        camera_rms_px,
        ir_from_board,
        ir_uncertainty,
        view_rms_px,
        iterations: solution.iterations,
        color_alone,
        ir_alone,
    })
}

/// The mean of poses close to each other: translations averaged, rotations
/// by the normalised sum of their quaternions on one hemisphere.
fn mean_pose(poses: &[Pose]) -> Pose {
    let n = poses.len() as f64;
    let t = poses
        .iter()
        .map(|p| p.translation.vector)
        .sum::<Vector3<f64>>()
        / n;
    let first = poses[0].rotation.coords;
    let q = poses.iter().fold(nalgebra::Vector4::zeros(), |acc, p| {
        let c = p.rotation.coords;
        acc + if c.dot(&first) < 0.0 { -c } else { c }
    });
    let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q));
    Pose::from_parts(t.into(), rotation)
}

/// One camera's corners of one view.
struct Observation<'a> {
    view: usize,
    camera: Camera,
    corners: &'a [Vector2<f64>],
}

/// The joint reprojection error, a block per observation.
struct Joint<'a> {
    object: &'a [Point2<f64>],
    observations: &'a [Observation<'a>],
    /// Residual weights, colour and IR: 1 / each camera's corner noise.
    weight: [f64; 2],
}

impl Blocks for Joint<'_> {
    fn blocks(&self) -> usize {
        self.observations.len()
    }

    fn block_len(&self, _: usize) -> usize {
        2 * self.object.len()
    }

    fn affects(&self, param: usize, b: usize) -> bool {
        let o = &self.observations[b];
        match param {
            p if p < IR_AT => o.camera == Camera::Color,
            p if p < EXTRINSIC_AT => o.camera == Camera::Ir,
            p if p < POSES_AT => o.camera == Camera::Color,
            p => (p - POSES_AT) / 6 == o.view,
        }
    }

    fn block_residuals(&self, x: &DVector<f64>, b: usize, out: &mut [f64]) {
        let o = &self.observations[b];
        let ir_from_board = pose_of(x, POSES_AT + 6 * o.view);
        let (camera, camera_from_board) = match o.camera {
            Camera::Color => (
                intrinsics_of(x, COLOR_AT),
                pose_of(x, EXTRINSIC_AT) * ir_from_board,
            ),
            Camera::Ir => (intrinsics_of(x, IR_AT), ir_from_board),
        };
        reproject(&camera, &camera_from_board, self.object, o.corners, out);
        let w = self.weight[usize::from(o.camera == Camera::Ir)];
        for r in out.iter_mut() {
            *r *= w;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::testkit::{board_pose, color_camera, ir_camera, seen, BOARD};
    use super::*;
    use crate::geometry::se3::rotation_from_opk;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::Normal;

    /// The Kinect's colour camera about 2.5 cm beside the IR camera.
    fn color_from_depth() -> Pose {
        let r = rotation_from_opk(0.0031, -0.0024, 0.0042);
        Pose::from_parts(
            Vector3::new(0.0251, 0.0009, -0.0017).into(),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }

    /// `n` board poses seen by both cameras (every `only_ir`-th by the IR
    /// camera alone), corners with Gaussian noise of `noise_px`.
    fn views(n: usize, noise_px: f64, seed: u64) -> Vec<StereoView> {
        views_with(n, [noise_px, noise_px], seed)
    }

    /// [`views`] with the colour and the IR corners' noise apart.
    fn views_with(n: usize, noise_px: [f64; 2], seed: u64) -> Vec<StereoView> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let color_noise = Normal::new(0.0, noise_px[0]).unwrap();
        let noise = Normal::new(0.0, noise_px[1]).unwrap();
        let (color, ir, c_d) = (color_camera(), ir_camera(), color_from_depth());
        let mut out = Vec::new();
        while out.len() < n {
            let ir_from_board = board_pose(&mut rng, (0.3, 0.2));
            let i = seen(&ir, &ir_from_board, 488.0, &noise, &mut rng);
            let c = seen(
                &color,
                &(c_d * ir_from_board),
                480.0,
                &color_noise,
                &mut rng,
            );
            let (Some(i), Some(c)) = (i, c) else {
                continue;
            };
            let color = (out.len() % 5 != 4).then_some(c);
            out.push(StereoView { color, ir: Some(i) });
        }
        out
    }

    #[test]
    fn the_pair_comes_back_within_2_mm_and_its_sigma_is_honest() {
        let truth = color_from_depth();
        let truth_opk = opk_from_rotation(&truth.rotation.to_rotation_matrix());
        let seeds = 8;
        let mut within = 0;
        let mut z2 = [0.0; 6];
        for seed in 0..seeds {
            let fit = calibrate_stereo(&BOARD, &views(20, 0.1, 40 + seed)).unwrap();
            assert_eq!(fit.pairs, 16);
            let d = fit.color_from_depth.translation.vector - truth.translation.vector;
            assert!(d.norm() < 0.002, "seed {seed}: translation off by {d}");
            let opk = opk_from_rotation(&fit.color_from_depth.rotation.to_rotation_matrix());
            let mut err = [0.0; 6];
            for k in 0..3 {
                err[k] = opk[k] - truth_opk[k];
                err[3 + k] = d[k];
            }
            assert!(
                err[..3].iter().all(|e| e.abs() < 0.1f64.to_radians()),
                "seed {seed}: angles off by {err:?}"
            );
            for k in 0..6 {
                let z = err[k] / fit.color_from_depth_sigma[k];
                z2[k] += z * z / seeds as f64;
                within += usize::from(z.abs() < 3.0);
            }
            // Both cameras' focal lengths within 0.3 %.
            assert!(
                (fit.color.fx / color_camera().fx - 1.0).abs() < 0.003,
                "{:?}",
                fit.color
            );
            assert!(
                (fit.ir.fx / ir_camera().fx - 1.0).abs() < 0.003,
                "{:?}",
                fit.ir
            );
            // The joint fit is at the noise (2D RMS √2·σ).
            assert!((fit.rms_px / (0.1 * std::f64::consts::SQRT_2) - 1.0).abs() < 0.15);
            assert!(fit.view_rms_px[4][0].is_none() && fit.view_rms_px[4][1].is_some());
        }
        assert!(
            within >= 6 * seeds as usize * 95 / 100,
            "{within} within 3σ"
        );
        assert!(
            z2.iter().all(|z| (0.2..4.0).contains(z)),
            "mean (error/σ)²: {z2:.2?}"
        );
    }

    #[test]
    fn unequal_corner_noise_keeps_both_cameras_sigma_honest() {
        // Colour corners 0.05 px, IR 0.3 px, as the rendered views give.
        let truth = (color_camera(), ir_camera());
        let seeds = 8;
        let mut z2 = [0.0; 4];
        for seed in 0..seeds {
            let fit = calibrate_stereo(&BOARD, &views_with(20, [0.05, 0.3], 70 + seed)).unwrap();
            let errors = [
                (fit.color.fx - truth.0.fx) / fit.color_sigma[0],
                (fit.color.cx - truth.0.cx) / fit.color_sigma[2],
                (fit.ir.fx - truth.1.fx) / fit.ir_sigma[0],
                (fit.ir.cx - truth.1.cx) / fit.ir_sigma[2],
            ];
            for (z, e) in z2.iter_mut().zip(errors) {
                *z += e * e / seeds as f64;
            }
            // Each camera's reprojection RMS is its own noise (2D: √2·σ).
            let sqrt2 = std::f64::consts::SQRT_2;
            assert!(
                (fit.camera_rms_px[0] / (0.05 * sqrt2) - 1.0).abs() < 0.2,
                "{:?}",
                fit.camera_rms_px
            );
            assert!(
                (fit.camera_rms_px[1] / (0.3 * sqrt2) - 1.0).abs() < 0.2,
                "{:?}",
                fit.camera_rms_px
            );
            assert!(fit.ir_uncertainty.is_some());
            // The pair adds to what each camera knew alone; the noisy IR
            // corners, weighted as such, do not blur the colour camera.
            // (With one common s² for both, the colour camera's σ of fx
            // came out 2.5–3.1× its σ alone.)
            let ratio = fit.color_sigma[0] / fit.color_alone.sigma[0];
            assert!(ratio < 1.05, "colour σ of fx {ratio:.2}× its σ alone");
        }
        // And the σ are honest for both cameras.
        assert!(
            z2.iter().all(|z| (0.2..4.0).contains(z)),
            "mean (error/σ)²: {z2:.2?}"
        );
    }

    #[test]
    fn without_a_common_view_there_is_no_pair() {
        let mut v = views(8, 0.1, 3);
        for (k, view) in v.iter_mut().enumerate() {
            if k % 2 == 0 {
                view.color = None;
            } else {
                view.ir = None;
            }
        }
        assert_eq!(
            calibrate_stereo(&BOARD, &v).unwrap_err(),
            StereoError::NoPairs
        );
        let e = calibrate_stereo(&BOARD, &v[..4]).unwrap_err();
        assert!(
            e.to_string().starts_with("the colour camera")
                || e.to_string().starts_with("the IR camera"),
            "{e}"
        );
    }
}
