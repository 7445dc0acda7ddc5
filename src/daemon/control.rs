//! `kinectd run`: the control plane. A current-thread tokio runtime serves
//! the Unix socket (many clients at once, one request and one reply per
//! line), watches SIGTERM/SIGINT (shutdown) and SIGHUP (reload), and talks
//! to systemd; the supervisor and the session threads do the frame work
//! outside it. No TCP listener exists anywhere.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crossbeam_channel::Sender;
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::{UnixListener, UnixStream};
use tokio::signal::unix::{signal, SignalKind};
use tracing::{error, info, warn};

use super::protocol::{ErrorReply, Request, SessionReply, SessionsReply, State, MAX_REQUEST_BYTES};
use super::shared::Shared;
use super::supervisor::{self, Command};
use super::systemd;
use crate::config::Config;
use crate::error::AppError;

/// The group that may use the socket, where it exists.
const SOCKET_GROUP: &str = "kinect";

/// Runs the service until SIGTERM or SIGINT.
pub fn run(config: Config, config_path: Option<PathBuf>) -> Result<(), AppError> {
    let storage = config.storage.dir.clone();
    std::fs::create_dir_all(&storage).map_err(|source| AppError::Output {
        path: storage.clone(),
        source,
    })?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()
        .map_err(|source| AppError::System {
            what: "the control plane (tokio)",
            source,
        })?;
    runtime.block_on(serve(config, config_path))
}

async fn serve(config: Config, config_path: Option<PathBuf>) -> Result<(), AppError> {
    let socket = config.service.socket.clone();
    let listener = bind(&socket).await?;
    let shared = Shared::new(
        &config.storage.dir,
        Duration::from_secs_f64(config.pipeline.status_interval_s),
        config.view.limits(),
    );
    let watch_timeout = Duration::from_secs_f64(config.view.write_timeout_s);
    let grace = Duration::from_secs_f64(config.service.stop_grace_s);
    let (commands, supervisor) =
        supervisor::spawn(config, Arc::clone(&shared)).map_err(|source| AppError::System {
            what: "the supervisor thread",
            source,
        })?;
    let signal_error = |source: std::io::Error| AppError::System {
        what: "watching for signals",
        source,
    };
    let mut sigterm = signal(SignalKind::terminate()).map_err(signal_error)?;
    let mut sigint = signal(SignalKind::interrupt()).map_err(signal_error)?;
    let mut sighup = signal(SignalKind::hangup()).map_err(signal_error)?;
    info!(socket = %socket.display(), "kinectd run: serving {}", socket.display());
    systemd::ready(&systemd::status_line(&shared.status()));
    let mut status_tick = tokio::time::interval(Duration::from_secs(1));
    let watchdog = systemd::watchdog_interval();
    let mut watchdog_tick = tokio::time::interval(watchdog.unwrap_or(Duration::from_secs(3600)));
    let mut last_status = String::new();
    let mut last_event = None;
    loop {
        tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => {
                    let (shared, commands) = (Arc::clone(&shared), commands.clone());
                    tokio::spawn(async move {
                        if let Err(e) = connection(stream, &shared, &commands, watch_timeout).await {
                            warn!("control connection: {e}");
                        }
                    });
                }
                Err(e) => warn!("control socket accept: {e}"),
            },
            _ = sigterm.recv() => { info!("SIGTERM: shutting down"); break; }
            _ = sigint.recv() => { info!("SIGINT: shutting down"); break; }
            _ = sighup.recv() => reload(config_path.as_deref(), &commands),
            _ = status_tick.tick() => {
                let line = systemd::status_line(&shared.status());
                if line != last_status {
                    systemd::status(&line);
                    last_status = line;
                }
                // The live view's status, when it changed.
                let event = shared.status_event();
                if last_event.as_ref() != Some(&event) {
                    shared.live.hub.publish(&crate::events::Event::Status(event.clone()));
                    last_event = Some(event);
                }
            }
            _ = watchdog_tick.tick(), if watchdog.is_some() => {
                // Only while the supervisor goes round its loop and a
                // recording session's pipeline reports: a wedged service is
                // restarted by systemd.
                if !supervisor.is_finished() && shared.alive() {
                    systemd::watchdog();
                }
            }
        }
    }
    systemd::stopping();
    let _ = commands.send(Command::Shutdown);
    // The supervisor gives the session `stop_grace_s`; a little more here
    // for it to notice and return.
    let joined = tokio::task::spawn_blocking(move || supervisor.join());
    match tokio::time::timeout(grace + Duration::from_secs(5), joined).await {
        Ok(Ok(Ok(()))) => {}
        Ok(_) => error!("the supervisor thread panicked"),
        Err(_) => error!("the supervisor did not stop within service.stop_grace_s"),
    }
    let _ = std::fs::remove_file(&socket);
    info!("kinectd run: stopped");
    Ok(())
}

/// Binds the socket: mode 0660, group `kinect` where it exists. A stale
/// socket file (no service answers on it) is replaced; a live one is an error.
async fn bind(socket: &Path) -> Result<UnixListener, AppError> {
    let fail = |message: String| AppError::Taken(message);
    if let Some(dir) = socket.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| AppError::Output {
            path: dir.to_owned(),
            source,
        })?;
        check_socket_dir(dir)?;
    }
    if socket.exists() {
        if UnixStream::connect(socket).await.is_ok() {
            return Err(fail(format!(
                "another kinectd is serving {}: stop it first (systemctl stop kinectd)",
                socket.display()
            )));
        }
        std::fs::remove_file(socket).map_err(|source| AppError::Output {
            path: socket.to_owned(),
            source,
        })?;
    }
    let listener = UnixListener::bind(socket).map_err(|source| AppError::Output {
        path: socket.to_owned(),
        source,
    })?;
    std::fs::set_permissions(socket, std::fs::Permissions::from_mode(0o660)).map_err(|source| {
        AppError::Output {
            path: socket.to_owned(),
            source,
        }
    })?;
    check_socket(socket)?;
    match nix::unistd::Group::from_name(SOCKET_GROUP) {
        Ok(Some(group)) => {
            if let Err(e) = std::os::unix::fs::chown(socket, None, Some(group.gid.as_raw())) {
                warn!(
                    "cannot give {} to group {SOCKET_GROUP}: {e}; only this user can use it",
                    socket.display()
                );
            }
        }
        _ => info!(
            "no group {SOCKET_GROUP} here: {} is this user's only",
            socket.display()
        ),
    }
    Ok(listener)
}

/// Refuses a socket directory in which another user could replace the
/// socket with their own: one anyone may write to without the sticky bit
/// (which keeps others from renaming or removing what is not theirs).
fn check_socket_dir(dir: &Path) -> Result<(), AppError> {
    use std::os::unix::fs::MetadataExt;
    let meta = std::fs::metadata(dir).map_err(|source| AppError::Output {
        path: dir.to_owned(),
        source,
    })?;
    let mode = meta.mode();
    if mode & 0o002 != 0 && mode & 0o1000 == 0 {
        return Err(AppError::Unsafe(format!(
            "the control socket's directory {} (mode {:o}) may be written by anyone and is not sticky: \
             another user could replace the socket. Use a directory of kinectd's own \
             (the unit's RuntimeDirectory, /run/kinectd) or chmod o-w it",
            dir.display(),
            mode & 0o7777
        )));
    }
    Ok(())
}

/// Checks the bound socket is this process's, mode 0660 (a umask or an
/// unusual file system could leave it otherwise): nobody else but the
/// socket's group may send a request.
fn check_socket(socket: &Path) -> Result<(), AppError> {
    use std::os::unix::fs::MetadataExt;
    let meta = std::fs::symlink_metadata(socket).map_err(|source| AppError::Output {
        path: socket.to_owned(),
        source,
    })?;
    let uid = nix::unistd::geteuid().as_raw();
    let mode = meta.mode() & 0o7777;
    if meta.uid() != uid || mode != 0o660 {
        return Err(AppError::Unsafe(format!(
            "the control socket {} is owned by uid {} with mode {mode:o}, not this service's (uid {uid}, mode 660): refusing to serve on it",
            socket.display(),
            meta.uid()
        )));
    }
    Ok(())
}

fn reload(config_path: Option<&Path>, commands: &Sender<Command>) {
    let Some(path) = config_path else {
        info!("SIGHUP: no --config file to reload");
        return;
    };
    match Config::load_live(Some(path)) {
        Ok(config) => {
            info!("SIGHUP: reloading {}", path.display());
            let _ = commands.send(Command::Reload(Box::new(config)));
        }
        Err(e) => error!("SIGHUP: {e}; keeping the configuration in use"),
    }
}

/// Serves one client: a reply per request line, until it hangs up; after
/// `watch`, the live view's events until it hangs up.
async fn connection(
    stream: UnixStream,
    shared: &Shared,
    commands: &Sender<Command>,
    watch_timeout: Duration,
) -> std::io::Result<()> {
    let (read, mut write) = stream.into_split();
    let mut reader = BufReader::new(read);
    let mut line = Vec::new();
    loop {
        line.clear();
        let n = (&mut reader)
            .take(MAX_REQUEST_BYTES as u64 + 1)
            .read_until(b'\n', &mut line)
            .await?;
        if n == 0 {
            return Ok(());
        }
        if line.len() > MAX_REQUEST_BYTES {
            let reply = ErrorReply::new(format!(
                "request longer than {MAX_REQUEST_BYTES} bytes: refused, connection closed"
            ));
            send(&mut write, &serde_json::to_value(reply).unwrap_or_default()).await?;
            return Ok(());
        }
        if matches!(super::protocol::parse_request(&line), Ok(Request::Watch {})) {
            return watch(write, shared, watch_timeout).await;
        }
        let reply = answer(&line, shared, commands).await;
        send(&mut write, &reply).await?;
    }
}

/// `watch`: `{"ok": true}`, then the hub's snapshot and every later event,
/// one JSON line each. A watcher that does not take a line within
/// `timeout`, or falls the hub's whole queue behind, is dropped (it
/// reconnects and gets a new snapshot); the session never waits for it.
async fn watch(
    mut write: tokio::net::unix::OwnedWriteHalf,
    shared: &Shared,
    timeout: Duration,
) -> std::io::Result<()> {
    let (snapshot, mut later) = shared.live.hub.subscribe();
    let mut out = String::from("{\"ok\":true}\n");
    for m in &snapshot {
        out.push_str(&m.line());
    }
    let slow = || {
        std::io::Error::new(
            std::io::ErrorKind::TimedOut,
            "a watcher did not take its events: dropped",
        )
    };
    tokio::time::timeout(timeout, write.write_all(out.as_bytes()))
        .await
        .map_err(|_| slow())??;
    loop {
        let m = match later.recv().await {
            Ok(m) => m,
            Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                info!("a watcher fell {n} events behind: dropped");
                return Ok(());
            }
            Err(tokio::sync::broadcast::error::RecvError::Closed) => return Ok(()),
        };
        let mut batch = m.line();
        while let Ok(m) = later.try_recv() {
            batch.push_str(&m.line());
        }
        tokio::time::timeout(timeout, write.write_all(batch.as_bytes()))
            .await
            .map_err(|_| slow())??;
    }
}

async fn send(
    write: &mut tokio::net::unix::OwnedWriteHalf,
    reply: &serde_json::Value,
) -> std::io::Result<()> {
    let mut text = reply.to_string();
    text.push('\n');
    write.write_all(text.as_bytes()).await
}

fn value(v: impl serde::Serialize) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or_else(|e| {
        serde_json::to_value(ErrorReply::new(format!("reply not serialisable: {e}")))
            .unwrap_or_default()
    })
}

async fn answer(line: &[u8], shared: &Shared, commands: &Sender<Command>) -> serde_json::Value {
    let request = match super::protocol::parse_request(line) {
        Ok(r) => r,
        Err(e) => return value(ErrorReply::new(e)),
    };
    match request {
        Request::Status {} => value(shared.status()),
        // Answered by `connection`, which streams instead of replying once.
        Request::Watch {} => value(ErrorReply::new(
            "watch streams events: send it first on a connection",
        )),
        Request::Sessions {} => match shared.sessions() {
            Ok(sessions) => value(SessionsReply { ok: true, sessions }),
            Err(e) => value(ErrorReply::new(e)),
        },
        Request::Start {
            label,
            video,
            continue_from,
        } => {
            let (tx, rx) = tokio::sync::oneshot::channel();
            let command = Command::Start {
                label,
                video,
                continue_from,
                reply: tx,
            };
            ask(commands, command, rx).await
        }
        Request::Stop {} => {
            if shared.state() == State::WaitingForDevice {
                return value(ErrorReply::new("no session is recording (no Kinect)"));
            }
            let (tx, rx) = tokio::sync::oneshot::channel();
            ask(commands, Command::Stop { reply: tx }, rx).await
        }
    }
}

async fn ask(
    commands: &Sender<Command>,
    command: Command,
    reply: tokio::sync::oneshot::Receiver<Result<String, String>>,
) -> serde_json::Value {
    if commands.send(command).is_err() {
        return value(ErrorReply::new("the service is shutting down"));
    }
    match reply.await {
        Ok(Ok(session)) => value(SessionReply { ok: true, session }),
        Ok(Err(e)) => value(ErrorReply::new(e)),
        Err(_) => value(ErrorReply::new("the service is shutting down")),
    }
}
