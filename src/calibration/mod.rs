//! The calibration model (paper §2.1, Table 1) and its file, `calibration.toml`.
//!
//! The file format is a contract (docs/formats.md): `depth_registered_to_color`, the
//! `[depth]` and `[color]` pinhole intrinsics with OpenCV-ordered distortion
//! `k1 k2 p1 p2 k3`, the `[color_from_depth]` rigid transform
//! (`X_color = R·X_depth + t`, `R = Rz(κ)·Ry(φ)·Rx(ω)`), and the `[disparity]`
//! normalisation `1/Z[m] = c2·d' + c3` (eq. 14) with the standard deviation of
//! the raw disparity for the weights of §2.2.1.6.
//!
//! Every value is validated once, when the file is loaded; an error names the
//! file and the key.

pub mod factory;

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::frame::RAW_DISPARITY_NO_DATA;
use crate::geometry::se3::{opk_from_rotation, rotation_from_opk};
use crate::geometry::{Distortion, Intrinsics, Pose};

/// Where a calibration came from, for reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CalibrationOrigin {
    File {
        path: PathBuf,
    },
    BuiltIn {
        name: String,
    },
    /// Made by `kinectd calibrate` from a calibration-views directory.
    Calibrated {
        views: PathBuf,
    },
    /// From the factory data the Kinect with this serial reports.
    Factory {
        serial: String,
    },
}

impl fmt::Display for CalibrationOrigin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CalibrationOrigin::File { path } => write!(f, "{}", path.display()),
            CalibrationOrigin::BuiltIn { name } => write!(f, "built-in {name} defaults"),
            CalibrationOrigin::Calibrated { views } => {
                write!(f, "kinectd calibrate of {}", views.display())
            }
            CalibrationOrigin::Factory { serial } => {
                write!(f, "the factory data of Kinect {serial}")
            }
        }
    }
}

/// The disparity-to-depth normalisation of eq. 14 and the disparity noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisparityModel {
    /// Slope, m⁻¹ per disparity unit (negative for the Kinect).
    pub c2: f64,
    /// Intercept, m⁻¹.
    pub c3: f64,
    /// Standard deviation of the raw disparity d', disparity units.
    pub sigma: f64,
}

impl DisparityModel {
    /// Depth in metres of a raw 11-bit disparity (eq. 14), `None` for 2047
    /// (no data) and for values the model maps behind the camera.
    #[inline]
    pub fn depth_m(&self, raw: u16) -> Option<f64> {
        if raw >= RAW_DISPARITY_NO_DATA {
            return None;
        }
        let inverse = self.c2 * f64::from(raw) + self.c3;
        (inverse > 0.0).then(|| 1.0 / inverse)
    }

    /// The (fractional) raw disparity that corresponds to depth `z_m`.
    pub fn disparity_of_depth(&self, z_m: f64) -> f64 {
        (1.0 / z_m - self.c3) / self.c2
    }

    /// Standard deviation of depth at `z_m` (eq. 20): `σ_Z = |c2|·σ_d'·Z²`.
    pub fn depth_sigma_m(&self, z_m: f64) -> f64 {
        self.c2.abs() * self.sigma * z_m * z_m
    }

    /// A lookup table of eq. 14 over all 2048 raw values; 0.0 marks no data.
    pub fn depth_table_m(&self) -> Vec<f32> {
        (0..=RAW_DISPARITY_NO_DATA)
            .map(|d| self.depth_m(d).unwrap_or(0.0) as f32)
            .collect()
    }
}

/// A validated calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// True when depth pixels already live in the colour camera (TUM, SUN3D).
    pub depth_registered_to_color: bool,
    /// The depth (IR) camera.
    pub depth: Intrinsics,
    /// The colour camera.
    pub color: Intrinsics,
    /// `X_color = color_from_depth · X_depth`.
    pub color_from_depth: Pose,
    pub disparity: DisparityModel,
    pub origin: CalibrationOrigin,
}

/// Errors reading or validating a calibration file.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("cannot read calibration file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("calibration file {} is not valid: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("calibration file {}: key `{key}` {reason}", path.display())]
    Invalid {
        path: PathBuf,
        key: String,
        reason: String,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraSection {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    distortion: [f64; 5],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExtrinsicsSection {
    translation_m: [f64; 3],
    rotation_rad: [f64; 3],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct DisparitySection {
    c2: f64,
    c3: f64,
    sigma: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    depth_registered_to_color: bool,
    depth: CameraSection,
    color: CameraSection,
    color_from_depth: ExtrinsicsSection,
    disparity: DisparitySection,
}

impl CameraSection {
    fn from_intrinsics(i: &Intrinsics) -> Self {
        Self {
            fx: i.fx,
            fy: i.fy,
            cx: i.cx,
            cy: i.cy,
            distortion: i.distortion.to_opencv(),
        }
    }
}

impl Calibration {
    /// Reads and validates a `calibration.toml`.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates calibration text; `path` is only used in errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, CalibrationError> {
        let file: CalibrationFile = toml::from_str(text).map_err(|e| CalibrationError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().to_owned(),
        })?;
        let origin = CalibrationOrigin::File {
            path: path.to_owned(),
        };
        Self::from_file(file, origin).map_err(|(key, reason)| CalibrationError::Invalid {
            path: path.to_owned(),
            key,
            reason,
        })
    }

    fn from_file(f: CalibrationFile, origin: CalibrationOrigin) -> Result<Self, (String, String)> {
        let depth = camera("depth", &f.depth)?;
        let color = camera("color", &f.color)?;
        let t = f.color_from_depth.translation_m;
        let r = f.color_from_depth.rotation_rad;
        for (i, v) in t.iter().enumerate() {
            if !v.is_finite() {
                return Err((
                    "color_from_depth.translation_m".into(),
                    format!("element {i} is not a finite number"),
                ));
            }
        }
        let baseline = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
        if baseline > 0.5 {
            return Err((
                "color_from_depth.translation_m".into(),
                format!("has length {baseline:.3} m; the Kinect's colour camera sits about 0.025 m from the IR camera (are these millimetres?)"),
            ));
        }
        for (i, v) in r.iter().enumerate() {
            if !v.is_finite() || v.abs() > std::f64::consts::PI {
                return Err((
                    "color_from_depth.rotation_rad".into(),
                    format!("element {i} = {v} must be a finite angle in radians within ±π"),
                ));
            }
        }
        let color_from_depth = Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_rotation_matrix(&rotation_from_opk(r[0], r[1], r[2])),
        );
        let disparity = disparity(&f.disparity)?;
        if f.depth_registered_to_color {
            if depth != color {
                return Err((
                    "depth_registered_to_color".into(),
                    "is true, so [depth] and [color] describe the same camera and must be equal"
                        .into(),
                ));
            }
            if baseline != 0.0 || r.iter().any(|v| *v != 0.0) {
                return Err((
                    "depth_registered_to_color".into(),
                    "is true, so [color_from_depth] must be the identity (all zeros)".into(),
                ));
            }
        }
        Ok(Self {
            depth_registered_to_color: f.depth_registered_to_color,
            depth,
            color,
            color_from_depth,
            disparity,
            origin,
        })
    }

    /// Kinect v1 defaults (OpenKinect's disparity fit; docs/formats.md).
    pub fn kinect_default() -> Self {
        let file = CalibrationFile {
            depth_registered_to_color: false,
            depth: CameraSection {
                fx: 585.0,
                fy: 585.0,
                cx: 320.0,
                cy: 240.0,
                distortion: [0.0; 5],
            },
            color: CameraSection {
                fx: 525.0,
                fy: 525.0,
                cx: 319.5,
                cy: 239.5,
                distortion: [0.0; 5],
            },
            color_from_depth: ExtrinsicsSection {
                translation_m: [0.025, 0.0, 0.0],
                rotation_rad: [0.0; 3],
            },
            disparity: DisparitySection {
                c2: -0.0030711016,
                c3: 3.3309495161,
                sigma: 0.5,
            },
        };
        Self::built_in(file, "kinect-v1")
    }

    /// The published TUM RGB-D freiburg1 calibration, depth registered to colour.
    pub fn tum_fr1() -> Self {
        let cam = CameraSection {
            fx: 517.3,
            fy: 516.5,
            cx: 318.6,
            cy: 255.3,
            distortion: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633],
        };
        let file = CalibrationFile {
            depth_registered_to_color: true,
            depth: cam.clone(),
            color: cam,
            color_from_depth: ExtrinsicsSection {
                translation_m: [0.0; 3],
                rotation_rad: [0.0; 3],
            },
            disparity: DisparitySection {
                c2: -0.0030711016,
                c3: 3.3309495161,
                sigma: 0.5,
            },
        };
        Self::built_in(file, "tum-fr1")
    }

    fn built_in(file: CalibrationFile, name: &str) -> Self {
        let origin = CalibrationOrigin::BuiltIn {
            name: name.to_owned(),
        };
        match Self::from_file(file, origin) {
            Ok(c) => c,
            // The built-in tables are constants checked by the tests below.
            Err((key, reason)) => {
                unreachable!("built-in calibration {name} invalid: {key} {reason}")
            }
        }
    }

    /// The calibration in the `calibration.toml` format (round-trips through [`Self::from_toml_str`]).
    pub fn to_toml(&self) -> String {
        // A struct of numbers, arrays and tables of them: TOML holds any such.
        let body =
            toml::to_string(&self.file()).expect("the calibration's sections encode as TOML");
        format!(
            "# kinectd calibration (from {}).\n# distortion: k1 k2 p1 p2 k3 (OpenCV order); rotation_rad: omega phi kappa, R = Rz(kappa)*Ry(phi)*Rx(omega); X_color = R*X_depth + t\n# disparity: 1/Z[m] = c2*d' + c3\n{body}",
            self.origin
        )
    }

    /// The file's sections as [`Self::to_toml`] writes them (report.json's
    /// `calibration.values`).
    /// The same sensor model as `other`, wherever each came from.
    pub fn same_values(&self, other: &Calibration) -> bool {
        let with_its_origin = Calibration {
            origin: other.origin.clone(),
            ..self.clone()
        };
        with_its_origin == *other
    }

    pub fn sections(&self) -> impl Serialize {
        self.file()
    }

    fn file(&self) -> CalibrationFile {
        let t = self.color_from_depth.translation.vector;
        CalibrationFile {
            depth_registered_to_color: self.depth_registered_to_color,
            depth: CameraSection::from_intrinsics(&self.depth),
            color: CameraSection::from_intrinsics(&self.color),
            color_from_depth: ExtrinsicsSection {
                translation_m: [t.x, t.y, t.z],
                rotation_rad: opk_from_rotation(
                    &self.color_from_depth.rotation.to_rotation_matrix(),
                ),
            },
            disparity: DisparitySection {
                c2: self.disparity.c2,
                c3: self.disparity.c3,
                sigma: self.disparity.sigma,
            },
        }
    }

    /// The colour pixel of a point given in the depth camera's frame.
    #[inline]
    pub fn color_pixel_of_depth_point(&self, p_depth: &Point3<f64>) -> Option<(f64, f64)> {
        if self.depth_registered_to_color {
            self.color.project(p_depth)
        } else {
            self.color.project(&(self.color_from_depth * p_depth))
        }
    }
}

fn camera(section: &str, c: &CameraSection) -> Result<Intrinsics, (String, String)> {
    let key = |k: &str| format!("{section}.{k}");
    for (name, v) in [("fx", c.fx), ("fy", c.fy)] {
        if !v.is_finite() || v <= 0.0 || v > 1e5 {
            return Err((
                key(name),
                format!("= {v} must be a focal length in pixels, > 0"),
            ));
        }
    }
    for (name, v) in [("cx", c.cx), ("cy", c.cy)] {
        if !v.is_finite() || !(-1e4..=1e4).contains(&v) {
            return Err((
                key(name),
                format!("= {v} must be a principal point in pixels"),
            ));
        }
    }
    for (i, v) in c.distortion.iter().enumerate() {
        if !v.is_finite() || v.abs() > 1e3 {
            return Err((
                key("distortion"),
                format!("element {i} = {v} is not a plausible coefficient"),
            ));
        }
    }
    Ok(Intrinsics {
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        distortion: Distortion::from_opencv(c.distortion),
    })
}

fn disparity(d: &DisparitySection) -> Result<DisparityModel, (String, String)> {
    if !d.c2.is_finite() || d.c2 >= 0.0 {
        return Err((
            "disparity.c2".into(),
            format!(
                "= {} must be negative (depth grows with raw disparity)",
                d.c2
            ),
        ));
    }
    if !d.c3.is_finite() || d.c3 <= 0.0 {
        return Err((
            "disparity.c3".into(),
            format!("= {} must be positive", d.c3),
        ));
    }
    if !d.sigma.is_finite() || d.sigma <= 0.0 {
        return Err((
            "disparity.sigma".into(),
            format!("= {} must be a positive standard deviation", d.sigma),
        ));
    }
    let model = DisparityModel {
        c2: d.c2,
        c3: d.c3,
        sigma: d.sigma,
    };
    // A raw disparity of 700 is about 0.85 m on every Kinect v1 (OpenKinect's
    // fit); a fit in other units (the paper prints c2, c3 in cm⁻¹) lands far
    // from that.
    match model.depth_m(700) {
        Some(z) if (0.5..=2.0).contains(&z) => Ok(model),
        z => Err((
            "disparity.c2".into(),
            format!(
                "and c3 give {} at raw disparity 700 instead of about 0.85 m: they must give 1/Z in m⁻¹ (the paper's cm⁻¹ values are 100× smaller)",
                z.map(|z| format!("Z = {z:.2} m")).unwrap_or_else(|| "no depth".into())
            ),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DESIGN_EXAMPLE: &str = r#"
depth_registered_to_color = false
[depth]
fx = 585.0
fy = 585.0
cx = 320.0
cy = 240.0
distortion = [0.0, 0.0, 0.0, 0.0, 0.0]
[color]
fx = 525.0
fy = 525.0
cx = 319.5
cy = 239.5
distortion = [0.0, 0.0, 0.0, 0.0, 0.0]
[color_from_depth]
translation_m = [0.025, 0.0, 0.0]
rotation_rad = [0.0, 0.0, 0.0]
[disparity]
c2 = -0.0030711016
c3 = 3.3309495161
sigma = 0.5
"#;

    fn parse(text: &str) -> Result<Calibration, CalibrationError> {
        Calibration::from_toml_str(text, Path::new("/data/calibration.toml"))
    }

    #[test]
    fn design_example_parses_and_equals_kinect_default() {
        let c = parse(DESIGN_EXAMPLE).unwrap();
        let d = Calibration::kinect_default();
        assert_eq!(c.depth, d.depth);
        assert_eq!(c.color, d.color);
        assert_eq!(c.disparity, d.disparity);
        assert!((c.color_from_depth.translation.vector.x - 0.025).abs() < 1e-15);
    }

    #[test]
    fn toml_round_trip() {
        for c in [Calibration::kinect_default(), Calibration::tum_fr1()] {
            let back = parse(&c.to_toml()).unwrap();
            assert_eq!(back.depth, c.depth);
            assert_eq!(back.color, c.color);
            assert_eq!(back.disparity, c.disparity);
            assert_eq!(back.depth_registered_to_color, c.depth_registered_to_color);
            assert!(
                (back.color_from_depth.inverse() * c.color_from_depth)
                    .translation
                    .vector
                    .norm()
                    < 1e-15
            );
        }
    }

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let text = DESIGN_EXAMPLE.replace("fx = 585.0", "fxx = 585.0");
        let msg = parse(&text).unwrap_err().to_string();
        assert!(msg.contains("/data/calibration.toml"), "{msg}");
        assert!(msg.contains("fxx"), "{msg}");
    }

    #[test]
    fn missing_key_is_named() {
        let text = DESIGN_EXAMPLE.replace("sigma = 0.5", "");
        let msg = parse(&text).unwrap_err().to_string();
        assert!(
            msg.contains("sigma") && msg.contains("/data/calibration.toml"),
            "{msg}"
        );
    }

    #[test]
    fn bad_values_name_the_key() {
        let cases = [
            ("fy = 585.0", "fy = -585.0", "depth.fy"),
            ("c2 = -0.0030711016", "c2 = 0.0030711016", "disparity.c2"),
            ("c2 = -0.0030711016", "c2 = -3.07e-5", "disparity.c2"),
            ("c3 = 3.3309495161", "c3 = 0.0334", "disparity.c2"),
            (
                "translation_m = [0.025, 0.0, 0.0]",
                "translation_m = [25.0, 0.0, 0.0]",
                "color_from_depth.translation_m",
            ),
            ("sigma = 0.5", "sigma = 0.0", "disparity.sigma"),
            (
                "depth_registered_to_color = false",
                "depth_registered_to_color = true",
                "depth_registered_to_color",
            ),
        ];
        for (from, to, key) in cases {
            let err = parse(&DESIGN_EXAMPLE.replace(from, to)).unwrap_err();
            match &err {
                CalibrationError::Invalid { key: k, path, .. } => {
                    assert_eq!(k, key, "{err}");
                    assert_eq!(path, Path::new("/data/calibration.toml"));
                }
                other => panic!("expected Invalid for {key}, got {other}"),
            }
        }
    }

    #[test]
    fn disparity_model_matches_openkinect_fit() {
        let d = Calibration::kinect_default().disparity;
        assert_eq!(d.depth_m(2047), None);
        // 1/(−0.0030711016·700 + 3.3309495161) = 0.8416... ⁻¹
        let z = d.depth_m(700).unwrap();
        assert!((z - 1.0 / (3.3309495161 - 0.0030711016 * 700.0)).abs() < 1e-12);
        assert!((d.disparity_of_depth(z) - 700.0).abs() < 1e-9);
        // σ_Z at 2 m with σ_d' = 0.5: 0.00307·0.5·4 = 6.1 mm (Khoshelham: 5.7 mm).
        assert!((d.depth_sigma_m(2.0) - 0.006142).abs() < 1e-5);
        let table = d.depth_table_m();
        assert_eq!(table.len(), 2048);
        assert_eq!(table[2047], 0.0);
    }

    #[test]
    fn missing_file_is_named() {
        let err = Calibration::load(Path::new("/nonexistent/calibration.toml")).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/calibration.toml"));
    }
}
