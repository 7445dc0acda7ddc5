//! `kinectd capture --out DIR [--frames N] [--seconds S] [--no-register]
//! [--calibration FILE] [--config FILE] [--view [ADDR]]`, and `kinectd capture
//! --calibration-views DIR --board COLSxROWS [--views N]`.

use std::path::{Path, PathBuf};

use super::print::{disk_full, print_summary};
use crate::calibrate::capture::{capture_views, CaptureOptions};
use crate::calibrate::zhang::Board;
use crate::config::Config;
use crate::error::AppError;
use crate::pipeline::Ending;
use crate::recording::layout::OutputDir;
use crate::session::capture::{capture, Capture};
use crate::source::acquisition::AcquisitionConfig;
use crate::source::freenect::driver::FreenectSource;
use crate::source::{FrameSource, SourceKind};

/// The flags of a session capture.
pub struct SessionArgs {
    pub out: PathBuf,
    pub calibration: Option<PathBuf>,
    pub frames: Option<usize>,
    pub seconds: Option<f64>,
    pub no_register: bool,
    pub config: Option<PathBuf>,
    /// `--view [ADDR]`.
    pub view: Option<String>,
    /// `--continue DIR`.
    pub continue_from: Option<PathBuf>,
}

pub fn session(args: SessionArgs) -> Result<(), AppError> {
    let config = Config::load_live(args.config.as_deref())?;
    if args.frames == Some(0) {
        return Err(AppError::Usage("--frames must be at least 1".into()));
    }
    if let Some(s) = args.seconds.filter(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(AppError::Usage(format!(
            "--seconds {s} must be a positive number"
        )));
    }
    let calibration = crate::session::calibration::resolve(
        args.calibration.as_deref(),
        None,
        SourceKind::Device,
    )?;
    let out_dir = args.out.as_path();
    let terminal = super::terminal_status(&config);
    let view = super::view::InProcess::start(args.view.as_deref(), &config, &args.out)?;
    let mut tee = None;
    let status = super::view::with_view(&terminal, &view, &mut tee);
    let summary = capture(
        Capture {
            out: out_dir,
            calibration: &calibration,
            config: &config,
            frames: args.frames,
            duration: args.seconds.map(std::time::Duration::from_secs_f64),
            register: !args.no_register,
            stop: super::shutdown_flag(),
            status,
            continue_from: args.continue_from.as_deref(),
        },
        &|device| {
            if let Some(v) = &view {
                v.set_device(&device.serial);
            }
            println!(
                "kinectd capture: recording Kinect {} into {} at {} fps{}; Ctrl-C to stop",
                device.serial,
                out_dir.display(),
                config.acquisition.target_fps,
                if args.no_register {
                    " (not registering)"
                } else {
                    ""
                }
            );
        },
    )?;
    drop(view);
    print_summary("capture", &OutputDir::new(out_dir), &summary);
    if args.no_register {
        println!(
            "register it later with `kinectd replay {} --out {}`",
            out_dir.display(),
            out_dir.display()
        );
    }
    disk_full(&summary.ending, out_dir)?;
    match summary.ending {
        Ending::DeviceLost { serial, reason } => Err(AppError::DeviceLost {
            serial,
            reason,
            out: out_dir.to_owned(),
        }),
        _ => Ok(()),
    }
}

pub fn views(
    dir: &Path,
    board: Option<(usize, usize)>,
    views: usize,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let config = Config::load_live(config)?;
    let (cols, rows) = board
        .ok_or_else(|| AppError::Usage("--calibration-views needs --board COLSxROWS".into()))?;
    if views == 0 {
        return Err(AppError::Usage("--views must be at least 1".into()));
    }
    let board = Board {
        cols,
        rows,
        // Detection does not need the square's size; `kinectd calibrate` does.
        square_m: 1.0,
    };
    let mut open = |mode| -> Result<Box<dyn FrameSource>, String> {
        let acquisition = AcquisitionConfig {
            video: mode,
            ..config.acquisition.clone()
        };
        FreenectSource::open(&acquisition)
            .map(|s| Box::new(s) as Box<dyn FrameSource>)
            .map_err(|e| e.to_string())
    };
    println!(
        "kinectd capture: {views} calibration views of a {cols}×{rows} board into {}; Ctrl-C to stop",
        dir.display()
    );
    let summary = capture_views(
        &mut open,
        dir,
        &CaptureOptions::new(board, views),
        &super::shutdown_flag(),
        &mut |line| println!("{line}"),
    )?;
    println!(
        "{} views in {} ({} not kept); next: kinectd calibrate {} --board {cols}x{rows} --square-mm S --out calibration.toml",
        summary.views,
        dir.display(),
        summary.discarded.len(),
        dir.display()
    );
    match summary.ended {
        Some(reason) => Err(AppError::ViewsEnded {
            views: summary.views,
            reason,
            dir: dir.to_owned(),
        }),
        None => Ok(()),
    }
}
