//! A calibration from the factory data a Kinect reports (libfreenect's
//! registration block), for `kinectd devices --calibration FILE`.
//!
//! What the block determines, following libfreenect's own use of it
//! (`registration.c`):
//!
//! - **Depth in mm** is `Z = 10·R·b / (b − m)` with
//!   `m = p·((d' − 4·s)/4 − 0.375)`, where R is the reference distance (mm), p
//!   the reference pixel size (mm), b the IR camera–emitter distance and s
//!   the constant shift. So `1/Z` is linear in d', which is eq. 14:
//!   `c2 = −p / (40·R·b)` and `c3 = 1/(10·R) + p·(s + 0.375)/(10·R·b)` per mm,
//!   ×1000 for m⁻¹.
//! - **The depth camera**: libfreenect back-projects depth pixel (x, y) as
//!   `(x − 320, y − 240)·2p·Z/R`, a pinhole of focal length `R/(2p)` pixels
//!   (p is given for the 1280-wide sensor; the depth image is half that)
//!   centred at (320, 240), without distortion.
//! - **The pair**: the RGB camera sits `dcmos_rcmos_dist` cm from the IR
//!   camera along x; libfreenect aligns the images with a shift table, not
//!   a rotation, so the rotation is taken as zero.
//! - **Not in the block**: the colour camera's intrinsics (libfreenect's
//!   table maps depth to colour pixels without them) and the disparity noise:
//!   both keep the Kinect defaults.

use super::{Calibration, CalibrationOrigin};
use crate::geometry::camera::{Distortion, Intrinsics};

/// The factory calibration a Kinect reports (libfreenect_registration.h's
/// zero-plane block and constant shift), in libfreenect's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FactoryData {
    /// Distance between the IR camera and the IR emitter, cm.
    pub dcmos_emitter_dist_cm: f64,
    /// Distance between the IR camera and the RGB camera, cm.
    pub dcmos_rcmos_dist_cm: f64,
    /// Distance of the reference (zero) plane, mm.
    pub reference_distance_mm: f64,
    /// Size of one pixel on the zero plane at 1280×1024, mm.
    pub reference_pixel_size_mm: f64,
    /// The raw disparity's constant shift.
    pub const_shift: f64,
}

/// Why factory data cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the factory data of Kinect {serial} is implausible: {reason}")]
pub struct FactoryError {
    pub serial: String,
    pub reason: String,
}

/// The calibration the factory data of the Kinect `serial` gives.
pub fn calibration(data: &FactoryData, serial: &str) -> Result<Calibration, FactoryError> {
    let bad = |reason: String| FactoryError {
        serial: serial.to_owned(),
        reason,
    };
    for (name, v, range) in [
        ("dcmos_emitter_dist", data.dcmos_emitter_dist_cm, 1.0..20.0),
        ("dcmos_rcmos_dist", data.dcmos_rcmos_dist_cm, 0.5..10.0),
        (
            "reference_distance",
            data.reference_distance_mm,
            10.0..1000.0,
        ),
        (
            "reference_pixel_size",
            data.reference_pixel_size_mm,
            0.01..1.0,
        ),
        ("const_shift", data.const_shift, -2000.0..2000.0),
    ] {
        if !range.contains(&v) {
            return Err(bad(format!(
                "{name} = {v} is outside {}..{} (is the device answering?)",
                range.start, range.end
            )));
        }
    }
    let (r, p, b, s) = (
        data.reference_distance_mm,
        data.reference_pixel_size_mm,
        data.dcmos_emitter_dist_cm,
        data.const_shift,
    );
    let mut c = Calibration::kinect_default();
    let f = r / (2.0 * p);
    c.depth = Intrinsics {
        fx: f,
        fy: f,
        cx: 320.0,
        cy: 240.0,
        distortion: Distortion::default(),
    };
    c.disparity.c2 = -1000.0 * p / (40.0 * r * b);
    c.disparity.c3 = 1000.0 * (1.0 / (10.0 * r) + p * (s + 0.375) / (10.0 * r * b));
    c.color_from_depth = crate::geometry::Pose::from_parts(
        nalgebra::Translation3::new(data.dcmos_rcmos_dist_cm / 100.0, 0.0, 0.0),
        nalgebra::UnitQuaternion::identity(),
    );
    c.origin = CalibrationOrigin::Factory {
        serial: serial.to_owned(),
    };
    // What the file would say must load.
    Calibration::from_toml_str(&c.to_toml(), std::path::Path::new("factory data"))
        .map_err(|e| bad(e.to_string()))?;
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Kinect v1's block as libfreenect users have printed it.
    fn typical() -> FactoryData {
        FactoryData {
            dcmos_emitter_dist_cm: 7.5,
            dcmos_rcmos_dist_cm: 2.3,
            reference_distance_mm: 120.0,
            reference_pixel_size_mm: 0.1042,
            const_shift: 200.0,
        }
    }

    /// libfreenect's `freenect_raw_to_mm`, before its rounding to whole mm.
    fn libfreenect_mm(raw: f64, d: &FactoryData) -> f64 {
        let m = ((raw - 4.0 * d.const_shift) / 4.0 - 0.375) * d.reference_pixel_size_mm;
        10.0 * (m * d.reference_distance_mm / (d.dcmos_emitter_dist_cm - m)
            + d.reference_distance_mm)
    }

    #[test]
    fn gives_libfreenects_depth_and_focal_length() {
        let d = typical();
        let c = calibration(&d, "A00364A12345").unwrap();
        for raw in (400..1050).step_by(50) {
            let ours = c.disparity.depth_m(raw).unwrap() * 1000.0;
            let theirs = libfreenect_mm(f64::from(raw), &d);
            assert!(
                (ours - theirs).abs() < 1e-6 * theirs,
                "raw {raw}: {ours} mm against libfreenect's {theirs} mm"
            );
        }
        // libfreenect's camera_to_world: x = (u − 320)·2p·Z/R.
        let z = 1.5;
        let p = c.depth.back_project(420.0, 240.0, z).unwrap();
        let theirs = 100.0 * 2.0 * d.reference_pixel_size_mm * z / d.reference_distance_mm;
        assert!((p.x - theirs).abs() < 1e-12, "{} against {theirs}", p.x);
        assert!((c.depth.fx - 575.816).abs() < 0.01, "{}", c.depth.fx);
        assert!((c.color_from_depth.translation.vector.x - 0.023).abs() < 1e-12);
        assert!(c.to_toml().contains("factory data of Kinect A00364A12345"));
    }

    #[test]
    fn an_implausible_block_is_refused_by_name() {
        let mut d = typical();
        d.reference_pixel_size_mm = 0.0;
        let e = calibration(&d, "X").unwrap_err().to_string();
        assert!(
            e.contains("reference_pixel_size") && e.contains("Kinect X"),
            "{e}"
        );
    }
}
