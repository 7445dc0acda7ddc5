//! The subcommands: what `main` calls once flags are parsed.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use serde_json::json;
use tracing::{info, warn};

use crate::adjust::{self, PostSession, PostSessionError, PostSessionInput};
use crate::calibration::{Calibration, CalibrationError};
use crate::cli::Command;
use crate::config::{Config, ConfigError};
use crate::eval::{self, EvalError};
use crate::pipeline::{self, Ending, PipelineError};
use crate::registration::weights::Weighting;
use crate::session::layout::{OutputDir, CALIBRATION_FILE};
use crate::session::manifest::{Manifest, ManifestError};
use crate::session::recorder::{FakenectWriter, RecorderError};
use crate::session::report::{Report, Totals, WeightingTable};
use crate::source::freenect::driver::{self, DriverError, FreenectSource};
use crate::source::replay::{self, Pace, Paced};
use crate::source::synthetic::SyntheticSource;
use crate::source::{FrameReader, FrameSource, Limited, SourceError, SourceKind};
use crate::trajectory::{write_tum, Stamped, TrajectoryError};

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
    #[error("the Kinect (serial {serial}) was lost: {reason}. The session in {} is finalized: every frame recorded before the loss is there, with the outputs", out.display())]
    DeviceLost {
        serial: String,
        reason: String,
        out: PathBuf,
    },
}

impl AppError {
    /// The process exit code: 64 usage/config, 65 bad input data, 66 input
    /// missing, 69 unavailable (no device, no permission, or a part not
    /// built yet), 70 internal, 73 cannot create output, 74 I/O, 75 the
    /// device was lost during a capture (the session is saved; try again).
    pub fn exit_code(&self) -> i32 {
        match self {
            AppError::Usage(_) | AppError::Config(_) => 64,
            AppError::Calibration(CalibrationError::Read { .. }) => 66,
            AppError::Calibration(_) => 64,
            AppError::Source(SourceError::Io { .. })
            | AppError::Trajectory(TrajectoryError::Read { .. }) => 66,
            AppError::Source(_)
            | AppError::Trajectory(_)
            | AppError::Manifest(ManifestError::Parse { .. }) => 65,
            AppError::Eval(EvalError::Trajectory(TrajectoryError::Read { .. })) => 66,
            AppError::Eval(_) => 65,
            AppError::Pipeline(PipelineError::Source(SourceError::Io { .. })) => 66,
            AppError::Pipeline(PipelineError::Source(_)) => 65,
            AppError::Pipeline(PipelineError::Output(_) | PipelineError::Graph(_)) => 74,
            AppError::Pipeline(PipelineError::Panicked(_)) => 70,
            AppError::PostSession(PostSessionError::Source(_))
            | AppError::PostSession(PostSessionError::Graph(adjust::graph::GraphError::Format {
                ..
            })) => 65,
            AppError::PostSession(PostSessionError::Input(_)) => 66,
            AppError::PostSession(_) => 74,
            AppError::Recorder(RecorderError::Exists { .. }) => 73,
            AppError::Recorder(_) | AppError::Manifest(_) | AppError::Output { .. } => 74,
            AppError::NotBuilt { .. } | AppError::Driver(_) => 69,
            AppError::DeviceLost { .. } => 75,
        }
    }
}

/// Runs one command.
pub fn run(command: Command) -> Result<(), AppError> {
    match command {
        Command::Demo {
            out,
            frames,
            seed,
            config,
        } => demo(&out, frames, seed, config.as_deref()),
        Command::Replay {
            input,
            out,
            pace,
            calibration,
            weights,
            config,
        } => replay(
            &input,
            &out,
            pace,
            calibration.as_deref(),
            weights,
            config.as_deref(),
        ),
        Command::Eval { gt, est, max_dt_ms } => {
            if !(max_dt_ms > 0.0 && max_dt_ms.is_finite()) {
                return Err(AppError::Usage(format!(
                    "--max-dt-ms {max_dt_ms} must be positive"
                )));
            }
            let ev = eval::evaluate_files(&gt, &est, max_dt_ms * 1e-3)?;
            println!("{}", ev.render());
            Ok(())
        }
        Command::Adjust {
            dir,
            calibration,
            config,
            close,
        } => adjust_dir(&dir, calibration.as_deref(), config.as_deref(), &close),
        Command::Capture {
            out,
            calibration,
            frames,
            seconds,
            no_register,
            config,
        } => capture(
            &out,
            calibration.as_deref(),
            frames,
            seconds,
            no_register,
            config.as_deref(),
        ),
        Command::Devices => devices(),
        Command::Run { .. } => Err(AppError::NotBuilt {
            what: "the service (`kinectd run`)",
            issue: "the service issue, after the live driver",
            hint: "`kinectd capture`, `kinectd replay` and `kinectd demo` work now.",
        }),
    }
}

fn load_config(path: Option<&Path>) -> Result<Config, AppError> {
    match path {
        Some(p) => Ok(Config::load(p)?),
        None => Ok(Config::default()),
    }
}

/// The calibration: `--calibration FILE`, else the input directory's own
/// `calibration.toml`, else the built-in defaults for the kind of input.
pub fn resolve_calibration(
    explicit: Option<&Path>,
    input: Option<&Path>,
    kind: SourceKind,
) -> Result<Calibration, AppError> {
    if let Some(p) = explicit {
        return Ok(Calibration::load(p)?);
    }
    if let Some(own) = input
        .map(|d| d.join(CALIBRATION_FILE))
        .filter(|p| p.is_file())
    {
        return Ok(Calibration::load(&own)?);
    }
    let c = match kind {
        SourceKind::Tum => Calibration::tum_fr1(),
        _ => Calibration::kinect_default(),
    };
    warn!(
        "no calibration given and none in the input directory: using {}",
        c.origin
    );
    Ok(c)
}

fn calibration_json(c: &Calibration) -> serde_json::Value {
    let values = toml::from_str::<toml::Value>(&c.to_toml())
        .ok()
        .and_then(|v| serde_json::to_value(v).ok())
        .unwrap_or_default();
    json!({ "origin": c.origin, "values": values })
}

fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), AppError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| AppError::Output {
        path: path.to_owned(),
        source: e.into(),
    })?;
    crate::source::pnm::write_atomically(path, text.as_bytes()).map_err(|e| AppError::Output {
        path: path.to_owned(),
        source: std::io::Error::other(e.to_string()),
    })
}

fn create_dir(dir: &Path) -> Result<(), AppError> {
    std::fs::create_dir_all(dir).map_err(|source| AppError::Output {
        path: dir.to_owned(),
        source,
    })
}

/// What a processing run did.
struct RunSummary {
    totals: Totals,
    post: Option<PostSession>,
    ending: Ending,
}

/// One run of the pipeline and what goes around it.
struct Job<'a> {
    source: Box<dyn FrameSource>,
    /// Opens the recorded frames for the post-session stage.
    reopen: &'a dyn Fn() -> Result<Box<dyn FrameReader>, SourceError>,
    calibration: &'a Calibration,
    config: &'a Config,
    /// False: record only (no registration, no post-session stage).
    register: bool,
    recorder: Option<FakenectWriter>,
    out: &'a OutputDir,
    stop: Arc<AtomicBool>,
    /// Called with the number of frames recorded, when recording.
    on_recorded: &'a dyn Fn(usize) -> Result<(), AppError>,
    /// Device and driver figures for the report, read after the run.
    acquisition: &'a dyn Fn() -> Option<serde_json::Value>,
}

/// Pipeline, post-session stage and report.
fn process(job: Job<'_>) -> Result<RunSummary, AppError> {
    let input = serde_json::to_value(job.source.info()).unwrap_or_default();
    let config = job.config;
    let outcome = pipeline::run(
        job.source,
        job.calibration,
        job.register.then_some(&config.registration),
        &config.adjust.loop_closure,
        &config.map,
        &config.pipeline,
        job.recorder,
        job.out,
        job.stop,
    )?;
    if let Some(n) = outcome.recorded {
        (job.on_recorded)(n)?;
    }
    let post = if job.register {
        let reader = (job.reopen)()?;
        Some(adjust::run(&PostSessionInput {
            reader: reader.as_ref(),
            calibration: job.calibration,
            registration: &config.registration,
            adjust: &config.adjust,
            map: &config.map,
            closures: &[],
            keyframes: &outcome.keyframes,
            map_samples: &outcome.map_samples,
            out: job.out,
        })?)
    } else {
        None
    };
    let report = Report {
        software: format!("kinectd {}", env!("CARGO_PKG_VERSION")),
        input,
        calibration: calibration_json(job.calibration),
        config: serde_json::to_value(config).unwrap_or_default(),
        ending: outcome.ending.clone(),
        acquisition: (job.acquisition)(),
        totals: outcome.totals.clone(),
        post_session: post.clone(),
        bad_frames: outcome.bad_frames,
        weighting_comparison: WeightingTable::build(&outcome.registrations),
        frames: outcome.reports,
    };
    write_json(&job.out.report(), &report)?;
    Ok(RunSummary {
        totals: outcome.totals,
        post,
        ending: outcome.ending,
    })
}

fn print_summary(command: &str, out: &OutputDir, s: &RunSummary) {
    let Some(post) = &s.post else {
        println!(
            "kinectd {command}: {} frames recorded in {} (not registered)",
            s.totals.frames_in,
            out.root.display()
        );
        return;
    };
    let t = &s.totals;
    println!(
        "kinectd {command}: {} frames ({} registered, {} failed) at {:.1} fps; {} dropped, {} unreadable",
        t.frames, t.registered, t.failed, t.fps, t.drops.registration_queue, t.drops.bad_frames
    );
    println!("outputs in {}:", out.root.display());
    println!("  {}", out.odometry().display());
    print_post_session(out, post);
    println!(
        "  {}  ({} points, {} m voxels)",
        out.map().display(),
        post.map_points,
        post.map_voxel_m
    );
    println!("  {}", out.report().display());
}

fn replay(
    input: &Path,
    out_dir: &Path,
    pace: Pace,
    calibration: Option<&Path>,
    weights: Option<Weighting>,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let mut config = load_config(config)?;
    if let Some(weights) = weights {
        config.registration.coarse.weights = weights;
    }
    let kind = replay::detect(input)?;
    let calibration = resolve_calibration(calibration, Some(input), kind)?;
    let out = OutputDir::new(out_dir);
    let same_dir = std::fs::canonicalize(input)
        .ok()
        .zip(std::fs::canonicalize(out_dir).ok())
        .is_some_and(|(a, b)| a == b);
    if out.holds_recording() && !same_dir {
        return Err(AppError::Usage(format!(
            "{} holds another recording; write the outputs of {} somewhere else",
            out_dir.display(),
            input.display()
        )));
    }
    create_dir(out_dir)?;
    let source = replay::open(input, &config.replay)?;
    info!(
        "replaying {} ({}), {} frames, calibration {}",
        input.display(),
        kind.name(),
        source.info().frames.unwrap_or(0),
        calibration.origin
    );
    let groundtruth = source.info().groundtruth.clone();
    let source: Box<dyn FrameSource> = match pace {
        Pace::Fast => source,
        Pace::Recorded => Box::new(Paced::new(source)),
    };
    let reopen = || replay::open_reader(input, &config.replay);
    let summary = process(Job {
        source,
        reopen: &reopen,
        calibration: &calibration,
        config: &config,
        register: true,
        recorder: None,
        out: &out,
        stop: interrupt_flag(),
        on_recorded: &|_| Ok(()),
        acquisition: &|| None,
    })?;
    print_summary("replay", &out, &summary);
    if let Some(gt) = groundtruth {
        match eval::evaluate_files(&gt, &out.trajectory(), 0.02) {
            Ok(ev) => println!("against {}: {}", gt.display(), ev.summary_line()),
            Err(e) => warn!("could not evaluate against {}: {e}", gt.display()),
        }
    }
    Ok(())
}

/// Removes an earlier synthetic demo from `out` (only the files it wrote),
/// or refuses if `out` holds any other recording.
fn clear_earlier_demo(out: &OutputDir) -> Result<(), AppError> {
    if !out.holds_recording() {
        return Ok(());
    }
    let synthetic = Manifest::load(&out.manifest())
        .map(|m| m.source == "synthetic")
        .unwrap_or(false);
    if !synthetic {
        return Err(RecorderError::Exists {
            dir: out.root.clone(),
        }
        .into());
    }
    info!("replacing the earlier demo in {}", out.root.display());
    let index = std::fs::read_to_string(out.index()).unwrap_or_default();
    let mut files: Vec<PathBuf> = index
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.contains('/'))
        .map(|l| out.root.join(l))
        .collect();
    files.extend([
        out.index(),
        out.manifest(),
        out.calibration(),
        out.groundtruth(),
        out.odometry(),
        out.trajectory(),
        out.map(),
        out.report(),
    ]);
    for f in files {
        match std::fs::remove_file(&f) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => return Err(AppError::Output { path: f, source }),
        }
    }
    Ok(())
}

fn demo(
    out_dir: &Path,
    frames: Option<usize>,
    seed: Option<u64>,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let mut config = load_config(config)?;
    if let Some(n) = frames {
        config.synthetic.frames = n;
    }
    if let Some(s) = seed {
        config.synthetic.seed = s;
    }
    config.validate().map_err(AppError::Usage)?;
    let out = OutputDir::new(out_dir);
    clear_earlier_demo(&out)?;
    let source = SyntheticSource::new(&config.synthetic).map_err(AppError::Usage)?;
    let calibration = source.calibration().clone();
    let recorder = FakenectWriter::create(out_dir)?;
    std::fs::write(out.calibration(), calibration.to_toml()).map_err(|source| {
        AppError::Output {
            path: out.calibration(),
            source,
        }
    })?;
    let truth = source.groundtruth();
    // Ground truth in the first camera's frame, like the trajectory kinectd writes.
    let world_from_first = truth[0].pose.inverse();
    let truth: Vec<Stamped> = truth
        .iter()
        .map(|s| Stamped {
            timestamp: s.timestamp,
            pose: world_from_first * s.pose,
        })
        .collect();
    write_tum(
        &out.groundtruth(),
        "synthetic ground truth, world_from_depth_camera (first frame = origin)",
        &truth,
    )?;
    let manifest = Manifest::started(
        "synthetic",
        &format!("synthetic-seed-{}", config.synthetic.seed),
        "rgb",
        config.synthetic.width,
        config.synthetic.height,
        CALIBRATION_FILE,
    );
    manifest.save(&out.manifest())?;
    println!(
        "kinectd demo: rendering a {}-frame walk through a synthetic room (seed {}) into {}",
        config.synthetic.frames,
        config.synthetic.seed,
        out_dir.display()
    );
    let reopen = || replay::open_reader(out_dir, &config.replay);
    let on_recorded =
        |n: usize| -> Result<(), AppError> { Ok(manifest.save_finished(n, &out.manifest())?) };
    let summary = process(Job {
        source: Box::new(source),
        reopen: &reopen,
        calibration: &calibration,
        config: &config,
        register: true,
        recorder: Some(recorder),
        out: &out,
        stop: interrupt_flag(),
        on_recorded: &on_recorded,
        acquisition: &|| None,
    })?;
    print_summary("demo", &out, &summary);
    let ev = eval::evaluate_files(&out.groundtruth(), &out.trajectory(), 0.02)?;
    println!(
        "against the synthetic ground truth ({}): {}",
        out.groundtruth().display(),
        ev.summary_line()
    );
    println!("the recording in {} replays with `kinectd replay {} --out OTHER_DIR` or `fakenect {} PROGRAM`", out_dir.display(), out_dir.display(), out_dir.display());
    Ok(())
}

/// What the post-session stage did, for the terminal.
fn print_post_session(out: &OutputDir, post: &PostSession) {
    println!("  {}  ({})", out.trajectory().display(), post.note);
    if post.recovery.missing > 0 {
        println!(
            "  {} frames the live registration dropped: {} registered from the recording, {} interpolated",
            post.recovery.missing,
            post.recovery.registered,
            post.interpolated_frames
        );
    }
    if post.recovery.retried > 0 {
        println!(
            "  {} frames whose live registration failed: {} registered after the session",
            post.recovery.retried, post.recovery.retried_registered
        );
    }
    if post.keyframes > 0 {
        let verified = post.loop_candidates.iter().filter(|c| c.verified).count();
        println!(
            "  loop closure: {} keyframes, {} candidates, {} verified, {} kept; largest correction {:.3} m / {:.2}°",
            post.keyframes,
            post.loop_candidates.len(),
            verified,
            post.loop_edges_kept,
            post.largest_correction_m,
            post.largest_correction_deg
        );
    }
    println!("  {}", out.graph().display());
}

/// `A:B` of `--close`.
fn parse_closure(text: &str) -> Result<(usize, usize), AppError> {
    let bad = || {
        AppError::Usage(format!(
            "--close {text}: expected two frame indices A:B (e.g. --close 0:74, the last frame to the first)"
        ))
    };
    let (a, b) = text.split_once(':').ok_or_else(bad)?;
    let (a, b): (usize, usize) = (
        a.trim().parse().map_err(|_| bad())?,
        b.trim().parse().map_err(|_| bad())?,
    );
    if a == b {
        return Err(bad());
    }
    Ok((a.min(b), a.max(b)))
}

/// The recording whose outputs are in `dir`: `dir` itself when it is one,
/// else the input named in its report.json (a replay written elsewhere).
fn recording_of(dir: &Path) -> Result<PathBuf, AppError> {
    if replay::detect(dir).is_ok() {
        return Ok(dir.to_owned());
    }
    let report = OutputDir::new(dir).report();
    let input = std::fs::read_to_string(&report)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|r| r["input"]["path"].as_str().map(PathBuf::from));
    match input {
        Some(p) if replay::detect(&p).is_ok() => Ok(p),
        _ => Err(AppError::Usage(format!(
            "{} holds no recording, and its {} names none that can be read",
            dir.display(),
            report.display()
        ))),
    }
}

fn adjust_dir(
    dir: &Path,
    calibration: Option<&Path>,
    config: Option<&Path>,
    close: &[String],
) -> Result<(), AppError> {
    let config = load_config(config)?;
    let closures = close
        .iter()
        .map(|c| parse_closure(c))
        .collect::<Result<Vec<_>, _>>()?;
    let out = OutputDir::new(dir);
    if !out.odometry().is_file() {
        return Err(AppError::Usage(format!(
            "{} has no odometry.tum: run `kinectd replay` or `kinectd capture` into it first",
            dir.display()
        )));
    }
    let recording = recording_of(dir)?;
    let kind = replay::detect(&recording)?;
    let calibration = resolve_calibration(calibration, Some(&recording), kind)?;
    let reader = replay::open_reader(&recording, &config.replay)?;
    let post = adjust::run(&PostSessionInput {
        reader: reader.as_ref(),
        calibration: &calibration,
        registration: &config.registration,
        adjust: &config.adjust,
        map: &config.map,
        closures: &closures,
        keyframes: &Default::default(),
        map_samples: &Default::default(),
        out: &out,
    })?;
    if let Ok(text) = std::fs::read_to_string(out.report()) {
        let mut r: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| AppError::Output {
                path: out.report(),
                source: std::io::Error::other(format!("report.json is not valid JSON: {e}")),
            })?;
        r["post_session"] = serde_json::to_value(&post).map_err(|e| AppError::Output {
            path: out.report(),
            source: std::io::Error::other(e.to_string()),
        })?;
        write_json(&out.report(), &r)?;
    }
    println!(
        "kinectd adjust: {} frames of {}",
        post.frames,
        recording.display()
    );
    print_post_session(&out, &post);
    println!(
        "  {}  ({} points from {} frames)",
        out.map().display(),
        post.map_points,
        post.map.frames
    );
    Ok(())
}

/// Set by Ctrl-C (SIGINT) or SIGTERM: the run stops, keeps what it has and
/// writes its outputs.
fn interrupt_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&flag)) {
            warn!("cannot watch for signal {signal}: {e}; Ctrl-C will kill kinectd without saving outputs");
        }
    }
    flag
}

fn capture(
    out_dir: &Path,
    calibration: Option<&Path>,
    frames: Option<usize>,
    seconds: Option<f64>,
    no_register: bool,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let config = load_config(config)?;
    if frames == Some(0) {
        return Err(AppError::Usage("--frames must be at least 1".into()));
    }
    if let Some(s) = seconds.filter(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(AppError::Usage(format!(
            "--seconds {s} must be a positive number"
        )));
    }
    let calibration = match calibration {
        Some(p) => Calibration::load(p)?,
        None => {
            warn!("no --calibration given: using the Kinect v1 defaults (the device's factory calibration is not read yet)");
            Calibration::kinect_default()
        }
    };
    let out = OutputDir::new(out_dir);
    let recorder = FakenectWriter::create(out_dir)?;
    let source = match FreenectSource::open(&config.acquisition) {
        Ok(s) => s,
        Err(e) => {
            // Nothing was recorded: leave no empty session behind.
            let _ = std::fs::remove_file(out.index());
            let _ = std::fs::remove_dir(out_dir);
            return Err(e.into());
        }
    };
    let device = source.device().clone();
    let stats = source.stats_handle();
    std::fs::write(out.calibration(), calibration.to_toml()).map_err(|source| {
        AppError::Output {
            path: out.calibration(),
            source,
        }
    })?;
    let manifest = Manifest::started(
        "device",
        &device.serial,
        &String::from(device.video),
        device.video_width,
        device.video_height,
        CALIBRATION_FILE,
    );
    manifest.save(&out.manifest())?;
    println!(
        "kinectd capture: recording Kinect {} into {} at {} fps{}; Ctrl-C to stop",
        device.serial,
        out_dir.display(),
        config.acquisition.target_fps,
        if no_register {
            " (not registering)"
        } else {
            ""
        }
    );
    let limited = Limited::new(
        source,
        frames,
        seconds.map(std::time::Duration::from_secs_f64),
    );
    let reopen = || replay::open_reader(out_dir, &config.replay);
    let on_recorded =
        |n: usize| -> Result<(), AppError> { Ok(manifest.save_finished(n, &out.manifest())?) };
    let acquisition = || {
        let driver = stats.lock().map(|s| s.clone()).unwrap_or_default();
        Some(json!({ "device": device, "driver": driver, "config": config.acquisition }))
    };
    let summary = process(Job {
        source: Box::new(limited),
        reopen: &reopen,
        calibration: &calibration,
        config: &config,
        register: !no_register,
        recorder: Some(recorder),
        out: &out,
        stop: interrupt_flag(),
        on_recorded: &on_recorded,
        acquisition: &acquisition,
    })?;
    print_summary("capture", &out, &summary);
    if no_register {
        println!(
            "register it later with `kinectd replay {} --out {}`",
            out_dir.display(),
            out_dir.display()
        );
    }
    match summary.ending {
        Ending::DeviceLost { serial, reason } => Err(AppError::DeviceLost {
            serial,
            reason,
            out: out_dir.to_owned(),
        }),
        _ => Ok(()),
    }
}

fn devices() -> Result<(), AppError> {
    let list = driver::list_devices()?;
    if list.is_empty() {
        return Err(DriverError::NoDevice { index: 0, found: 0 }.into());
    }
    for d in &list {
        let serial = match &d.serial {
            Ok(s) => s.clone(),
            Err(why) => format!("unknown ({why})"),
        };
        let opened = match (&d.opened, &d.subdevices) {
            (Err(why), _) => format!("could not open: {why}"),
            (Ok(()), Ok(sub)) => {
                let names: Vec<&str> = [
                    (sub.camera, "camera"),
                    (sub.motor, "motor"),
                    (sub.audio, "audio"),
                ]
                .into_iter()
                .filter_map(|(on, n)| on.then_some(n))
                .collect();
                format!(
                    "opened: {}",
                    if names.is_empty() {
                        "nothing".into()
                    } else {
                        names.join(", ")
                    }
                )
            }
            (Ok(()), Err(why)) => format!(
                "opened (camera and motor requested; which subdevices opened is unknown: {why})"
            ),
        };
        println!("#{}  serial {serial}  {opened}", d.index);
    }
    Ok(())
}
