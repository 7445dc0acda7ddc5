//! What the service's threads share: the state the control socket reads
//! (status, sessions, the last error), the live status sink each session
//! reports to, and the sessions as their files on disk tell them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tracing::info;

use super::protocol::{SessionEntry, SessionState, State, StatusReply};
use crate::events::{Event, StatusEvent};
use crate::io::disk::free_mb;
use crate::progress::{Status, StatusSink};
use crate::recording::layout::OutputDir;
use crate::recording::manifest::{Manifest, ManifestError};
use crate::view::hub::{Hub, HubLimits};

/// A running session's progress, as the pipeline reports it: read by the
/// control socket, and logged every `pipeline.status_interval_s` with the
/// session and frame counts as fields (journald keeps them as such).
pub struct LiveStatus {
    inner: Mutex<Live>,
    interval: Duration,
    /// The live view's events, for `watch` requests.
    pub hub: Arc<Hub>,
}

pub(super) struct Live {
    pub(super) status: Status,
    pub(super) session: String,
    /// When the pipeline last reported (the watchdog's evidence that frames flow).
    pub(super) updated: Instant,
    pub(super) logged: Instant,
}

impl LiveStatus {
    pub(super) fn new(interval: Duration, limits: HubLimits) -> Self {
        Self {
            inner: Mutex::new(Live {
                status: Status::default(),
                session: String::new(),
                updated: Instant::now(),
                logged: Instant::now(),
            }),
            interval,
            hub: Hub::new(limits),
        }
    }

    pub(super) fn lock(&self) -> MutexGuard<'_, Live> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn snapshot(&self) -> Status {
        self.lock().status.clone()
    }

    /// Time since the pipeline last reported.
    pub fn since_update(&self) -> Duration {
        self.lock().updated.elapsed()
    }
}

impl StatusSink for LiveStatus {
    fn begin(&self, _: Option<usize>, _: bool) {
        let mut live = self.lock();
        live.status = Status::default();
        live.updated = Instant::now();
        live.logged = Instant::now();
    }

    fn update(&self, status: &Status) {
        let mut live = self.lock();
        live.status.clone_from(status);
        live.updated = Instant::now();
        if live.logged.elapsed() >= self.interval {
            live.logged = Instant::now();
            info!(
                session = %live.session,
                frames_recorded = status.frames_in,
                frames_registered = status.registered,
                drops = status.drops,
                "{}",
                status.line(true)
            );
        }
    }

    fn finish(&self) {}

    /// Always: a viewer may join at any moment and needs the snapshot.
    fn watching(&self) -> bool {
        true
    }

    fn event(&self, event: &Event) {
        self.hub.publish(event);
    }
}

/// What the control plane reads.
pub struct Shared {
    inner: Mutex<Inner>,
    pub(super) live: LiveStatus,
    /// Milliseconds since `started` at the supervisor's last turn (the watchdog's evidence).
    heartbeat_ms: AtomicU64,
    started: Instant,
}

pub(super) struct Inner {
    pub(super) state: State,
    pub(super) device_serial: Option<String>,
    pub(super) session: Option<PathBuf>,
    pub(super) last_error: Option<String>,
    pub(super) storage: PathBuf,
    pub(super) disk_free_mb: Option<u64>,
    /// Sessions this process ran, by directory: their state and error.
    pub(super) sessions: BTreeMap<PathBuf, (SessionState, Option<String>)>,
}

impl Shared {
    pub fn new(storage: &Path, status_interval: Duration, limits: HubLimits) -> Arc<Self> {
        Arc::new(Self {
            inner: Mutex::new(Inner {
                state: State::WaitingForDevice,
                device_serial: None,
                session: None,
                last_error: None,
                storage: storage.to_owned(),
                disk_free_mb: free_mb(storage).ok(),
                sessions: BTreeMap::new(),
            }),
            live: LiveStatus::new(status_interval, limits),
            heartbeat_ms: AtomicU64::new(0),
            started: Instant::now(),
        })
    }

    pub(super) fn lock(&self) -> MutexGuard<'_, Inner> {
        // A poisoned lock means a panic elsewhere; the data is still the last state.
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    pub(super) fn beat(&self) {
        self.heartbeat_ms
            .store(self.started.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// Time since the supervisor last went round its loop.
    pub fn since_heartbeat(&self) -> Duration {
        let last = Duration::from_millis(self.heartbeat_ms.load(Ordering::Relaxed));
        self.started.elapsed().saturating_sub(last)
    }

    pub fn state(&self) -> State {
        self.lock().state
    }

    /// Alive for the watchdog: the supervisor turns, and while a session
    /// records, the pipeline reports.
    pub fn alive(&self) -> bool {
        let recording = self.state() == State::Recording;
        self.since_heartbeat() < Duration::from_secs(5)
            && (!recording || self.live.since_update() < Duration::from_secs(30))
    }

    /// The `status` reply.
    pub fn status(&self) -> StatusReply {
        let inner = self.lock();
        let recording = matches!(inner.state, State::Recording | State::Finishing);
        let live = if recording {
            self.live.snapshot()
        } else {
            Status::default()
        };
        StatusReply {
            ok: true,
            state: inner.state,
            device_serial: inner.device_serial.clone(),
            session: inner.session.as_ref().map(|p| p.display().to_string()),
            frames_recorded: live.frames_in,
            frames_registered: live.registered as u64,
            fps_in: live.fps_in(),
            fps_registered: live.fps_registered(),
            drops: live.drops,
            tracking: live.tracking,
            relocalised: live.relocalised as u64,
            disk_free_mb: inner.disk_free_mb,
            last_error: inner.last_error.clone(),
        }
    }

    /// The live view's `status` event: the session, the device, disk, last error.
    pub fn status_event(&self) -> StatusEvent {
        let inner = self.lock();
        StatusEvent {
            session: inner.session.as_deref().map(|p| OutputDir::new(p).name()),
            state: inner.state.name().to_owned(),
            device: inner.device_serial.clone(),
            disk_free_mb: inner.disk_free_mb,
            last_error: inner.last_error.clone(),
        }
    }

    /// Every session in the storage folder, newest last: this process's
    /// from memory, earlier ones from their files.
    /// An error when the storage directory cannot be listed; a session
    /// whose manifest cannot be read is listed with the reason.
    pub fn sessions(&self) -> Result<Vec<SessionEntry>, String> {
        let (storage, known) = {
            let inner = self.lock();
            (inner.storage.clone(), inner.sessions.clone())
        };
        let mut dirs = session_dirs(&storage)?;
        dirs.sort();
        Ok(dirs
            .into_iter()
            .map(|path| {
                let out = OutputDir::new(&path);
                let (manifest, unreadable) = read_manifest(&out);
                let (state, error) = match known.get(&path) {
                    Some((s, e)) => (*s, e.clone().or(unreadable)),
                    None => (on_disk_state(&out, manifest.as_ref()), unreadable),
                };
                let outputs = [
                    out.trajectory(),
                    out.odometry(),
                    out.map(),
                    out.graph(),
                    out.report(),
                    out.report_html(),
                ]
                .iter()
                .filter(|p| p.is_file())
                .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
                .collect();
                SessionEntry {
                    name: path
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                    path: path.display().to_string(),
                    state,
                    frames: manifest
                        .as_ref()
                        .filter(|m| m.complete || m.recovered.is_some())
                        .map(|m| m.frames as u64),
                    outputs,
                    error,
                }
            })
            .collect())
    }
}

/// The directories in `storage`, or why it cannot be listed.
pub(super) fn session_dirs(storage: &Path) -> Result<Vec<PathBuf>, String> {
    let listing =
        |e: std::io::Error| format!("cannot list the sessions in {}: {e}", storage.display());
    let mut dirs = Vec::new();
    for entry in std::fs::read_dir(storage).map_err(listing)? {
        let path = entry.map_err(listing)?.path();
        if path.is_dir() {
            dirs.push(path);
        }
    }
    Ok(dirs)
}

/// A session's manifest, none when it has none (not a session of this
/// service's), or why it cannot be read.
pub(super) fn read_manifest(out: &OutputDir) -> (Option<Manifest>, Option<String>) {
    match Manifest::load(&out.manifest()) {
        Ok(m) => (Some(m), None),
        Err(ManifestError::Read { source, .. })
            if source.kind() == std::io::ErrorKind::NotFound =>
        {
            (None, None)
        }
        Err(e) => (None, Some(e.to_string())),
    }
}

pub(super) fn on_disk_state(out: &OutputDir, manifest: Option<&Manifest>) -> SessionState {
    match manifest {
        Some(m) if m.complete && out.report().is_file() && out.trajectory().is_file() => {
            SessionState::Done
        }
        Some(m) if m.complete => SessionState::Recorded,
        Some(m)
            if m.recovered.is_some() && out.report().is_file() && out.trajectory().is_file() =>
        {
            SessionState::Recovered
        }
        _ => SessionState::Incomplete,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::layout::CALIBRATION_FILE;

    /// Sessions of earlier runs are judged from their files.
    #[test]
    fn earlier_sessions_are_read_from_disk() {
        let storage = tempfile::tempdir().unwrap();
        let manifest = Manifest::started("device", "A00", "rgb", 640, 480, CALIBRATION_FILE);
        let make = |name: &str, finished: Option<usize>, outputs: &[&str]| {
            let dir = storage.path().join(name);
            std::fs::create_dir_all(&dir).unwrap();
            let out = OutputDir::new(&dir);
            match finished {
                Some(n) => manifest.save_finished(n, &out.manifest()).unwrap(),
                None => manifest.save(&out.manifest()).unwrap(),
            }
            for o in outputs {
                std::fs::write(dir.join(o), "").unwrap();
            }
        };
        make(
            "20261216T100000Z-done",
            Some(12),
            &["trajectory.tum", "report.json", "map.ply"],
        );
        make(
            "20261216T110000Z-recorded",
            Some(7),
            &["odometry.tum", "graph.g2o"],
        );
        make("20261216T120000Z-killed", None, &["odometry.tum"]);
        make(
            "20261216T130000Z-recovered",
            None,
            &["trajectory.tum", "report.json", "map.ply"],
        );
        let recovered = OutputDir::new(&storage.path().join("20261216T130000Z-recovered"));
        manifest
            .save_recovered(9, String::new(), &recovered.manifest())
            .unwrap();
        std::fs::write(storage.path().join("not-a-session.txt"), "").unwrap();
        let shared = Shared::new(storage.path(), Duration::from_secs(2), HubLimits::default());
        let list = shared.sessions().unwrap();
        let states: Vec<(&str, SessionState, Option<u64>)> = list
            .iter()
            .map(|e| (e.name.as_str(), e.state, e.frames))
            .collect();
        assert_eq!(
            states,
            [
                ("20261216T100000Z-done", SessionState::Done, Some(12)),
                ("20261216T110000Z-recorded", SessionState::Recorded, Some(7)),
                ("20261216T120000Z-killed", SessionState::Incomplete, None),
                (
                    "20261216T130000Z-recovered",
                    SessionState::Recovered,
                    Some(9)
                ),
            ]
        );
        assert_eq!(
            list[0].outputs,
            ["trajectory.tum", "map.ply", "report.json"]
        );
        assert_eq!(list[1].outputs, ["odometry.tum", "graph.g2o"]);
        // What this process knows wins over the files.
        let killed = storage.path().join("20261216T120000Z-killed");
        shared
            .lock()
            .sessions
            .insert(killed, (SessionState::Recording, None));
        assert_eq!(shared.sessions().unwrap()[2].state, SessionState::Recording);
        // A manifest that cannot be read is listed with why; storage that
        // cannot be listed is an error, never an empty list.
        std::fs::write(
            storage.path().join("20261216T100000Z-done/session.toml"),
            "complete = \"yes\"",
        )
        .unwrap();
        let list = shared.sessions().unwrap();
        assert_eq!(list[0].state, SessionState::Incomplete);
        assert!(
            list[0]
                .error
                .as_ref()
                .is_some_and(|e| e.contains("session.toml")),
            "{:?}",
            list[0].error
        );
        let gone = Shared::new(
            &storage.path().join("missing"),
            Duration::from_secs(2),
            HubLimits::default(),
        );
        let e = gone.sessions().unwrap_err();
        assert!(
            e.contains("cannot list the sessions") && e.contains("missing"),
            "{e}"
        );
    }
}
