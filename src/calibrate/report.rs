//! What `kinectd calibrate` found: every parameter with its standard
//! deviation and every view's fate (the `.json` beside the calibration),
//! and the summary printed like the paper's Table 1.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::disparity::DisparityFit;
use super::views::{Stream, ViewsDir};
use super::zhang::{Board, INTRINSIC_NAMES, INTRINSIC_PARAMS};
use super::{json_path, Corners, Fitted};
use crate::geometry::camera::Intrinsics;
use crate::geometry::se3::opk_from_rotation;

/// A parameter and its standard deviation (`null` where the adjustment
/// could not give one).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Param {
    pub value: f64,
    pub sigma: Option<f64>,
}

impl Param {
    fn new(value: f64, sigma: f64) -> Self {
        Self {
            value,
            sigma: sigma.is_finite().then_some(sigma),
        }
    }
}

/// Named parameters, kept in their order (a JSON object).
#[derive(Debug, Clone, Default)]
pub struct Parameters(pub Vec<(String, Param)>);

impl Serialize for Parameters {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (name, p) in &self.0 {
            map.serialize_entry(name, p)?;
        }
        map.end()
    }
}

/// One camera's part of the report.
#[derive(Debug, Clone, Serialize)]
pub struct CameraReport {
    pub calibrated: bool,
    /// Why not, when not (the defaults were kept).
    pub not_calibrated: Option<String>,
    pub views_used: usize,
    pub views_rejected: usize,
    /// fx, fy, cx, cy (pixels), k1, k2, p1, p2, k3, in that order.
    pub parameters: Parameters,
    /// Reprojection RMS of this camera's corners, pixels.
    pub rms_px: Option<f64>,
    /// When both cameras were adjusted together: this camera calibrated
    /// alone first (Zhang's method on its own views; the start of the joint
    /// adjustment and what a one-camera tool such as OpenCV's
    /// `calibrateCamera` gives). The pair's views tie the two cameras'
    /// board poses together, so the joint σ are smaller.
    pub alone: Option<AloneReport>,
}

/// A camera calibrated alone.
#[derive(Debug, Clone, Serialize)]
pub struct AloneReport {
    pub parameters: Parameters,
    pub rms_px: f64,
}

/// The pair: `X_color = R·X_depth + t`, `R = Rz(κ)·Ry(φ)·Rx(ω)`.
#[derive(Debug, Clone, Serialize)]
pub struct StereoReport {
    pub pairs: usize,
    pub omega_rad: Param,
    pub phi_rad: Param,
    pub kappa_rad: Param,
    pub tx_m: Param,
    pub ty_m: Param,
    pub tz_m: Param,
    /// Reprojection RMS of both cameras' corners in the joint adjustment.
    pub rms_px: f64,
}

/// Eq. 14 and the depth image's offset from the IR image.
#[derive(Debug, Clone, Serialize)]
pub struct DisparityReport {
    pub fitted: bool,
    pub not_fitted: Option<String>,
    pub c2: Option<Param>,
    pub c3: Option<Param>,
    /// σ of d' (the fit's residual standard deviation), disparity units.
    pub sigma_d: Option<f64>,
    /// Depth pixel (u, v) sees IR pixel (u + du, v + dv).
    pub depth_offset_px: Option<[Param; 2]>,
    /// The depth camera's principal point, `(cx − du, cy − dv)` of the IR
    /// camera, as written to the calibration (σ from both, as independent).
    pub depth_principal_point: Option<[Param; 2]>,
    /// The part of c2's and c3's σ that the IR calibration's own
    /// uncertainty (intrinsics and board poses) carries in; the σ above
    /// include it.
    pub sigma_from_ir_calibration: Option<[f64; 2]>,
    pub views_used: usize,
    pub samples: usize,
    pub samples_rejected: usize,
    pub depth_range_m: Option<[f64; 2]>,
}

/// What became of one stream of one view.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum StreamStatus {
    Absent,
    /// Used; `rms` is the view's residual RMS, pixels for the cameras and
    /// disparity units for depth.
    Used {
        rms: Option<f64>,
    },
    Rejected {
        reason: String,
    },
}

#[derive(Debug, Clone, Serialize)]
pub struct ViewReport {
    pub stem: String,
    pub color: StreamStatus,
    pub ir: StreamStatus,
    pub depth: StreamStatus,
}

/// Everything `kinectd calibrate` found; the `.json` beside the calibration.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub views_dir: PathBuf,
    pub calibration_file: PathBuf,
    pub board_cols: usize,
    pub board_rows: usize,
    pub square_mm: f64,
    pub color: CameraReport,
    pub ir: CameraReport,
    pub stereo: Option<StereoReport>,
    pub disparity: DisparityReport,
    pub views: Vec<ViewReport>,
}

fn parameters(camera: &Intrinsics, sigma: &[f64; INTRINSIC_PARAMS]) -> Parameters {
    let d = camera.distortion.to_opencv();
    let values = [
        camera.fx, camera.fy, camera.cx, camera.cy, d[0], d[1], d[2], d[3], d[4],
    ];
    Parameters(
        INTRINSIC_NAMES
            .iter()
            .zip(values)
            .zip(sigma)
            .map(|((n, v), s)| ((*n).to_owned(), Param::new(v, *s)))
            .collect(),
    )
}

fn not_calibrated(reason: impl Into<String>, used: usize, rejected: usize) -> CameraReport {
    CameraReport {
        calibrated: false,
        not_calibrated: Some(reason.into()),
        views_used: used,
        views_rejected: rejected,
        parameters: Parameters::default(),
        rms_px: None,
        alone: None,
    }
}

/// The fitted cameras: intrinsics and σ of each, the pair, and the IR
/// board pose and per-camera RMS of each view.
pub(super) fn report(
    listing: &ViewsDir,
    board: &Board,
    out: &Path,
    corners: &[[Corners; 2]],
    fitted: &Fitted,
    // The fit, and the part of its σ the IR calibration carried in.
    (disparity, carried): (&Result<DisparityFit, String>, Option<[f64; 2]>),
    depth_status: Vec<StreamStatus>,
) -> Report {
    let status = |k: usize, slot: usize, calibrated: bool| match &corners[k][slot] {
        Corners::Absent => StreamStatus::Absent,
        Corners::Rejected(reason) => StreamStatus::Rejected {
            reason: reason.clone(),
        },
        Corners::Found(_) if calibrated => StreamStatus::Used {
            rms: fitted.view_rms[k][slot],
        },
        Corners::Found(_) => StreamStatus::Rejected {
            reason: "the camera was not calibrated".into(),
        },
    };
    let camera = |slot: usize, stream: Stream| {
        let used = corners.iter().filter(|c| c[slot].found().is_some()).count();
        let rejected = corners
            .iter()
            .filter(|c| matches!(c[slot], Corners::Rejected(_)))
            .count();
        let fit = if slot == 0 { &fitted.color } else { &fitted.ir };
        match fit {
            Some((i, sigma, rms)) => CameraReport {
                calibrated: true,
                not_calibrated: None,
                views_used: used,
                views_rejected: rejected,
                parameters: parameters(i, sigma),
                rms_px: Some(*rms),
                alone: fitted.stereo.as_ref().map(|s| {
                    let fit = if slot == 0 {
                        &s.color_alone
                    } else {
                        &s.ir_alone
                    };
                    AloneReport {
                        parameters: parameters(&fit.intrinsics, &fit.sigma),
                        rms_px: fit.rms_px,
                    }
                }),
            },
            None if !listing.has(stream) => not_calibrated(
                format!(
                    "no {}/ folder: the Kinect defaults are kept",
                    stream.folder()
                ),
                0,
                0,
            ),
            None => not_calibrated("the fit failed", used, rejected),
        }
    };
    let stereo = fitted.stereo.as_ref().map(|s| {
        let opk = opk_from_rotation(&s.color_from_depth.rotation.to_rotation_matrix());
        let t = s.color_from_depth.translation.vector;
        let sg = s.color_from_depth_sigma;
        StereoReport {
            pairs: s.pairs,
            omega_rad: Param::new(opk[0], sg[0]),
            phi_rad: Param::new(opk[1], sg[1]),
            kappa_rad: Param::new(opk[2], sg[2]),
            tx_m: Param::new(t.x, sg[3]),
            ty_m: Param::new(t.y, sg[4]),
            tz_m: Param::new(t.z, sg[5]),
            rms_px: s.rms_px,
        }
    });
    let disparity = match disparity {
        Ok(f) => DisparityReport {
            fitted: true,
            not_fitted: None,
            c2: Some(Param::new(f.model.c2, f.c2_sigma)),
            c3: Some(Param::new(f.model.c3, f.c3_sigma)),
            sigma_d: Some(f.model.sigma),
            depth_offset_px: Some([
                Param::new(f.depth_offset_px[0], f.depth_offset_sigma_px[0]),
                Param::new(f.depth_offset_px[1], f.depth_offset_sigma_px[1]),
            ]),
            sigma_from_ir_calibration: carried,
            depth_principal_point: fitted.ir.map(|(ir, sigma, _)| {
                [
                    Param::new(ir.cx - f.depth_offset_px[0], sigma[2].hypot(f.depth_offset_sigma_px[0])),
                    Param::new(ir.cy - f.depth_offset_px[1], sigma[3].hypot(f.depth_offset_sigma_px[1])),
                ]
            }),
            views_used: f.view_rms.len(),
            samples: f.samples,
            samples_rejected: f.rejected,
            depth_range_m: Some(f.depth_range_m),
        },
        Err(reason) => DisparityReport {
            fitted: false,
            not_fitted: Some(format!(
                "{reason}: the Kinect defaults of c2, c3 and σ are kept, and the depth camera is the IR camera unshifted"
            )),
            c2: None,
            c3: None,
            sigma_d: None,
            depth_offset_px: None,
            sigma_from_ir_calibration: None,
            depth_principal_point: None,
            views_used: 0,
            samples: 0,
            samples_rejected: 0,
            depth_range_m: None,
        },
    };
    let views = listing
        .views
        .iter()
        .enumerate()
        .zip(depth_status)
        .map(|((k, v), depth)| ViewReport {
            stem: v.stem.clone(),
            color: status(k, 0, fitted.color.is_some()),
            ir: status(k, 1, fitted.ir.is_some()),
            depth,
        })
        .collect();
    Report {
        views_dir: listing.dir.clone(),
        calibration_file: out.to_owned(),
        board_cols: board.cols,
        board_rows: board.rows,
        square_mm: board.square_m * 1000.0,
        color: camera(0, Stream::Color),
        ir: camera(1, Stream::Ir),
        stereo,
        disparity,
        views,
    }
}

fn param(p: &Param, scale: f64, digits: usize) -> String {
    match p.sigma {
        Some(s) => format!("{:.*} ± {:.*}", digits, p.value * scale, digits, s * scale),
        None => format!("{:.*} ± ?", digits, p.value * scale),
    }
}

/// The report as a table like the paper's Table 1.
pub fn summary(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let count = |f: fn(&ViewReport) -> &StreamStatus, used: bool| {
        r.views
            .iter()
            .filter(|v| {
                matches!(f(v), StreamStatus::Used { .. }) == used
                    && !matches!(f(v), StreamStatus::Absent)
            })
            .count()
    };
    let _ = writeln!(
        s,
        "{} views in {} ({}×{} board, {} mm squares): colour {} used, {} rejected; IR {} used, {} rejected; depth {} used, {} rejected",
        r.views.len(),
        r.views_dir.display(),
        r.board_cols,
        r.board_rows,
        r.square_mm,
        count(|v| &v.color, true),
        count(|v| &v.color, false),
        count(|v| &v.ir, true),
        count(|v| &v.ir, false),
        count(|v| &v.depth, true),
        count(|v| &v.depth, false),
    );
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "{:<18}{:>26}{:>26}",
        "parameter", "colour (RGB)", "IR (depth)"
    );
    let cell = |c: &CameraReport, k: usize| {
        c.parameters.0.get(k).map_or_else(
            || "not calibrated".to_owned(),
            |(_, p)| param(p, 1.0, if k < 4 { 3 } else { 5 }),
        )
    };
    let units = ["px", "px", "px", "px", "", "", "", "", ""];
    for (k, name) in INTRINSIC_NAMES.iter().enumerate() {
        let label = if units[k].is_empty() {
            (*name).to_owned()
        } else {
            format!("{name} ({})", units[k])
        };
        let _ = writeln!(
            s,
            "{label:<18}{:>26}{:>26}",
            cell(&r.color, k),
            cell(&r.ir, k)
        );
    }
    let rms = |c: &CameraReport| c.rms_px.map_or("-".to_owned(), |v| format!("{v:.3}"));
    let _ = writeln!(
        s,
        "{:<18}{:>26}{:>26}",
        "RMS (px)",
        rms(&r.color),
        rms(&r.ir)
    );
    for c in [&r.color, &r.ir] {
        if let Some(why) = &c.not_calibrated {
            let name = if std::ptr::eq(c, &r.color) {
                "colour"
            } else {
                "IR"
            };
            let _ = writeln!(s, "  the {name} camera is not calibrated: {why}");
        }
    }
    let _ = writeln!(s);
    match &r.stereo {
        Some(st) => {
            let deg = 180.0 / std::f64::consts::PI;
            let _ = writeln!(
                s,
                "colour from depth ({} pairs, RMS {:.3} px):\n  Δω {}°  Δφ {}°  Δκ {}°\n  ΔTx {} mm  ΔTy {} mm  ΔTz {} mm",
                st.pairs,
                st.rms_px,
                param(&st.omega_rad, deg, 4),
                param(&st.phi_rad, deg, 4),
                param(&st.kappa_rad, deg, 4),
                param(&st.tx_m, 1000.0, 2),
                param(&st.ty_m, 1000.0, 2),
                param(&st.tz_m, 1000.0, 2),
            );
        }
        None => {
            let _ = writeln!(
                s,
                "colour from depth: not calibrated (needs both color/ and ir/): the default is kept"
            );
        }
    }
    let d = &r.disparity;
    match (&d.c2, &d.c3, &d.depth_offset_px) {
        (Some(c2), Some(c3), Some(off)) => {
            let _ = writeln!(
                s,
                "disparity (eq. 14, {} views, {} samples, {} rejected, {:.2}–{:.2} m):\n  c2 {} m⁻¹  c3 {} m⁻¹  σ of d' {:.3}\n  depth image offset from IR: du {} px  dv {} px, so the depth camera's cx {} px  cy {} px",
                d.views_used,
                d.samples,
                d.samples_rejected,
                d.depth_range_m.map_or(0.0, |r| r[0]),
                d.depth_range_m.map_or(0.0, |r| r[1]),
                param(c2, 1.0, 8),
                param(c3, 1.0, 6),
                d.sigma_d.unwrap_or(f64::NAN),
                param(&off[0], 1.0, 2),
                param(&off[1], 1.0, 2),
                d.depth_principal_point.map_or("?".into(), |p| param(&p[0], 1.0, 2)),
                d.depth_principal_point.map_or("?".into(), |p| param(&p[1], 1.0, 2)),
            );
        }
        _ => {
            let _ = writeln!(
                s,
                "disparity: not fitted ({})",
                d.not_fitted.as_deref().unwrap_or("unknown")
            );
        }
    }
    let rejected: Vec<String> = r
        .views
        .iter()
        .flat_map(|v| {
            [("colour", &v.color), ("IR", &v.ir), ("depth", &v.depth)]
                .into_iter()
                .filter_map(move |(name, st)| match st {
                    StreamStatus::Rejected { reason } => {
                        Some(format!("  {} {name}: {reason}", v.stem))
                    }
                    _ => None,
                })
        })
        .collect();
    if !rejected.is_empty() {
        let _ = writeln!(s, "\nviews left out:");
        for line in rejected {
            let _ = writeln!(s, "{line}");
        }
    }
    let _ = writeln!(
        s,
        "\nwrote {} and {}",
        r.calibration_file.display(),
        json_path(&r.calibration_file).display()
    );
    s
}
