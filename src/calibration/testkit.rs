//! The synthetic board, cameras and board views the calibration tests share.

use nalgebra::{Point3, UnitQuaternion, Vector2, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::zhang::Board;
use crate::geometry::camera::{Distortion, Intrinsics};
use crate::geometry::Pose;

/// 9 × 6 inner corners 4 cm apart: a board of about 40 × 28 cm.
pub const BOARD: Board = Board {
    cols: 9,
    rows: 6,
    square_m: 0.04,
};

/// A Kinect-like colour camera with visible distortion.
pub fn color_camera() -> Intrinsics {
    Intrinsics {
        fx: 524.3,
        fy: 521.9,
        cx: 316.2,
        cy: 243.7,
        distortion: Distortion::from_opencv([0.21, -0.55, 0.0012, -0.0021, 0.45]),
    }
}

/// A Kinect-like IR camera.
pub fn ir_camera() -> Intrinsics {
    Intrinsics {
        fx: 583.1,
        fy: 580.6,
        cx: 321.4,
        cy: 248.2,
        distortion: Distortion::from_opencv([-0.11, 0.32, 0.0008, 0.0011, -0.25]),
    }
}

/// A `camera_from_board` 0.5–1.2 m away, tilted up to 40°, the board's
/// centre within `±spread.0·z` across and `±spread.1·z` down the image.
pub fn board_pose(rng: &mut ChaCha8Rng, spread: (f64, f64)) -> Pose {
    let centre = Vector3::new(
        (BOARD.cols - 1) as f64 * BOARD.square_m / 2.0,
        (BOARD.rows - 1) as f64 * BOARD.square_m / 2.0,
        0.0,
    );
    let tilt = Vector3::new(
        rng.random_range(-0.7..0.7),
        rng.random_range(-0.7..0.7),
        rng.random_range(-0.4..0.4),
    );
    let z = rng.random_range(0.5..1.2);
    let at = Vector3::new(
        rng.random_range(-spread.0..spread.0) * z,
        rng.random_range(-spread.1..spread.1) * z,
        z,
    );
    // The board's centre at `at`, turned by `tilt` about its centre.
    let r = UnitQuaternion::from_scaled_axis(tilt);
    Pose::from_parts((at - r * centre).into(), r)
}

/// The board's corners seen by `camera` at `camera_from_board`, each with
/// `noise`; `None` when one falls outside the 640 × `height` image.
pub fn seen(
    camera: &Intrinsics,
    camera_from_board: &Pose,
    height: f64,
    noise: &Normal<f64>,
    rng: &mut ChaCha8Rng,
) -> Option<Vec<Vector2<f64>>> {
    BOARD
        .corners()
        .iter()
        .map(|p| {
            let (u, v) = camera.project(&(camera_from_board * Point3::new(p.x, p.y, 0.0)))?;
            ((0.0..640.0).contains(&u) && (0.0..height).contains(&v))
                .then(|| Vector2::new(u + noise.sample(rng), v + noise.sample(rng)))
        })
        .collect()
}
