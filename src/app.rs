//! The subcommands: what `main` calls once flags are parsed.

use std::path::{Path, PathBuf};

use tracing::{info, warn};

pub use crate::error::AppError;

use crate::adjust::{self, PostSessionInput};
use crate::calibration::Calibration;
use crate::cli::{ClientArgs, Command};
use crate::config::Config;
use crate::daemon::protocol::Request;
use crate::eval;
use crate::pipeline::Ending;
use crate::progress::TerminalStatus;
use crate::recording::layout::{OutputDir, CALIBRATION_FILE};
use crate::recording::manifest::Manifest;
use crate::recording::recorder::{FakenectWriter, RecorderError};
use crate::registration::weights::Weighting;
use crate::session::runner::{
    self, print_post_session, print_summary, shutdown_flag, write_json, Session,
};
use crate::source::freenect::driver::{self, DriverError, FreenectSource};
use crate::source::replay::{self, Pace, Paced};
use crate::source::synthetic::SyntheticSource;
use crate::source::{FrameSource, Limited, SourceKind};
use crate::trajectory::{write_tum, Stamped, BENCHMARK_MAX_DT_S};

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
            calibration_views: Some(dir),
            board,
            views,
            config,
            ..
        } => capture_calibration_views(&dir, board, views, config.as_deref()),
        Command::Capture {
            out,
            calibration,
            frames,
            seconds,
            no_register,
            config,
            ..
        } => capture(
            &out.ok_or_else(|| AppError::Usage("capture needs --out DIR".into()))?,
            calibration.as_deref(),
            frames,
            seconds,
            no_register,
            config.as_deref(),
        ),
        Command::Devices { calibration } => devices(calibration.as_deref()),
        Command::Report { dir } => {
            if !dir.is_dir() {
                return Err(AppError::Usage(format!(
                    "{} is not a directory: `kinectd report` takes an output or session directory",
                    dir.display()
                )));
            }
            let written = crate::report::write(
                &dir,
                crate::progress::ProgressMode::Terminal {
                    interval_s: Config::default().pipeline.status_interval_s,
                },
            )?;
            for note in &written.notes {
                println!("  note: {note}");
            }
            println!(
                "kinectd report: {} ({} figures, {} kB)",
                written.path.display(),
                written.figures.len(),
                written.bytes / 1024
            );
            Ok(())
        }
        Command::Calibrate {
            dir,
            board,
            square_mm,
            out,
        } => {
            let board = crate::calibrate::zhang::Board {
                cols: board.0,
                rows: board.1,
                square_m: square_mm / 1000.0,
            };
            let report = crate::calibrate::calibrate(&dir, &board, &out)?;
            print!("{}", crate::calibrate::report::summary(&report));
            Ok(())
        }
        Command::Run { config } => {
            let loaded = Config::load_live(config.as_deref())?;
            crate::daemon::control::run(loaded, config)
        }
        Command::Status { client } => ask(&client, &Request::Status {}),
        Command::Start {
            label,
            video,
            client,
        } => ask(&client, &Request::Start { label, video }),
        Command::Stop { client } => ask(&client, &Request::Stop {}),
        Command::Sessions { client } => ask(&client, &Request::Sessions {}),
    }
}

/// One request to the service.
fn ask(client: &ClientArgs, request: &Request) -> Result<(), AppError> {
    let config = load_config(client.config.as_deref())?;
    let socket =
        crate::daemon::client::socket_path(client.socket.as_deref(), &config.service.socket);
    crate::daemon::client::run(&socket, request, client.json)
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

fn create_dir(dir: &Path) -> Result<(), AppError> {
    std::fs::create_dir_all(dir).map_err(|source| AppError::Output {
        path: dir.to_owned(),
        source,
    })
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
    let status = TerminalStatus::new(config.pipeline.status_interval_s);
    let summary = runner::run(
        Session {
            source,
            calibration: &calibration,
            config: &config,
            register: true,
            recorder: None,
            manifest: None,
            out: &out,
            stop: shutdown_flag(),
            status: &status,
        },
        &reopen,
        &|| None,
    )?;
    print_summary("replay", &out, &summary);
    if let Some(gt) = groundtruth {
        match eval::evaluate_files(&gt, &out.trajectory(), BENCHMARK_MAX_DT_S) {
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
        out.report_html(),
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
    let recorder = FakenectWriter::create_with(out_dir, config.storage.recording_policy())?;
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
    runner::begin_recording(&out, &calibration, &manifest)?;
    println!(
        "kinectd demo: rendering a {}-frame walk through a synthetic room (seed {}) into {}",
        config.synthetic.frames,
        config.synthetic.seed,
        out_dir.display()
    );
    let reopen = || replay::open_reader(out_dir, &config.replay);
    let status = TerminalStatus::new(config.pipeline.status_interval_s);
    let summary = runner::run(
        Session {
            source: Box::new(source),
            calibration: &calibration,
            config: &config,
            register: true,
            recorder: Some(Box::new(recorder)),
            manifest: Some(&manifest),
            out: &out,
            stop: shutdown_flag(),
            status: &status,
        },
        &reopen,
        &|| None,
    )?;
    print_summary("demo", &out, &summary);
    disk_full(&summary.ending, out_dir)?;
    let ev = eval::evaluate_files(&out.groundtruth(), &out.trajectory(), BENCHMARK_MAX_DT_S)?;
    println!(
        "against the synthetic ground truth ({}): {}",
        out.groundtruth().display(),
        ev.summary_line()
    );
    println!("the recording in {} replays with `kinectd replay {} --out OTHER_DIR` or `fakenect {} PROGRAM`", out_dir.display(), out_dir.display(), out_dir.display());
    Ok(())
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
    let progress = crate::progress::ProgressMode::Terminal {
        interval_s: config.pipeline.status_interval_s,
    };
    let done = adjust_session(dir, calibration, &config, &closures, progress)?;
    let out = OutputDir::new(dir);
    if let Some(frames) = done.recovered {
        println!(
            "kinectd adjust: {} did not end cleanly; finished from its {frames} recorded frames and marked recovered in {}",
            dir.display(),
            out.manifest().display()
        );
    }
    let post = &done.post;
    println!(
        "kinectd adjust: {} frames of {}",
        post.frames,
        done.recording.display()
    );
    print_post_session(&out, post);
    println!(
        "  {}  ({} points from {} frames)",
        out.map().display(),
        post.map_points,
        post.map.frames
    );
    if out.report_html().is_file() {
        println!("  {}", out.report_html().display());
    }
    Ok(())
}

/// What [`adjust_session`] did.
pub struct Adjusted {
    pub post: adjust::PostSession,
    /// The recording the session's outputs were made from.
    pub recording: PathBuf,
    /// The frames an unfinished session was finished from, when it was one
    /// (its `session.toml` now has `[recovered]`).
    pub recovered: Option<usize>,
}

/// The post-session stage run again on the session or output directory
/// `dir` (`kinectd adjust`, and the service at start-up for the sessions a
/// crash left unfinished). A session that did not end (killed, or the power
/// cut) is repaired to its last whole frame first, finished with a report
/// of its own, and marked recovered.
pub fn adjust_session(
    dir: &Path,
    calibration: Option<&Path>,
    config: &Config,
    closures: &[(usize, usize)],
    progress: crate::progress::ProgressMode,
) -> Result<Adjusted, AppError> {
    let out = OutputDir::new(dir);
    // A session that did not end (killed, or the power cut) is repaired to
    // its last whole frame first, and finished with a report of its own.
    let unfinished = match out.manifest().is_file() {
        true => Some(Manifest::load(&out.manifest())?).filter(|m| !m.complete),
        false => None,
    };
    let repairs = match &unfinished {
        Some(_) => crate::recording::recovery::repair(&out),
        // A finished session can still hold an output a kill interrupted.
        None if out.holds_recording() => crate::recording::recovery::remove_parts(&out),
        None => Ok(Vec::new()),
    }
    .map_err(|e| AppError::Output {
        path: e.path,
        source: e.source,
    })?;
    for n in &repairs {
        warn!("{}: {n}", dir.display());
    }
    if !out.odometry().is_file() {
        return Err(AppError::Usage(match unfinished {
            Some(_) => format!(
                "{} is an unfinished recording that was not being registered (no odometry.tum): \
                 register it with `kinectd replay {} --out OTHER_DIR`",
                dir.display(),
                dir.display()
            ),
            None => format!(
                "{} has no odometry.tum: run `kinectd replay` or `kinectd capture` into it first",
                dir.display()
            ),
        }));
    }
    let recording = recording_of(dir)?;
    let kind = replay::detect(&recording)?;
    let calibration = resolve_calibration(calibration, Some(&recording), kind)?;
    let reader = replay::open_reader(&recording, &config.replay)?;
    let odometry = crate::adjust::odometry::SessionOdometry::read(&out)
        .map_err(crate::adjust::PostSessionError::from)?;
    let post = adjust::run(
        &PostSessionInput {
            reader: reader.as_ref(),
            calibration: &calibration,
            registration: &config.registration,
            adjust: &config.adjust,
            map: &config.map,
            closures,
            out: &out,
            progress,
        },
        odometry,
    )?;
    if let Ok(text) = std::fs::read_to_string(out.report()) {
        // Each top-level section is kept as the text it is on disk, and
        // `post_session` replaced: a 30-minute session's report.json is
        // 228 MB, and as a `serde_json::Value` it took 0.9 GB more.
        let failed = |problem: String| AppError::Output {
            path: out.report(),
            source: std::io::Error::other(problem),
        };
        let mut r: std::collections::BTreeMap<String, &serde_json::value::RawValue> =
            serde_json::from_str(&text)
                .map_err(|e| failed(format!("report.json is not valid JSON: {e}")))?;
        let section = std::collections::BTreeMap::from([("post_session", &post)]);
        crate::io::json::check(&section).map_err(|e| failed(e.to_string()))?;
        let post_json =
            serde_json::value::to_raw_value(&post).map_err(|e| failed(e.to_string()))?;
        r.insert("post_session".into(), &post_json);
        write_json(&out.report(), &r)?;
        // The frame log of a process killed after it wrote report.json,
        // which holds its lines.
        crate::pipeline::frame_log::remove_log(&out.frame_log()).map_err(|source| {
            AppError::Output {
                path: out.frame_log(),
                source,
            }
        })?;
    } else {
        // The command that made the session died before its report.
        runner::write_recovered_report(&out, reader.info(), &calibration, config, &post)?;
    }
    if out.report().is_file() {
        crate::report::write(dir, progress)?;
    }
    let mut recovered = None;
    if let Some(manifest) = &unfinished {
        // Last: a session killed again while being finished is still unfinished.
        manifest.save_recovered(reader.len(), repairs.join("; "), &out.manifest())?;
        recovered = Some(reader.len());
    }
    Ok(Adjusted {
        post,
        recording,
        recovered,
    })
}

fn capture_calibration_views(
    dir: &Path,
    board: Option<(usize, usize)>,
    views: usize,
    config: Option<&Path>,
) -> Result<(), AppError> {
    use crate::calibrate::capture::{capture_views, CaptureOptions};
    let config = Config::load_live(config)?;
    let (cols, rows) = board
        .ok_or_else(|| AppError::Usage("--calibration-views needs --board COLSxROWS".into()))?;
    if views == 0 {
        return Err(AppError::Usage("--views must be at least 1".into()));
    }
    let board = crate::calibrate::zhang::Board {
        cols,
        rows,
        // Detection does not need the square's size; `kinectd calibrate` does.
        square_m: 1.0,
    };
    let mut open = |mode| -> Result<Box<dyn FrameSource>, String> {
        let acquisition = crate::source::acquisition::AcquisitionConfig {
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
    let stop = shutdown_flag();
    let summary = capture_views(
        &mut open,
        dir,
        &CaptureOptions::new(board, views),
        &stop,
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

fn capture(
    out_dir: &Path,
    calibration: Option<&Path>,
    frames: Option<usize>,
    seconds: Option<f64>,
    no_register: bool,
    config: Option<&Path>,
) -> Result<(), AppError> {
    let config = Config::load_live(config)?;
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
            warn!("no --calibration given: using the Kinect v1 defaults (`kinectd devices --calibration FILE` writes this Kinect's factory calibration, `kinectd calibrate` a measured one)");
            Calibration::kinect_default()
        }
    };
    let out = OutputDir::new(out_dir);
    let recorder = FakenectWriter::create_with(out_dir, config.storage.recording_policy())?;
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
    let manifest = runner::device_manifest(&device);
    runner::begin_recording(&out, &calibration, &manifest)?;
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
    let acquisition = || {
        Some(runner::acquisition_json(
            &device,
            &stats,
            &config.acquisition,
        ))
    };
    let status = TerminalStatus::new(config.pipeline.status_interval_s);
    let summary = runner::run(
        Session {
            source: Box::new(limited),
            calibration: &calibration,
            config: &config,
            register: !no_register,
            recorder: Some(Box::new(recorder)),
            manifest: Some(&manifest),
            out: &out,
            stop: shutdown_flag(),
            status: &status,
        },
        &reopen,
        &acquisition,
    )?;
    print_summary("capture", &out, &summary);
    if no_register {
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

/// A session whose recording stopped for disk space is finalized, and
/// its command fails so that the operator hears of it.
fn disk_full(ending: &Ending, out: &Path) -> Result<(), AppError> {
    match ending {
        Ending::DiskFull { reason, .. } => Err(AppError::DiskFull {
            reason: reason.clone(),
            out: out.to_owned(),
        }),
        _ => Ok(()),
    }
}

fn devices(calibration: Option<&Path>) -> Result<(), AppError> {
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
    if let Some(out) = calibration {
        let (serial, data) = driver::factory_data(0)?;
        let c = crate::calibration::factory::calibration(&data, &serial)
            .map_err(|e| AppError::Usage(e.to_string()))?;
        crate::io::write_atomically(out, c.to_toml().as_bytes())?;
        println!(
            "wrote {} from the factory data of Kinect #0 (serial {serial}): depth camera f = {:.1} px, c2 = {:.8}, c3 = {:.6}; the colour camera keeps the Kinect defaults",
            out.display(),
            c.depth.fx,
            c.disparity.c2,
            c.disparity.c3
        );
    }
    Ok(())
}
