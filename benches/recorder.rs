//! The recorder's cost under each `storage.fsync` policy: 30 frames of
//! 640×480 (a second of the Kinect) written into a fresh recording, per
//! policy, in the same run so the three are comparable. The frames are
//! written as fast as the disk takes them; the budget at 30 Hz is 33 ms a
//! frame. `KINECTD_BENCH_DIR` picks the file system (default: the system's
//! temporary directory; on a laptop, bench where sessions go).

mod common;

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use kinectd::recording::recorder::{FakenectWriter, Fsync, RecordingPolicy};

const FRAMES: usize = 30;

fn recorder(c: &mut Criterion) {
    let (label, _, mut frames) = common::frames(2);
    // Distinct timestamps: each frame gets its own files.
    let template = frames.remove(0);
    let frames: Vec<_> = (0..FRAMES)
        .map(|k| {
            let mut f = template.clone();
            f.timestamp.0 += k as f64 / 30.0;
            f.rgb_timestamp.0 += k as f64 / 30.0;
            f
        })
        .collect();
    let base = std::env::var_os("KINECTD_BENCH_DIR")
        .map_or_else(std::env::temp_dir, std::path::PathBuf::from);
    let mut group = c.benchmark_group(format!("record {FRAMES} frames ({label})"));
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(8));
    for fsync in [Fsync::None, Fsync::Interval, Fsync::Frame] {
        let policy = RecordingPolicy {
            fsync,
            interval: Duration::from_secs(1),
            min_free_bytes: 0,
        };
        group.bench_function(format!("{fsync:?}"), |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    let dir = tempfile::tempdir_in(&base).expect("a temporary directory");
                    let start = Instant::now();
                    let mut w = FakenectWriter::create_with(dir.path(), policy).expect("recorder");
                    for f in &frames {
                        w.write(f).expect("frame written");
                    }
                    w.finish().expect("recording finished");
                    total += start.elapsed();
                }
                total
            });
        });
    }
    group.finish();
}

criterion_group!(benches, recorder);
criterion_main!(benches);
