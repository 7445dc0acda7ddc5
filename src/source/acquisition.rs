//! Live acquisition settings (`[acquisition]`): which Kinect, which video
//! stream, the rate kept, and the driver's queues. Plain data, apart from the
//! driver that reads it ([`super::freenect::driver`]).

use serde::{Deserialize, Serialize};

/// The video stream to pair with depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum VideoMode {
    Rgb,
    Ir,
}

impl TryFrom<String> for VideoMode {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "rgb" => Ok(VideoMode::Rgb),
            "ir" => Ok(VideoMode::Ir),
            "both" | "rgb+ir" | "ir+rgb" | "rgb,ir" | "ir,rgb" => Err(
                "the Kinect streams one video format at a time: RGB and IR are both video modes and cannot run together; \
                 choose acquisition.video = \"rgb\" or \"ir\""
                    .into(),
            ),
            other => Err(format!("acquisition.video = {other:?}: expected \"rgb\" or \"ir\"")),
        }
    }
}

impl From<VideoMode> for String {
    fn from(v: VideoMode) -> String {
        match v {
            VideoMode::Rgb => "rgb".into(),
            VideoMode::Ir => "ir".into(),
        }
    }
}

/// Live acquisition settings (`[acquisition]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AcquisitionConfig {
    /// Which Kinect, in libfreenect's order (`kinectd devices`).
    pub device_index: usize,
    pub video: VideoMode,
    /// Frames per second kept after pairing (the paper used 25; 30 keeps every frame).
    pub target_fps: f64,
    /// Depth and video images closer than this are one frame.
    pub pair_tolerance_ms: f64,
    /// No image for this long means the device is lost.
    pub lost_after_s: f64,
    /// Frames between the driver and the pipeline.
    pub queue_capacity: usize,
    /// Spare image buffers kept for reuse.
    pub buffer_pool: usize,
    /// Light the LED green while capturing.
    pub led: bool,
}

impl Default for AcquisitionConfig {
    fn default() -> Self {
        Self {
            device_index: 0,
            video: VideoMode::Rgb,
            target_fps: 25.0,
            pair_tolerance_ms: 2.0,
            lost_after_s: 2.0,
            queue_capacity: 8,
            buffer_pool: 64,
            led: true,
        }
    }
}

impl AcquisitionConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.target_fps > 0.0 && self.target_fps <= 30.0) {
            return Err(format!(
                "acquisition.target_fps = {} must be in (0, 30]: the Kinect delivers 30 Hz",
                self.target_fps
            ));
        }
        if !(self.pair_tolerance_ms > 0.0 && self.pair_tolerance_ms < 16.7) {
            return Err(format!(
                "acquisition.pair_tolerance_ms = {} must be in (0, 16.7): half a frame period",
                self.pair_tolerance_ms
            ));
        }
        if !(self.lost_after_s > 0.0 && self.lost_after_s.is_finite()) {
            return Err(format!(
                "acquisition.lost_after_s = {} must be positive",
                self.lost_after_s
            ));
        }
        if self.queue_capacity == 0 || self.queue_capacity > 1024 {
            return Err(format!(
                "acquisition.queue_capacity = {} must be 1..=1024",
                self.queue_capacity
            ));
        }
        if self.buffer_pool == 0 || self.buffer_pool > 4096 {
            return Err(format!(
                "acquisition.buffer_pool = {} must be 1..=4096 (spare image buffers: without one the driver could not hand a frame on)",
                self.buffer_pool
            ));
        }
        Ok(())
    }
}
