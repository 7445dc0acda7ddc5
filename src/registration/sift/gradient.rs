//! Gradient magnitude and orientation of a Gaussian level at a pixel, as
//! OpenCV computes them: dx = L(x+1) − L(x−1), dy = L(y−1) − L(y+1) (y up),
//! orientation in degrees [0, 360). Computed in the keypoints' windows only,
//! a row of a window at a time: at 640×480 they cover far fewer pixels than
//! the levels do.

#[cfg(test)]
use super::scale_space::Plane;

/// atan2(y, x) in degrees in [0, 360), to about 0.3° (the polynomial of
/// OpenCV's `fastAtan2`, which its SIFT uses).
#[inline]
pub fn atan2_deg(y: f32, x: f32) -> f32 {
    const P1: f32 = 0.999_787_84 * 57.295_78;
    const P3: f32 = -0.325_808_4 * 57.295_78;
    const P5: f32 = 0.155_578_65 * 57.295_78;
    const P7: f32 = -0.044_326_556 * 57.295_78;
    // Written with selects, no branches, so that loops over it vectorise.
    let (ax, ay) = (x.abs(), y.abs());
    let swap = ay > ax;
    let num = if swap { ax } else { ay };
    let den = if swap { ay } else { ax };
    let c = num / (den + f32::EPSILON);
    let c2 = c * c;
    let a = (((P7 * c2 + P5) * c2 + P3) * c2 + P1) * c;
    let a = if swap { 90.0 - a } else { a };
    let a = if x < 0.0 { 180.0 - a } else { a };
    let a = if y < 0.0 { 360.0 - a } else { a };
    if a >= 360.0 {
        a - 360.0
    } else {
        a
    }
}

/// dx = L(x+1) − L(x−1) and dy = L(y−1) − L(y+1) along a row of a level:
/// `here` from one pixel before the row's first to one after its last,
/// `above` and `below` the rows over and under it, as long as `dx`.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+avx"))]
pub fn row_differences(here: &[f32], above: &[f32], below: &[f32], dx: &mut [f32], dy: &mut [f32]) {
    let m = dx.len().min(dy.len());
    let (here, above, below) = (&here[..m + 2], &above[..m], &below[..m]);
    let (dx, dy) = (&mut dx[..m], &mut dy[..m]);
    for k in 0..m {
        dx[k] = here[k + 2] - here[k];
        dy[k] = above[k] - below[k];
    }
}

/// Magnitudes and orientations (degrees) of gradient samples.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+avx"))]
pub fn magnitudes_and_orientations(
    dx: &[f32],
    dy: &[f32],
    magnitude: &mut [f32],
    orientation: &mut [f32],
) {
    let n = dx
        .len()
        .min(dy.len())
        .min(magnitude.len())
        .min(orientation.len());
    let (dx, dy, m, o) = (
        &dx[..n],
        &dy[..n],
        &mut magnitude[..n],
        &mut orientation[..n],
    );
    for k in 0..n {
        m[k] = (dx[k] * dx[k] + dy[k] * dy[k]).sqrt();
        o[k] = atan2_deg(dy[k], dx[k]);
    }
}

/// Gradient magnitude and orientation (degrees) of an interior pixel: the
/// per-pixel definition the row functions above are tested against.
#[cfg(test)]
#[inline]
pub fn at(level: &Plane, x: usize, y: usize) -> (f32, f32) {
    let w = level.width;
    let i = y * w + x;
    let d = &level.data;
    let dx = d[i + 1] - d[i - 1];
    let dy = d[i - w] - d[i + w];
    ((dx * dx + dy * dy).sqrt(), atan2_deg(dy, dx))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_is_within_a_third_of_a_degree() {
        let mut worst: f32 = 0.0;
        for i in 0..3600 {
            let t = (i as f32 / 10.0).to_radians();
            let (y, x) = (t.sin() * 3.0, t.cos() * 3.0);
            let exact = y.atan2(x).to_degrees().rem_euclid(360.0);
            let mut d = (atan2_deg(y, x) - exact).abs();
            d = d.min(360.0 - d);
            worst = worst.max(d);
        }
        assert!(worst < 0.35, "worst {worst}°");
        assert_eq!(atan2_deg(0.0, 1.0), 0.0);
    }
}
