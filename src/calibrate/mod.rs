//! `kinectd calibrate`: a calibration-views directory ([`views`]) to
//! a `calibration.toml`, a `.json` beside it with every parameter's
//! standard deviation and every view's fate, and a summary like the paper's
//! Table 1.
//!
//! The board is found in each colour and IR view ([`board`]); views
//! where it is not found completely are reported and left out. Both cameras
//! and the pair are adjusted together when both folders exist
//! ([`stereo`]), a camera alone otherwise ([`zhang`]); the
//! disparity normalisation and the depth image's offset come from the depth
//! views with the IR poses ([`disparity`]), the offset folded into the
//! depth camera's principal point. What was not calibrated keeps the Kinect
//! defaults, and the summary and the `.json` say so.

pub mod board;
pub mod capture;
pub mod disparity;
mod lm;
pub mod render;
pub mod report;
pub mod stereo;
#[cfg(test)]
mod testkit;
pub mod views;
pub mod zhang;

use std::path::{Path, PathBuf};

use nalgebra::Vector2;

use self::board::{find_corners, Grey};
use self::disparity::{carried_sigma, fit_disparity, DisparityFit, DisparityView};
use self::report::{report, Report, StreamStatus};
use self::stereo::{calibrate_stereo, StereoFit, StereoView};
use self::views::{read_color, read_depth, read_ir, Stream, ViewsDir, ViewsError};
use self::zhang::{calibrate_camera, Board, CameraFit, Uncertainty, INTRINSIC_PARAMS};
use crate::calibration::{Calibration, CalibrationOrigin};
use crate::frame::DepthImage;
use crate::geometry::camera::Intrinsics;
use crate::geometry::Pose;
use crate::panicked::Panicked;

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error(transparent)]
    Views(#[from] ViewsError),
    #[error("{} views: {reason}", dir.display())]
    Fit { dir: PathBuf, reason: String },
    #[error(
        "the calibration from {} came out implausible: {reason} (is --square-mm right, and the board flat?)",
        dir.display()
    )]
    Implausible { dir: PathBuf, reason: String },
    #[error(transparent)]
    Write(#[from] crate::io::WriteError),
    #[error(transparent)]
    Json(#[from] crate::io::json::JsonError),
    #[error(transparent)]
    Panicked(#[from] Panicked),
}

/// One view's board corners per camera, or what stopped them.
#[derive(Debug, Clone)]
enum Corners {
    Absent,
    Found(Vec<Vector2<f64>>),
    Rejected(String),
}

impl Corners {
    fn found(&self) -> Option<&Vec<Vector2<f64>>> {
        match self {
            Corners::Found(c) => Some(c),
            _ => None,
        }
    }
}

/// Reads `path` with `read` and finds the board in it, checking the image
/// has the stream's `size`.
fn detect(
    path: Option<&Path>,
    read: fn(&Path) -> Result<Grey, String>,
    size: (usize, usize),
    board: &Board,
) -> Corners {
    let Some(path) = path else {
        return Corners::Absent;
    };
    let image = match read(path) {
        Ok(i) => i,
        Err(e) => return Corners::Rejected(e),
    };
    if (image.width, image.height) != size {
        return Corners::Rejected(format!(
            "{} is {}×{}; the stream's views are {}×{}",
            path.display(),
            image.width,
            image.height,
            size.0,
            size.1
        ));
    }
    match find_corners(&image, board) {
        Ok(c) => Corners::Found(c),
        Err(e) => Corners::Rejected(e.to_string()),
    }
}

/// The colour and IR corners of every view, found on all cores.
fn detect_all(listing: &ViewsDir, board: &Board) -> Vec<[Corners; 2]> {
    // Each stream's size: its first view's (the contract's 640×480 and
    // 640×488 for the Kinect; other sensors differ).
    let size_of = |stream: Stream, read: fn(&Path) -> Result<Grey, String>| {
        listing
            .views
            .iter()
            .filter_map(|v| v.file(stream))
            .find_map(|p| read(p).ok())
            .map_or((0, 0), |g| (g.width, g.height))
    };
    let sizes = [
        size_of(Stream::Color, read_color),
        size_of(Stream::Ir, read_ir),
    ];
    let threads = crate::parallel::threads(0).min(4);
    let (corners, _) = crate::parallel::map_indexed(
        listing.views.len(),
        threads,
        || (),
        |(), k| {
            let view = &listing.views[k];
            [
                detect(view.color.as_deref(), read_color, sizes[0], board),
                detect(view.ir.as_deref(), read_ir, sizes[1], board),
            ]
        },
    );
    corners
}

struct Fitted {
    color: Option<(Intrinsics, [f64; INTRINSIC_PARAMS], f64)>,
    ir: Option<(Intrinsics, [f64; INTRINSIC_PARAMS], f64)>,
    stereo: Option<StereoFit>,
    ir_from_board: Vec<Option<Pose>>,
    /// The IR camera's parameters with their covariance, and where each
    /// view's pose is in them.
    ir_uncertainty: Option<Uncertainty>,
    ir_pose_index: Vec<Option<usize>>,
    view_rms: Vec<[Option<f64>; 2]>,
}

fn fit_cameras(
    listing: &ViewsDir,
    corners: &[[Corners; 2]],
    board: &Board,
) -> Result<Fitted, String> {
    let n = corners.len();
    let mut fitted = Fitted {
        color: None,
        ir: None,
        stereo: None,
        ir_from_board: vec![None; n],
        ir_uncertainty: None,
        ir_pose_index: vec![None; n],
        view_rms: vec![[None, None]; n],
    };
    let alone = |slot: usize| -> Result<(Vec<usize>, CameraFit), String> {
        let used: Vec<usize> = (0..n)
            .filter(|k| corners[*k][slot].found().is_some())
            .collect();
        let views: Vec<Vec<Vector2<f64>>> = used
            .iter()
            .filter_map(|k| corners[*k][slot].found().cloned())
            .collect();
        let camera = if slot == 0 { "colour" } else { "IR" };
        calibrate_camera(board, &views)
            .map(|fit| (used, fit))
            .map_err(|e| format!("the {camera} camera: {e}"))
    };
    match (listing.has(Stream::Color), listing.has(Stream::Ir)) {
        (true, true) => {
            let used: Vec<usize> = (0..n)
                .filter(|k| corners[*k].iter().any(|c| c.found().is_some()))
                .collect();
            let views: Vec<StereoView> = used
                .iter()
                .map(|k| StereoView {
                    color: corners[*k][0].found().cloned(),
                    ir: corners[*k][1].found().cloned(),
                })
                .collect();
            let fit = calibrate_stereo(board, &views).map_err(|e| e.to_string())?;
            for (j, k) in used.iter().enumerate() {
                fitted.view_rms[*k] = fit.view_rms_px[j];
                if views[j].ir.is_some() {
                    fitted.ir_from_board[*k] = Some(fit.ir_from_board[j]);
                    fitted.ir_pose_index[*k] = Some(j);
                }
            }
            fitted.ir_uncertainty = fit.ir_uncertainty.clone();
            fitted.color = Some((fit.color, fit.color_sigma, fit.camera_rms_px[0]));
            fitted.ir = Some((fit.ir, fit.ir_sigma, fit.camera_rms_px[1]));
            fitted.stereo = Some(fit);
        }
        (color, _) => {
            let slot = usize::from(!color);
            let (used, fit) = alone(slot)?;
            for (j, k) in used.iter().enumerate() {
                fitted.view_rms[*k][slot] = Some(fit.view_rms_px[j]);
                if slot == 1 {
                    fitted.ir_from_board[*k] = Some(fit.board_poses[j]);
                    fitted.ir_pose_index[*k] = Some(j);
                }
            }
            if slot == 1 {
                fitted.ir_uncertainty = fit.uncertainty.clone();
            }
            let result = Some((fit.intrinsics, fit.sigma, fit.rms_px));
            if slot == 0 {
                fitted.color = result;
            } else {
                fitted.ir = result;
            }
        }
    }
    Ok(fitted)
}

/// Calibrates from the views in `dir`, writes `out` and its `.json`, and
/// returns the report.
pub fn calibrate(dir: &Path, board: &Board, out: &Path) -> Result<Report, CalibrateError> {
    let listing = ViewsDir::scan(dir)?;
    // A detector's panic is an error of this stage, never views left out.
    let corners =
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| detect_all(&listing, board)))
            .map_err(|p| Panicked::new("board detection", p.as_ref()))?;
    let fitted = fit_cameras(&listing, &corners, board).map_err(|reason| CalibrateError::Fit {
        dir: dir.to_owned(),
        reason,
    })?;

    // The disparity views: those with an IR pose and a depth image.
    let mut depth_status: Vec<StreamStatus> = listing
        .views
        .iter()
        .map(|v| match v.depth {
            None => StreamStatus::Absent,
            Some(_) => StreamStatus::Rejected {
                reason: "the board was not found in this view's IR image".into(),
            },
        })
        .collect();
    let mut images: Vec<(usize, Pose, DepthImage)> = Vec::new();
    if fitted.ir.is_some() {
        for (k, view) in listing.views.iter().enumerate() {
            let (Some(path), Some(pose)) = (view.depth.as_deref(), fitted.ir_from_board[k]) else {
                continue;
            };
            match read_depth(path) {
                Ok(image) => images.push((k, pose, image)),
                Err(reason) => depth_status[k] = StreamStatus::Rejected { reason },
            }
        }
    }
    let ir = fitted.ir.map(|(i, _, _)| i);
    let mut carried_from_ir = None;
    let disparity_fit: Result<DisparityFit, String> = match (&ir, listing.has(Stream::Depth)) {
        (None, _) => Err("the IR camera was not calibrated".into()),
        (Some(_), false) => Err("no depth/ folder".into()),
        (Some(ir), true) => {
            let views: Vec<DisparityView> = images
                .iter()
                .map(|(_, pose, image)| DisparityView {
                    ir_from_board: *pose,
                    width: image.width,
                    height: image.height,
                    disparity: &image.data,
                })
                .collect();
            fit_disparity(board, ir, &views)
                .map(|mut fit| {
                    // The IR calibration's own uncertainty, carried in.
                    let index: Option<Vec<usize>> = images
                        .iter()
                        .map(|(k, _, _)| fitted.ir_pose_index[*k])
                        .collect();
                    if let (Some(u), Some(index)) = (&fitted.ir_uncertainty, index) {
                        if let Some(carried) = carried_sigma(&views, &fit, u, &index) {
                            fit.c2_sigma = fit.c2_sigma.hypot(carried[0]);
                            fit.c3_sigma = fit.c3_sigma.hypot(carried[1]);
                            carried_from_ir = Some(carried);
                        }
                    }
                    fit
                })
                .map_err(|e| e.to_string())
        }
    };
    if let Ok(fit) = &disparity_fit {
        for ((k, _, _), rms) in images.iter().zip(&fit.view_rms) {
            depth_status[*k] = StreamStatus::Used { rms: *rms };
        }
    } else if let Err(reason) = &disparity_fit {
        for (k, _, _) in &images {
            depth_status[*k] = StreamStatus::Rejected {
                reason: format!("the fit failed: {reason}"),
            };
        }
    }

    // The calibration: what was fitted, the defaults elsewhere.
    let mut calibration = Calibration::kinect_default();
    if let Some((color, _, _)) = fitted.color {
        calibration.color = color;
    }
    if let Some(ir) = ir {
        let offset = disparity_fit
            .as_ref()
            .map_or([0.0; 2], |f| f.depth_offset_px);
        calibration.depth = Intrinsics {
            cx: ir.cx - offset[0],
            cy: ir.cy - offset[1],
            ..ir
        };
    }
    if let Some(stereo) = &fitted.stereo {
        calibration.color_from_depth = stereo.color_from_depth;
    }
    if let Ok(fit) = &disparity_fit {
        calibration.disparity = fit.model;
    }
    calibration.origin = CalibrationOrigin::Calibrated {
        views: dir.to_owned(),
    };
    let text = calibration.to_toml();
    Calibration::from_toml_str(&text, out).map_err(|e| CalibrateError::Implausible {
        dir: dir.to_owned(),
        reason: e.to_string(),
    })?;

    let report = report(
        &listing,
        board,
        out,
        &corners,
        &fitted,
        (&disparity_fit, carried_from_ir),
        depth_status,
    );
    crate::io::write_atomically(out, text.as_bytes())?;
    crate::io::json::write_json(&json_path(out), &report)?;
    Ok(report)
}

/// The `.json` beside calibration file `out`.
pub fn json_path(out: &Path) -> PathBuf {
    out.with_extension("json")
}
