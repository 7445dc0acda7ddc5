//! Soak: a long live session, to see that memory, queues and file
//! descriptors stay bounded (RELIABILITY.md, #13 item 6).
//!
//! `cargo run --release --example soak -- MINUTES OUT_DIR [WIDTH HEIGHT [CONFIG]]`
//!
//! A live source at 30 Hz (it never waits for kinectd: a full frame queue
//! drops its oldest frame, as with the Kinect) plays the seeded synthetic
//! walk back and forth, so the volume explored stops growing after the
//! first pass while frames keep coming. Every frame is recorded for real
//! into OUT_DIR (at 320×240 by default: 0.4 MB a frame, 21 GB for 30
//! minutes), registered live, and after the session the post-session stage
//! adjusts and maps it, as `kinectd capture` does. Every 10 s a line gives
//! the process's resident memory, its peak so far, the open file
//! descriptors and the frames in and registered; the last lines give the
//! peaks of the live part and of the post-session stage. The live view's
//! events are built and kept for late joiners as in the service (the
//! keyframe points within `[view] points_budget`); the last line gives
//! the points held.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use kinectd::config::Config;
use kinectd::frame::{Frame, Timestamp};
use kinectd::recording::layout::OutputDir;
use kinectd::recording::manifest::Manifest;
use kinectd::recording::recorder::FakenectWriter;
use kinectd::session::run::{self as runner, Session};
use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
use kinectd::source::{FrameSource, SourceError, SourceInfo, SourceKind};

/// The walk played back and forth at the sensor's rate, for `duration`.
struct PingPong {
    frames: Vec<Frame>,
    info: SourceInfo,
    next: usize,
    start: Instant,
    duration: Duration,
    delivered: Arc<AtomicU64>,
}

impl FrameSource for PingPong {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let due = self.start + Duration::from_secs_f64(self.next as f64 / 30.0);
        if due > self.start + self.duration {
            return Ok(None);
        }
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let n = self.frames.len();
        let period = 2 * (n - 1);
        let phase = self.next % period;
        let k = if phase < n { phase } else { period - phase };
        let mut f = self.frames[k].clone();
        let t = 1_700_000_000.0 + self.next as f64 / 30.0;
        f.index = self.next;
        f.timestamp = Timestamp(t);
        f.rgb_timestamp = Timestamp(t + 0.001);
        f.depth_ticks = None;
        f.rgb_ticks = None;
        self.next += 1;
        self.delivered.store(self.next as u64, Ordering::Relaxed);
        Ok(Some(f))
    }
}

/// Resident and peak resident memory (kB) and open descriptors of this process.
fn sample() -> (u64, u64, usize) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb = |key: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap_or(0)
    };
    let fds = std::fs::read_dir("/proc/self/fd").map_or(0, Iterator::count);
    (kb("VmRSS:"), kb("VmHWM:"), fds)
}

fn main() {
    tracing_subscriber::fmt()
        .with_max_level(tracing::Level::WARN)
        .with_writer(std::io::stderr)
        .init();
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: soak MINUTES OUT_DIR [WIDTH HEIGHT [CONFIG]]");
        std::process::exit(64);
    }
    let minutes: f64 = args[1].parse().expect("MINUTES is a number");
    let out_dir = PathBuf::from(&args[2]);
    let width: usize = args.get(3).map_or(320, |w| w.parse().expect("WIDTH"));
    let height: usize = args.get(4).map_or(240, |h| h.parse().expect("HEIGHT"));
    let synthetic = SyntheticConfig {
        width,
        height,
        frames: 150,
        ..SyntheticConfig::default()
    };
    let walk = SyntheticSource::new(&synthetic).expect("synthetic config");
    let calibration = walk.calibration().clone();
    let frames: Vec<Frame> = (0..synthetic.frames).map(|k| walk.render(k)).collect();
    let delivered = Arc::new(AtomicU64::new(0));
    let source = PingPong {
        frames,
        info: SourceInfo {
            kind: SourceKind::Synthetic,
            path: None,
            frames: None,
            unpaired_rgb: 0,
            unpaired_depth: 0,
            depth_only: 0,
            groundtruth: None,
            live: true,
            device_serial: Some("soak".into()),
        },
        next: 0,
        start: Instant::now(),
        duration: Duration::from_secs_f64(minutes * 60.0),
        delivered: Arc::clone(&delivered),
    };
    // CONFIG: a kinectd config file, e.g. with smaller session caches to
    // see memory level off sooner.
    let mut config = match args.get(5) {
        Some(path) => Config::load(std::path::Path::new(path)).expect("CONFIG"),
        None => Config::default(),
    };
    config.storage.min_free_mb = config.storage.min_free_mb.max(2048);
    let out = OutputDir::new(&out_dir);
    let recorder = FakenectWriter::create_with(&out_dir, config.storage.recording_policy())
        .expect("a new session directory");
    let manifest = Manifest::started(
        "synthetic",
        "soak",
        "rgb",
        width,
        height,
        "calibration.toml",
    );
    runner::begin_recording(&out, &calibration, &manifest).expect("session files");

    let phase = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let (fds_at_start, start) = (sample().2, Instant::now());
    let sampler = {
        let (phase, done, delivered) = (Arc::clone(&phase), Arc::clone(&done), delivered);
        std::thread::spawn(move || {
            let mut peak = [0u64; 2];
            let mut fds_max = 0;
            while !done.load(Ordering::Relaxed) {
                let (rss, hwm, fds) = sample();
                let p = phase.load(Ordering::Relaxed) as usize;
                peak[p] = peak[p].max(rss);
                fds_max = fds_max.max(fds);
                println!(
                    "t={:>6.0}s {} rss={} MB peak={} MB fds={fds} frames_in={}",
                    start.elapsed().as_secs_f64(),
                    ["live", "post"][p],
                    rss / 1024,
                    hwm / 1024,
                    delivered.load(Ordering::Relaxed)
                );
                for _ in 0..100 {
                    if done.load(Ordering::Relaxed) {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
            (peak, fds_max)
        })
    };
    let reopen = || kinectd::source::replay::open_reader(&out_dir, &config.replay);
    // The live view's events are built and kept, as the service always does.
    let view = kinectd::view::ViewSink {
        hub: kinectd::view::hub::Hub::new(config.view.limits()),
    };
    let recorded = runner::record(Session {
        source: Box::new(source),
        calibration: &calibration,
        config: &config,
        register: true,
        recorder: Some(Box::new(recorder)),
        manifest: Some(&manifest),
        out: &out,
        stop: Arc::new(AtomicBool::new(false)),
        status: &view,
        prior: None,
    })
    .expect("the live part");
    let live_s = start.elapsed().as_secs_f64();
    phase.store(1, Ordering::Relaxed);
    let summary = runner::finish(
        recorded,
        &runner::Finish {
            reopen: &reopen,
            calibration: &calibration,
            config: &config,
            out: &out,
            acquisition: None,
            progress: kinectd::progress::ProgressMode::Quiet,
            status: &view,
        },
    )
    .expect("the post-session stage");
    done.store(true, Ordering::Relaxed);
    let (peak, fds_max) = sampler.join().expect("sampler");
    let (_, hwm, fds_end) = sample();
    let t = &summary.totals;
    println!(
        "live {live_s:.0} s: {} frames in, {} registered, {} dropped by the registration queue, \
         {} record-queue drops; post-session {:.0} s",
        t.frames_in,
        t.registered,
        t.drops.registration_queue,
        t.drops.record_queue,
        start.elapsed().as_secs_f64() - live_s
    );
    if let Some(p) = &summary.post {
        println!("map: {} points", p.map_points);
    }
    println!(
        "live view: {} keyframe points held for late joiners (budget {})",
        view.hub.points_held(),
        config.view.points_budget
    );
    println!(
        "peak resident memory: live {} MB, post-session {} MB (VmHWM {} MB); \
         file descriptors: {fds_at_start} at start, at most {fds_max}, {fds_end} at the end",
        peak[0] / 1024,
        peak[1] / 1024,
        hwm / 1024
    );
}
