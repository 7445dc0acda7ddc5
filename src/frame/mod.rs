//! Frames as they travel through the pipeline: one RGB image and one depth
//! image taken (nearly) together, with their time.

pub mod image;
pub mod pnm;

use std::fmt;
use std::ops::{Deref, DerefMut};
use std::sync::Arc;

use crossbeam_channel::{bounded, Receiver, Sender};

/// A pool of image buffers that the live driver reuses: a frame's buffers go
/// back to the pool when the last holder of the frame drops it, so that in
/// steady state the driver copies each image into memory that already exists.
pub struct BufferPool<T> {
    free_tx: Sender<Vec<T>>,
    free_rx: Receiver<Vec<T>>,
    len: usize,
}

impl<T: Copy + Default + Send + 'static> BufferPool<T> {
    /// A pool of buffers of `len` elements, keeping at most `capacity` spare.
    pub fn new(len: usize, capacity: usize) -> Arc<Self> {
        let (free_tx, free_rx) = bounded(capacity.max(1));
        Arc::new(Self {
            free_tx,
            free_rx,
            len,
        })
    }

    /// A buffer of `len` elements (contents unspecified): a spare one when
    /// there is one, else newly allocated. The flag says which.
    pub fn take(self: &Arc<Self>) -> (Buffer<T>, bool) {
        let (vec, reused) = match self.free_rx.try_recv() {
            Ok(v) => (v, true),
            Err(_) => (vec![T::default(); self.len], false),
        };
        (
            Buffer {
                vec,
                pool: Some(Arc::clone(self)),
            },
            reused,
        )
    }

    /// Spare buffers waiting in the pool.
    pub fn spare(&self) -> usize {
        self.free_rx.len()
    }
}

/// Image samples: a vector that, when it came from a [`BufferPool`], returns
/// to it on drop instead of being freed.
pub struct Buffer<T: Send + 'static> {
    vec: Vec<T>,
    pool: Option<Arc<BufferPool<T>>>,
}

impl<T: Send + 'static> Drop for Buffer<T> {
    fn drop(&mut self) {
        if let Some(pool) = self.pool.take() {
            if self.vec.len() == pool.len {
                // A full pool lets the buffer go.
                let _ = pool.free_tx.try_send(std::mem::take(&mut self.vec));
            }
        }
    }
}

impl<T: Send + 'static> Deref for Buffer<T> {
    type Target = Vec<T>;
    fn deref(&self) -> &Vec<T> {
        &self.vec
    }
}

impl<T: Send + 'static> DerefMut for Buffer<T> {
    fn deref_mut(&mut self) -> &mut Vec<T> {
        &mut self.vec
    }
}

impl<T: Send + 'static> From<Vec<T>> for Buffer<T> {
    fn from(vec: Vec<T>) -> Self {
        Self { vec, pool: None }
    }
}

impl<T: Send + 'static> FromIterator<T> for Buffer<T> {
    fn from_iter<I: IntoIterator<Item = T>>(iter: I) -> Self {
        Vec::from_iter(iter).into()
    }
}

impl<'a, T: Send + 'static> IntoIterator for &'a Buffer<T> {
    type Item = &'a T;
    type IntoIter = std::slice::Iter<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.vec.iter()
    }
}

impl<T: Clone + Send + 'static> Clone for Buffer<T> {
    /// A copy of the samples, not tied to any pool.
    fn clone(&self) -> Self {
        Self {
            vec: self.vec.clone(),
            pool: None,
        }
    }
}

impl<T: PartialEq + Send + 'static> PartialEq for Buffer<T> {
    fn eq(&self, other: &Self) -> bool {
        self.vec == other.vec
    }
}

impl<T: Send + 'static> fmt::Debug for Buffer<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Buffer({} samples)", self.vec.len())
    }
}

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
    pub data: Buffer<u8>,
}

impl RgbImage {
    #[inline]
    pub fn pixel(&self, u: usize, v: usize) -> [u8; 3] {
        let i = 3 * (v * self.width + u);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// The raw 11-bit value the Kinect reports where it has no depth.
pub const RAW_DISPARITY_NO_DATA: u16 = 2047;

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
    pub data: Buffer<u16>,
    pub units: DepthUnits,
}

/// One RGB + depth pair, or a depth image alone (a depth-only frame: the
/// colour stream had no image near it, see [`crate::source::pairing`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Position in the source, from 0, counting every frame the source produced.
    pub index: usize,
    /// Time of the depth image.
    pub timestamp: Timestamp,
    /// Device clock of the depth and RGB images, where the source has one.
    pub depth_ticks: Option<DeviceTicks>,
    pub rgb_ticks: Option<DeviceTicks>,
    /// Time of the RGB image (equal to `timestamp` when the source has one
    /// time, or the frame has no RGB image).
    pub rgb_timestamp: Timestamp,
    /// `None` for a depth-only frame: registered by ICP alone, and left out
    /// of the map, whose points are coloured.
    pub rgb: Option<RgbImage>,
    pub depth: DepthImage,
}

impl Frame {
    /// A frame without an RGB image.
    pub fn is_depth_only(&self) -> bool {
        self.rgb.is_none()
    }
}

/// Frames are shared between the registration and recorder queues.
pub type SharedFrame = Arc<Frame>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooled_buffers_come_back_and_are_reused() {
        let pool = BufferPool::<u16>::new(640 * 480, 4);
        let (a, reused) = pool.take();
        assert!(!reused);
        let ptr = a.as_ptr();
        drop(a);
        assert_eq!(pool.spare(), 1);
        let (b, reused) = pool.take();
        assert!(reused);
        assert_eq!(b.as_ptr(), ptr, "the same memory, not a new allocation");
        // A clone is an independent copy that does not return to the pool.
        let c = b.clone();
        drop(c);
        assert_eq!(pool.spare(), 0);
        // Buffers dropped in another thread return too.
        std::thread::spawn(move || drop(b)).join().unwrap();
        assert_eq!(pool.spare(), 1);
    }
}
