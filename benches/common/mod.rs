//! Frames the benches run on: real ones from the development recordings
//! when `KINECTD_DATA` names their directory, rendered synthetic ones
//! otherwise (the label says which).

use std::path::{Path, PathBuf};

use kinectd::calibration::Calibration;
use kinectd::frame::Frame;
use kinectd::source::replay::{self, ReplayConfig};
use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
use kinectd::source::FrameSource;

/// The first `n` frames of 7-Scenes redkitchen 150–199, or synthetic frames
/// from 10 on; with a label naming them and the calibration they need.
#[allow(dead_code)]
pub fn frames(n: usize) -> (String, Calibration, Vec<Frame>) {
    let last = n.saturating_sub(1);
    if let Some(real) = redkitchen() {
        let calibration =
            Calibration::load(&real.join("calibration.toml")).expect("shipped calibration");
        let mut source = replay::open(&real, &ReplayConfig::default()).expect("readable data");
        let frames = (0..n)
            .map(|_| source.next_frame().expect("frame").expect("frame"))
            .collect();
        let label = format!("7scenes redkitchen frames 150-{}", 150 + last);
        (label, calibration, frames)
    } else {
        let source = SyntheticSource::new(&SyntheticConfig::default()).expect("default config");
        let frames = (10..10 + n).map(|k| source.render(k)).collect();
        let label = format!("synthetic frames 10-{} (real data absent)", 10 + last);
        (label, source.calibration().clone(), frames)
    }
}

/// The colour file of 7-Scenes redkitchen frame `k` (0 = frame 150), when
/// the data is present.
#[allow(dead_code)]
pub fn real_rgb_file(k: usize) -> Option<std::path::PathBuf> {
    let real = redkitchen()?;
    let list = std::fs::read_to_string(real.join("rgb.txt")).ok()?;
    let name = list
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .nth(k)?
        .split_whitespace()
        .nth(1)?
        .to_owned();
    Some(real.join(name))
}

/// OpenCV's SIFT on `file` in this run (`benches/opencv_sift.py`, one
/// thread), printed as the reference the bench's times are read against:
/// the machine's speed drifts, the ratio stands.
#[allow(dead_code)]
pub fn opencv_reference(file: &Path) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/opencv_sift.py");
    match std::process::Command::new("python3")
        .arg(&script)
        .arg(file)
        .output()
    {
        Ok(o) if o.status.success() => eprint!("{}", String::from_utf8_lossy(&o.stdout)),
        Ok(o) => eprintln!(
            "OpenCV comparison not run (pip install opencv-python-headless): {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Err(e) => eprintln!("OpenCV comparison not run: python3: {e}"),
    }
}

/// 7-Scenes redkitchen 150–199 among the development recordings, when
/// `KINECTD_DATA` names their directory and it holds it.
#[allow(dead_code)]
pub fn redkitchen() -> Option<PathBuf> {
    let dir = PathBuf::from(std::env::var_os("KINECTD_DATA")?).join("7scenes-redkitchen-150-199");
    dir.is_dir().then_some(dir)
}
