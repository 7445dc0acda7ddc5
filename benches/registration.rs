//! One frame's registration against the previous one: the whole of it
//! (cloud, cells, k-d tree, SIFT, association, matching, RANSAC, WLS, ICP),
//! its two pipeline stages apart (the preparer's and the registrar's, which
//! `kinectd replay` runs on two threads), and ICP alone (coarse step off),
//! on two real 640×480 Kinect frames of
//! `../shared/data/7scenes-redkitchen-150-199`, or on synthetic frames where
//! that data is absent (the bench says which).

mod common;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use kinectd::calibration::Calibration;
use kinectd::frame::Frame;
use kinectd::registration::{Preparer, Registrar, RegistrationConfig};

fn frames() -> (String, Calibration, Frame, Frame) {
    let (label, calibration, mut frames) = common::frames(2);
    let b = frames.pop().expect("two frames");
    let a = frames.pop().expect("two frames");
    (label, calibration, a, b)
}

fn registration(c: &mut Criterion) {
    let (what, calibration, a, b) = frames();
    eprintln!("benchmarking on {what}");
    let icp_alone = {
        let mut config = RegistrationConfig::default();
        config.coarse.enabled = false;
        config
    };
    for (name, config) in [
        (
            "register one 640x480 frame pair (SIFT + coarse + ICP)",
            RegistrationConfig::default(),
        ),
        ("register one 640x480 frame pair (ICP alone)", icp_alone),
    ] {
        c.bench_function(name, |bench| {
            bench.iter_batched(
                || {
                    let mut r = Registrar::new(config.clone(), calibration.clone());
                    r.process(&a);
                    r
                },
                |mut r| r.process(&b),
                BatchSize::LargeInput,
            )
        });
    }
    let config = RegistrationConfig::default();
    let mut preparer = Preparer::new(config.clone(), calibration.clone());
    c.bench_function("prepare stage (cloud, cells, SIFT, association)", |bench| {
        bench.iter(|| preparer.prepare(&b))
    });
    c.bench_function(
        "register stage (k-d tree, match, RANSAC, WLS, ICP)",
        |bench| {
            bench.iter_batched(
                || {
                    let mut r = Registrar::new(config.clone(), calibration.clone());
                    r.register(&a, preparer.prepare(&a));
                    (r, preparer.prepare(&b))
                },
                |(mut r, prepared)| r.register(&b, prepared),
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
