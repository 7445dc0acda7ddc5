//! Every way a command can fail, and its exit code.

use std::path::PathBuf;

use crate::adjust::{self, PostSessionError};
use crate::calibrate::views::ViewsError;
use crate::calibrate::CalibrateError;
use crate::calibration::CalibrationError;
use crate::config::ConfigError;
use crate::eval::EvalError;
use crate::pipeline::PipelineError;
use crate::recording::manifest::ManifestError;
use crate::recording::recorder::RecorderError;
use crate::source::freenect::driver::DriverError;
use crate::source::SourceError;
use crate::trajectory::TrajectoryError;

/// Every way a command can fail, with its exit code (sysexits.h).
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error(transparent)]
    Calibrate(#[from] CalibrateError),
    #[error(transparent)]
    CaptureViews(#[from] crate::calibrate::capture::CaptureError),
    #[error("the sensor ended after {views} calibration views: {reason}. The views in {} are kept", dir.display())]
    ViewsEnded {
        views: usize,
        reason: String,
        dir: PathBuf,
    },
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error(transparent)]
    PostSession(#[from] PostSessionError),
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    #[error(transparent)]
    Write(#[from] crate::io::WriteError),
    #[error(transparent)]
    Json(#[from] crate::io::json::JsonError),
    #[error("cannot write {}: {source}", path.display())]
    Output {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{what} is not built yet ({issue}). {hint}")]
    NotBuilt {
        what: &'static str,
        issue: &'static str,
        hint: &'static str,
    },
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error("cannot reach the service at {}: {reason}. Is `kinectd run` running (systemctl status kinectd)? --socket or KINECTD_SOCKET name another socket", socket.display())]
    ServiceUnavailable { socket: PathBuf, reason: String },
    #[error("the service refused: {0}")]
    Refused(String),
    #[error("the Kinect (serial {serial}) was lost: {reason}. The session in {} is finalized: every frame recorded before the loss is there, with the outputs", out.display())]
    DeviceLost {
        serial: String,
        reason: String,
        out: PathBuf,
    },
    #[error("{reason}. The session in {} is finalized with every frame written before", out.display())]
    DiskFull { reason: String, out: PathBuf },
}

impl AppError {
    /// The process exit code: 64 usage/config, 65 bad input data, 66 input
    /// missing, 69 unavailable (no device, no permission, or a part not
    /// built yet), 70 internal, 73 cannot create output, 74 I/O (also: a
    /// recording stopped for disk space, its session finalized), 75 the
    /// device was lost during a capture (the session is saved; try again);
    /// 1 the service refused a client's request (its reason is printed).
    pub fn exit_code(&self) -> i32 {
        match self {
            AppError::Usage(_) | AppError::Config(_) => 64,
            AppError::Calibration(CalibrationError::Read { .. }) => 66,
            AppError::Calibration(_) => 64,
            AppError::Calibrate(CalibrateError::Views(ViewsError::Read { .. })) => 66,
            AppError::Calibrate(CalibrateError::Write(_)) => 73,
            AppError::Calibrate(_) => 65,
            AppError::CaptureViews(crate::calibrate::capture::CaptureError::Open { .. }) => 69,
            AppError::CaptureViews(_) => 73,
            AppError::Source(SourceError::Io { .. })
            | AppError::Trajectory(TrajectoryError::Read { .. }) => 66,
            AppError::Source(_)
            | AppError::Trajectory(_)
            | AppError::Manifest(ManifestError::Parse { .. }) => 65,
            AppError::Eval(EvalError::Trajectory(TrajectoryError::Read { .. })) => 66,
            AppError::Eval(_) => 65,
            AppError::Pipeline(PipelineError::Source(SourceError::Io { .. })) => 66,
            AppError::Pipeline(PipelineError::Source(_)) => 65,
            AppError::Pipeline(
                PipelineError::Odometry(_)
                | PipelineError::Recorder(_)
                | PipelineError::FrameLog { .. },
            ) => 74,
            AppError::Pipeline(PipelineError::Panicked(_) | PipelineError::Spawn { .. }) => 70,
            AppError::PostSession(
                PostSessionError::Source(_)
                | PostSessionError::Graph(adjust::graph::GraphError::Format { .. }),
            ) => 65,
            AppError::PostSession(PostSessionError::Input(_)) => 66,
            AppError::PostSession(_) => 74,
            AppError::Report(crate::report::ReportError::NoReport { .. }) => 66,
            AppError::Report(
                crate::report::ReportError::Read(crate::report::json::ReadError::Json { .. })
                | crate::report::ReportError::Map { .. },
            ) => 65,
            AppError::Report(_) => 74,
            AppError::Recorder(RecorderError::Exists { .. }) => 73,
            AppError::Recorder(_)
            | AppError::Manifest(_)
            | AppError::Output { .. }
            | AppError::Write(_)
            | AppError::Json(_)
            | AppError::DiskFull { .. } => 74,
            AppError::NotBuilt { .. }
            | AppError::Driver(_)
            | AppError::ServiceUnavailable { .. } => 69,
            AppError::Refused(_) => 1,
            AppError::DeviceLost { .. } | AppError::ViewsEnded { .. } => 75,
        }
    }
}
