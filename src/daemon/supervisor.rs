//! The supervisor thread: the device's life and the sessions'.
//!
//! ```text
//!   waiting_for_device ──Kinect seen──▶ idle ──start──▶ recording ──stop──▶ finishing ──▶ idle
//!          ▲   (probe with back-off,      │  (auto_start                │ unplug                 │
//!          │    1 s doubling to 8 s)      │   starts one)               ▼                        │
//!          └──────────── gone ────────────┘                        waiting_for_device ◀──────────┘
//! ```
//!
//! While no session runs the device is closed and only probed
//! (`freenect_num_devices`); `start` opens it. A session's thread records
//! and registers through [`runner::record`]; once its recording is complete
//! the supervisor is free for the next session while the same thread runs
//! the post-session stage ([`runner::finish`]). An unplug ends the session
//! like `stop` does (every frame before it is kept) and the supervisor goes
//! back to probing. Free space under `storage.min_free_mb` stops the
//! recording with an error naming the directory.
//!
//! At start-up, the sessions an earlier run left unfinished (killed, or the
//! power cut, while recording or while adjusting) are finished one after
//! another by a thread of their own, as `kinectd adjust DIR` would
//! ([`crate::session::adjust::adjust_session`]): repaired to their last whole frame,
//! adjusted, mapped, reported and marked recovered. Before each, it waits
//! while a session records, so that the live registration keeps the cores.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

use crossbeam_channel::{select, unbounded, Receiver, Sender};
use tracing::{error, info, warn};

use super::protocol::{session_name, utc_stamp, SessionState, State};
use super::shared::{on_disk_state, read_manifest, session_dirs, Shared};
use crate::config::Config;
use crate::io::disk::free_mb;
use crate::pipeline::Ending;
use crate::progress::StatusSink;
use crate::recording::layout::OutputDir;
use crate::recording::recorder::FakenectWriter;
use crate::session::run::{self as runner, Finish, Session};
use crate::source::acquisition::VideoMode;
use crate::source::freenect::driver::{self, DriverError, FreenectSource};
use crate::source::{replay, SourceKind};

/// What clients can ask the supervisor; each carries where its answer goes.
pub enum Command {
    /// Start a session; the answer is its directory.
    Start {
        label: Option<String>,
        video: Option<VideoMode>,
        /// An earlier session's name, to continue in its map.
        continue_from: Option<String>,
        reply: tokio::sync::oneshot::Sender<Result<String, String>>,
    },
    /// Stop the running session; the answer is its directory.
    Stop {
        reply: tokio::sync::oneshot::Sender<Result<String, String>>,
    },
    /// Settings that apply without a restart (`auto_start`, `min_free_mb`,
    /// `stop_grace_s`, the pipeline and post-session sections for the next
    /// session).
    Reload(Box<Config>),
    /// Stop the running session and finish it (within `stop_grace_s`), then end.
    Shutdown,
}

/// What a session's thread tells the supervisor.
enum Event {
    /// The recording is complete on disk (or could not be made).
    Recorded {
        path: PathBuf,
        result: Result<Ending, String>,
    },
    /// The post-session stage ended: the session's state then, or why it
    /// failed and the state it is left in.
    Adjusted {
        path: PathBuf,
        result: Result<SessionState, String>,
        failed: SessionState,
    },
}

struct Running {
    path: PathBuf,
    stop: Arc<AtomicBool>,
}

/// Starts the supervisor thread.
pub fn spawn(
    config: Config,
    shared: Arc<Shared>,
) -> std::io::Result<(Sender<Command>, JoinHandle<()>)> {
    let (tx, rx) = unbounded();
    let handle = std::thread::Builder::new()
        .name("supervisor".into())
        .spawn(move || Supervisor::new(config, shared).run(&rx))?;
    Ok((tx, handle))
}

struct Supervisor {
    config: Config,
    shared: Arc<Shared>,
    events_tx: Sender<Event>,
    events_rx: Receiver<Event>,
    running: Option<Running>,
    /// Sessions whose thread is still running (recording or adjusting).
    threads: Vec<JoinHandle<()>>,
    next_probe: Instant,
    backoff: Duration,
    /// Set once the service is asked to end: the start-up recovery starts no
    /// further session.
    shutting_down: Arc<AtomicBool>,
}

const FIRST_BACKOFF: Duration = Duration::from_secs(1);
const LONGEST_BACKOFF: Duration = Duration::from_secs(8);
const IDLE_PROBE: Duration = Duration::from_secs(2);

impl Supervisor {
    fn new(config: Config, shared: Arc<Shared>) -> Self {
        let (events_tx, events_rx) = unbounded();
        Self {
            config,
            shared,
            events_tx,
            events_rx,
            running: None,
            threads: Vec::new(),
            next_probe: Instant::now(),
            backoff: FIRST_BACKOFF,
            shutting_down: Arc::new(AtomicBool::new(false)),
        }
    }

    fn set_state(&self, state: State) {
        let mut inner = self.shared.lock();
        if inner.state != state {
            info!(state = state.name(), "service state: {}", state.name());
            inner.state = state;
        }
    }

    fn run(mut self, commands: &Receiver<Command>) {
        let mut deadline: Option<Instant> = None;
        self.finish_unfinished();
        loop {
            self.shared.beat();
            select! {
                recv(commands) -> command => match command {
                    Ok(Command::Start { label, video, continue_from, reply }) => {
                        let r = if deadline.is_some() {
                            Err("the service is shutting down".to_owned())
                        } else {
                            self.start(label.as_deref(), video, continue_from.as_deref())
                        };
                        let _ = reply.send(r);
                    }
                    Ok(Command::Stop { reply }) => {
                        let _ = reply.send(self.stop());
                    }
                    Ok(Command::Reload(config)) => self.reload(*config),
                    Ok(Command::Shutdown) | Err(_) => {
                        self.shutting_down.store(true, Ordering::Relaxed);
                        if deadline.is_none() {
                            let grace = Duration::from_secs_f64(self.config.service.stop_grace_s);
                            deadline = Some(Instant::now() + grace);
                            if let Some(r) = &self.running {
                                info!(session = %r.path.display(), "shutting down: stopping the session");
                                r.stop.store(true, Ordering::Relaxed);
                                self.set_state(State::Finishing);
                            }
                        }
                    }
                },
                recv(self.events_rx) -> event => {
                    if let Ok(e) = event {
                        self.on_event(e);
                    }
                },
                default(Duration::from_millis(250)) => {}
            }
            self.threads.retain(|t| !t.is_finished());
            if let Some(d) = deadline {
                if self.threads.is_empty() {
                    break;
                }
                if Instant::now() >= d {
                    warn!(
                        "service.stop_grace_s = {} s passed with a session still finishing; \
                         its recording is kept and `kinectd adjust DIR` completes it",
                        self.config.service.stop_grace_s
                    );
                    break;
                }
                continue;
            }
            if self.running.is_some() {
                self.watch_disk();
            } else if Instant::now() >= self.next_probe {
                self.probe();
            }
        }
    }

    /// Starts the thread that finishes the sessions an earlier run left
    /// unfinished: `complete = false` in session.toml (killed or the power
    /// cut while recording), or complete without its trajectory or report
    /// (while adjusting). They are listed as `adjusting` until finished.
    fn finish_unfinished(&mut self) {
        let storage = self.config.storage.dir.clone();
        let dirs = match session_dirs(&storage) {
            Ok(d) => d,
            Err(e) => {
                error!("{e}: the sessions an earlier run left unfinished are not finished");
                self.shared.lock().last_error = Some(e);
                return;
            }
        };
        let mut todo: Vec<(PathBuf, SessionState)> = dirs
            .into_iter()
            .filter_map(|path| {
                let out = OutputDir::new(&path);
                // Only this service's sessions: a recording with its manifest.
                let manifest = match read_manifest(&out) {
                    (Some(m), _) => m,
                    (None, None) => return None,
                    (None, Some(e)) => {
                        error!("{e}: the session is not finished");
                        return None;
                    }
                };
                let state = on_disk_state(&out, Some(&manifest));
                (out.holds_recording()
                    && matches!(state, SessionState::Incomplete | SessionState::Recorded))
                .then_some((path, state))
            })
            .collect();
        if todo.is_empty() {
            return;
        }
        todo.sort_by(|a, b| a.0.cmp(&b.0));
        {
            let mut inner = self.shared.lock();
            for (path, _) in &todo {
                inner
                    .sessions
                    .insert(path.clone(), (SessionState::Adjusting, None));
            }
        }
        info!(
            sessions = todo.len(),
            "{} session(s) an earlier run left unfinished: finishing them",
            todo.len()
        );
        let paths: Vec<PathBuf> = todo.iter().map(|(p, _)| p.clone()).collect();
        let (config, shared, events, shutting_down) = (
            self.config.clone(),
            Arc::clone(&self.shared),
            self.events_tx.clone(),
            Arc::clone(&self.shutting_down),
        );
        let thread = std::thread::Builder::new()
            .name("recovery".into())
            .spawn(move || {
                for (path, was) in todo {
                    // A live session keeps the cores to itself.
                    while matches!(shared.state(), State::Recording | State::Finishing)
                        && !shutting_down.load(Ordering::Relaxed)
                    {
                        std::thread::sleep(Duration::from_millis(250));
                    }
                    if shutting_down.load(Ordering::Relaxed) {
                        // Still unfinished on disk: the next start takes it up.
                        shared.lock().sessions.insert(path, (was, None));
                        continue;
                    }
                    info!(session = %path.display(), "finishing a session an earlier run left unfinished");
                    let result = std::panic::catch_unwind(|| {
                        crate::session::adjust::adjust_session(
                            &path,
                            None,
                            &config,
                            &[],
                            crate::progress::ProgressMode::Quiet,
                        )
                    })
                    .map_err(|_| "the recovery thread panicked".to_owned())
                    .and_then(|r| r.map_err(|e| e.to_string()))
                    .map(|done| match done.recovered {
                        Some(_) => SessionState::Recovered,
                        None => SessionState::Done,
                    });
                    let _ = events.send(Event::Adjusted {
                        path,
                        result,
                        failed: was,
                    });
                }
            });
        match thread {
            Ok(t) => self.threads.push(t),
            Err(e) => {
                error!("cannot start the thread that finishes unfinished sessions: {e}");
                // Listed from their files again: unfinished.
                let mut inner = self.shared.lock();
                for path in &paths {
                    inner.sessions.remove(path);
                }
            }
        }
    }

    /// Is a Kinect there? Moves between waiting and idle, and starts a
    /// session when `auto_start` is set.
    fn probe(&mut self) {
        let found = match driver::device_count() {
            Ok(n) => n > 0,
            Err(e) => {
                warn!("cannot look for a Kinect: {e}");
                false
            }
        };
        let state = self.shared.state();
        if found {
            self.backoff = FIRST_BACKOFF;
            self.next_probe = Instant::now() + IDLE_PROBE;
            if state == State::WaitingForDevice {
                info!("a Kinect is there");
                self.set_state(State::Idle);
                if self.config.service.auto_start {
                    if let Err(e) = self.start(None, None, None) {
                        error!("auto_start: {e}");
                    }
                }
            }
        } else {
            if state != State::WaitingForDevice {
                info!("no Kinect: waiting for one");
                self.set_state(State::WaitingForDevice);
            }
            self.next_probe = Instant::now() + self.backoff;
            self.backoff = (self.backoff * 2).min(LONGEST_BACKOFF);
        }
    }

    fn fail(&self, message: String) -> Result<String, String> {
        error!("{message}");
        self.shared.lock().last_error = Some(message.clone());
        Err(message)
    }

    fn start(
        &mut self,
        label: Option<&str>,
        video: Option<VideoMode>,
        continue_from: Option<&str>,
    ) -> Result<String, String> {
        if let Some(r) = &self.running {
            return Err(format!(
                "a session is already recording: {}",
                r.path.display()
            ));
        }
        let storage = self.config.storage.dir.clone();
        // An earlier session of this service, by its folder's name: its map
        // must be there (its keyframes are read in the session's thread).
        let earlier = match continue_from {
            None => None,
            Some(name)
                if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') =>
            {
                return Err(format!(
                    "--continue {name:?}: a session's folder name under storage.dir, not a path"
                ))
            }
            Some(name) => {
                let dir = storage.join(name);
                if !OutputDir::new(&dir).trajectory().is_file() {
                    return Err(format!(
                        "--continue {name}: {} has no trajectory.tum (no such session, or it is not finished)",
                        dir.display()
                    ));
                }
                Some(dir)
            }
        };
        if let Err(e) = std::fs::create_dir_all(&storage) {
            return self.fail(format!(
                "cannot create the storage folder {}: {e}",
                storage.display()
            ));
        }
        match free_mb(&storage) {
            Ok(free) if free < self.config.storage.min_free_mb => {
                return self.fail(format!(
                    "only {free} MB free in {}, under storage.min_free_mb = {}: not starting a session",
                    storage.display(),
                    self.config.storage.min_free_mb
                ));
            }
            Ok(_) => {}
            Err(e) => {
                return self.fail(format!(
                    "cannot read the free space of {}: {e}",
                    storage.display()
                ))
            }
        }
        let name = session_name(&utc_stamp(SystemTime::now()), label)?;
        let mut path = storage.join(&name);
        for n in 2.. {
            if !path.exists() {
                break;
            }
            path = storage.join(format!("{name}-{n}"));
        }
        let file =
            Some(Path::new(&self.config.service.calibration)).filter(|f| !f.as_os_str().is_empty());
        let calibration = match crate::session::calibration::resolve(file, None, SourceKind::Device)
        {
            Ok(c) => c,
            Err(e) => return self.fail(format!("service.calibration: {e}")),
        };
        let recorder =
            match FakenectWriter::create_with(&path, self.config.storage.recording_policy()) {
                Ok(r) => r,
                Err(e) => return self.fail(e.to_string()),
            };
        let mut acquisition = self.config.acquisition.clone();
        if let Some(v) = video {
            acquisition.video = v;
        }
        let source = match FreenectSource::open(&acquisition) {
            Ok(s) => s,
            Err(e) => {
                // Nothing was recorded: leave no empty session behind.
                drop(recorder);
                let _ = std::fs::remove_dir_all(&path);
                if matches!(e, DriverError::NoDevice { .. }) {
                    self.set_state(State::WaitingForDevice);
                    self.next_probe = Instant::now() + self.backoff;
                }
                return self.fail(format!("cannot open the Kinect: {e}"));
            }
        };
        let out = OutputDir::new(&path);
        let device = source.device().clone();
        let serial = device.serial.clone();
        let manifest = runner::device_manifest(&device);
        if let Err(e) = runner::begin_recording(&out, &calibration, &manifest) {
            return self.fail(e.to_string());
        }
        // The counts the status reply shows are this session's from the
        // moment `start` answers, not the previous session's until the
        // pipeline first reports.
        self.shared.live.begin(None, true);
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (config, shared, events, stop, path) = (
                self.config.clone(),
                Arc::clone(&self.shared),
                self.events_tx.clone(),
                Arc::clone(&stop),
                path.clone(),
            );
            let stats = source.stats_handle();
            std::thread::Builder::new()
                .name("session".into())
                .spawn(move || {
                    // A panic in the session's own code (the pipeline's
                    // threads report theirs as errors) must not leave the
                    // supervisor waiting for a session that is gone.
                    let recorded_sent = AtomicBool::new(false);
                    let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        let out = OutputDir::new(&path);
                        let prior = earlier
                            .as_deref()
                            .map(|dir| {
                                crate::session::continuation::places(dir, &calibration, &config)
                            })
                            .transpose();
                        let prior = match prior {
                            Ok(p) => p,
                            Err(e) => {
                                let _ = events.send(Event::Recorded {
                                    path: path.clone(),
                                    result: Err(format!("--continue: {e}")),
                                });
                                recorded_sent.store(true, Ordering::Relaxed);
                                return;
                            }
                        };
                        let recorded = runner::record(Session {
                            source: Box::new(source),
                            calibration: &calibration,
                            config: &config,
                            register: true,
                            recorder: Some(Box::new(recorder)),
                            manifest: Some(&manifest),
                            out: &out,
                            stop,
                            status: &shared.live,
                            prior,
                        });
                        let recorded = match recorded {
                            Ok(r) => r,
                            Err(e) => {
                                let _ = events.send(Event::Recorded {
                                    path: path.clone(),
                                    result: Err(e.to_string()),
                                });
                                recorded_sent.store(true, Ordering::Relaxed);
                                return;
                            }
                        };
                        let _ = events.send(Event::Recorded {
                            path: path.clone(),
                            result: Ok(recorded.ending().clone()),
                        });
                        recorded_sent.store(true, Ordering::Relaxed);
                        let acquisition =
                            runner::acquisition_json(&device, &stats, &config.acquisition);
                        let reopen = || replay::open_reader(&path, &config.replay);
                        let finished = runner::finish(
                            recorded,
                            &Finish {
                                reopen: &reopen,
                                calibration: &calibration,
                                config: &config,
                                out: &out,
                                acquisition: Some(acquisition),
                                // The journal has the session's own lines;
                                // `kinectd status` shows the stage.
                                progress: crate::progress::ProgressMode::Quiet,
                                status: &shared.live,
                            },
                        );
                        let _ = events.send(Event::Adjusted {
                            path: path.clone(),
                            result: finished
                                .map(|_| SessionState::Done)
                                .map_err(|e| e.to_string()),
                            failed: SessionState::Recorded,
                        });
                    }));
                    if caught.is_err() {
                        let why = "the session thread panicked".to_owned();
                        let _ = events.send(if recorded_sent.load(Ordering::Relaxed) {
                            Event::Adjusted {
                                path,
                                result: Err(why),
                                failed: SessionState::Recorded,
                            }
                        } else {
                            Event::Recorded {
                                path,
                                result: Err(why),
                            }
                        });
                    }
                })
        };
        let thread = match thread {
            Ok(t) => t,
            Err(e) => return self.fail(format!("cannot start the session thread: {e}")),
        };
        self.threads.push(thread);
        info!(session = %path.display(), serial = %serial, "session started");
        {
            let mut inner = self.shared.lock();
            inner.device_serial = Some(serial);
            self.shared.live.lock().session = path.display().to_string();
            inner.session = Some(path.clone());
            inner
                .sessions
                .insert(path.clone(), (SessionState::Recording, None));
        }
        self.set_state(State::Recording);
        self.running = Some(Running {
            path: path.clone(),
            stop,
        });
        Ok(path.display().to_string())
    }

    fn stop(&mut self) -> Result<String, String> {
        match &self.running {
            Some(r) => {
                r.stop.store(true, Ordering::Relaxed);
                info!(session = %r.path.display(), "stopping the session");
                let path = r.path.display().to_string();
                self.set_state(State::Finishing);
                Ok(path)
            }
            None => Err("no session is recording".into()),
        }
    }

    fn reload(&mut self, config: Config) {
        let restart_needed = config.service.socket != self.config.service.socket
            || config.storage.dir != self.config.storage.dir;
        if restart_needed {
            warn!("service.socket and storage.dir take effect at the next start of the service");
        }
        let (socket, dir) = (
            self.config.service.socket.clone(),
            self.config.storage.dir.clone(),
        );
        self.config = config;
        self.config.service.socket = socket;
        self.config.storage.dir = dir;
        info!("configuration reloaded: it applies from the next session");
    }

    fn watch_disk(&mut self) {
        let storage = &self.config.storage.dir;
        let free = free_mb(storage).ok();
        self.shared.lock().disk_free_mb = free;
        let Some(free) = free else { return };
        if free >= self.config.storage.min_free_mb {
            return;
        }
        let Some(r) = &self.running else { return };
        if r.stop.swap(true, Ordering::Relaxed) {
            return;
        }
        let message = format!(
            "only {free} MB free in {}, under storage.min_free_mb = {}: recording of {} stopped",
            storage.display(),
            self.config.storage.min_free_mb,
            r.path.display()
        );
        error!("{message}");
        self.shared.lock().last_error = Some(message);
        self.set_state(State::Finishing);
    }

    fn on_event(&mut self, event: Event) {
        match event {
            Event::Recorded { path, result } => {
                if self.running.as_ref().is_some_and(|r| r.path == path) {
                    self.running = None;
                }
                let mut lost = false;
                let state = match &result {
                    Ok(ending) => {
                        if let Ending::DiskFull { reason, .. } = ending {
                            let message = format!(
                                "{reason}; the session {} is finalized with every frame written before",
                                path.display()
                            );
                            error!("{message}");
                            self.shared.lock().last_error = Some(message);
                        }
                        if let Ending::DeviceLost { serial, reason } = ending {
                            lost = true;
                            let message = format!(
                                "the Kinect (serial {serial}) was lost: {reason}; the session {} is finalized with every frame recorded before",
                                path.display()
                            );
                            warn!("{message}");
                            self.shared.lock().last_error = Some(message);
                        }
                        info!(session = %path.display(), "session recorded; adjusting it");
                        (SessionState::Adjusting, None)
                    }
                    Err(e) => {
                        let message = format!("session {} failed: {e}", path.display());
                        error!("{message}");
                        self.shared.lock().last_error = Some(message.clone());
                        (SessionState::Incomplete, Some(message))
                    }
                };
                {
                    let mut inner = self.shared.lock();
                    inner.sessions.insert(path, state);
                    inner.session = None;
                }
                if lost {
                    self.set_state(State::WaitingForDevice);
                    self.backoff = FIRST_BACKOFF;
                    self.next_probe = Instant::now() + self.backoff;
                } else {
                    self.set_state(State::Idle);
                    self.next_probe = Instant::now();
                }
            }
            Event::Adjusted {
                path,
                result,
                failed,
            } => {
                let entry = match result {
                    Ok(state) => {
                        info!(session = %path.display(), state = ?state, "session finished: trajectory, map and report written");
                        (state, None)
                    }
                    Err(e) => {
                        let message = format!(
                            "post-session stage of {} failed: {e}; the recording is kept (`kinectd adjust {}` reruns it)",
                            path.display(),
                            path.display()
                        );
                        error!("{message}");
                        self.shared.lock().last_error = Some(message.clone());
                        (failed, Some(message))
                    }
                };
                self.shared.lock().sessions.insert(path, entry);
            }
        }
    }
}
