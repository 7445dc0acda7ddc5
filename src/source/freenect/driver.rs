//! The driver thread: it owns the libfreenect context and device, runs the
//! USB event loop, copies each image into a pooled buffer inside the
//! callback, pairs depth with video by device timestamp, decimates to the
//! target rate ([`super::pairing`]) and hands complete frames to
//! [`FreenectSource`], which the pipeline reads like any other source.
//!
//! A negative return from the event loop (the device was unplugged; under
//! fakenect, the recording ended) or no image for `lost_after_s` means the
//! device is lost: the source then reports [`SourceError::DeviceLost`] with
//! the serial, after every frame already delivered.

use std::cell::RefCell;
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use serde::Serialize;
use tracing::{error, info, warn};

use super::ffi::{Context, FrameMode, FreenectError, Led, Stream, Subdevices, VideoFormat};
use super::pairing::{Paired, Pairer, PairingCounts, Pending};
use crate::frame::{
    Buffer, BufferPool, DepthImage, DepthUnits, DeviceTicks, Frame, RgbImage, Timestamp,
};
use crate::source::{FrameSource, SourceError, SourceInfo, SourceKind};

pub use crate::source::acquisition::{AcquisitionConfig, VideoMode};

/// Why a device could not be used.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    #[error("no Kinect found (libfreenect sees {found} device(s), index {index} was asked for); is it plugged in and powered?")]
    NoDevice { index: usize, found: usize },
    #[error(
        "permission denied opening the Kinect at {}: install the udev rules in udev/ (see udev/README.md) and join the group `kinect`",
        node.display()
    )]
    PermissionDenied { node: PathBuf },
    #[error(transparent)]
    Freenect(#[from] FreenectError),
    #[error("the driver thread stopped before the device was ready")]
    Died,
}

/// What the driver found when it opened the device.
#[derive(Debug, Clone, Serialize)]
pub struct DeviceInfo {
    pub serial: String,
    pub depth_width: usize,
    pub depth_height: usize,
    pub video: VideoMode,
    pub video_width: usize,
    pub video_height: usize,
    /// Accelerometer at start, m/s² (gravity in the sensor frame).
    pub accel_mps2: Option<[f64; 3]>,
    pub tilt_deg: Option<f64>,
}

/// Counters of the driver thread.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DriverStats {
    pub pairing: PairingCounts,
    /// Frames lost because the pipeline did not take them in time (an ERROR:
    /// they were never recorded).
    pub queue_drops: u64,
    /// Images whose buffer had to be allocated (the pool was empty): a few
    /// at start, none in steady state.
    pub buffer_allocations: u64,
    /// Images of an unexpected size, skipped.
    pub bad_images: u64,
}

enum Event {
    Frame(Frame),
    Lost(String),
}

/// The live Kinect as a [`FrameSource`].
pub struct FreenectSource {
    info: SourceInfo,
    device: DeviceInfo,
    rx: Receiver<Event>,
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<DriverStats>>,
    thread: Option<JoinHandle<()>>,
}

impl FreenectSource {
    /// Opens the Kinect and starts streaming; returns once frames can flow.
    pub fn open(config: &AcquisitionConfig) -> Result<Self, DriverError> {
        let (ready_tx, ready_rx) = bounded::<Result<DeviceInfo, DriverError>>(1);
        let (tx, rx) = bounded::<Event>(config.queue_capacity);
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(DriverStats::default()));
        let thread = {
            let (config, stop, stats) = (config.clone(), Arc::clone(&stop), Arc::clone(&stats));
            std::thread::Builder::new()
                .name("driver".into())
                .spawn(move || run_driver(&config, &tx, &stop, &stats, &ready_tx))
                .map_err(|_| DriverError::Died)?
        };
        let device = match ready_rx.recv() {
            Ok(Ok(info)) => info,
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e);
            }
            Err(_) => {
                let _ = thread.join();
                return Err(DriverError::Died);
            }
        };
        let info = SourceInfo {
            kind: SourceKind::Device,
            path: None,
            frames: None,
            unpaired_rgb: 0,
            unpaired_depth: 0,
            depth_only: 0,
            groundtruth: None,
            live: true,
            device_serial: Some(device.serial.clone()),
        };
        Ok(Self {
            info,
            device,
            rx,
            stop,
            stats,
            thread: Some(thread),
        })
    }

    pub fn device(&self) -> &DeviceInfo {
        &self.device
    }

    /// A snapshot of the driver's counters.
    pub fn stats(&self) -> DriverStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// The driver's counters, readable after the source has moved into the pipeline.
    pub fn stats_handle(&self) -> Arc<Mutex<DriverStats>> {
        Arc::clone(&self.stats)
    }
}

impl FrameSource for FreenectSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        match self.rx.recv() {
            Ok(Event::Frame(f)) => Ok(Some(f)),
            Ok(Event::Lost(reason)) => Err(SourceError::DeviceLost {
                serial: self.device.serial.clone(),
                reason,
            }),
            Err(_) => Ok(None),
        }
    }
}

impl Drop for FreenectSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Let the driver finish a blocked hand-over.
        while self.rx.try_recv().is_ok() {}
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The Kinect's USB product ids (Xbox 360 1414/1473, Kinect for Windows).
const KINECT_PRODUCTS: [&str; 6] = ["02ae", "02ad", "02b0", "02bf", "02be", "02c2"];

/// A Kinect USB device node this user cannot open, if there is one.
pub fn usb_permission_problem() -> Option<PathBuf> {
    let entries = std::fs::read_dir("/sys/bus/usb/devices").ok()?;
    for e in entries.flatten() {
        let dir = e.path();
        let read = |f: &str| {
            std::fs::read_to_string(dir.join(f))
                .ok()
                .map(|s| s.trim().to_owned())
        };
        let (Some(vendor), Some(product)) = (read("idVendor"), read("idProduct")) else {
            continue;
        };
        if vendor != "045e" || !KINECT_PRODUCTS.contains(&product.as_str()) {
            continue;
        }
        let (Some(bus), Some(dev)) = (read("busnum"), read("devnum")) else {
            continue;
        };
        let (Ok(bus), Ok(dev)) = (bus.parse::<u32>(), dev.parse::<u32>()) else {
            continue;
        };
        let node = PathBuf::from(format!("/dev/bus/usb/{bus:03}/{dev:03}"));
        if let Err(err) = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&node)
        {
            if err.kind() == std::io::ErrorKind::PermissionDenied {
                return Some(node);
            }
        }
    }
    None
}

/// Per-image work inside the libfreenect callback: copy the image into a
/// pooled buffer and pair it ([`Self::on_image`]); then the frames it
/// completes, if kept ([`Self::next_frame`]).
pub struct Assembler {
    pairer: Pairer<Buffer<u16>, Buffer<u8>>,
    depth_pool: Arc<BufferPool<u16>>,
    video_pool: Arc<BufferPool<u8>>,
    depth_size: (usize, usize),
    video_size: (usize, usize),
    video: VideoMode,
    next_index: usize,
    pub stats: DriverStats,
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl Assembler {
    /// For depth of `depth_size` and video of `video_size` pixels, keeping
    /// `pool` spare buffers of each.
    pub fn new(
        config: &AcquisitionConfig,
        depth_size: (usize, usize),
        video_size: (usize, usize),
    ) -> Self {
        // At least 1: `AcquisitionConfig::validate` refuses 0.
        let pool = config.buffer_pool;
        Self {
            pairer: Pairer::new(config.pair_tolerance_ms * 1e-3, config.target_fps),
            depth_pool: BufferPool::new(depth_size.0 * depth_size.1, pool),
            video_pool: BufferPool::new(video_size.0 * video_size.1 * 3, pool),
            depth_size,
            video_size,
            video: config.video,
            next_index: 0,
            stats: DriverStats::default(),
        }
    }

    /// One image from libfreenect: `bytes` as delivered (11-bit depth as
    /// host-order u16; RGB 3 bytes or IR 1 byte per pixel), `ticks` its
    /// device timestamp.
    pub fn on_image(&mut self, stream: Stream, bytes: &[u8], ticks: u32) {
        let host_time_s = now_s();
        let ticks = DeviceTicks(ticks);
        match stream {
            Stream::Depth => {
                let (mut buf, reused) = self.depth_pool.take();
                if bytes.len() != 2 * buf.len() {
                    self.stats.bad_images += 1;
                    return;
                }
                self.stats.buffer_allocations += u64::from(!reused);
                for (d, c) in buf.iter_mut().zip(bytes.chunks_exact(2)) {
                    *d = u16::from_le_bytes([c[0], c[1]]);
                }
                self.pairer.push_depth(Pending {
                    ticks,
                    host_time_s,
                    image: buf,
                });
            }
            Stream::Video => {
                let (mut buf, reused) = self.video_pool.take();
                let expected = match self.video {
                    VideoMode::Rgb => buf.len(),
                    VideoMode::Ir => buf.len() / 3,
                };
                if bytes.len() != expected {
                    self.stats.bad_images += 1;
                    return;
                }
                self.stats.buffer_allocations += u64::from(!reused);
                match self.video {
                    VideoMode::Rgb => buf.copy_from_slice(bytes),
                    // IR is kept as a grey RGB image so that every consumer reads it.
                    VideoMode::Ir => {
                        for (px, &g) in buf.chunks_exact_mut(3).zip(bytes) {
                            px.fill(g);
                        }
                    }
                }
                self.pairer.push_video(Pending {
                    ticks,
                    host_time_s,
                    image: buf,
                });
            }
        }
        self.stats.pairing = self.pairer.counts;
    }

    /// The next frame the images so far completed and kept, oldest first.
    pub fn next_frame(&mut self) -> Option<Frame> {
        let Paired { depth: d, video } = self.pairer.pop()?;
        let frame = Frame {
            index: self.next_index,
            timestamp: Timestamp(d.host_time_s),
            depth_ticks: Some(d.ticks),
            rgb_ticks: video.as_ref().map(|v| v.ticks),
            rgb_timestamp: Timestamp(video.as_ref().map_or(d.host_time_s, |v| v.host_time_s)),
            rgb: video.map(|v| RgbImage {
                width: self.video_size.0,
                height: self.video_size.1,
                data: v.image,
            }),
            depth: DepthImage {
                width: self.depth_size.0,
                height: self.depth_size.1,
                data: d.image,
                units: DepthUnits::RawDisparity,
            },
        };
        self.next_index += 1;
        Some(frame)
    }
}

/// The driver thread's side of the callback: assemble, hand over, count.
struct Collector {
    assembler: Assembler,
    tx: Sender<Event>,
    stats: Arc<Mutex<DriverStats>>,
    last_image: Instant,
}

impl Collector {
    fn on_image(&mut self, stream: Stream, bytes: &[u8], ticks: u32) {
        self.last_image = Instant::now();
        self.assembler.on_image(stream, bytes, ticks);
        while let Some(frame) = self.assembler.next_frame() {
            let index = frame.index;
            match self.tx.try_send(Event::Frame(frame)) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => {
                    self.assembler.stats.queue_drops += 1;
                    error!("driver queue full: frame {index} lost before it could be recorded");
                }
                Err(TrySendError::Disconnected(_)) => {}
            }
        }
        if let Ok(mut s) = self.stats.try_lock() {
            s.clone_from(&self.assembler.stats);
        }
    }
}

fn run_driver(
    config: &AcquisitionConfig,
    tx: &Sender<Event>,
    stop: &AtomicBool,
    stats: &Arc<Mutex<DriverStats>>,
    ready: &Sender<Result<DeviceInfo, DriverError>>,
) {
    let ctx = match Context::new() {
        Ok(c) => c,
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return;
        }
    };
    let found = ctx.num_devices();
    if config.device_index >= found {
        let _ = ready.send(Err(DriverError::NoDevice {
            index: config.device_index,
            found,
        }));
        return;
    }
    let serial = match ctx.serials() {
        Ok(list) => list
            .get(config.device_index)
            .cloned()
            .filter(|s| !s.is_empty())
            .unwrap_or_else(|| "unknown".into()),
        Err(e) => {
            info!("device serial not available: {e}");
            "unknown".into()
        }
    };
    ctx.select_subdevices(Subdevices {
        motor: true,
        camera: true,
        audio: false,
    });
    let mut dev = match ctx.open(config.device_index) {
        Ok(d) => d,
        Err(e) => {
            let err = usb_permission_problem().map_or(DriverError::Freenect(e), |node| {
                DriverError::PermissionDenied { node }
            });
            let _ = ready.send(Err(err));
            return;
        }
    };
    let format = match config.video {
        VideoMode::Rgb => VideoFormat::Rgb,
        VideoMode::Ir => VideoFormat::Ir8,
    };
    if format == VideoFormat::Ir8 && ctx.is_fakenect() {
        // fakenect asserts (and so aborts the process) on any video mode
        // but RGB.
        let _ = ready.send(Err(FreenectError::FakenectRgbOnly.into()));
        return;
    }
    let modes = FrameMode::depth_11bit()
        .ok_or(FreenectError::NoMode("11-bit depth"))
        .and_then(|d| {
            FrameMode::video(format)
                .ok_or(FreenectError::NoMode("video"))
                .map(|v| (d, v))
        });
    let (depth_mode, video_mode) = match modes.and_then(|(d, v)| {
        dev.set_depth_mode(&d)?;
        dev.set_video_mode(&v)?;
        Ok((d, v))
    }) {
        Ok(m) => m,
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return;
        }
    };
    let tilt = dev.tilt_state().ok();
    let collector = Rc::new(RefCell::new(Collector {
        assembler: Assembler::new(
            config,
            (depth_mode.width, depth_mode.height),
            (video_mode.width, video_mode.height),
        ),
        tx: tx.clone(),
        stats: Arc::clone(stats),
        last_image: Instant::now(),
    }));
    let handler = {
        let collector = Rc::clone(&collector);
        Box::new(move |stream: Stream, bytes: &[u8], ticks: u32| {
            collector.borrow_mut().on_image(stream, bytes, ticks);
        })
    };
    if let Err(e) = dev.start(handler) {
        let _ = ready.send(Err(e.into()));
        return;
    }
    if config.led {
        if let Err(e) = dev.set_led(Led::Green) {
            warn!("LED: {e}");
        }
    }
    let info = DeviceInfo {
        serial: serial.clone(),
        depth_width: depth_mode.width,
        depth_height: depth_mode.height,
        video: config.video,
        video_width: video_mode.width,
        video_height: video_mode.height,
        accel_mps2: tilt.map(|t| t.accel_mps2),
        tilt_deg: tilt.map(|t| t.angle_deg),
    };
    info!(serial = %serial, "Kinect #{} streaming depth {:?} and video {:?}", config.device_index, depth_mode, video_mode);
    let _ = ready.send(Ok(info));
    let lost_after = Duration::from_secs_f64(config.lost_after_s);
    let mut lost = None;
    while !stop.load(Ordering::Relaxed) {
        if let Err(code) = ctx.process_events(Duration::from_millis(100)) {
            lost = Some(format!("libfreenect's event loop returned {code}: the device was unplugged (under fakenect: the recording ended)"));
            break;
        }
        let quiet = collector.borrow().last_image.elapsed();
        if quiet > lost_after {
            lost = Some(format!("no image for {:.1} s", quiet.as_secs_f64()));
            break;
        }
    }
    if let Ok(mut s) = stats.lock() {
        *s = collector.borrow().assembler.stats.clone();
    }
    if config.led && lost.is_none() {
        let _ = dev.set_led(Led::Yellow);
    }
    drop(dev);
    drop(ctx);
    if let Some(reason) = lost {
        error!(serial = %serial, "Kinect lost: {reason}");
        // Blocking: the pipeline must see every frame before the loss.
        let _ = tx.send(Event::Lost(reason));
    }
}

/// One Kinect as `kinectd devices` lists it.
#[derive(Debug, Clone)]
pub struct Listing {
    pub index: usize,
    /// The camera serial, or why it is not known.
    pub serial: Result<String, String>,
    /// Whether opening it (camera and motor) succeeded.
    pub opened: Result<(), String>,
    /// The subdevices libfreenect reports open, or why it cannot say.
    pub subdevices: Result<Subdevices, String>,
}

/// How many Kinects libfreenect sees, without opening any.
pub fn device_count() -> Result<usize, DriverError> {
    Ok(Context::new()?.num_devices())
}

/// Enumerates the Kinects libfreenect sees, opening each in turn.
pub fn list_devices() -> Result<Vec<Listing>, DriverError> {
    let ctx = Context::new()?;
    let n = ctx.num_devices();
    let serials = ctx.serials().map_err(|e| e.to_string());
    let mut out = Vec::with_capacity(n);
    for index in 0..n {
        let serial = match &serials {
            Ok(list) => list
                .get(index)
                .cloned()
                .filter(|s| !s.is_empty())
                .ok_or_else(|| "not reported".to_owned()),
            Err(e) => Err(e.clone()),
        };
        ctx.select_subdevices(Subdevices {
            motor: true,
            camera: true,
            audio: false,
        });
        let (opened, subdevices) = match ctx.open(index) {
            Ok(dev) => {
                let sub = ctx.enabled_subdevices().map_err(|e| e.to_string());
                drop(dev);
                (Ok(()), sub)
            }
            Err(e) => {
                let why = usb_permission_problem().map_or_else(
                    || e.to_string(),
                    |node| DriverError::PermissionDenied { node }.to_string(),
                );
                (Err(why), Err("not opened".to_owned()))
            }
        };
        out.push(Listing {
            index,
            serial,
            opened,
            subdevices,
        });
    }
    Ok(out)
}

/// The serial and factory data of Kinect `index`.
pub fn factory_data(
    index: usize,
) -> Result<(String, crate::calibration::factory::FactoryData), DriverError> {
    let ctx = Context::new()?;
    let serial = ctx
        .serials()
        .ok()
        .and_then(|s| s.get(index).cloned())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| format!("#{index}"));
    ctx.select_subdevices(Subdevices {
        motor: false,
        camera: true,
        audio: false,
    });
    let dev = ctx.open(index)?;
    let data = ctx.factory_data(&dev)?;
    drop(dev);
    Ok((serial, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One image in; the frame it completes, if any.
    fn push(a: &mut Assembler, stream: Stream, bytes: &[u8], ticks: u32) -> Option<Frame> {
        a.on_image(stream, bytes, ticks);
        a.next_frame()
    }

    fn depth_bytes(v: u16) -> Vec<u8> {
        std::iter::repeat_n(v.to_le_bytes(), 640 * 480)
            .flatten()
            .collect()
    }

    #[test]
    fn assembler_pairs_copies_and_reuses_buffers() {
        let cfg = AcquisitionConfig {
            target_fps: 30.0,
            ..AcquisitionConfig::default()
        };
        let mut a = Assembler::new(&cfg, (640, 480), (640, 480));
        let rgb = vec![7u8; 640 * 480 * 3];
        let mut frames = Vec::new();
        for k in 0..10u32 {
            let t = k.wrapping_mul(2_000_000).wrapping_sub(5_000_000); // wraps at k = 3
            assert!(push(&mut a, Stream::Video, &rgb, t).is_none());
            let depth = depth_bytes(700 + k as u16);
            let f = push(&mut a, Stream::Depth, &depth, t.wrapping_add(30_000))
                .expect("paired within 2 ms");
            assert_eq!(f.depth.data[12345], 700 + k as u16);
            assert_eq!(f.rgb.as_ref().expect("paired").data[999], 7);
            assert_eq!(f.index, k as usize);
            frames.push(f);
            frames.truncate(1); // the pipeline lets frames go
        }
        // Two buffers of each stream in flight at most: the rest were reused.
        assert!(a.stats.buffer_allocations <= 4, "{:?}", a.stats);
        assert_eq!(a.stats.pairing.kept, 10);
        // A wrongly sized image is counted, not copied.
        assert!(push(&mut a, Stream::Depth, &[0u8; 10], 0).is_none());
        assert_eq!(a.stats.bad_images, 1);
    }

    #[test]
    fn ir_video_becomes_grey_rgb() {
        let cfg = AcquisitionConfig {
            video: VideoMode::Ir,
            target_fps: 30.0,
            ..AcquisitionConfig::default()
        };
        let mut a = Assembler::new(&cfg, (640, 480), (640, 488));
        let ir: Vec<u8> = (0..640 * 488).map(|i| (i % 251) as u8).collect();
        a.on_image(Stream::Video, &ir, 100);
        let f = push(&mut a, Stream::Depth, &depth_bytes(800), 100).unwrap();
        let rgb = f.rgb.expect("paired");
        assert_eq!((rgb.width, rgb.height), (640, 488));
        assert_eq!(rgb.pixel(5, 0), [5, 5, 5]);
    }

    #[test]
    fn video_mode_rejects_rgb_and_ir_together() {
        let err = VideoMode::try_from("rgb+ir".to_owned()).unwrap_err();
        assert!(err.contains("one video format at a time"), "{err}");
        assert_eq!(VideoMode::try_from("IR".to_owned()).unwrap(), VideoMode::Ir);
    }
}
