//! Live RGB/depth pairing and decimation, on device timestamps.
//!
//! The Kinect streams depth and video separately, each stamped by the same
//! 60 MHz device clock (32 bits, wrapping every 71.6 s); libfreenect does not
//! synchronise them. An image is paired with the closest image of the other
//! stream within the tolerance (2 ms by default: the two are then
//! simultaneous); images that find no partner are dropped and counted. Time
//! differences are taken modulo 2³², so the wrap is invisible.
//!
//! Paired frames are then decimated evenly to the target rate: each frame
//! earns `Δt × target_fps` of credit and is kept while the credit reaches ½
//! (30 → 25 Hz keeps 5 of every 6, evenly spaced; 30 → 30 keeps all), with
//! the credit capped at 1.5 frames so that a gap in the stream does not
//! release a burst.

use std::collections::VecDeque;

use crate::frame::DeviceTicks;

/// Signed difference `a − b` in device ticks, valid across the wrap.
#[inline]
pub fn tick_diff(a: u32, b: u32) -> i64 {
    i64::from(a.wrapping_sub(b) as i32)
}

/// One image waiting for its partner.
#[derive(Debug)]
pub struct Pending<T> {
    pub ticks: DeviceTicks,
    /// Host time of arrival, seconds since the Unix epoch.
    pub host_time_s: f64,
    pub image: T,
}

/// What happened to the images pushed so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PairingCounts {
    pub paired: u64,
    pub kept: u64,
    pub decimated: u64,
    pub unpaired_depth: u64,
    pub unpaired_video: u64,
}

/// Pairs depth with video and decimates; `D`, `V` are the image types.
pub struct Pairer<D, V> {
    tolerance_ticks: i64,
    target_fps: f64,
    depth: VecDeque<Pending<D>>,
    video: VecDeque<Pending<V>>,
    last_kept: Option<u32>,
    credit: f64,
    pub counts: PairingCounts,
}

/// Images older than the newest by more than this many frames are given up.
const QUEUE: usize = 3;
/// Credit beyond one frame and a half is forgotten (no bursts after a gap).
const MAX_CREDIT: f64 = 1.5;

impl<D, V> Pairer<D, V> {
    pub fn new(tolerance_s: f64, target_fps: f64) -> Self {
        Self {
            tolerance_ticks: (tolerance_s * DeviceTicks::HZ).round() as i64,
            target_fps,
            depth: VecDeque::with_capacity(QUEUE + 1),
            video: VecDeque::with_capacity(QUEUE + 1),
            last_kept: None,
            credit: 0.0,
            counts: PairingCounts::default(),
        }
    }

    /// A depth image arrived; returns a frame when one is complete and kept.
    pub fn push_depth(&mut self, d: Pending<D>) -> Option<(Pending<D>, Pending<V>)> {
        let ticks = d.ticks.0;
        match take_partner(
            &mut self.video,
            ticks,
            self.tolerance_ticks,
            &mut self.counts.unpaired_video,
        ) {
            Some(v) => {
                drop_older(&mut self.depth, ticks, &mut self.counts.unpaired_depth);
                self.decimate(d, v)
            }
            None => {
                wait(&mut self.depth, d, &mut self.counts.unpaired_depth);
                None
            }
        }
    }

    /// A video image arrived; returns a frame when one is complete and kept.
    pub fn push_video(&mut self, v: Pending<V>) -> Option<(Pending<D>, Pending<V>)> {
        let ticks = v.ticks.0;
        match take_partner(
            &mut self.depth,
            ticks,
            self.tolerance_ticks,
            &mut self.counts.unpaired_depth,
        ) {
            Some(d) => {
                drop_older(&mut self.video, ticks, &mut self.counts.unpaired_video);
                self.decimate(d, v)
            }
            None => {
                wait(&mut self.video, v, &mut self.counts.unpaired_video);
                None
            }
        }
    }

    fn decimate(&mut self, d: Pending<D>, v: Pending<V>) -> Option<(Pending<D>, Pending<V>)> {
        self.counts.paired += 1;
        let keep = match self.last_kept {
            None => true,
            Some(last) => {
                let dt = tick_diff(d.ticks.0, last).max(0) as f64 / DeviceTicks::HZ;
                self.credit = (self.credit + dt * self.target_fps).min(MAX_CREDIT);
                self.credit >= 0.5
            }
        };
        if keep {
            if self.last_kept.is_some() {
                self.credit -= 1.0;
            }
            self.last_kept = Some(d.ticks.0);
            self.counts.kept += 1;
            Some((d, v))
        } else {
            // The skipped frame still advances time.
            self.last_kept = Some(d.ticks.0);
            self.counts.decimated += 1;
            None
        }
    }
}

/// The other stream's image closest to `ticks` within the tolerance, taken
/// from its queue; the older ones before it can no longer pair and are
/// dropped into `dropped`.
fn take_partner<T>(
    queue: &mut VecDeque<Pending<T>>,
    ticks: u32,
    tolerance: i64,
    dropped: &mut u64,
) -> Option<Pending<T>> {
    let i = closest(queue, ticks, tolerance)?;
    *dropped += i as u64;
    queue.drain(..i);
    queue.pop_front()
}

/// Images of a stream older than a paired frame can no longer pair.
fn drop_older<T>(queue: &mut VecDeque<Pending<T>>, ticks: u32, dropped: &mut u64) {
    while queue
        .front()
        .is_some_and(|p| tick_diff(p.ticks.0, ticks) < 0)
    {
        queue.pop_front();
        *dropped += 1;
    }
}

/// Queues an image to wait for its partner, giving up the oldest beyond
/// `QUEUE`.
fn wait<T>(queue: &mut VecDeque<Pending<T>>, image: Pending<T>, dropped: &mut u64) {
    queue.push_back(image);
    if queue.len() > QUEUE {
        queue.pop_front();
        *dropped += 1;
    }
}

/// Index of the queued image closest to `ticks` within the tolerance.
fn closest<T>(queue: &VecDeque<Pending<T>>, ticks: u32, tolerance: i64) -> Option<usize> {
    queue
        .iter()
        .enumerate()
        .map(|(i, p)| (i, tick_diff(p.ticks.0, ticks).abs()))
        .filter(|(_, d)| *d <= tolerance)
        .min_by_key(|(_, d)| *d)
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FRAME: u32 = 2_000_000; // 1/30 s at 60 MHz
    const MS: u32 = 60_000;

    fn p(ticks: u32, tag: u32) -> Pending<u32> {
        Pending {
            ticks: DeviceTicks(ticks),
            host_time_s: 0.0,
            image: tag,
        }
    }

    fn run(pairer: &mut Pairer<u32, u32>, events: &[(char, u32, u32)]) -> Vec<(u32, u32)> {
        let mut out = Vec::new();
        for &(kind, ticks, tag) in events {
            let r = if kind == 'd' {
                pairer.push_depth(p(ticks, tag))
            } else {
                pairer.push_video(p(ticks, tag))
            };
            if let Some((d, v)) = r {
                out.push((d.image, v.image));
            }
        }
        out
    }

    #[test]
    fn pairs_across_the_clock_wrap() {
        let mut pairer = Pairer::new(0.002, 30.0);
        let start = u32::MAX - FRAME - MS;
        let mut events = Vec::new();
        for k in 0..4u32 {
            let t = start.wrapping_add(k * FRAME);
            events.push(('d', t, k));
            events.push(('v', t.wrapping_add(MS), k)); // 1 ms later
        }
        assert_eq!(
            run(&mut pairer, &events),
            vec![(0, 0), (1, 1), (2, 2), (3, 3)]
        );
        assert_eq!(
            pairer.counts.unpaired_depth + pairer.counts.unpaired_video,
            0
        );
    }

    #[test]
    fn a_missing_rgb_frame_drops_only_its_depth() {
        let mut pairer = Pairer::new(0.002, 30.0);
        let events = [
            ('d', 0, 0),
            ('v', MS, 0),
            ('d', FRAME, 1),
            ('d', 2 * FRAME, 2),
            ('v', 2 * FRAME + MS, 2),
        ];
        assert_eq!(run(&mut pairer, &events), vec![(0, 0), (2, 2)]);
        assert_eq!(pairer.counts.unpaired_depth, 1);
    }

    #[test]
    fn a_late_depth_frame_still_finds_its_rgb() {
        // RGB k+1 arrives before depth k.
        let mut pairer = Pairer::new(0.002, 30.0);
        let events = [
            ('v', 0, 0),
            ('v', FRAME, 1),
            ('d', MS / 2, 0),
            ('d', FRAME + MS / 2, 1),
        ];
        assert_eq!(run(&mut pairer, &events), vec![(0, 0), (1, 1)]);
        assert_eq!(pairer.counts.unpaired_video, 0);
    }

    #[test]
    fn images_further_apart_than_the_tolerance_do_not_pair() {
        let mut pairer = Pairer::new(0.002, 30.0);
        let events = [('d', 0, 0), ('v', 3 * MS, 0)];
        assert!(run(&mut pairer, &events).is_empty());
    }

    #[test]
    fn decimation_30_to_25_keeps_5_of_6_evenly() {
        let mut pairer = Pairer::new(0.002, 25.0);
        let events: Vec<_> = (0..60u32)
            .flat_map(|k| [('d', k * FRAME, k), ('v', k * FRAME, k)])
            .collect();
        let kept: Vec<u32> = run(&mut pairer, &events)
            .into_iter()
            .map(|(d, _)| d)
            .collect();
        assert_eq!(kept.len(), 50);
        // Never two frames skipped in a row, never a gap over 2 frame periods.
        for w in kept.windows(2) {
            assert!(w[1] - w[0] <= 2, "{kept:?}");
        }
        assert_eq!(pairer.counts.decimated, 10);
        let mut all = Pairer::new(0.002, 30.0);
        assert_eq!(run(&mut all, &events).len(), 60);
    }
}
