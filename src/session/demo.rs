//! `kinectd demo`: a seeded synthetic room walk rendered with the Kinect
//! v1's noise, recorded as a kinectd session with its ground truth, and
//! run through the whole method.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use tracing::info;

use super::run::{self, RunSummary, Session};
use crate::config::Config;
use crate::error::AppError;
use crate::progress::StatusSink;
use crate::recording::layout::{OutputDir, CALIBRATION_FILE};
use crate::recording::manifest::Manifest;
use crate::recording::recorder::{FakenectWriter, RecorderError};
use crate::source::replay;
use crate::source::synthetic::SyntheticSource;
use crate::trajectory::{write_tum, Stamped};

/// Renders `config.synthetic`'s walk into `out` and runs it. `started` is
/// called once the recording is set up, before the first frame.
pub fn demo(
    out_dir: &Path,
    config: &Config,
    stop: Arc<AtomicBool>,
    status: &dyn StatusSink,
    started: &dyn Fn(),
) -> Result<RunSummary, AppError> {
    let out = OutputDir::new(out_dir);
    clear_earlier_demo(&out)?;
    let source = SyntheticSource::new(&config.synthetic).map_err(AppError::Setting)?;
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
    run::begin_recording(&out, &calibration, &manifest)?;
    started();
    let reopen = || replay::open_reader(out_dir, &config.replay);
    run::run(
        Session {
            source: Box::new(source),
            calibration: &calibration,
            config,
            register: true,
            recorder: Some(Box::new(recorder)),
            manifest: Some(&manifest),
            out: &out,
            stop,
            status,
            prior: None,
        },
        &reopen,
        &|| None,
    )
}

/// Removes an earlier synthetic demo from `out` (only the files it wrote),
/// or refuses if `out` holds any other recording.
fn clear_earlier_demo(out: &OutputDir) -> Result<(), AppError> {
    if !out.holds_recording() {
        return Ok(());
    }
    let synthetic = match Manifest::load(&out.manifest()) {
        Ok(m) => m.source == "synthetic",
        Err(crate::recording::manifest::ManifestError::Read { source, .. })
            if source.kind() == std::io::ErrorKind::NotFound =>
        {
            false
        }
        Err(e) => return Err(e.into()),
    };
    if !synthetic {
        return Err(RecorderError::Exists {
            dir: out.root.clone(),
        }
        .into());
    }
    info!("replacing the earlier demo in {}", out.root.display());
    let index =
        std::fs::read_to_string(out.index()).map_err(|source| crate::source::SourceError::Io {
            path: out.index(),
            source,
        })?;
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
