//! Association of RGB and depth images by time, never by order.
//!
//! The rule is the TUM benchmark's `associate.py`: every (depth, rgb) pair
//! whose times differ by at most the tolerance is a candidate; candidates are
//! taken greedily from the smallest difference up, each image used at most
//! once. The result is sorted by depth time.
//!
//! Depth-only frames. A depth image left without a partner is dropped when
//! some RGB image lies within [`DEPTH_ONLY_AFTER_S`] of it (the colour
//! stream only missed an image or two, or the two clocks disagree: the
//! frame after registers across with SIFT). One further than that from
//! every RGB image is a frame of its own, without colour: the colour stream
//! stalled, and ICP alone keeps the trajectory going through it. Replay
//! ([`frames`]) and the live pairer (`source::freenect::pairing`) apply the
//! same rule on the same clock, so that a recorded session replays into the
//! frames it had live.

use crate::trajectory::associate;

/// A depth image further than this from every RGB image is a depth-only
/// frame: 90 ms, between two and three frame periods at 30 Hz, so that
/// one or two RGB images missing in a row never make one, and five do
/// (the middle one is three periods from both neighbours). Not a multiple
/// of the 30 or 25 Hz period, so that evenly timed streams are never on
/// the border.
pub const DEPTH_ONLY_AFTER_S: f64 = 0.09;

/// The frames of a recording: `(depth, Some(rgb))` for each pair
/// [`associate`] makes, and `(depth, None)` for each depth image further
/// than [`DEPTH_ONLY_AFTER_S`] from every RGB image; sorted by depth time.
/// Both inputs must be sorted ascending.
pub fn frames(
    depth_times: &[f64],
    rgb_times: &[f64],
    tolerance_s: f64,
) -> Vec<(usize, Option<usize>)> {
    let pairs = associate(depth_times, rgb_times, tolerance_s);
    let mut out: Vec<(usize, Option<usize>)> = Vec::with_capacity(depth_times.len());
    let mut paired = pairs.iter().peekable();
    let mut lo = 0;
    for (di, &t) in depth_times.iter().enumerate() {
        if let Some(&&(d, r)) = paired.peek() {
            if d == di {
                paired.next();
                out.push((di, Some(r)));
                continue;
            }
        }
        // The RGB images just before and after `t`.
        while lo < rgb_times.len() && rgb_times[lo] < t {
            lo += 1;
        }
        let before = lo.checked_sub(1).map(|i| t - rgb_times[i]);
        let after = rgb_times.get(lo).map(|&r| r - t);
        let nearest = before
            .into_iter()
            .chain(after)
            .fold(f64::INFINITY, f64::min);
        if nearest > DEPTH_ONLY_AFTER_S {
            out.push((di, None));
        }
    }
    out
}

/// Unwraps a sequence of 32-bit device tick values taken in arrival order
/// into a monotone 64-bit count. A step backwards of more than half the
/// range is a wrap; smaller steps back (the two streams interleave) are kept.
pub fn unwrap_ticks(ticks: impl IntoIterator<Item = u32>) -> Vec<u64> {
    let mut epoch: u64 = 0;
    let mut last: Option<u32> = None;
    ticks
        .into_iter()
        .map(|t| {
            if let Some(prev) = last {
                if t < prev && prev - t > u32::MAX / 2 {
                    epoch += 1 << 32;
                } else if t > prev && t - prev > u32::MAX / 2 && epoch > 0 {
                    // A late sample from before the wrap.
                    return epoch - (1 << 32) + u64::from(t);
                }
            }
            last = Some(t);
            epoch + u64::from(t)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_by_time_not_by_order() {
        // RGB stream starts late and misses one frame; depth 2 has no partner.
        let depth = [0.000, 0.033, 0.066, 0.100];
        let rgb = [0.030, 0.101, 0.135];
        let pairs = associate(&depth, &rgb, 0.020);
        assert_eq!(pairs, vec![(1, 0), (3, 1)]);
    }

    #[test]
    fn a_depth_image_far_from_every_rgb_image_is_a_frame_of_its_own() {
        // 30 Hz; RGB missing from 0.1 to 0.5 s, and once alone at 0.7 s.
        let depth: Vec<f64> = (0..30).map(|k| f64::from(k) / 30.0).collect();
        let rgb: Vec<f64> = depth
            .iter()
            .copied()
            .filter(|&t| !(0.09..0.51).contains(&t) && (t - 0.7).abs() > 0.01)
            .collect();
        let f = frames(&depth, &rgb, 0.005);
        let alone: Vec<usize> = f.iter().filter(|p| p.1.is_none()).map(|p| p.0).collect();
        // Depth 3..=15 have no partner; of those, 5..=13 are three frame
        // periods or more from the RGB images 2 and 16. Depth 21 (0.7 s)
        // has RGB images 33 ms either side: dropped.
        assert_eq!(alone, (5..=13).collect::<Vec<_>>());
        assert_eq!(f.len(), rgb.len() + 9);
        assert!(f.windows(2).all(|w| w[0].0 < w[1].0), "in depth order");
        // No RGB at all: every depth image is a frame.
        assert_eq!(frames(&depth, &[], 0.005).len(), 30);
        // Exactly the limit away is near enough to drop.
        let limit = DEPTH_ONLY_AFTER_S;
        assert_eq!(frames(&[0.0, limit], &[0.0], 0.005), vec![(0, Some(0))]);
        assert_eq!(
            frames(&[0.0, 0.1], &[0.0], 0.005),
            vec![(0, Some(0)), (1, None)]
        );
    }

    #[test]
    fn each_image_is_used_once_and_closest_wins() {
        let depth = [1.000, 1.010];
        let rgb = [1.008];
        assert_eq!(associate(&depth, &rgb, 0.020), vec![(1, 0)]);
    }

    #[test]
    fn unwrap_handles_wrap_and_interleaving() {
        let near_end = u32::MAX - 1000;
        let ticks = [near_end, near_end + 500, 200, near_end + 900, 1200];
        let u = unwrap_ticks(ticks);
        assert_eq!(u[0], u64::from(near_end));
        assert_eq!(u[2], (1u64 << 32) + 200);
        assert_eq!(u[3], u64::from(near_end + 900));
        assert_eq!(u[4], (1u64 << 32) + 1200);
    }
}
