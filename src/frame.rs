//! Frames as they travel through the pipeline: one RGB image and one depth
//! image taken (nearly) together, with their time.

use std::sync::Arc;

/// Seconds on the clock of the recording (host time for fakenect recordings
/// and live capture, dataset time for TUM folders). Not device ticks.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, serde::Serialize)]
pub struct Timestamp(pub f64);

/// The Kinect's 60 MHz frame clock, 32 bits, wrapping about every 71.6 s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct DeviceTicks(pub u32);

impl DeviceTicks {
    pub const HZ: f64 = 60_000_000.0;
}

/// An 8-bit RGB image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    #[inline]
    pub fn pixel(&self, u: usize, v: usize) -> [u8; 3] {
        let i = 3 * (v * self.width + u);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// What the samples of a depth image mean.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthUnits {
    /// Raw 11-bit Kinect disparity d' (eq. 14); 2047 = no data.
    RawDisparity,
    /// Depth along the optical axis in units of `1/per_metre` m; 0 = no data
    /// (TUM: `per_metre` = 5000; millimetres: 1000).
    Scaled { per_metre: f64 },
}

/// A 16-bit depth image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u16>,
    pub units: DepthUnits,
}

/// One RGB + depth pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Position in the source, from 0, counting every frame the source produced.
    pub index: usize,
    /// Time of the depth image.
    pub timestamp: Timestamp,
    /// Device clock of the depth and RGB images, where the source has one.
    pub depth_ticks: Option<DeviceTicks>,
    pub rgb_ticks: Option<DeviceTicks>,
    /// Time of the RGB image (equal to `timestamp` when the source has one time).
    pub rgb_timestamp: Timestamp,
    pub rgb: RgbImage,
    pub depth: DepthImage,
}

/// Frames are shared between the registration and recorder queues.
pub type SharedFrame = Arc<Frame>;
