//! Writes a recording kinectd replays (a TUM RGB-D folder, a fakenect
//! recording or a session) as a fakenect recording, re-timed to a steady
//! rate, so that `fakenect` can play it behind the real libfreenect API at
//! the sensor's rate (the live measurements on the development recordings):
//!
//! ```sh
//! cargo run --release --example to_fakenect -- IN OUT [FPS]
//! fakenect OUT kinectd capture --out C --calibration OUT/calibration.toml
//! ```
//!
//! Depth in metric units becomes raw 11-bit disparity through the inverse of
//! eq. 14 with the input's `calibration.toml` (which is copied beside the
//! frames), rounded to the nearest step as the sensor quantizes it; depths
//! outside the 11-bit range become 2047 (no data). Frame `k` is stamped
//! `k / FPS` s after the first (default 30 Hz) on the host and on the
//! device clock, its RGB image 1 ms later, so ground truth is matched by frame order, not by time.

use std::path::PathBuf;

use kinectd::calibration::Calibration;
use kinectd::frame::RAW_DISPARITY_NO_DATA;
use kinectd::frame::{DepthImage, DepthUnits, DeviceTicks, Timestamp};
use kinectd::recording::recorder::FakenectWriter;
use kinectd::source::replay::{open, ReplayConfig};

/// How long after its depth image an RGB image is stamped, as by the
/// sensor, whose two streams run on one clock: kinectd's live pairing takes
/// images within `acquisition.pair_tolerance_ms` (2 ms) of each other, so
/// the input's own RGB-to-depth offset (up to 20 ms in TUM's association)
/// is not kept. After its depth image, the first RGB image's device time is
/// never before the first depth image's, where it would wrap the 32-bit
/// clock (a conversion that did that was played by fakenect for 8 frames
/// only).
const RGB_AFTER_S: f64 = 0.001;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [input, output, rest @ ..] = args.as_slice() else {
        return Err("usage: to_fakenect IN OUT [FPS]".into());
    };
    let fps: f64 = match rest {
        [] => 30.0,
        [f] => f.parse().map_err(|e| format!("FPS {f:?}: {e}"))?,
        _ => return Err("usage: to_fakenect IN OUT [FPS]".into()),
    };
    if !(fps > 0.0 && fps.is_finite()) {
        return Err(format!("FPS must be positive, not {fps}").into());
    }
    let (input, output) = (PathBuf::from(input), PathBuf::from(output));
    let calibration_file = input.join("calibration.toml");
    let calibration = Calibration::load(&calibration_file)?;
    let model = calibration.disparity;
    let mut source = open(&input, &ReplayConfig::default())?;
    let mut writer = FakenectWriter::create(&output)?;
    let mut t0 = None;
    while let Some(mut frame) = source.next_frame()? {
        let start = *t0.get_or_insert(frame.timestamp.0);
        let t = start + writer.frames() as f64 / fps;
        frame.timestamp = Timestamp(t);
        frame.rgb_timestamp = Timestamp(t + RGB_AFTER_S);
        // fakenect hands the third field of a file name to the callbacks as
        // the device's 60 MHz clock; kinectd pairs and orders by it.
        let ticks = |s: f64| DeviceTicks(((s - start) * DeviceTicks::HZ).round() as i64 as u32);
        frame.depth_ticks = Some(ticks(t));
        frame.rgb_ticks = Some(ticks(t + RGB_AFTER_S));
        if let DepthUnits::Scaled { per_metre } = frame.depth.units {
            let raw = frame.depth.data.iter().map(|&v| {
                if v == 0 {
                    return RAW_DISPARITY_NO_DATA;
                }
                let d = model.disparity_of_depth(f64::from(v) / per_metre).round();
                if (0.0..f64::from(RAW_DISPARITY_NO_DATA)).contains(&d) {
                    d as u16
                } else {
                    RAW_DISPARITY_NO_DATA
                }
            });
            frame.depth = DepthImage {
                width: frame.depth.width,
                height: frame.depth.height,
                data: raw.collect(),
                units: DepthUnits::RawDisparity,
            };
        }
        writer.write(&frame)?;
    }
    let frames = writer.finish()?;
    std::fs::copy(&calibration_file, output.join("calibration.toml"))?;
    println!("{frames} frames at {fps} Hz in {}", output.display());
    Ok(())
}
