//! The service (`kinectd run`): a Kinect plugged into a capture laptop is
//! recorded and registered session after session, driven through a control
//! socket, under systemd.
//!
//! - [`supervisor`]: one thread that owns the device's life: it waits for a
//!   Kinect (polling with back-off), opens it for a session, watches free
//!   disk space, and hands each recorded session's post-session stage to its
//!   own thread so the next session can start.
//! - [`control`]: the Unix socket, newline-delimited JSON ([`protocol`]); the
//!   only place tokio runs. Frame work never touches the runtime.
//! - [`systemd`]: READY=1, STATUS=, WATCHDOG=1 and STOPPING=1.
//! - [`client`]: `kinectd status|start|stop|sessions`.

pub mod client;
pub mod control;
pub mod protocol;
pub mod supervisor;
pub mod systemd;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::session::recorder::{Fsync, RecordingPolicy};

/// `[service]`: the control socket and how sessions start and stop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// The control socket (`kinectd status --socket` overrides it for clients).
    pub socket: PathBuf,
    /// Start a session as soon as a Kinect appears.
    pub auto_start: bool,
    /// On SIGTERM, how long the running session may take to finish its
    /// recording and its post-session stage before the service exits.
    pub stop_grace_s: f64,
    /// calibration.toml of the sensor, copied into every session; empty:
    /// the Kinect v1 defaults.
    pub calibration: String,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            socket: PathBuf::from("/run/kinectd/control.sock"),
            auto_start: false,
            stop_grace_s: 60.0,
            calibration: String::new(),
        }
    }
}

/// `[storage]`: where the service's sessions go, and how every recording
/// (the service's, `capture`'s, `demo`'s) is kept safe on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StorageConfig {
    /// The service's sessions.
    pub dir: PathBuf,
    /// A recording stops when a frame would leave less free space than
    /// this on its file system (and the service starts no session), so the
    /// session's outputs still fit.
    pub min_free_mb: u64,
    /// When a recording is synced to disk: see [`crate::session::recorder`].
    pub fsync: Fsync,
    /// `fsync = "interval"`: at most this long between syncs.
    pub fsync_interval_s: f64,
}

impl Default for StorageConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("/var/lib/kinectd/sessions"),
            min_free_mb: 1024,
            fsync: Fsync::Interval,
            fsync_interval_s: 1.0,
        }
    }
}

impl ServiceConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.socket.as_os_str().is_empty() {
            return Err("service.socket must name a path".into());
        }
        // sockaddr_un holds 108 bytes with the terminating NUL.
        if self.socket.as_os_str().len() > 107 {
            return Err(format!(
                "service.socket = {} is longer than a Unix socket path can be (107 bytes)",
                self.socket.display()
            ));
        }
        if !(self.stop_grace_s.is_finite() && self.stop_grace_s > 0.0) {
            return Err(format!(
                "service.stop_grace_s = {} must be positive",
                self.stop_grace_s
            ));
        }
        Ok(())
    }
}

impl StorageConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.dir.as_os_str().is_empty() {
            return Err("storage.dir must name a directory".into());
        }
        if !(self.fsync_interval_s.is_finite()
            && self.fsync_interval_s > 0.0
            && self.fsync_interval_s <= 60.0)
        {
            return Err(format!(
                "storage.fsync_interval_s = {} must be in (0, 60]",
                self.fsync_interval_s
            ));
        }
        if self.min_free_mb > u64::MAX / 1_000_000 {
            return Err(format!(
                "storage.min_free_mb = {} is larger than any disk",
                self.min_free_mb
            ));
        }
        Ok(())
    }

    /// What the recorder does with these settings.
    pub fn recording_policy(&self) -> RecordingPolicy {
        RecordingPolicy {
            fsync: self.fsync,
            interval: std::time::Duration::from_secs_f64(self.fsync_interval_s),
            min_free_bytes: self.min_free_mb * 1_000_000,
        }
    }
}

/// Free space of the file system holding `dir`, in MB (10⁶ bytes).
pub fn free_mb(dir: &Path) -> std::io::Result<u64> {
    Ok(free_bytes(dir)? / 1_000_000)
}

/// Free space of the file system holding `dir` that an unprivileged
/// process may use, in bytes.
pub fn free_bytes(dir: &Path) -> std::io::Result<u64> {
    let s = nix::sys::statvfs::statvfs(dir).map_err(std::io::Error::from)?;
    Ok((s.blocks_available() as u64).saturating_mul(s.fragment_size() as u64))
}
