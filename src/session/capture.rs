//! `kinectd capture`: a session recorded from the Kinect and registered
//! live, until a limit, Ctrl-C, a lost device or a full disk ends it.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use super::run::{self, RunSummary, Session};
use crate::calibration::Calibration;
use crate::config::Config;
use crate::error::AppError;
use crate::progress::StatusSink;
use crate::recording::layout::OutputDir;
use crate::recording::recorder::FakenectWriter;
use crate::source::freenect::driver::{DeviceInfo, FreenectSource};
use crate::source::{replay, Limited};

/// One capture.
pub struct Capture<'a> {
    pub out: &'a Path,
    pub calibration: &'a Calibration,
    pub config: &'a Config,
    pub frames: Option<usize>,
    pub duration: Option<std::time::Duration>,
    /// False: record only.
    pub register: bool,
    pub stop: Arc<AtomicBool>,
    pub status: &'a dyn StatusSink,
    /// `--continue DIR`: continue in that session's map.
    pub continue_from: Option<&'a Path>,
}

/// Opens the Kinect, records into `c.out` (refusing a directory that holds
/// a recording) and registers; `started` is told the device once frames
/// flow. A lost device or a full disk still finalizes the session: the
/// summary's `ending` says which.
pub fn capture(c: Capture<'_>, started: &dyn Fn(&DeviceInfo)) -> Result<RunSummary, AppError> {
    let out = OutputDir::new(c.out);
    // Before the device opens: a map that cannot be read is refused first.
    let prior = c
        .continue_from
        .map(|dir| super::continuation::places(dir, c.calibration, c.config))
        .transpose()?;
    let recorder = FakenectWriter::create_with(c.out, c.config.storage.recording_policy())?;
    let source = match FreenectSource::open(&c.config.acquisition) {
        Ok(s) => s,
        Err(e) => {
            // Nothing was recorded: leave no empty session behind.
            drop(recorder);
            let _ = std::fs::remove_file(out.index());
            let _ = std::fs::remove_dir(c.out);
            return Err(e.into());
        }
    };
    let device = source.device().clone();
    let stats = source.stats_handle();
    let manifest = run::device_manifest(&device);
    run::begin_recording(&out, c.calibration, &manifest)?;
    started(&device);
    let limited = Limited::new(source, c.frames, c.duration);
    let reopen = || replay::open_reader(c.out, &c.config.replay);
    let acquisition = || {
        Some(run::acquisition_json(
            &device,
            &stats,
            &c.config.acquisition,
        ))
    };
    run::run(
        Session {
            source: Box::new(limited),
            calibration: c.calibration,
            config: c.config,
            register: c.register,
            recorder: Some(Box::new(recorder)),
            manifest: Some(&manifest),
            out: &out,
            stop: c.stop,
            status: c.status,
            prior,
        },
        &reopen,
        &acquisition,
    )
}
