//! Live RGB/depth pairing and decimation, on device timestamps.
//!
//! The Kinect streams depth and video separately, each stamped by the same
//! 60 MHz device clock (32 bits, wrapping every 71.6 s); libfreenect does not
//! synchronise them. An image is paired with the closest image of the other
//! stream within the tolerance (2 ms by default: the two are then
//! simultaneous); images that find no partner are dropped and counted. Time
//! differences are taken modulo 2³², so the wrap is invisible.
//!
//! A depth image without a partner is a depth-only frame when no video image
//! lies within [`crate::source::pairing::DEPTH_ONLY_AFTER_S`] of it, the rule
//! replay applies to a recording. Live, that is known once the video stream
//! has passed that far beyond it, or, when the video stream has stalled,
//! once the depth stream has passed twice as far: a depth-only frame comes
//! out up to 0.18 s late, still in time order.
//!
//! Frames are then decimated evenly to the target rate: each frame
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
    /// Depth images made frames alone (no video image near them).
    pub depth_only: u64,
    pub kept: u64,
    pub decimated: u64,
    pub unpaired_depth: u64,
    pub unpaired_video: u64,
}

/// A frame the pairer completed: a depth image, and its video image unless
/// it is a depth-only frame.
#[derive(Debug)]
pub struct Paired<D, V> {
    pub depth: Pending<D>,
    pub video: Option<Pending<V>>,
}

/// Pairs depth with video and decimates; `D`, `V` are the image types.
/// Frames come out of [`Self::pop`] in depth-time order.
pub struct Pairer<D, V> {
    tolerance_ticks: i64,
    depth_only_ticks: i64,
    target_fps: f64,
    depth: VecDeque<Pending<D>>,
    video: VecDeque<Pending<V>>,
    /// Depth images that found no partner, oldest first, until it is known
    /// whether a video image lies within `depth_only_ticks` of them.
    alone: VecDeque<Pending<D>>,
    /// The last video images' ticks, arrival order.
    recent_video: VecDeque<u32>,
    /// The newest depth image's ticks.
    newest_depth: Option<u32>,
    ready: VecDeque<Paired<D, V>>,
    last_kept: Option<u32>,
    credit: f64,
    pub counts: PairingCounts,
}

/// Images older than the newest by more than this many frames are given up.
const QUEUE: usize = 3;
/// Video ticks remembered: half a second at 30 Hz, past the time a depth
/// image waits to be decided (`2 × DEPTH_ONLY_AFTER_S`).
const RECENT_VIDEO: usize = 16;
/// Depth images left alone waiting for their decision, at most: past this
/// (a device clock that jumped back, so that the streams never pass them)
/// the oldest is decided on what has been seen.
const ALONE: usize = 16;
/// Credit beyond one frame and a half is forgotten (no bursts after a gap).
const MAX_CREDIT: f64 = 1.5;

impl<D, V> Pairer<D, V> {
    pub fn new(tolerance_s: f64, target_fps: f64) -> Self {
        let ticks = |s: f64| (s * DeviceTicks::HZ).round() as i64;
        Self {
            tolerance_ticks: ticks(tolerance_s),
            depth_only_ticks: ticks(crate::source::pairing::DEPTH_ONLY_AFTER_S),
            target_fps,
            depth: VecDeque::with_capacity(QUEUE + 1),
            video: VecDeque::with_capacity(QUEUE + 1),
            alone: VecDeque::new(),
            recent_video: VecDeque::with_capacity(RECENT_VIDEO),
            newest_depth: None,
            ready: VecDeque::new(),
            last_kept: None,
            credit: 0.0,
            counts: PairingCounts::default(),
        }
    }

    /// The next completed and kept frame, oldest first.
    pub fn pop(&mut self) -> Option<Paired<D, V>> {
        self.ready.pop_front()
    }

    /// A depth image arrived; the frames it completes go to [`Self::pop`].
    pub fn push_depth(&mut self, d: Pending<D>) {
        let ticks = d.ticks.0;
        self.newest_depth = Some(ticks);
        match take_partner(&mut self.video, ticks, self.tolerance_ticks) {
            Some((v, older)) => {
                self.counts.unpaired_video += older.len() as u64;
                let alone = &mut self.alone;
                drop_older(&mut self.depth, ticks, |p| alone.push_back(p));
                self.settle();
                self.decimate(d, Some(v));
            }
            None => {
                if let Some(p) = wait(&mut self.depth, d) {
                    self.alone.push_back(p);
                }
                self.settle();
            }
        }
    }

    /// A video image arrived; the frames it completes go to [`Self::pop`].
    pub fn push_video(&mut self, v: Pending<V>) {
        let ticks = v.ticks.0;
        if self.recent_video.len() == RECENT_VIDEO {
            self.recent_video.pop_front();
        }
        self.recent_video.push_back(ticks);
        match take_partner(&mut self.depth, ticks, self.tolerance_ticks) {
            Some((d, older)) => {
                self.alone.extend(older);
                let dropped = &mut self.counts.unpaired_video;
                drop_older(&mut self.video, ticks, |_| *dropped += 1);
                self.settle();
                self.decimate(d, Some(v));
            }
            None => {
                if wait(&mut self.video, v).is_some() {
                    self.counts.unpaired_video += 1;
                }
                self.settle();
            }
        }
    }

    /// Decides the depth images left alone, oldest first, as far as the
    /// streams tell: one with a video image within `depth_only_ticks` is
    /// dropped; one without is a depth-only frame once the video stream has
    /// passed that far beyond it, or the depth stream twice as far (the
    /// video stream stalled). Runs before a pair is released, which the
    /// alone images are all older than, so frames leave in time order.
    fn settle(&mut self) {
        while let Some(d) = self.alone.front() {
            let t = d.ticks.0;
            let near = self
                .recent_video
                .iter()
                .any(|&v| tick_diff(v, t).abs() <= self.depth_only_ticks);
            let beyond =
                |newest: Option<u32>, by: i64| newest.is_some_and(|n| tick_diff(n, t) > by);
            let decided = near
                || beyond(self.recent_video.back().copied(), self.depth_only_ticks)
                || beyond(self.newest_depth, 2 * self.depth_only_ticks)
                || self.alone.len() > ALONE;
            if !decided {
                break;
            }
            let d = self.alone.pop_front().expect("front exists");
            if near {
                self.counts.unpaired_depth += 1;
            } else {
                self.counts.depth_only += 1;
                self.decimate(d, None);
            }
        }
    }

    fn decimate(&mut self, d: Pending<D>, v: Option<Pending<V>>) {
        self.counts.paired += u64::from(v.is_some());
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
            self.ready.push_back(Paired { depth: d, video: v });
        } else {
            // The skipped frame still advances time.
            self.last_kept = Some(d.ticks.0);
            self.counts.decimated += 1;
        }
    }
}

/// The other stream's image closest to `ticks` within the tolerance, taken
/// from its queue, with the older ones queued before it, which can no
/// longer pair.
fn take_partner<T>(
    queue: &mut VecDeque<Pending<T>>,
    ticks: u32,
    tolerance: i64,
) -> Option<(Pending<T>, Vec<Pending<T>>)> {
    let i = closest(queue, ticks, tolerance)?;
    let partner = queue.remove(i).expect("index from the queue");
    Some((partner, queue.drain(..i).collect()))
}

/// Images of a stream older than a paired frame can no longer pair: each
/// goes to `gone`.
fn drop_older<T>(queue: &mut VecDeque<Pending<T>>, ticks: u32, mut gone: impl FnMut(Pending<T>)) {
    while queue
        .front()
        .is_some_and(|p| tick_diff(p.ticks.0, ticks) < 0)
    {
        gone(queue.pop_front().expect("front exists"));
    }
}

/// Queues an image to wait for its partner; returns the oldest, given up,
/// beyond `QUEUE`.
fn wait<T>(queue: &mut VecDeque<Pending<T>>, image: Pending<T>) -> Option<Pending<T>> {
    queue.push_back(image);
    if queue.len() > QUEUE {
        queue.pop_front()
    } else {
        None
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
    use proptest::prelude::*;

    const FRAME: u32 = 2_000_000; // 1/30 s at 60 MHz
    const MS: u32 = 60_000;

    fn p(ticks: u32, tag: u32) -> Pending<u32> {
        Pending {
            ticks: DeviceTicks(ticks),
            host_time_s: 0.0,
            image: tag,
        }
    }

    /// The frames `events` complete, as (depth tag, video tag or none).
    fn frames(
        pairer: &mut Pairer<u32, u32>,
        events: &[(char, u32, u32)],
    ) -> Vec<(u32, Option<u32>)> {
        let mut out = Vec::new();
        for &(kind, ticks, tag) in events {
            if kind == 'd' {
                pairer.push_depth(p(ticks, tag));
            } else {
                pairer.push_video(p(ticks, tag));
            }
            while let Some(f) = pairer.pop() {
                out.push((f.depth.image, f.video.map(|v| v.image)));
            }
        }
        out
    }

    /// The paired frames `events` complete, as (depth tag, video tag).
    fn run(pairer: &mut Pairer<u32, u32>, events: &[(char, u32, u32)]) -> Vec<(u32, u32)> {
        frames(pairer, events)
            .into_iter()
            .map(|(d, v)| (d, v.expect("a paired frame")))
            .collect()
    }

    #[test]
    fn depth_far_from_every_video_image_is_a_frame_alone_as_in_replay() {
        // 30 Hz for 2 s; video missing from 0.5 to 1.5 s, and once alone at
        // 1.8 s; video arrives 1 ms after its depth.
        let (mut events, mut depth_s, mut video_s) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..60u32 {
            let t = k * FRAME;
            events.push(('d', t, k));
            depth_s.push(f64::from(t) / DeviceTicks::HZ);
            let s = f64::from(k) / 30.0;
            if !(0.49..1.51).contains(&s) && (s - 1.8).abs() > 0.01 {
                events.push(('v', t + MS, k));
                video_s.push(f64::from(t + MS) / DeviceTicks::HZ);
            }
        }
        let mut pairer = Pairer::new(0.002, 30.0);
        let live = frames(&mut pairer, &events);
        let replay: Vec<(u32, Option<u32>)> =
            crate::source::pairing::frames(&depth_s, &video_s, 0.002)
                .into_iter()
                .map(|(d, r)| (d as u32, r.map(|_| d as u32)))
                .collect();
        assert_eq!(live, replay, "live and replay make the same frames");
        let alone: Vec<u32> = live.iter().filter(|f| f.1.is_none()).map(|f| f.0).collect();
        // Depth 15..=45 have no video; the two at either end are within
        // 90 ms of the video images 14 and 46, and so is depth 54.
        assert_eq!(alone, (17..=43).collect::<Vec<_>>());
        assert_eq!(pairer.counts.depth_only, 27);
        assert_eq!(pairer.counts.unpaired_depth, 5);
    }

    /// A 30 Hz stream of `n` frames: depth missing where `no_depth`, video
    /// missing in the `gaps` (start, length) and where `no_video`; each
    /// video image up to 1.5 ms after its depth image and arriving up to
    /// 15 ms before or after it; depth ticks jittered by up to 0.5 ms.
    /// Events in arrival order, and the depth and video (time in seconds,
    /// frame number).
    #[allow(clippy::type_complexity)]
    fn stream(
        n: usize,
        no_depth: &[bool],
        no_video: &[bool],
        gaps: &[(usize, usize)],
        jitter: &[(i32, i32, i32)],
    ) -> (Vec<(char, u32, u32)>, Vec<(f64, u32)>, Vec<(f64, u32)>) {
        let mut arrivals: Vec<(i64, char, u32, u32)> = Vec::new();
        let (mut depth_s, mut video_s) = (Vec::new(), Vec::new());
        for k in 0..n {
            let (dj, off, lat) = jitter[k];
            let t = (k as i64 * i64::from(FRAME) + i64::from(dj)) as u32 + FRAME;
            if !no_depth[k] {
                arrivals.push((i64::from(t), 'd', t, k as u32));
                depth_s.push((f64::from(t) / DeviceTicks::HZ, k as u32));
            }
            let gap = gaps.iter().any(|&(s, l)| (s..s + l).contains(&k));
            if !no_video[k] && !gap {
                let v = t + off as u32;
                arrivals.push((i64::from(v) + i64::from(lat), 'v', v, k as u32));
                video_s.push((f64::from(v) / DeviceTicks::HZ, k as u32));
            }
        }
        arrivals.sort_by_key(|a| a.0);
        let events = arrivals.into_iter().map(|(_, c, t, k)| (c, t, k)).collect();
        (events, depth_s, video_s)
    }

    proptest! {
        #[test]
        fn live_pairing_orders_counts_and_agrees_with_replay(
            (n, no_depth, no_video, gaps, jitter) in (20usize..160).prop_flat_map(|n| (
                Just(n),
                proptest::collection::vec(proptest::bool::weighted(0.05), n),
                proptest::collection::vec(proptest::bool::weighted(0.1), n),
                proptest::collection::vec((0..n, 0..40usize), 0..3),
                proptest::collection::vec((-30_000i32..30_000, 0..90_000i32, -900_000i32..900_000), n),
            ))
        ) {
            let (events, depth_s, video_s) = stream(n, &no_depth, &no_video, &gaps, &jitter);
            // A high target rate: nothing decimated, the pairing alone.
            let mut pairer = Pairer::new(0.002, 1000.0);
            let live = frames(&mut pairer, &events);
            let tags: Vec<u32> = live.iter().map(|f| f.0).collect();
            prop_assert!(tags.windows(2).all(|w| w[0] < w[1]), "in time order: {tags:?}");
            // Every image is accounted for: in a frame, dropped, or still waiting.
            let c = pairer.counts;
            let pushed = |kind| events.iter().filter(|e| e.0 == kind).count() as u64;
            let waiting_depth = (pairer.depth.len() + pairer.alone.len()) as u64;
            prop_assert_eq!(c.paired + c.depth_only + c.unpaired_depth + waiting_depth, pushed('d'));
            prop_assert_eq!(c.paired + c.unpaired_video + pairer.video.len() as u64, pushed('v'));
            prop_assert_eq!(c.kept, live.len() as u64);
            // Replay of the whole stream makes the same frames, but for the
            // last 7 frames (0.23 s), which live may still be deciding.
            let settled = depth_s.last().map_or(0, |d| d.1).saturating_sub(7);
            let times = |v: &[(f64, u32)]| v.iter().map(|x| x.0).collect::<Vec<f64>>();
            let mut replay: Vec<(u32, Option<u32>)> =
                crate::source::pairing::frames(&times(&depth_s), &times(&video_s), 0.002)
                    .into_iter()
                    .map(|(d, r)| (depth_s[d].1, r.map(|r| video_s[r].1)))
                    .collect();
            replay.retain(|f| f.0 < settled);
            let mut live = live;
            live.retain(|f| f.0 < settled);
            prop_assert_eq!(live, replay);
        }
    }

    #[test]
    fn a_stalled_video_stream_still_lets_depth_frames_out() {
        let mut pairer = Pairer::new(0.002, 30.0);
        let mut events = vec![('d', 0, 0), ('v', MS, 0)];
        // Video never comes again: depth images come out alone, each once
        // the depth stream is 180 ms past it, in order.
        events.extend((1..40u32).map(|k| ('d', k * FRAME, k)));
        let out = frames(&mut pairer, &events);
        assert_eq!(out[0], (0, Some(0)));
        let alone: Vec<u32> = out[1..].iter().map(|f| f.0).collect();
        // Depth 1 and 2 are within 90 ms of video 0; 3..=33 are decided by
        // depth 39 (more than 6 frames later).
        assert_eq!(alone, (3..=33).collect::<Vec<_>>());
        assert!(out[1..].iter().all(|f| f.1.is_none()));
        // A depth clock that jumps back (never passing the waiting images)
        // holds at most `ALONE` of them.
        let mut pairer = Pairer::new(0.002, 30.0);
        let back: Vec<_> = (0..100u32)
            .map(|k| ('d', 1_000 * FRAME - k * FRAME, k))
            .collect();
        frames(&mut pairer, &back);
        assert!(pairer.alone.len() <= ALONE, "{}", pairer.alone.len());
        let waiting = pairer.alone.len() + pairer.depth.len();
        assert_eq!(pairer.counts.depth_only as usize + waiting, 100);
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
