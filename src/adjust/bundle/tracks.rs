//! Tracks: the keypoints that verified matches join across keyframes.
//!
//! Every verified pair of keyframes (a loop, or a keyframe and the one
//! before it: loop closure's local candidates) gives the keypoint pairs its
//! coarse step kept: matched by descriptor, inliers of the fundamental
//! matrix, kept by the WLS's data snooping. Those pairs join keypoints into
//! tracks by union–find; nothing is matched again.
//!
//! **The rule for contradicting tracks.** A track that holds two different
//! keypoints of one keyframe says that one point is two places in one
//! image: one of its matches is wrong, and the matches alone cannot tell
//! which. Such a track is dropped whole. A track whose members disagree in
//! space (a member farther from the others than its covariance allows)
//! loses those members where the landmarks are placed ([`super::landmarks`]).

use rustc_hash::FxHashMap;

use crate::adjust::loop_closure::KeyframeMatches;

/// A keypoint of a keyframe: (position in the keyframe list, keypoint index).
pub type Member = (u32, u32);

/// What building the tracks found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Tracks {
    /// Each track's members, by keyframe then keypoint; tracks in the order
    /// of their first member.
    pub tracks: Vec<Vec<Member>>,
    /// Tracks dropped for holding two keypoints of one keyframe.
    pub contradicting: usize,
}

fn find(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        parent[x as usize] = parent[parent[x as usize] as usize];
        x = parent[x as usize];
    }
    x
}

/// The tracks the verified `matches` make, of two members or more.
pub fn build(matches: &[KeyframeMatches]) -> Tracks {
    let mut node: FxHashMap<Member, u32> = FxHashMap::default();
    let mut members: Vec<Member> = Vec::new();
    let mut parent: Vec<u32> = Vec::new();
    let mut id = |m: Member, parent: &mut Vec<u32>| -> u32 {
        *node.entry(m).or_insert_with(|| {
            let k = members.len() as u32;
            members.push(m);
            parent.push(k);
            k
        })
    };
    for pair in matches {
        for &(r, c) in &pair.keypoints {
            let a = id((pair.reference as u32, r), &mut parent);
            let b = id((pair.current as u32, c), &mut parent);
            let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
            if ra != rb {
                parent[ra.max(rb) as usize] = ra.min(rb);
            }
        }
    }
    let mut by_root: FxHashMap<u32, Vec<Member>> = FxHashMap::default();
    let mut order: Vec<u32> = Vec::new();
    for k in 0..members.len() as u32 {
        let root = find(&mut parent, k);
        let group = by_root.entry(root).or_insert_with(|| {
            order.push(root);
            Vec::new()
        });
        group.push(members[k as usize]);
    }
    let mut out = Tracks::default();
    for root in order {
        let mut track = by_root.remove(&root).unwrap_or_default();
        if track.len() < 2 {
            continue;
        }
        track.sort_unstable();
        if track.windows(2).any(|w| w[0].0 == w[1].0) {
            out.contradicting += 1;
            continue;
        }
        out.tracks.push(track);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(reference: usize, current: usize, keypoints: &[(u32, u32)]) -> KeyframeMatches {
        KeyframeMatches {
            reference,
            current,
            keypoints: keypoints.to_vec(),
        }
    }

    #[test]
    fn matches_chain_into_tracks_and_a_contradicting_one_is_dropped() {
        let tracks = build(&[
            // Keypoint 5 of keyframe 0 seen as 7 in 1 and 2 in 2: one track.
            pair(0, 1, &[(5, 7), (6, 8)]),
            pair(1, 2, &[(7, 2)]),
            // A loop from 3 back to 0 joins it too.
            pair(0, 3, &[(5, 1)]),
            // Keypoints 9 and 10 of keyframe 4 both matched to 3 of keyframe 5,
            // and 10 to 4 of keyframe 6: one point two places in keyframe 4.
            pair(4, 5, &[(9, 3), (10, 3)]),
            pair(4, 6, &[(10, 4)]),
        ]);
        assert_eq!(
            tracks.tracks,
            vec![vec![(0, 5), (1, 7), (2, 2), (3, 1)], vec![(0, 6), (1, 8)]]
        );
        assert_eq!(tracks.contradicting, 1);
    }
}
