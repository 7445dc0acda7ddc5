//! The closed-form rigid alignment of two point sets.

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::Pose;

/// Weighted Kabsch/Horn: the rotation and translation minimising
/// `Σ w_i |R s_i + t − q_i|²` (closed form via SVD).
pub fn kabsch(target: &[Vector3<f64>], source: &[Vector3<f64>], weights: Option<&[f64]>) -> Pose {
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let total: f64 = (0..source.len()).map(w).sum();
    let mut cs = Vector3::zeros();
    let mut ct = Vector3::zeros();
    for i in 0..source.len() {
        cs += source[i] * w(i);
        ct += target[i] * w(i);
    }
    cs /= total;
    ct /= total;
    let mut h = Matrix3::zeros();
    for i in 0..source.len() {
        h += (source[i] - cs) * (target[i] - ct).transpose() * w(i);
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Pose::translation(ct.x - cs.x, ct.y - cs.y, ct.z - cs.z);
    };
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation = Rotation3::from_matrix_unchecked(r);
    let t = ct - rotation * cs;
    Pose::from_parts(
        t.into(),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
    )
}
