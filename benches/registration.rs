//! One frame's registration against the previous one: the whole of it
//! (cloud, cells, nearest-neighbour index, SIFT, association, matching, RANSAC, WLS, ICP),
//! its two pipeline stages apart (the preparer's and the registrar's, which
//! `kinectd replay` runs on two threads), and ICP alone (coarse step off),
//! on two real 640×480 Kinect frames of
//! 7-Scenes redkitchen 150–199 (`KINECTD_DATA`), or on synthetic frames where
//! that data is absent (the bench says which). Then OpenCV's SIFT on the
//! second frame's colour image in the same run (`benches/opencv_sift.py`,
//! one thread, when python3 has cv2): each time above reads as a ratio of
//! it, which holds when the machine's speed drifts. The per-stage times of
//! one frame are printed first, from the frame's own timings.

mod common;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use kinectd::calibration::Calibration;
use kinectd::frame::Frame;
use kinectd::registration::{Preparer, Registrar, RegistrationConfig, StageTimings};

/// A stage's name and its time in a frame's timings.
type Stage = (&'static str, fn(&StageTimings) -> f64);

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
            );
        });
    }
    let config = RegistrationConfig::default();
    let mut preparer = Preparer::new(config.clone(), calibration.clone());
    c.bench_function("prepare stage (cloud, cells, SIFT, association)", |bench| {
        bench.iter(|| preparer.prepare(&b));
    });
    c.bench_function("register stage (index, match, RANSAC, WLS, ICP)", |bench| {
        bench.iter_batched(
            || {
                let mut r = Registrar::new(config.clone(), calibration.clone());
                r.register(&a, preparer.prepare(&a));
                (r, preparer.prepare(&b))
            },
            |(mut r, prepared)| r.register(&b, prepared),
            BatchSize::LargeInput,
        );
    });
}

/// Each stage's time on the frame pair, from the frames' own timings
/// (median of 15 runs), next to the OpenCV reference printed at the end.
fn stage_times(what: &str, calibration: &Calibration, a: &Frame, b: &Frame) {
    let mut runs: Vec<StageTimings> = (0..15)
        .map(|_| {
            let mut r = Registrar::new(RegistrationConfig::default(), calibration.clone());
            r.process(a);
            r.process(b).timings
        })
        .collect();
    let median = |f: fn(&StageTimings) -> f64, runs: &mut Vec<StageTimings>| {
        runs.sort_by(|x, y| f(x).total_cmp(&f(y)));
        f(&runs[runs.len() / 2])
    };
    let stages: [Stage; 10] = [
        ("cloud", |t| t.cloud_ms),
        ("cells", |t| t.cells_ms),
        ("index", |t| t.kdtree_ms),
        ("SIFT", |t| t.sift_ms),
        ("association", |t| t.association_ms),
        ("match", |t| t.match_ms),
        ("RANSAC", |t| t.ransac_ms),
        ("WLS", |t| t.wls_ms),
        ("ICP", |t| t.icp_ms),
        ("total", |t| t.total_ms),
    ];
    let line: Vec<String> = stages
        .iter()
        .map(|(name, f)| format!("{name} {:.1}", median(*f, &mut runs)))
        .collect();
    eprintln!("stage medians (ms) on {what}: {}", line.join(", "));
}

fn opencv(_: &mut Criterion) {
    let (what, calibration, a, b) = frames();
    stage_times(&what, &calibration, &a, &b);
    if let Some(file) = common::real_rgb_file(1) {
        common::opencv_reference(&file);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = registration, opencv
}
criterion_main!(benches);
