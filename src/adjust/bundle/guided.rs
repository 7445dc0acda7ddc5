//! Guided search: the keyframes that see a landmark but whose verified
//! pairs did not match it (ORB-SLAM's search by projection, Mur-Artal et
//! al. 2015 §V-D, here in 3D, since every keypoint has its depth).
//!
//! A track only holds the keyframes whose pairs were verified, and a pair
//! keeps only the matches that passed Lowe's ratio test against the whole
//! other image. A keyframe that sees the landmark from a third view, or a
//! keypoint that a similar one elsewhere in the image made ambiguous, is
//! left out, so tracks are short (fr1/rpy: 3.9 members a landmark). Here
//! every keypoint with depth of every keyframe is placed in the world at
//! the pose graph's pose and looked up among the landmarks near it:
//! - **in space**: within `radius_m` of the landmark (the pose graph's
//!   errors are centimetres);
//! - **by descriptor**: nearer to one of the landmark's members than the
//!   members of one track, which verified matches joined, mostly are to
//!   each other (the `quantile` of those distances), and
//!   nearer than `ratio` × the next landmark within the radius (Lowe's test,
//!   among the candidates the geometry leaves);
//! - **one to one**: a keypoint already in a track, a keyframe that already
//!   observes the landmark, or a second keypoint of one keyframe wanting the
//!   same landmark (only the nearest by descriptor stays) is not added.
//!
//! What is added is a track member like any other: [`super::place`] still
//! removes members far from the landmark, and the adjustment's outlier
//! round those its solution contradicts. The verified matches themselves
//! are never matched again.

use std::sync::Arc;

use nalgebra::Vector3;
use rustc_hash::{FxHashMap, FxHashSet};

use super::tracks::Member;
use crate::adjust::graph::PoseGraph;
use crate::registration::coarse::FrameFeatures;
use crate::registration::matching::distance_sq;
use crate::registration::nn::{KdIndex, NearestNeighbour};
use crate::registration::sift::descriptor::LEN;

/// The gates (`[adjust.bundle_adjustment] guided_*`).
#[derive(Debug, Clone, Copy)]
pub struct Gates {
    pub radius_m: f64,
    pub quantile: f64,
    pub ratio: f64,
}

/// Adds to `tracks` the members the guided search finds; returns how many.
pub fn extend(
    tracks: &mut [Vec<Member>],
    station_of: &[Option<usize>],
    features: &[Option<Arc<FrameFeatures>>],
    graph: &PoseGraph,
    gates: Gates,
) -> usize {
    let descriptor = |(kf, kp): Member| -> Option<&[u8; LEN]> {
        features[kf as usize]
            .as_ref()?
            .features
            .descriptors
            .get(kp as usize)
    };
    let world = |m: Member| super::member_points(m, station_of, features, graph).map(|p| p.2);
    // The landmarks as the pose graph places them, and the descriptor
    // distances between members of one track (consecutive by keyframe),
    // which verified matches joined.
    let mut used: FxHashSet<Member> = FxHashSet::default();
    let mut at: Vec<[f32; 3]> = Vec::new();
    let mut landmark_track: Vec<usize> = Vec::new();
    let mut accepted: Vec<u32> = Vec::new();
    for (t, track) in tracks.iter().enumerate() {
        used.extend(track.iter().copied());
        let points: Vec<Vector3<f64>> = track.iter().filter_map(|&m| world(m)).collect();
        if points.len() < 2 {
            continue;
        }
        let x = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
        at.push([x.x as f32, x.y as f32, x.z as f32]);
        landmark_track.push(t);
        let ds: Vec<&[u8; LEN]> = track.iter().filter_map(|&m| descriptor(m)).collect();
        accepted.extend(ds.windows(2).map(|w| distance_sq(w[0], w[1])));
    }
    if at.is_empty() || accepted.is_empty() {
        return 0;
    }
    accepted.sort_unstable();
    let max_sq = accepted[((accepted.len() - 1) as f64 * gates.quantile).round() as usize];
    let ratio_sq = gates.ratio * gates.ratio;
    let index = KdIndex::new(at);
    let radius_sq = (gates.radius_m * gates.radius_m) as f32;
    let mut near = Vec::new();
    let mut scored: Vec<(u32, usize)> = Vec::new();
    // (keyframe, track) → (descriptor distance², keypoint), the nearest
    // keypoint of each keyframe for each track.
    let mut found: FxHashMap<(u32, usize), (u32, u32)> = FxHashMap::default();
    let observed: FxHashSet<(u32, usize)> = tracks
        .iter()
        .enumerate()
        .flat_map(|(t, track)| track.iter().map(move |&(kf, _)| (kf, t)))
        .collect();
    for (kf, f) in features.iter().enumerate() {
        let Some(f) = f else { continue };
        if station_of[kf].is_none() {
            continue;
        }
        let kf = kf as u32;
        for kp in 0..f.points.len() as u32 {
            if used.contains(&(kf, kp)) {
                continue;
            }
            let (Some(w), Some(d)) = (world((kf, kp)), descriptor((kf, kp))) else {
                continue;
            };
            let q = [w.x as f32, w.y as f32, w.z as f32];
            index.nearest_k_within_into(&q, 4, radius_sq, &mut near);
            // The landmarks near in space by descriptor distance (to their
            // nearest member); the first two decide.
            scored.clear();
            scored.extend(near.iter().map(|&(j, _)| {
                let t = landmark_track[j];
                let dist = tracks[t]
                    .iter()
                    .filter_map(|&m| descriptor(m))
                    .map(|m| distance_sq(d, m))
                    .min()
                    .unwrap_or(u32::MAX);
                (dist, t)
            }));
            scored.sort_unstable();
            let Some(&(dist, t)) = scored.first() else {
                continue;
            };
            let second = scored.get(1).map_or(u32::MAX, |s| s.0);
            let unambiguous = f64::from(dist) < ratio_sq * f64::from(second);
            if dist > max_sq || !unambiguous || observed.contains(&(kf, t)) {
                continue;
            }
            let entry = found.entry((kf, t)).or_insert((dist, kp));
            if dist < entry.0 {
                *entry = (dist, kp);
            }
        }
    }
    let mut added: Vec<((u32, usize), (u32, u32))> = found.into_iter().collect();
    added.sort_unstable();
    for &((kf, t), (_, kp)) in &added {
        tracks[t].push((kf, kp));
    }
    for track in tracks.iter_mut() {
        track.sort_unstable();
    }
    added.len()
}
