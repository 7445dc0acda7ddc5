//! The per-frame cost on the driver thread: copy a 640×480 depth and RGB
//! image out of libfreenect's buffers into pooled buffers, pair them by
//! device timestamp, and hand the frame to the pipeline's channel.

use criterion::{criterion_group, criterion_main, Criterion};
use kinectd::source::freenect::driver::{AcquisitionConfig, Assembler};
use kinectd::source::freenect::ffi::Stream;

fn driver(c: &mut Criterion) {
    let config = AcquisitionConfig {
        target_fps: 30.0,
        ..AcquisitionConfig::default()
    };
    let mut assembler = Assembler::new(&config, (640, 480), (640, 480));
    let depth: Vec<u8> = (0..640 * 480)
        .flat_map(|i: u32| ((i % 2047) as u16).to_le_bytes())
        .collect();
    let rgb: Vec<u8> = (0..640 * 480 * 3).map(|i: u32| (i % 251) as u8).collect();
    let (tx, rx) = crossbeam_channel::bounded(8);
    let mut ticks = 0u32;
    c.bench_function(
        "driver thread: copy + pair + enqueue one RGB-D frame",
        |b| {
            b.iter(|| {
                ticks = ticks.wrapping_add(2_000_000);
                assembler.on_image(Stream::Video, &rgb, ticks);
                assembler.on_image(Stream::Depth, &depth, ticks.wrapping_add(30_000));
                let frame = assembler.next_frame().expect("pairs");
                tx.try_send(frame).expect("room in the queue");
                // The pipeline takes it and, eventually, lets its buffers go back to the pool.
                drop(rx.try_recv());
            });
        },
    );
    assert!(
        assembler.stats.buffer_allocations <= 4,
        "steady state reuses buffers: {:?}",
        assembler.stats
    );
}

criterion_group!(benches, driver);
criterion_main!(benches);
