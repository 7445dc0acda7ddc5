//! The control socket's protocol: one JSON object per line each way.
//!
//! Requests: `{"cmd": "status"}`, `{"cmd": "start", "label": "kitchen"}`
//! (label optional), `{"cmd": "stop"}`, `{"cmd": "sessions"}`, and
//! `{"cmd": "watch"}`, after which the connection carries the live view's
//! events, one JSON line each (ARCHITECTURE.md lists them). Every reply
//! has `"ok"`; a failed one has `"error"` with the reason. A request longer
//! than [`MAX_REQUEST_BYTES`] is answered with an error and the connection
//! closed.

use serde::{Deserialize, Serialize};

use crate::events::TrackingState;
use crate::source::acquisition::VideoMode;

/// The longest request line the service reads.
pub const MAX_REQUEST_BYTES: usize = 64 * 1024;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    // Braced, so that a stray key is refused like an unknown command.
    Status {},
    Start {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        label: Option<String>,
        /// The video stream for this session (`"rgb"` or `"ir"`), else
        /// `acquisition.video`: IR views for calibration need it.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        video: Option<VideoMode>,
        /// Continue in the map of this earlier session (its folder's name
        /// under `storage.dir`).
        #[serde(default, rename = "continue", skip_serializing_if = "Option::is_none")]
        continue_from: Option<String>,
    },
    Stop {},
    Sessions {},
    /// The live view's events: `{"ok": true}`, then a snapshot and every
    /// later event, one `{"event": ..., "data": ...}` line each, until the
    /// client hangs up (what `kinectd view` reads).
    Watch {},
}

/// The service's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// No Kinect is plugged in (or it cannot be opened).
    WaitingForDevice,
    /// A Kinect is there; no session runs.
    Idle,
    Recording,
    /// The session was told to stop; its last frames are being written.
    Finishing,
}

impl State {
    pub fn name(self) -> &'static str {
        match self {
            State::WaitingForDevice => "waiting_for_device",
            State::Idle => "idle",
            State::Recording => "recording",
            State::Finishing => "finishing",
        }
    }
}

/// The reply to `status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReply {
    pub ok: bool,
    pub state: State,
    pub device_serial: Option<String>,
    /// The session recording now.
    pub session: Option<String>,
    pub frames_recorded: u64,
    pub frames_registered: u64,
    pub fps_in: f64,
    pub fps_registered: f64,
    pub drops: u64,
    /// The last frame's tracking state (`tracking`, `weak`, `lost`,
    /// `relocalised`), and the frames relocalised in the session so far.
    #[serde(default)]
    pub tracking: TrackingState,
    #[serde(default)]
    pub relocalised: u64,
    pub disk_free_mb: Option<u64>,
    pub last_error: Option<String>,
}

/// Where a session is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionState {
    Recording,
    /// Recorded; the post-session stage (adjustment, map, report) is running.
    Adjusting,
    /// Recorded and adjusted: every output is there.
    Done,
    /// Recorded, but the post-session stage failed or never ran (the
    /// service retries it at its next start; `kinectd adjust DIR` too).
    Recorded,
    /// The recording did not finish cleanly (the service was killed, or
    /// the power cut); the service finishes it at its next start, and
    /// `kinectd adjust DIR` does too.
    Incomplete,
    /// Did not finish cleanly, then finished by `kinectd adjust` from what
    /// was on disk: every output is there (session.toml `[recovered]`).
    Recovered,
}

/// One session in the `sessions` reply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionEntry {
    pub name: String,
    pub path: String,
    pub state: SessionState,
    /// Frames recorded, once the recording is finished.
    pub frames: Option<u64>,
    /// Output files present, by name.
    pub outputs: Vec<String>,
    pub error: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionsReply {
    pub ok: bool,
    pub sessions: Vec<SessionEntry>,
}

/// The reply to `start` and `stop`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionReply {
    pub ok: bool,
    pub session: String,
}

/// Any failed request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    pub ok: bool,
    pub error: String,
}

impl ErrorReply {
    pub fn new(error: impl Into<String>) -> Self {
        Self {
            ok: false,
            error: error.into(),
        }
    }
}

/// A session's folder name: `<UTC time>[-label]`. A label may hold letters,
/// digits, `.`, `_` and `-`, at most 64 of them, and not start with `.`:
/// it can never name another folder.
/// One request line as the control socket reads it (at most
/// [`MAX_REQUEST_BYTES`]), or why it is refused.
pub fn parse_request(line: &[u8]) -> Result<Request, String> {
    let text = std::str::from_utf8(line)
        .map_err(|e| format!("request is not UTF-8 (at byte {})", e.valid_up_to()))?;
    serde_json::from_str(text.trim()).map_err(|e| {
        format!(
            "bad request ({e}); expected one JSON object per line: \
             {{\"cmd\": \"status\" | \"start\" | \"stop\" | \"sessions\"}}"
        )
    })
}

pub fn session_name(utc: &str, label: Option<&str>) -> Result<String, String> {
    let Some(label) = label.filter(|l| !l.is_empty()) else {
        return Ok(utc.to_owned());
    };
    let allowed = |c: char| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-');
    if label.len() > 64 || label.starts_with('.') || !label.chars().all(allowed) {
        return Err(format!(
            "label {label:?}: use at most 64 letters, digits, '.', '_' or '-', not starting with '.'"
        ));
    }
    Ok(format!("{utc}-{label}"))
}

/// `SystemTime` as `YYYYMMDDTHHMMSSZ` (UTC).
pub fn utc_stamp(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, UNIX_EPOCH};

    #[test]
    fn requests_parse_and_unknown_ones_do_not() {
        let r: Request = serde_json::from_str(r#"{"cmd":"start","label":"kitchen"}"#).unwrap();
        assert_eq!(
            r,
            Request::Start {
                label: Some("kitchen".into()),
                video: None,
                continue_from: None,
            }
        );
        let r: Request = serde_json::from_str(r#"{"cmd":"start","video":"ir"}"#).unwrap();
        assert_eq!(
            r,
            Request::Start {
                label: None,
                video: Some(VideoMode::Ir),
                continue_from: None,
            }
        );
        let r: Request =
            serde_json::from_str(r#"{"cmd":"start","continue":"20261220T031500Z-kitchen"}"#)
                .unwrap();
        assert_eq!(
            r,
            Request::Start {
                label: None,
                video: None,
                continue_from: Some("20261220T031500Z-kitchen".into()),
            }
        );
        assert!(serde_json::from_str::<Request>(r#"{"cmd":"start","video":"both"}"#).is_err());
        let r: Request = serde_json::from_str(r#"{"cmd":"status"}"#).unwrap();
        assert_eq!(r, Request::Status {});
        assert!(serde_json::from_str::<Request>(r#"{"cmd":"reboot"}"#).is_err());
        assert!(serde_json::from_str::<Request>(r#"{"cmd":"stop","x":1}"#).is_err());
        assert!(serde_json::from_str::<Request>("status").is_err());
    }

    #[test]
    fn labels_cannot_escape_the_storage_folder() {
        assert_eq!(session_name("T", None).unwrap(), "T");
        assert_eq!(session_name("T", Some("")).unwrap(), "T");
        assert_eq!(
            session_name("T", Some("kitchen-2.a_b")).unwrap(),
            "T-kitchen-2.a_b"
        );
        for bad in [
            "../x",
            "a/b",
            ".hidden",
            "a b",
            "é",
            &"x".repeat(65),
            "..",
            "a\0b",
        ] {
            assert!(session_name("T", Some(bad)).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn utc_stamps_are_civil_dates() {
        assert_eq!(utc_stamp(UNIX_EPOCH), "19700101T000000Z");
        // 2026-12-16 15:04:05 UTC.
        let t = UNIX_EPOCH + Duration::from_secs(1_797_433_445);
        assert_eq!(utc_stamp(t), "20261216T150405Z");
        // A leap day.
        let t = UNIX_EPOCH + Duration::from_secs(951_782_400);
        assert_eq!(utc_stamp(t), "20000229T000000Z");
    }
}
