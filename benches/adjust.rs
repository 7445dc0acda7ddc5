//! The post-session stage's two heaviest parts apart:
//!
//! - pose-graph optimisation of 1,000 and 10,000 stations with 5 % loop
//!   edges (the goal: 10,000 under a second, growth close to linear),
//!   and the paper's adjustment of the translations on the same graphs;
//! - map fusion of one real 640×480 frame (7-Scenes redkitchen, `KINECTD_DATA`, or a
//!   synthetic frame where that data is absent; the bench says which).
//!
//! The graphs: a walk of laps of 250 stations around a 10 m ring, each lap
//! 0.3 m above the last, measured with σ 5 mm and 0.2° per edge; each loop
//! edge ties a station to the one at the same place a lap earlier. The
//! optimisation starts from the chained noisy odometry, as after a session.

mod common;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use kinectd::adjust::graph::{Edge, EdgeKind, PoseGraph};
use kinectd::adjust::lum::{adjust_translations, LumConfig};
use kinectd::adjust::map::{MapConfig, VoxelMap};
use kinectd::adjust::optimize::{optimize, PoseGraphConfig};
use kinectd::calibration::Calibration;
use kinectd::frame::Frame;
use kinectd::geometry::se3::pose_from_params;
use kinectd::geometry::Pose;
use nalgebra::Matrix6;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

const LAP: usize = 250;

fn graph(n: usize, seed: u64) -> PoseGraph {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let truth: Vec<Pose> = (0..n)
        .map(|k| {
            let a = std::f64::consts::TAU * (k % LAP) as f64 / LAP as f64;
            let lap = (k / LAP) as f64;
            pose_from_params(&[0.0, 0.0, a, 10.0 * a.cos(), 10.0 * a.sin(), 0.3 * lap])
        })
        .collect();
    let (st, sr) = (0.005, 0.2f64.to_radians());
    let mut information = Matrix6::zeros();
    for k in 0..3 {
        information[(k, k)] = 1.0 / (st * st);
        information[(k + 3, k + 3)] = 1.0 / (sr * sr);
    }
    let noise = Normal::new(0.0, 1.0).expect("unit normal");
    let measure = |a: usize, b: usize, kind, rng: &mut rand_chacha::ChaCha8Rng| {
        let mut p = [0.0; 6];
        for (k, v) in p.iter_mut().enumerate() {
            *v = noise.sample(rng) * if k < 3 { sr } else { st };
        }
        Edge {
            from: a,
            to: b,
            from_from_to: truth[a].inverse() * truth[b] * pose_from_params(&p),
            information,
            kind,
        }
    };
    let mut edges: Vec<Edge> = (1..n)
        .map(|k| measure(k - 1, k, EdgeKind::Odometry, &mut rng))
        .collect();
    let loops = n / 20;
    for _ in 0..loops {
        let to = rng.random_range(LAP.min(n - 1)..n);
        let from = to - LAP;
        edges.push(measure(from, to, EdgeKind::Loop, &mut rng));
    }
    PoseGraph::chained(truth[0], edges, |k| k as f64 / 30.0)
}

fn pose_graphs(c: &mut Criterion) {
    let mut group = c.benchmark_group("pose_graph");
    group.sample_size(10);
    for n in [1_000, 10_000] {
        let g = graph(n, 7);
        // One run first, to say what a run does.
        let mut once = g.clone();
        let t = std::time::Instant::now();
        let r = optimize(&mut once, 0, &PoseGraphConfig::default()).expect("optimises");
        eprintln!(
            "{n} stations: {} iterations, {} factorisations, converged {}, cost {:.1} → {:.1}, {:.3} s",
            r.iterations,
            r.factorizations,
            r.converged,
            r.initial_cost,
            r.final_cost,
            t.elapsed().as_secs_f64()
        );
        let mut once = g.clone();
        let t = std::time::Instant::now();
        let r = adjust_translations(&mut once, 0, &LumConfig::default()).expect("solves");
        eprintln!(
            "{n} stations, translation-lum: {} rejected, {:.3} s",
            r.rejected.len(),
            t.elapsed().as_secs_f64()
        );
        group.bench_function(
            format!("optimize {n} stations, {} loop edges", n / 20),
            |b| {
                b.iter_batched(
                    || g.clone(),
                    |mut g| optimize(&mut g, 0, &PoseGraphConfig::default()).expect("optimises"),
                    BatchSize::LargeInput,
                );
            },
        );
        group.bench_function(format!("translation-lum {n} stations"), |b| {
            b.iter_batched(
                || g.clone(),
                |mut g| adjust_translations(&mut g, 0, &LumConfig::default()).expect("solves"),
                BatchSize::LargeInput,
            );
        });
    }
    group.finish();
}

fn frame() -> (String, Calibration, Frame) {
    let (label, calibration, mut frames) = common::frames(1);
    (label, calibration, frames.pop().expect("one frame"))
}

fn map_fusion(c: &mut Criterion) {
    let (name, calibration, frame) = frame();
    let config = MapConfig::default();
    let mut group = c.benchmark_group("map");
    // Into a map that already holds the frame: the steady state of a session.
    let mut map = VoxelMap::new(config.voxel_m);
    map.add_frame(&frame, &Pose::identity(), &calibration, &config);
    group.bench_function(
        format!("fuse one frame, {name}, stride {}", config.stride_px),
        |b| b.iter(|| map.add_frame(&frame, &Pose::identity(), &calibration, &config)),
    );
    group.finish();
}

criterion_group!(benches, pose_graphs, map_fusion);
criterion_main!(benches);
