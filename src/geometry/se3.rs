//! Rigid transforms.
//!
//! Conventions (used everywhere in kinectd):
//! - A pose is an [`Isometry3<f64>`] named `b_from_a`: it maps coordinates of a
//!   point expressed in frame `a` into frame `b` (`x_b = b_from_a * x_a`), and
//!   transforms compose right to left (`c_from_a = c_from_b * b_from_a`).
//! - Rotations are parameterised as in the paper (§2.2.1.5) by the Euler angles
//!   (ω, φ, κ) with `R = Rz(κ)·Ry(φ)·Rx(ω)`, radians. This is nalgebra's
//!   `from_euler_angles(roll = ω, pitch = φ, yaw = κ)`. The parameterisation is
//!   singular at φ = ±90°; it is only used for frame-to-frame motions, which are
//!   small, and for the calibration's colour-from-depth rotation.
//! - Metres and radians unless a name says otherwise.

use nalgebra::{Isometry3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `b_from_a`.
pub type Pose = Isometry3<f64>;

/// `R = Rz(κ)·Ry(φ)·Rx(ω)` (paper §2.2.1.5, calibration `rotation_rad`).
pub fn rotation_from_opk(omega: f64, phi: f64, kappa: f64) -> Rotation3<f64> {
    Rotation3::from_euler_angles(omega, phi, kappa)
}

/// The inverse of [`rotation_from_opk`]: `(ω, φ, κ)` with φ in [-π/2, π/2].
pub fn opk_from_rotation(rotation: &Rotation3<f64>) -> [f64; 3] {
    let (omega, phi, kappa) = rotation.euler_angles();
    [omega, phi, kappa]
}

/// A pose from the six parameters `(ω, φ, κ, tx, ty, tz)` of eq. 15.
pub fn pose_from_params(params: &[f64; 6]) -> Pose {
    let rotation = rotation_from_opk(params[0], params[1], params[2]);
    Isometry3::from_parts(
        Translation3::new(params[3], params[4], params[5]),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// The six parameters `(ω, φ, κ, tx, ty, tz)` of a pose.
pub fn params_from_pose(pose: &Pose) -> [f64; 6] {
    let [omega, phi, kappa] = opk_from_rotation(&pose.rotation.to_rotation_matrix());
    let t = pose.translation.vector;
    [omega, phi, kappa, t.x, t.y, t.z]
}

/// The pose with its rotation quaternion rescaled to unit length.
///
/// nalgebra composes unit quaternions without renormalising, and its
/// `inverse` of a unit quaternion is the conjugate. Where poses feed back on
/// themselves (odometry chained frame after frame, a velocity taken from two
/// chained poses and chained again) the rounding error in the norm then grows
/// geometrically, and a quaternion of norm 1 + ε scales every vector it
/// rotates by (1 + ε)². Renormalise at every such point.
pub fn renormalized(pose: &Pose) -> Pose {
    let mut p = *pose;
    p.rotation.renormalize();
    p
}

/// The motion `pose` scaled by `s` along its screw-free approximation:
/// rotation vector and translation both multiplied by `s`. Used to stretch a
/// constant-velocity prediction to an unequal frame interval.
pub fn scale_motion(pose: &Pose, s: f64) -> Pose {
    let axis_angle = pose.rotation.scaled_axis() * s;
    Isometry3::from_parts(
        Translation3::from(pose.translation.vector * s),
        UnitQuaternion::from_scaled_axis(axis_angle),
    )
}

/// A pose from the seven TUM numbers `tx ty tz qx qy qz qw`.
pub fn pose_from_tum(values: &[f64; 7]) -> Option<Pose> {
    let q = Quaternion::new(values[6], values[3], values[4], values[5]);
    let norm = q.norm();
    if !norm.is_finite() || norm < 1e-9 {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(values[0], values[1], values[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// The seven TUM numbers `tx ty tz qx qy qz qw` of a pose (qw ≥ 0).
pub fn tum_from_pose(pose: &Pose) -> [f64; 7] {
    let t = pose.translation.vector;
    let mut q = *pose.rotation.quaternion();
    if q.w < 0.0 {
        q = -q;
    }
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

/// A threshold on motion: a relative pose passes it when its translation
/// reaches `translation_m` or its rotation angle `rotation_deg`. One rule
/// for every "has the sensor moved enough" decision: the registration's
/// next reference, the loop closure's keyframes, the map's frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionGate {
    pub translation_m: f64,
    pub rotation_deg: f64,
}

impl MotionGate {
    /// True when the motion `relative` reaches the gate.
    pub fn passed_by(&self, relative: &Pose) -> bool {
        relative.translation.vector.norm() >= self.translation_m
            || relative.rotation.angle().to_degrees() >= self.rotation_deg
    }

    /// True when `to` has moved past the gate from `from`.
    pub fn moved(&self, from: &Pose, to: &Pose) -> bool {
        self.passed_by(&(from.inverse() * to))
    }
}

/// Keeps, of poses offered in time order, the first and then each that
/// moved past the gate from the last one kept.
#[derive(Debug, Clone, Copy)]
pub struct MotionSelector {
    gate: MotionGate,
    last: Option<Pose>,
}

impl MotionSelector {
    pub fn new(gate: MotionGate) -> Self {
        Self { gate, last: None }
    }

    /// True (and `pose` becomes the last kept) when `pose` is kept.
    pub fn offer(&mut self, pose: &Pose) -> bool {
        let keep = self.last.is_none_or(|last| self.gate.moved(&last, pose));
        if keep {
            self.last = Some(*pose);
        }
        keep
    }
}

/// Skew-symmetric matrix `[v]×`.
pub fn skew(v: &Vector3<f64>) -> nalgebra::Matrix3<f64> {
    nalgebra::Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    #[test]
    fn opk_matches_explicit_product_rz_ry_rx() {
        let (o, p, k) = (0.1, -0.2, 0.3);
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), o);
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), p);
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), k);
        let expected = rz * ry * rx;
        assert_relative_eq!(rotation_from_opk(o, p, k), expected, epsilon = 1e-12);
    }

    proptest! {
        #[test]
        fn params_round_trip(o in -1.4f64..1.4, p in -1.4f64..1.4, k in -3.0f64..3.0,
                             x in -5.0f64..5.0, y in -5.0f64..5.0, z in -5.0f64..5.0) {
            let params = [o, p, k, x, y, z];
            let back = params_from_pose(&pose_from_params(&params));
            for (a, b) in params.iter().zip(back.iter()) {
                prop_assert!((a - b).abs() < 1e-9, "{params:?} -> {back:?}");
            }
        }

        #[test]
        fn tum_round_trip(o in -3.0f64..3.0, p in -1.5f64..1.5, k in -3.0f64..3.0,
                          x in -5.0f64..5.0, y in -5.0f64..5.0, z in -5.0f64..5.0) {
            let pose = pose_from_params(&[o, p, k, x, y, z]);
            let back = pose_from_tum(&tum_from_pose(&pose)).unwrap();
            prop_assert!((pose.inverse() * back).rotation.angle() < 1e-12);
            prop_assert!((pose.translation.vector - back.translation.vector).norm() < 1e-12);
        }

        #[test]
        fn composition_is_right_to_left(a in proptest::array::uniform6(-1.0f64..1.0),
                                        b in proptest::array::uniform6(-1.0f64..1.0)) {
            let c_from_b = pose_from_params(&a);
            let b_from_a = pose_from_params(&b);
            let p_a = nalgebra::Point3::new(0.3, -0.2, 1.5);
            let direct = c_from_b * (b_from_a * p_a);
            let composed = (c_from_b * b_from_a) * p_a;
            prop_assert!((direct - composed).norm() < 1e-12);
        }
    }

    #[test]
    fn renormalized_pose_stays_unit_through_feedback() {
        // The odometry recursion: velocity = last⁻¹·current, next = current·velocity.
        let step = pose_from_params(&[0.001, -0.0185, -0.005, -0.0077, -0.0007, 0.0071]);
        let (mut last, mut current) = (Pose::identity(), step);
        for _ in 0..200 {
            let velocity = renormalized(&(last.inverse() * current));
            last = current;
            current = renormalized(&(current * velocity));
        }
        assert!((current.rotation.quaternion().norm() - 1.0).abs() < 1e-12);
        assert!((current.inverse() * current).translation.vector.norm() < 1e-9);
    }

    #[test]
    fn scale_motion_halves_and_doubles() {
        let m = pose_from_params(&[0.01, 0.02, -0.03, 0.1, 0.0, -0.05]);
        let half = scale_motion(&m, 0.5);
        let twice = half * half;
        assert_relative_eq!(twice.rotation.angle(), m.rotation.angle(), epsilon = 1e-9);
        assert!((twice.translation.vector - m.translation.vector).norm() < 1e-3);
        assert!(pose_from_tum(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).is_none());
    }
}
