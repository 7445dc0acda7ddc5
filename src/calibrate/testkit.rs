//! The synthetic board, cameras and board views the calibration tests share.

use nalgebra::{Point3, UnitQuaternion, Vector2, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::render::Truth;
use super::zhang::Board;
use crate::geometry::camera::Intrinsics;
use crate::geometry::Pose;

/// 9 × 6 inner corners 4 cm apart: a board of about 40 × 28 cm.
pub const BOARD: Board = Board {
    cols: 9,
    rows: 6,
    square_m: 0.04,
};

/// A Kinect-like colour camera with visible distortion (the rendered
/// sensor's, [`Truth::kinect_like`]).
pub fn color_camera() -> Intrinsics {
    Truth::kinect_like().color
}

/// A Kinect-like IR camera (the rendered sensor's).
pub fn ir_camera() -> Intrinsics {
    Truth::kinect_like().ir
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
