//! The subcommands: what `main` calls once flags are parsed. Each file is
//! one subcommand's argument handling and what it prints; the work is in
//! the rooms below (the session-level jobs in [`crate::session`]).

pub mod cli;

mod adjust;
mod calibrate;
mod capture;
mod demo;
mod devices;
mod eval;
mod export;
mod merge;
mod mesh;
mod print;
mod replay;
mod report;
mod service;
mod view;

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, OnceLock};

use tracing::warn;

use self::cli::Command;
use crate::config::Config;
use crate::error::AppError;

/// Runs one command.
pub fn run(command: Command) -> Result<(), AppError> {
    match command {
        Command::Demo {
            out,
            frames,
            seed,
            config,
        } => demo::run(&out, frames, seed, config.as_deref()),
        Command::Replay {
            input,
            out,
            pace,
            calibration,
            weights,
            config,
            view,
            continue_from,
        } => replay::run(
            &input,
            &out,
            (pace, continue_from.as_deref()),
            calibration.as_deref(),
            weights,
            config.as_deref(),
            view.as_deref(),
        ),
        Command::Eval { gt, est, max_dt_ms } => eval::run(&gt, &est, max_dt_ms),
        Command::Adjust {
            dir,
            calibration,
            config,
            close,
        } => adjust::run(&dir, calibration.as_deref(), config.as_deref(), &close),
        Command::Mesh {
            dir,
            voxel_mm,
            calibration,
            config,
        } => mesh::run(&dir, voxel_mm, calibration.as_deref(), config.as_deref()),
        Command::Export { dir, format, out } => export::run(&dir, format, out.as_deref()),
        Command::Merge {
            sessions,
            out,
            calibration,
            config,
        } => merge::run(&sessions, &out, calibration.as_deref(), config.as_deref()),
        Command::Capture {
            calibration_views: Some(dir),
            board,
            views,
            config,
            ..
        } => capture::views(&dir, board, views, config.as_deref()),
        Command::Capture {
            out,
            calibration,
            frames,
            seconds,
            no_register,
            config,
            view,
            continue_from,
            ..
        } => capture::session(capture::SessionArgs {
            out: out.ok_or_else(|| AppError::Usage("capture needs --out DIR".into()))?,
            calibration,
            frames,
            seconds,
            no_register,
            config,
            view,
            continue_from,
        }),
        Command::View {
            socket,
            listen,
            config,
        } => view::run(socket.as_deref(), &listen, config.as_deref()),
        Command::Devices { calibration } => devices::run(calibration.as_deref()),
        Command::Report { dir } => report::run(&dir),
        Command::Calibrate {
            dir,
            board,
            square_mm,
            out,
        } => calibrate::run(&dir, board, square_mm, &out),
        Command::Run { config } => service::serve(config),
        Command::Status { client } => {
            service::ask(&client, &crate::daemon::protocol::Request::Status {})
        }
        Command::Start {
            label,
            video,
            continue_from,
            client,
        } => service::ask(
            &client,
            &crate::daemon::protocol::Request::Start {
                label,
                video,
                continue_from,
            },
        ),
        Command::Stop { client } => {
            service::ask(&client, &crate::daemon::protocol::Request::Stop {})
        }
        Command::Sessions { client } => {
            service::ask(&client, &crate::daemon::protocol::Request::Sessions {})
        }
    }
}

/// The config of `--config FILE`, else the defaults.
fn load_config(path: Option<&Path>) -> Result<Config, AppError> {
    match path {
        Some(p) => Ok(Config::load(p)?),
        None => Ok(Config::default()),
    }
}

/// The process's shutdown flag, set by SIGINT (Ctrl-C) or SIGTERM: a
/// command's session stops, keeps what it has and writes its outputs.
/// Registered once per process.
fn shutdown_flag() -> Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    Arc::clone(FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&flag)) {
                warn!("cannot watch for signal {signal}: {e}; Ctrl-C will kill kinectd without saving outputs");
            }
        }
        flag
    }))
}

/// A terminal's view of a command's progress.
fn terminal_status(config: &Config) -> crate::progress::TerminalStatus {
    crate::progress::TerminalStatus::new(config.pipeline.status_interval_s)
}

/// How a command's long steps show progress.
fn progress_mode(config: &Config) -> crate::progress::ProgressMode {
    crate::progress::ProgressMode::Terminal {
        interval_s: config.pipeline.status_interval_s,
    }
}
