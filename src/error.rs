//! Every way a command, a session or the service can fail, and its exit
//! code (sysexits.h; README.md has the table).

use std::io::ErrorKind;
use std::path::PathBuf;

use crate::adjust::graph::GraphError;
use crate::adjust::odometry::OdometryError;
use crate::adjust::PostSessionError;
use crate::calibrate::capture::CaptureError;
use crate::calibrate::views::ViewsError;
use crate::calibrate::CalibrateError;
use crate::calibration::factory::FactoryError;
use crate::calibration::CalibrationError;
use crate::config::ConfigError;
use crate::eval::EvalError;
use crate::export::ExportError;
use crate::io::json::JsonError;
use crate::io::WriteError;
use crate::panicked::Panicked;
use crate::pipeline::PipelineError;
use crate::recording::manifest::ManifestError;
use crate::recording::recorder::RecorderError;
use crate::report::json::ReadError;
use crate::report::ReportError;
use crate::source::freenect::driver::DriverError;
use crate::source::SourceError;
use crate::trajectory::TrajectoryError;
use crate::view::ViewError;

/// Exit codes (sysexits.h), and 1 for a request the service refused.
pub mod exit {
    pub const REFUSED: i32 = 1;
    /// The command was used wrongly: a bad flag or argument.
    pub const USAGE: i32 = 64;
    /// An input's content is wrong (a corrupt image, a malformed file).
    pub const DATA: i32 = 65;
    /// An input does not exist or cannot be read.
    pub const NO_INPUT: i32 = 66;
    /// The Kinect or the service is not there (or not allowed).
    pub const UNAVAILABLE: i32 = 69;
    /// kinectd itself failed: a worker panicked, a value it cannot write.
    pub const SOFTWARE: i32 = 70;
    /// The system refused a resource: a thread, the signals, the runtime.
    pub const OS: i32 = 71;
    /// An output cannot be created (it exists, or holds a recording).
    pub const CANT_CREATE: i32 = 73;
    /// Reading or writing failed, or the disk filled (the session is finalized).
    pub const IO: i32 = 74;
    /// Try again: the Kinect was lost mid-capture (the session is kept).
    pub const TEMPORARY: i32 = 75;
    /// A place kinectd would use is not safe to (the socket's directory).
    pub const NO_PERMISSION: i32 = 77;
    /// The configuration is wrong: a key, a value, a setting a command cannot apply.
    pub const CONFIG: i32 = 78;
}

/// Every way a command can fail, with its exit code ([`AppError::exit_code`]).
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// A bad flag or argument.
    #[error("{0}")]
    Usage(String),
    /// An input the command needs is not there.
    #[error("{0}")]
    NoInput(String),
    /// A setting the command cannot use.
    #[error("{0}")]
    Setting(String),
    /// A place the service would use is not safe.
    #[error("{0}")]
    Unsafe(String),
    /// An output kinectd would create is taken.
    #[error("{0}")]
    Taken(String),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error(transparent)]
    Factory(#[from] FactoryError),
    #[error(transparent)]
    Calibrate(#[from] CalibrateError),
    #[error(transparent)]
    CaptureViews(#[from] CaptureError),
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
    Export(#[from] crate::export::ExportError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Json(#[from] JsonError),
    #[error(transparent)]
    Panicked(#[from] Panicked),
    #[error("cannot write {}: {source}", path.display())]
    Output {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot start {what}: {source}")]
    System {
        what: &'static str,
        source: std::io::Error,
    },
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error("cannot reach the service at {}: {reason}. Is `kinectd run` running (systemctl status kinectd)? --socket or KINECTD_SOCKET name another socket", socket.display())]
    ServiceUnavailable { socket: PathBuf, reason: String },
    #[error("the service refused: {0}")]
    Refused(String),
    #[error(transparent)]
    View(#[from] ViewError),
    #[error("the Kinect (serial {serial}) was lost: {reason}. The session in {} is finalized: every frame recorded before the loss is there, with the outputs", out.display())]
    DeviceLost {
        serial: String,
        reason: String,
        out: PathBuf,
    },
    #[error("{reason}. The session in {} is finalized with every frame written before", out.display())]
    DiskFull { reason: String, out: PathBuf },
}

impl From<ReadError> for AppError {
    fn from(e: ReadError) -> Self {
        AppError::Report(ReportError::Read(e))
    }
}

/// 66 for a file that is not there, 74 for one that cannot be read.
fn reading(source: &std::io::Error) -> i32 {
    match source.kind() {
        ErrorKind::NotFound => exit::NO_INPUT,
        _ => exit::IO,
    }
}

fn source_code(e: &SourceError) -> i32 {
    match e {
        SourceError::Io { source, .. } => reading(source),
        SourceError::NoInput { .. } | SourceError::MissingFile { .. } => exit::NO_INPUT,
        SourceError::DeviceLost { .. } => exit::TEMPORARY,
        _ => exit::DATA,
    }
}

fn trajectory_code(e: &TrajectoryError) -> i32 {
    match e {
        TrajectoryError::Read { source, .. } => reading(source),
        TrajectoryError::Write(_) => exit::IO,
        TrajectoryError::Format { .. } | TrajectoryError::Empty { .. } => exit::DATA,
    }
}

fn graph_code(e: &GraphError) -> i32 {
    match e {
        GraphError::Read { source, .. } => reading(source),
        GraphError::Write(_) => exit::IO,
        GraphError::Format { .. } => exit::DATA,
    }
}

fn odometry_code(e: &OdometryError) -> i32 {
    match e {
        OdometryError::Trajectory(t) => trajectory_code(t),
        OdometryError::Graph(g) => graph_code(g),
        OdometryError::NoGraph { .. } => exit::NO_INPUT,
    }
}

impl AppError {
    /// The process exit code (the README's table).
    pub fn exit_code(&self) -> i32 {
        match self {
            AppError::Usage(_) => exit::USAGE,
            AppError::NoInput(_) => exit::NO_INPUT,
            AppError::Setting(_) => exit::CONFIG,
            AppError::Unsafe(_) => exit::NO_PERMISSION,
            AppError::Taken(_) => exit::CANT_CREATE,
            AppError::Config(ConfigError::Read { source, .. }) => reading(source),
            AppError::Config(_) => exit::CONFIG,
            AppError::Calibration(CalibrationError::Read { source, .. }) => reading(source),
            AppError::Calibration(_) | AppError::Factory(_) => exit::DATA,
            AppError::Calibrate(CalibrateError::Views(ViewsError::Read { source, .. })) => {
                reading(source)
            }
            AppError::Calibrate(CalibrateError::Write(_) | CalibrateError::Json(_)) => exit::IO,
            AppError::Calibrate(CalibrateError::Panicked(_)) => exit::SOFTWARE,
            AppError::Calibrate(_) => exit::DATA,
            AppError::CaptureViews(CaptureError::Open { .. }) => exit::UNAVAILABLE,
            AppError::CaptureViews(CaptureError::NotEmpty { .. }) => exit::CANT_CREATE,
            AppError::CaptureViews(CaptureError::Write(_)) => exit::IO,
            AppError::ViewsEnded { .. } | AppError::DeviceLost { .. } => exit::TEMPORARY,
            AppError::Source(e) => source_code(e),
            AppError::Pipeline(PipelineError::Source(e)) => source_code(e),
            AppError::Pipeline(PipelineError::Odometry(e)) => odometry_code(e),
            AppError::Pipeline(PipelineError::Recorder(_) | PipelineError::FrameLog { .. }) => {
                exit::IO
            }
            AppError::Pipeline(PipelineError::Panicked(_)) => exit::SOFTWARE,
            AppError::Pipeline(PipelineError::Spawn { .. }) => exit::OS,
            AppError::PostSession(e) => match e {
                PostSessionError::Source(s) => source_code(s),
                PostSessionError::Trajectory(t) => trajectory_code(t),
                PostSessionError::Graph(g) => graph_code(g),
                PostSessionError::Odometry(o) => odometry_code(o),
                PostSessionError::Input(_) => exit::NO_INPUT,
                PostSessionError::Write(_) => exit::IO,
                PostSessionError::Optimize(_) | PostSessionError::Lum(_) => exit::SOFTWARE,
            },
            AppError::Eval(EvalError::Trajectory(t)) | AppError::Trajectory(t) => {
                trajectory_code(t)
            }
            AppError::Eval(_) => exit::DATA,
            AppError::Export(e) => match e {
                ExportError::Missing { .. } | ExportError::Empty { .. } => exit::NO_INPUT,
                ExportError::Read(_) => exit::DATA,
                ExportError::Write(_) => exit::IO,
            },
            AppError::Recorder(RecorderError::Exists { .. }) => exit::CANT_CREATE,
            AppError::Recorder(_) => exit::IO,
            AppError::Manifest(ManifestError::Read { source, .. }) => reading(source),
            AppError::Manifest(ManifestError::Parse { .. }) => exit::DATA,
            AppError::Manifest(ManifestError::Encode { .. }) => exit::SOFTWARE,
            AppError::Manifest(ManifestError::Write(_)) => exit::IO,
            AppError::Report(ReportError::NoReport { .. }) => exit::NO_INPUT,
            AppError::Report(ReportError::Read(ReadError::Io { source, .. })) => reading(source),
            AppError::Report(
                ReportError::Read(ReadError::Json { .. }) | ReportError::Map { .. },
            ) => exit::DATA,
            AppError::Report(ReportError::Write(_)) => exit::IO,
            AppError::Json(JsonError::NotFinite { .. }) | AppError::Panicked(_) => exit::SOFTWARE,
            AppError::Json(JsonError::Write(_))
            | AppError::Write(_)
            | AppError::Output { .. }
            | AppError::DiskFull { .. } => exit::IO,
            AppError::System { .. } => exit::OS,
            AppError::Driver(_) | AppError::ServiceUnavailable { .. } => exit::UNAVAILABLE,
            AppError::Refused(_) => exit::REFUSED,
            AppError::View(ViewError::Address(_)) => exit::USAGE,
            // The address is taken, or not this machine's.
            AppError::View(ViewError::Bind { .. }) => exit::UNAVAILABLE,
            AppError::View(ViewError::Runtime(_)) => exit::OS,
        }
    }
}
