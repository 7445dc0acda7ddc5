//! Our SIFT (§2.2.1.1) on a real 640×480 Kinect colour frame of
//! 7-Scenes redkitchen 150–199 among the development recordings
//! (`KINECTD_DATA`; a synthetic frame where they are absent), with and without the doubled first octave, on one
//! and two threads; descriptor matching at 1000 × 1000; then OpenCV's SIFT on the same file in the same run
//! (`benches/opencv_sift.py`, one thread) when python3 has cv2.

use std::path::PathBuf;

mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use kinectd::registration::matching::{match_descriptors, MatchConfig};
use kinectd::registration::sift::descriptor::LEN;
use kinectd::registration::sift::scale_space::Plane;
use kinectd::registration::sift::{Sift, SiftConfig};
use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};

/// The image, and its file when it is a real frame.
fn image() -> (Plane, Option<PathBuf>) {
    let mut files: Vec<PathBuf> = common::redkitchen()
        .and_then(|real| std::fs::read_dir(real.join("rgb")).ok())
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    files.sort();
    if let Some(file) = files.first() {
        let rgb = kinectd::frame::image::read_rgb_image(file).expect("a readable PNG");
        let (w, h) = (rgb.width, rgb.height);
        eprintln!("benchmarking on {}", file.display());
        return (Plane::from_rgb(w, h, &rgb.data), Some(file.clone()));
    }
    eprintln!("benchmarking on a synthetic frame (real data absent)");
    let rgb = SyntheticSource::new(&SyntheticConfig::default())
        .expect("default config")
        .render(10)
        .rgb
        .expect("the synthetic room has colour");
    (Plane::from_rgb(rgb.width, rgb.height, &rgb.data), None)
}

fn sift(c: &mut Criterion) {
    let (plane, file) = image();
    for (first_octave, threads) in [(0, 1), (0, 2), (-1, 1), (-1, 2), (1, 1)] {
        let config = SiftConfig {
            first_octave,
            threads,
            ..SiftConfig::default()
        };
        let mut detector = Sift::new(config);
        let n = detector.detect(&plane).len();
        let name = format!(
            "SIFT 640x480, {} first octave, {threads} thread(s), {n} keypoints",
            match first_octave {
                -1 => "doubled",
                0 => "input-size",
                _ => "halved",
            }
        );
        c.bench_function(&name, |b| b.iter(|| detector.detect(&plane)));
    }
    // Matching at the size the issue names: 1000 × 1000 descriptors (the
    // frame's own, repeated with small changes so that the ratio test works).
    let base = Sift::new(SiftConfig {
        first_octave: -1,
        ..SiftConfig::default()
    })
    .detect(&plane)
    .descriptors;
    if !base.is_empty() {
        let grow = |shift: u8| -> Vec<[u8; LEN]> {
            (0..1000)
                .map(|i| {
                    let mut d = base[i % base.len()];
                    d[i % LEN] = d[i % LEN].wrapping_add(shift + (i / base.len()) as u8);
                    d
                })
                .collect()
        };
        let (query, train) = (grow(1), grow(3));
        c.bench_function("match 1000 x 1000 descriptors (ratio test)", |b| {
            b.iter(|| match_descriptors(&query, &train, &MatchConfig::default()));
        });
    }
    if let Some(file) = file {
        common::opencv_reference(&file);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = sift
}
criterion_main!(benches);
