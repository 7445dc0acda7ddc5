//! libfreenect, bound by bindgen at build time, and the safe wrapper the rest
//! of kinectd uses. Every `unsafe` block of the crate is in this file.
//!
//! Linking: libfreenect is linked dynamically and the binary references only
//! the functions Debian's `fakenect` library also provides, because a Rust
//! binary binds all its symbols at start-up and would die at once under
//! fakenect otherwise. The functions fakenect lacks (device serials,
//! enabled subdevices, flags) are looked up at run time with `dlsym`
//! (`Optional`) and their absence is reported, not fatal.
//!
//! Threads: a [`Context`] and its [`Device`]s are not `Send`; the driver
//! thread creates, uses and drops them. libfreenect calls the frame
//! callbacks from inside [`Context::process_events`], on that same thread.

// The one module allowed `unsafe` (Cargo.toml [lints] denies it elsewhere).
#![allow(unsafe_code)]

use std::ffi::{c_char, c_int, c_void, CStr};
use std::marker::PhantomData;
use std::ptr::NonNull;
use std::time::Duration;

use crate::calibration::factory::FactoryData;

#[allow(
    non_upper_case_globals,
    non_camel_case_types,
    non_snake_case,
    dead_code,
    clippy::all
)]
mod sys {
    include!(concat!(env!("OUT_DIR"), "/freenect.rs"));
}

/// Errors from libfreenect.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FreenectError {
    #[error("libfreenect could not start (freenect_init returned {0}); is libusb usable on this machine?")]
    Init(i32),
    #[error("libfreenect could not open Kinect #{index} (freenect_open_device returned {code})")]
    Open { index: usize, code: i32 },
    #[error("libfreenect refused {what} (returned {code})")]
    Call { what: &'static str, code: i32 },
    #[error("libfreenect has no {0} mode at 640×480 (640×488 for IR)")]
    NoMode(&'static str),
    #[error("this libfreenect build has no {0} (fakenect's library lacks it)")]
    Missing(&'static str),
    #[error(
        "this libfreenect is fakenect's, which replays RGB video only: IR needs a real Kinect"
    )]
    FakenectRgbOnly,
}

/// A depth or video stream, for callbacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Depth,
    Video,
}

/// The video formats kinectd uses. The hardware streams one video format at
/// a time, so RGB and IR cannot run together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VideoFormat {
    /// 640×480, 3 bytes per pixel.
    Rgb,
    /// 640×488, 1 byte per pixel.
    Ir8,
}

/// A frame mode as libfreenect describes it.
#[derive(Clone, Copy)]
pub struct FrameMode {
    pub width: usize,
    pub height: usize,
    pub bytes: usize,
    pub framerate: u32,
    raw: sys::freenect_frame_mode,
}

impl std::fmt::Debug for FrameMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}×{} ({} bytes, {} Hz)",
            self.width, self.height, self.bytes, self.framerate
        )
    }
}

impl FrameMode {
    fn from_raw(raw: sys::freenect_frame_mode) -> Option<Self> {
        (raw.is_valid != 0 && raw.width > 0 && raw.height > 0 && raw.bytes > 0).then(|| Self {
            width: raw.width as usize,
            height: raw.height as usize,
            bytes: raw.bytes as usize,
            framerate: raw.framerate.max(0) as u32,
            raw,
        })
    }

    /// Raw 11-bit depth at 640×480.
    pub fn depth_11bit() -> Option<Self> {
        // SAFETY: a pure lookup in libfreenect's static mode table.
        let raw = unsafe {
            sys::freenect_find_depth_mode(
                sys::freenect_resolution::FREENECT_RESOLUTION_MEDIUM,
                sys::freenect_depth_format::FREENECT_DEPTH_11BIT,
            )
        };
        Self::from_raw(raw)
    }

    pub fn video(format: VideoFormat) -> Option<Self> {
        let fmt = match format {
            VideoFormat::Rgb => sys::freenect_video_format::FREENECT_VIDEO_RGB,
            VideoFormat::Ir8 => sys::freenect_video_format::FREENECT_VIDEO_IR_8BIT,
        };
        // SAFETY: a pure lookup in libfreenect's static mode table.
        let raw = unsafe {
            sys::freenect_find_video_mode(sys::freenect_resolution::FREENECT_RESOLUTION_MEDIUM, fmt)
        };
        Self::from_raw(raw)
    }
}

/// LED colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Led {
    Off,
    Green,
    Red,
    Yellow,
    BlinkGreen,
    BlinkRedYellow,
}

/// Tilt motor and accelerometer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltState {
    pub angle_deg: f64,
    /// Accelerometer, m/s², in the sensor frame.
    pub accel_mps2: [f64; 3],
    pub moving: bool,
}

/// Which parts of a Kinect an application opens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Subdevices {
    pub motor: bool,
    pub camera: bool,
    pub audio: bool,
}

impl Subdevices {
    fn to_flags(self) -> sys::freenect_device_flags {
        let mut f = 0;
        if self.motor {
            f |= sys::freenect_device_flags::FREENECT_DEVICE_MOTOR.0;
        }
        if self.camera {
            f |= sys::freenect_device_flags::FREENECT_DEVICE_CAMERA.0;
        }
        if self.audio {
            f |= sys::freenect_device_flags::FREENECT_DEVICE_AUDIO.0;
        }
        sys::freenect_device_flags(f)
    }

    fn from_flags(f: sys::freenect_device_flags) -> Self {
        Self {
            motor: f.0 & sys::freenect_device_flags::FREENECT_DEVICE_MOTOR.0 != 0,
            camera: f.0 & sys::freenect_device_flags::FREENECT_DEVICE_CAMERA.0 != 0,
            audio: f.0 & sys::freenect_device_flags::FREENECT_DEVICE_AUDIO.0 != 0,
        }
    }
}

/// libfreenect functions that fakenect's library lacks, resolved at run time.
struct Optional {
    lib: libloading::os::unix::Library,
}

type ListAttributes = unsafe extern "C" fn(
    *mut sys::freenect_context,
    *mut *mut sys::freenect_device_attributes,
) -> c_int;
type FreeAttributes = unsafe extern "C" fn(*mut sys::freenect_device_attributes);
type EnabledSubdevices =
    unsafe extern "C" fn(*mut sys::freenect_context) -> sys::freenect_device_flags;
type CopyRegistration =
    unsafe extern "C" fn(*mut sys::freenect_device) -> sys::freenect_registration;
type DestroyRegistration = unsafe extern "C" fn(*mut sys::freenect_registration) -> c_int;

impl Optional {
    fn load() -> Self {
        // `this()` is dlopen(NULL): the global symbol scope, which holds the
        // libfreenect the dynamic linker chose (the real one or fakenect's).
        Self {
            lib: libloading::os::unix::Library::this(),
        }
    }

    fn get<T: Copy>(&self, name: &'static str) -> Result<T, FreenectError> {
        let symbol = format!("{name}\0");
        // SAFETY: the type parameter is the exact C signature of `name` as
        // declared in libfreenect.h (the aliases above); the symbol is only
        // called while the library stays loaded, which is the process lifetime.
        unsafe {
            self.lib
                .get::<T>(symbol.as_bytes())
                .map(|s| *s)
                .map_err(|_| FreenectError::Missing(name))
        }
    }
}

extern "C" fn log_trampoline(
    _ctx: *mut sys::freenect_context,
    level: sys::freenect_loglevel,
    msg: *const c_char,
) {
    if msg.is_null() {
        return;
    }
    // SAFETY: libfreenect passes a NUL-terminated message valid for the call.
    let text = unsafe { CStr::from_ptr(msg) }.to_string_lossy();
    let text = text.trim_end();
    match level.0 {
        0 | 1 => tracing::error!(target: "libfreenect", "{text}"),
        2 => tracing::warn!(target: "libfreenect", "{text}"),
        3 | 4 => tracing::info!(target: "libfreenect", "{text}"),
        _ => tracing::debug!(target: "libfreenect", "{text}"),
    }
}

/// A libfreenect context (one per process is plenty).
pub struct Context {
    ptr: NonNull<sys::freenect_context>,
    optional: Optional,
    _not_send: PhantomData<*mut ()>,
}

impl Context {
    pub fn new() -> Result<Self, FreenectError> {
        let mut ptr: *mut sys::freenect_context = std::ptr::null_mut();
        // SAFETY: freenect_init writes a context pointer into `ptr`; a null
        // usb context asks libfreenect to create its own.
        let code = unsafe { sys::freenect_init(&mut ptr, std::ptr::null_mut()) };
        let ptr = NonNull::new(ptr)
            .filter(|_| code >= 0)
            .ok_or(FreenectError::Init(code))?;
        // SAFETY: `ptr` is the live context just created; the callback is a
        // plain extern "C" function that outlives it.
        unsafe {
            sys::freenect_set_log_level(ptr.as_ptr(), sys::freenect_loglevel::FREENECT_LOG_WARNING);
            sys::freenect_set_log_callback(ptr.as_ptr(), Some(log_trampoline));
        }
        Ok(Self {
            ptr,
            optional: Optional::load(),
            _not_send: PhantomData,
        })
    }

    /// The factory calibration of an open device (`freenect_copy_registration`,
    /// which fakenect's library lacks).
    pub fn factory_data(&self, device: &Device<'_>) -> Result<FactoryData, FreenectError> {
        let copy: CopyRegistration = self.optional.get("freenect_copy_registration")?;
        let destroy: DestroyRegistration = self.optional.get("freenect_destroy_registration")?;
        // SAFETY: the device is live; copy returns the registration by value
        // with three tables libfreenect allocated, which destroy frees once.
        unsafe {
            let mut reg = copy(device.ptr.as_ptr());
            let z = reg.zero_plane_info;
            let data = FactoryData {
                dcmos_emitter_dist_cm: f64::from(z.dcmos_emitter_dist),
                dcmos_rcmos_dist_cm: f64::from(z.dcmos_rcmos_dist),
                reference_distance_mm: f64::from(z.reference_distance),
                reference_pixel_size_mm: f64::from(z.reference_pixel_size),
                const_shift: reg.const_shift,
            };
            destroy(&mut reg);
            Ok(data)
        }
    }

    /// Whether this is fakenect's library (it lacks the device-attribute
    /// functions every libfreenect since 0.2 has).
    pub fn is_fakenect(&self) -> bool {
        self.optional
            .get::<ListAttributes>("freenect_list_device_attributes")
            .is_err()
    }

    /// Number of Kinects libfreenect sees.
    pub fn num_devices(&self) -> usize {
        // SAFETY: the context is live for `&self`.
        let n = unsafe { sys::freenect_num_devices(self.ptr.as_ptr()) };
        n.max(0) as usize
    }

    /// Camera serial numbers, in device index order.
    pub fn serials(&self) -> Result<Vec<String>, FreenectError> {
        let list: ListAttributes = self.optional.get("freenect_list_device_attributes")?;
        let free: FreeAttributes = self.optional.get("freenect_free_device_attributes")?;
        let mut head: *mut sys::freenect_device_attributes = std::ptr::null_mut();
        // SAFETY: list fills `head` with a linked list that libfreenect
        // allocated; we read it and hand it back to free exactly once.
        unsafe {
            let n = list(self.ptr.as_ptr(), &mut head);
            if n < 0 {
                return Err(FreenectError::Call {
                    what: "freenect_list_device_attributes",
                    code: n,
                });
            }
            let mut out = Vec::new();
            let mut node = head;
            while !node.is_null() {
                let serial = (*node).camera_serial;
                out.push(if serial.is_null() {
                    String::new()
                } else {
                    CStr::from_ptr(serial).to_string_lossy().into_owned()
                });
                node = (*node).next;
            }
            if !head.is_null() {
                free(head);
            }
            Ok(out)
        }
    }

    /// Chooses the parts of the Kinect the next `open` opens.
    pub fn select_subdevices(&self, which: Subdevices) {
        // SAFETY: the context is live for `&self`.
        unsafe { sys::freenect_select_subdevices(self.ptr.as_ptr(), which.to_flags()) }
    }

    /// The parts the last `open` actually opened.
    pub fn enabled_subdevices(&self) -> Result<Subdevices, FreenectError> {
        let enabled: EnabledSubdevices = self.optional.get("freenect_enabled_subdevices")?;
        // SAFETY: the signature matches libfreenect.h; the context is live.
        Ok(Subdevices::from_flags(unsafe {
            enabled(self.ptr.as_ptr())
        }))
    }

    /// Opens Kinect number `index`.
    pub fn open(&self, index: usize) -> Result<Device<'_>, FreenectError> {
        let mut dev: *mut sys::freenect_device = std::ptr::null_mut();
        let idx = c_int::try_from(index).map_err(|_| FreenectError::Open { index, code: -1 })?;
        // SAFETY: the context is live; libfreenect writes the device pointer.
        let code = unsafe { sys::freenect_open_device(self.ptr.as_ptr(), &mut dev, idx) };
        let ptr = NonNull::new(dev)
            .filter(|_| code >= 0)
            .ok_or(FreenectError::Open { index, code })?;
        Ok(Device {
            ptr,
            _ctx: PhantomData,
            handler: None,
            depth_bytes: 0,
            video_bytes: 0,
            depth_on: false,
            video_on: false,
        })
    }

    /// Runs libfreenect's USB event loop once (callbacks fire inside).
    /// Returns libfreenect's negative code when the device is gone or, under
    /// fakenect, the recording has ended.
    pub fn process_events(&self, timeout: Duration) -> Result<(), i32> {
        let mut tv = sys::timeval {
            tv_sec: timeout.as_secs() as _,
            tv_usec: timeout.subsec_micros().into(),
        };
        // SAFETY: the context is live; `tv` outlives the call.
        let code = unsafe { sys::freenect_process_events_timeout(self.ptr.as_ptr(), &mut tv) };
        if code < 0 {
            Err(code)
        } else {
            Ok(())
        }
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        // SAFETY: every Device borrowed the context and is dropped by now.
        unsafe {
            sys::freenect_shutdown(self.ptr.as_ptr());
        }
    }
}

/// What a device calls with each frame: the stream, its bytes (valid only
/// during the call) and the 60 MHz device timestamp.
pub type FrameHandler = Box<dyn FnMut(Stream, &[u8], u32)>;

/// State reachable from the C callbacks through `freenect_set_user`.
struct HandlerSlot {
    handler: FrameHandler,
    depth_bytes: usize,
    video_bytes: usize,
}

fn dispatch(dev: *mut sys::freenect_device, data: *mut c_void, ts: u32, stream: Stream) {
    // SAFETY: the user pointer is the HandlerSlot the Device set before
    // starting the streams and keeps alive until they are stopped; the
    // buffer holds `*_bytes` bytes of the current mode for this call.
    unsafe {
        let slot = sys::freenect_get_user(dev) as *mut HandlerSlot;
        if slot.is_null() || data.is_null() {
            return;
        }
        let slot = &mut *slot;
        let len = match stream {
            Stream::Depth => slot.depth_bytes,
            Stream::Video => slot.video_bytes,
        };
        let bytes = std::slice::from_raw_parts(data as *const u8, len);
        // A panic must not unwind into C.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            (slot.handler)(stream, bytes, ts);
        }));
    }
}

extern "C" fn depth_trampoline(dev: *mut sys::freenect_device, data: *mut c_void, ts: u32) {
    dispatch(dev, data, ts, Stream::Depth);
}

extern "C" fn video_trampoline(dev: *mut sys::freenect_device, data: *mut c_void, ts: u32) {
    dispatch(dev, data, ts, Stream::Video);
}

/// An open Kinect. Closed, streams stopped, on drop.
pub struct Device<'ctx> {
    ptr: NonNull<sys::freenect_device>,
    _ctx: PhantomData<&'ctx Context>,
    handler: Option<Box<HandlerSlot>>,
    depth_bytes: usize,
    video_bytes: usize,
    depth_on: bool,
    video_on: bool,
}

impl Device<'_> {
    pub fn set_depth_mode(&mut self, mode: &FrameMode) -> Result<(), FreenectError> {
        // SAFETY: the device is live; the mode came from libfreenect's table.
        let code = unsafe { sys::freenect_set_depth_mode(self.ptr.as_ptr(), mode.raw) };
        self.depth_bytes = mode.bytes;
        (code >= 0).then_some(()).ok_or(FreenectError::Call {
            what: "the depth mode",
            code,
        })
    }

    pub fn set_video_mode(&mut self, mode: &FrameMode) -> Result<(), FreenectError> {
        // SAFETY: as above.
        let code = unsafe { sys::freenect_set_video_mode(self.ptr.as_ptr(), mode.raw) };
        self.video_bytes = mode.bytes;
        (code >= 0).then_some(()).ok_or(FreenectError::Call {
            what: "the video mode",
            code,
        })
    }

    /// Starts depth and video with `handler` receiving every frame. Set the
    /// modes first.
    pub fn start(&mut self, handler: FrameHandler) -> Result<(), FreenectError> {
        let mut slot = Box::new(HandlerSlot {
            handler,
            depth_bytes: self.depth_bytes,
            video_bytes: self.video_bytes,
        });
        let user = &mut *slot as *mut HandlerSlot as *mut c_void;
        self.handler = Some(slot);
        // SAFETY: `user` points into the boxed slot owned by self, which
        // lives until `stop` has run (see Drop); the trampolines match the
        // callback types of libfreenect.h.
        unsafe {
            sys::freenect_set_user(self.ptr.as_ptr(), user);
            sys::freenect_set_depth_callback(self.ptr.as_ptr(), Some(depth_trampoline));
            sys::freenect_set_video_callback(self.ptr.as_ptr(), Some(video_trampoline));
            let code = sys::freenect_start_depth(self.ptr.as_ptr());
            if code < 0 {
                return Err(FreenectError::Call {
                    what: "starting depth",
                    code,
                });
            }
            self.depth_on = true;
            let code = sys::freenect_start_video(self.ptr.as_ptr());
            if code < 0 {
                return Err(FreenectError::Call {
                    what: "starting video",
                    code,
                });
            }
            self.video_on = true;
        }
        Ok(())
    }

    /// Stops both streams (also done on drop).
    pub fn stop(&mut self) {
        // SAFETY: the device is live; stopping a stopped stream is skipped.
        unsafe {
            if self.depth_on {
                sys::freenect_stop_depth(self.ptr.as_ptr());
                self.depth_on = false;
            }
            if self.video_on {
                sys::freenect_stop_video(self.ptr.as_ptr());
                self.video_on = false;
            }
        }
    }

    pub fn set_led(&self, led: Led) -> Result<(), FreenectError> {
        let option = match led {
            Led::Off => sys::freenect_led_options::LED_OFF,
            Led::Green => sys::freenect_led_options::LED_GREEN,
            Led::Red => sys::freenect_led_options::LED_RED,
            Led::Yellow => sys::freenect_led_options::LED_YELLOW,
            Led::BlinkGreen => sys::freenect_led_options::LED_BLINK_GREEN,
            Led::BlinkRedYellow => sys::freenect_led_options::LED_BLINK_RED_YELLOW,
        };
        // SAFETY: the device is live.
        let code = unsafe { sys::freenect_set_led(self.ptr.as_ptr(), option) };
        (code >= 0).then_some(()).ok_or(FreenectError::Call {
            what: "the LED",
            code,
        })
    }

    /// Reads the tilt motor and accelerometer.
    pub fn tilt_state(&self) -> Result<TiltState, FreenectError> {
        // SAFETY: the device is live; libfreenect returns a pointer into the
        // device's own state, valid until the next update, read at once.
        unsafe {
            let code = sys::freenect_update_tilt_state(self.ptr.as_ptr());
            if code < 0 {
                return Err(FreenectError::Call {
                    what: "reading the tilt state",
                    code,
                });
            }
            let state = sys::freenect_get_tilt_state(self.ptr.as_ptr());
            if state.is_null() {
                return Err(FreenectError::Call {
                    what: "reading the tilt state",
                    code: -1,
                });
            }
            let (mut x, mut y, mut z) = (0.0, 0.0, 0.0);
            sys::freenect_get_mks_accel(state, &mut x, &mut y, &mut z);
            let status = sys::freenect_get_tilt_status(state);
            Ok(TiltState {
                angle_deg: sys::freenect_get_tilt_degs(state),
                accel_mps2: [x, y, z],
                moving: status == sys::freenect_tilt_status_code::TILT_STATUS_MOVING,
            })
        }
    }
}

impl Drop for Device<'_> {
    fn drop(&mut self) {
        self.stop();
        // SAFETY: streams are stopped, so no callback can run any more; the
        // user pointer is cleared before the slot it points to is freed.
        unsafe {
            sys::freenect_set_user(self.ptr.as_ptr(), std::ptr::null_mut());
            sys::freenect_close_device(self.ptr.as_ptr());
        }
        self.handler = None;
    }
}
