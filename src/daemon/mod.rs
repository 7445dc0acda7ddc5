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

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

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
