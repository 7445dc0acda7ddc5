//! One frame registration (back-projection, cells, k-d tree, ICP against the
//! previous frame) on two real 640×480 Kinect frames of
//! `../shared/data/7scenes-redkitchen-150-199`, or on synthetic frames where
//! that data is absent (the bench says which).

use std::path::Path;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use kinectd::calibration::Calibration;
use kinectd::frame::Frame;
use kinectd::registration::{Registrar, RegistrationConfig};
use kinectd::source::replay::{self, ReplayConfig};
use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
use kinectd::source::FrameSource;

fn frames() -> (String, Calibration, Frame, Frame) {
    let real =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/7scenes-redkitchen-150-199");
    if real.is_dir() {
        let calibration =
            Calibration::load(&real.join("calibration.toml")).expect("shipped calibration");
        let mut source = replay::open(&real, &ReplayConfig::default()).expect("readable data");
        let a = source.next_frame().expect("frame").expect("frame");
        let b = source.next_frame().expect("frame").expect("frame");
        (
            "7scenes redkitchen frames 150-151".into(),
            calibration,
            a,
            b,
        )
    } else {
        let source = SyntheticSource::new(&SyntheticConfig::default()).expect("default config");
        (
            "synthetic frames 10-11 (real data absent)".into(),
            source.calibration().clone(),
            source.render(10),
            source.render(11),
        )
    }
}

fn registration(c: &mut Criterion) {
    let (what, calibration, a, b) = frames();
    eprintln!("benchmarking on {what}");
    c.bench_function(
        "register one 640x480 frame pair (cloud + cells + k-d tree + ICP)",
        |bench| {
            bench.iter_batched(
                || {
                    let mut r = Registrar::new(RegistrationConfig::default(), calibration.clone());
                    r.process(&a);
                    r
                },
                |mut r| r.process(&b),
                BatchSize::LargeInput,
            )
        },
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = registration
}
criterion_main!(benches);
