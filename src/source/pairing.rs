//! Association of RGB and depth images by time, never by order.
//!
//! The rule is the TUM benchmark's `associate.py`: every (depth, rgb) pair
//! whose times differ by at most the tolerance is a candidate; candidates are
//! taken greedily from the smallest difference up, each image used at most
//! once. The result is sorted by depth time.

/// Index pairs `(depth, rgb)` associated within `tolerance_s`.
/// Both inputs must be sorted ascending.
pub fn associate(depth_times: &[f64], rgb_times: &[f64], tolerance_s: f64) -> Vec<(usize, usize)> {
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    let mut lo = 0;
    for (di, &t) in depth_times.iter().enumerate() {
        while lo < rgb_times.len() && rgb_times[lo] < t - tolerance_s {
            lo += 1;
        }
        let mut ri = lo;
        while ri < rgb_times.len() && rgb_times[ri] <= t + tolerance_s {
            candidates.push(((rgb_times[ri] - t).abs(), di, ri));
            ri += 1;
        }
    }
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut depth_used = vec![false; depth_times.len()];
    let mut rgb_used = vec![false; rgb_times.len()];
    let mut pairs = Vec::new();
    for (_, di, ri) in candidates {
        if !depth_used[di] && !rgb_used[ri] {
            depth_used[di] = true;
            rgb_used[ri] = true;
            pairs.push((di, ri));
        }
    }
    pairs.sort_unstable();
    pairs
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
