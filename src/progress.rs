//! Where a running session's progress goes: a [`StatusSink`]. The terminal
//! is one sink ([`TerminalStatus`]: a bar on a terminal, plain periodic log
//! lines otherwise); the service's control socket and the journal read
//! another (`daemon`'s live status). The pipeline only calls the trait.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use tracing::info;

use crate::events::{Event, TrackingState};

/// A session's progress at one moment.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Status {
    /// Frames the source delivered (recorded, when recording).
    pub frames_in: u64,
    /// Frames registration has finished with.
    pub registered: usize,
    pub elapsed: Duration,
    /// Frames dropped from the registration queue and the record queue.
    pub drops: u64,
    /// Frames whose registration failed since the last one that worked.
    pub failed_in_a_row: usize,
    /// The last frame's tracking state, and the frames relocalised so far.
    pub tracking: TrackingState,
    pub relocalised: usize,
}

impl Status {
    /// Frames delivered per second so far.
    pub fn fps_in(&self) -> f64 {
        self.frames_in as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }

    /// Frames registered per second so far.
    pub fn fps_registered(&self) -> f64 {
        self.registered as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }

    /// One line for a person: rates, drops and tracking.
    pub fn line(&self, live: bool) -> String {
        let mut tracking = match (self.failed_in_a_row, self.tracking) {
            (0, TrackingState::Relocalised) => "RELOCALISED".to_owned(),
            (0, _) => "tracking".to_owned(),
            (n, _) => format!("LOST tracking ({n} frames)"),
        };
        if self.relocalised > 0 {
            tracking += &format!(", relocalised {}×", self.relocalised);
        }
        if live {
            format!(
                "{} in ({:.1} fps), {} registered ({:.1} fps), {} dropped, {tracking}",
                self.frames_in,
                self.fps_in(),
                self.registered,
                self.fps_registered(),
                self.drops
            )
        } else {
            format!(
                "{:.1} fps  {} dropped  {tracking}",
                self.fps_registered(),
                self.drops
            )
        }
    }
}

/// Receives a session's progress. Called from the thread that runs the
/// session, often (once per frame): implementations keep it cheap.
pub trait StatusSink: Sync {
    /// The session starts: `frames` when the source knows its length, `live`
    /// for a sensor.
    fn begin(&self, frames: Option<usize>, live: bool);
    fn update(&self, status: &Status);
    /// The frames have stopped.
    fn finish(&self);
    /// Someone may watch the session's live events: the pipeline builds
    /// them ([`Event`]) only then.
    fn watching(&self) -> bool {
        false
    }
    /// A live event, when [`StatusSink::watching`].
    fn event(&self, _event: &Event) {}
}

/// Two sinks at once (the terminal and the live view).
pub struct Tee<'a>(pub &'a dyn StatusSink, pub &'a dyn StatusSink);

impl StatusSink for Tee<'_> {
    fn begin(&self, frames: Option<usize>, live: bool) {
        self.0.begin(frames, live);
        self.1.begin(frames, live);
    }
    fn update(&self, status: &Status) {
        self.0.update(status);
        self.1.update(status);
    }
    fn finish(&self) {
        self.0.finish();
        self.1.finish();
    }
    fn watching(&self) -> bool {
        self.0.watching() || self.1.watching()
    }
    fn event(&self, event: &Event) {
        self.0.event(event);
        self.1.event(event);
    }
}

/// A sink that keeps nothing.
pub struct NoStatus;

impl StatusSink for NoStatus {
    fn begin(&self, _: Option<usize>, _: bool) {}
    fn update(&self, _: &Status) {}
    fn finish(&self) {}
}

/// A progress bar on a terminal, plain log lines every `interval` otherwise.
pub struct TerminalStatus {
    interval: Duration,
    state: Mutex<TerminalState>,
}

struct TerminalState {
    bar: Option<indicatif::ProgressBar>,
    last_line: Instant,
    live: bool,
}

impl TerminalStatus {
    pub fn new(interval_s: f64) -> Self {
        Self {
            interval: Duration::from_secs_f64(interval_s),
            state: Mutex::new(TerminalState {
                bar: None,
                last_line: Instant::now(),
                live: false,
            }),
        }
    }
}

impl StatusSink for TerminalStatus {
    fn begin(&self, frames: Option<usize>, live: bool) {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = match frames {
                Some(n) => indicatif::ProgressBar::new(n as u64),
                None => indicatif::ProgressBar::new_spinner(),
            };
            let template = if frames.is_some() {
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} frames  ETA {eta}  {msg}"
            } else {
                "{spinner} [{elapsed_precise}] {msg}"
            };
            bar.set_style(
                indicatif::ProgressStyle::with_template(template)
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar
        });
        if let Ok(mut s) = self.state.lock() {
            *s = TerminalState {
                bar,
                last_line: Instant::now(),
                live,
            };
        }
    }

    fn update(&self, status: &Status) {
        let Ok(mut s) = self.state.lock() else {
            return;
        };
        let msg = status.line(s.live);
        let live = s.live;
        if let Some(bar) = &s.bar {
            bar.set_position(if live {
                status.frames_in
            } else {
                status.registered as u64
            });
            bar.set_message(msg);
        } else if s.last_line.elapsed() >= self.interval {
            s.last_line = Instant::now();
            info!("{msg}");
        }
    }

    fn finish(&self) {
        if let Ok(s) = self.state.lock() {
            if let Some(bar) = &s.bar {
                bar.finish();
            }
        }
    }
}

/// How an offline command shows the progress of its long steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ProgressMode {
    /// Nothing (the service, tests).
    Quiet,
    /// A bar with rate and ETA on a terminal; a plain line every
    /// `interval_s` otherwise (a log, a pipe).
    Terminal { interval_s: f64 },
}

impl ProgressMode {
    /// Starts a step over `total` items, each one `unit` (e.g. "frames").
    pub fn start(&self, label: &str, total: usize, unit: &'static str) -> Progress {
        let ProgressMode::Terminal { interval_s } = *self else {
            return Progress { inner: None };
        };
        if total == 0 {
            return Progress { inner: None };
        }
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = indicatif::ProgressBar::new(total as u64);
            let template = format!(
                "{{spinner}} {label} {{bar:30}} {{pos}}/{{len}} {unit}  {{per_sec}}  ETA {{eta}}"
            );
            bar.set_style(
                indicatif::ProgressStyle::with_template(&template)
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar
        });
        Progress {
            inner: Some(std::sync::Arc::new(ProgressInner {
                label: label.to_owned(),
                unit,
                total: total as u64,
                done: std::sync::atomic::AtomicU64::new(0),
                bar,
                interval: Duration::from_secs_f64(interval_s.max(0.1)),
                start: Instant::now(),
                last_line: Mutex::new(Instant::now()),
            })),
        }
    }
}

/// One step's progress; cheap to clone and to count from several threads.
#[derive(Clone)]
pub struct Progress {
    inner: Option<std::sync::Arc<ProgressInner>>,
}

struct ProgressInner {
    label: String,
    unit: &'static str,
    total: u64,
    done: std::sync::atomic::AtomicU64,
    bar: Option<indicatif::ProgressBar>,
    interval: Duration,
    start: Instant,
    last_line: Mutex<Instant>,
}

impl ProgressInner {
    /// The plain line: count, share, rate and the time left.
    fn line(&self, done: u64) -> String {
        let elapsed = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = done as f64 / elapsed;
        let left = if rate > 0.0 {
            format!(
                ", about {:.0} s left",
                (self.total.saturating_sub(done)) as f64 / rate
            )
        } else {
            String::new()
        };
        format!(
            "{}: {done}/{} {} ({:.0} %), {rate:.1} {}/s{left}",
            self.label,
            self.total,
            self.unit,
            100.0 * done as f64 / self.total.max(1) as f64,
            self.unit
        )
    }
}

impl Progress {
    /// Shows nothing.
    pub fn hidden() -> Self {
        Self { inner: None }
    }

    /// `n` more items done.
    pub fn inc(&self, n: u64) {
        let Some(p) = &self.inner else { return };
        let done = p.done.fetch_add(n, std::sync::atomic::Ordering::Relaxed) + n;
        if let Some(bar) = &p.bar {
            bar.set_position(done);
        } else if let Ok(mut last) = p.last_line.try_lock() {
            if last.elapsed() >= p.interval {
                *last = Instant::now();
                info!("{}", p.line(done));
            }
        }
    }

    /// The step is over: the bar is cleared; off a terminal, a last line
    /// when the step was long enough to have printed any.
    pub fn finish(&self) {
        let Some(p) = &self.inner else { return };
        if let Some(bar) = &p.bar {
            bar.finish_and_clear();
        } else if p.start.elapsed() >= p.interval {
            let done = p.done.load(std::sync::atomic::Ordering::Relaxed);
            info!("{}", p.line(done));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plain_progress_line_gives_count_share_rate_and_time_left() {
        let p = ProgressInner {
            label: "map".into(),
            unit: "frames",
            total: 200,
            done: Default::default(),
            bar: None,
            interval: Duration::from_secs(1),
            start: Instant::now() - Duration::from_secs(10),
            last_line: Mutex::new(Instant::now()),
        };
        let line = p.line(50);
        assert!(
            line.starts_with("map: 50/200 frames (25 %), 5.0 frames/s, about 30 s left"),
            "{line}"
        );
    }

    #[test]
    fn quiet_progress_and_empty_steps_show_nothing() {
        let p = ProgressMode::Quiet.start("x", 10, "frames");
        assert!(p.inner.is_none());
        let p = ProgressMode::Terminal { interval_s: 1.0 }.start("x", 0, "frames");
        assert!(p.inner.is_none());
        p.inc(3);
        p.finish();
    }

    #[test]
    fn the_line_gives_rates_and_tracking() {
        let s = Status {
            frames_in: 50,
            registered: 40,
            elapsed: Duration::from_secs(2),
            drops: 3,
            failed_in_a_row: 2,
            ..Status::default()
        };
        assert_eq!(
            s.line(true),
            "50 in (25.0 fps), 40 registered (20.0 fps), 3 dropped, LOST tracking (2 frames)"
        );
        assert_eq!(
            s.line(false),
            "20.0 fps  3 dropped  LOST tracking (2 frames)"
        );
        let back = Status {
            failed_in_a_row: 0,
            tracking: TrackingState::Relocalised,
            relocalised: 1,
            ..s.clone()
        };
        assert_eq!(
            back.line(false),
            "20.0 fps  3 dropped  RELOCALISED, relocalised 1×"
        );
    }
}
