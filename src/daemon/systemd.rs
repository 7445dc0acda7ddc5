//! The service manager's notify protocol (sd-notify): READY=1 once the
//! control socket is bound, STATUS= with the state and rates, WATCHDOG=1
//! only while the supervisor is alive, STOPPING=1 on shutdown. Without
//! `NOTIFY_SOCKET` (not under systemd) every call does nothing.

use std::time::Duration;

use sd_notify::NotifyState;
use tracing::warn;

use super::protocol::StatusReply;

fn send(states: &[NotifyState]) {
    if let Err(e) = sd_notify::notify(states) {
        warn!("cannot notify the service manager: {e}");
    }
}

pub fn ready(status: &str) {
    send(&[NotifyState::Ready, NotifyState::Status(status)]);
}

pub fn status(status: &str) {
    send(&[NotifyState::Status(status)]);
}

pub fn stopping() {
    send(&[NotifyState::Stopping, NotifyState::Status("stopping")]);
}

pub fn watchdog() {
    send(&[NotifyState::Watchdog]);
}

/// How often to send WATCHDOG=1: half the manager's `WatchdogSec=`, or
/// `None` when it asks for none.
pub fn watchdog_interval() -> Option<Duration> {
    sd_notify::watchdog_enabled().map(|d| d / 2)
}

/// The STATUS= line: state, session and rates.
pub fn status_line(s: &StatusReply) -> String {
    match &s.session {
        Some(session) => format!(
            "{}: {session}, {} frames ({:.1} fps in, {:.1} fps registered), {} dropped",
            s.state.name(),
            s.frames_recorded,
            s.fps_in,
            s.fps_registered,
            s.drops
        ),
        None => s.state.name().to_owned(),
    }
}
