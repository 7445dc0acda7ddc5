//! `kinectd view [--socket PATH] [--listen ADDR]`: the live view of the
//! service's sessions, read through the control socket's `watch`; and the
//! in-process view of `capture|replay --view [ADDR]`.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tracing::{info, warn};

use crate::config::Config;
use crate::daemon::client;
use crate::error::AppError;
use crate::events::{Event, StatusEvent};
use crate::progress::{StatusSink, Tee};
use crate::view::http::ViewServer;
use crate::view::hub::Hub;
use crate::view::{parse_listen, ViewSink};

pub fn run(socket: Option<&Path>, listen: &str, config: Option<&Path>) -> Result<(), AppError> {
    let config = super::load_config(config)?;
    let socket = client::socket_path(socket, &config.service.socket);
    let hub = Hub::new(config.view.limits());
    let server = ViewServer::start(parse_listen(listen)?, Arc::clone(&hub), &config.view)?;
    println!(
        "kinectd view: {} shows the sessions of the service at {}; Ctrl-C to stop",
        server.url(),
        socket.display()
    );
    let stop = super::shutdown_flag();
    let mut was_reachable = None;
    while !stop.load(Ordering::Relaxed) {
        let watched = client::watch(&socket, &stop, &mut |event| hub.publish(&event));
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // The service is gone (restarted, stopped) or refused: the page
        // keeps what it drew and is told; the stream is asked for again.
        let why = match watched {
            Ok(()) => "the service closed the event stream".to_owned(),
            Err(AppError::Refused(e)) => return Err(AppError::Refused(e)),
            Err(e) => e.to_string(),
        };
        if was_reachable != Some(false) {
            warn!("{why}; trying again every second");
        }
        was_reachable = Some(false);
        hub.publish(&Event::Status(StatusEvent {
            session: None,
            state: "unreachable".into(),
            device: None,
            disk_free_mb: None,
            last_error: Some(why),
        }));
        for _ in 0..10 {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    info!("kinectd view: stopped");
    drop(server);
    Ok(())
}

/// `--view [ADDR]`: the page served by this process while its session
/// runs, with a `status` event (the session, disk free) each second it changes.
pub(super) struct InProcess {
    /// Serves until dropped.
    _server: ViewServer,
    sink: ViewSink,
    status: Arc<Mutex<StatusEvent>>,
    done: Arc<AtomicBool>,
    publisher: Option<std::thread::JoinHandle<()>>,
}

impl InProcess {
    /// The view on `listen` (none without `--view`) of the session in
    /// `out`; its URL is printed.
    pub(super) fn start(
        listen: Option<&str>,
        config: &Config,
        out: &Path,
    ) -> Result<Option<Self>, AppError> {
        let Some(listen) = listen else {
            return Ok(None);
        };
        let hub = Hub::new(config.view.limits());
        let server = ViewServer::start(parse_listen(listen)?, Arc::clone(&hub), &config.view)?;
        println!("live view: {}", server.url());
        let status = Arc::new(Mutex::new(StatusEvent {
            session: Some(crate::recording::layout::OutputDir::new(out).name()),
            state: "running".into(),
            device: None,
            disk_free_mb: None,
            last_error: None,
        }));
        let done = Arc::new(AtomicBool::new(false));
        let publisher = {
            let (hub, status, done, out) = (
                Arc::clone(&hub),
                Arc::clone(&status),
                Arc::clone(&done),
                out.to_owned(),
            );
            std::thread::Builder::new()
                .name("kinectd-view-status".into())
                .spawn(move || publish_status(&hub, &status, &done, &out))
                .map_err(|source| AppError::System {
                    what: "the live view's status thread",
                    source,
                })?
        };
        Ok(Some(Self {
            _server: server,
            sink: ViewSink { hub },
            status,
            done,
            publisher: Some(publisher),
        }))
    }

    /// The Kinect the session records from.
    pub(super) fn set_device(&self, serial: &str) {
        if let Ok(mut s) = self.status.lock() {
            s.device = Some(serial.to_owned());
        }
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.publisher.take() {
            let _ = t.join();
        }
    }
}

/// Every 100 ms: the status, published when it changed; `ended` last.
fn publish_status(hub: &Hub, status: &Mutex<StatusEvent>, done: &AtomicBool, out: &Path) {
    let mut last: Option<StatusEvent> = None;
    let mut disk_checked = std::time::Instant::now() - Duration::from_secs(10);
    let mut disk = None;
    loop {
        let ended = done.load(Ordering::Relaxed);
        if disk_checked.elapsed() >= Duration::from_secs(1) || ended {
            disk = crate::io::disk::free_mb(out).ok();
            disk_checked = std::time::Instant::now();
        }
        let mut now = match status.lock() {
            Ok(s) => s.clone(),
            Err(_) => return,
        };
        now.disk_free_mb = disk;
        if ended {
            now.state = "ended".into();
        }
        if last.as_ref() != Some(&now) {
            hub.publish(&Event::Status(now.clone()));
            last = Some(now);
        }
        if ended {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// `terminal`, and the view when there is one.
pub(super) fn with_view<'a>(
    terminal: &'a dyn StatusSink,
    view: &'a Option<InProcess>,
    tee: &'a mut Option<Tee<'a>>,
) -> &'a dyn StatusSink {
    match view {
        Some(v) => tee.insert(Tee(terminal, &v.sink)),
        None => terminal,
    }
}
