//! The keyframes: which stations loop closure looks at (one rule,
//! [`super::loop_closure::LoopClosureConfig::keyframe_gate`], for the session and the stage
//! after it), and those the session keeps ready for it, within a budget.

use std::sync::Arc;

use rustc_hash::FxHashMap;

use super::MemoryBudget;
use super::Station;
use crate::geometry::se3::{MotionGate, MotionSelector};
use crate::registration::coarse::FrameFeatures;
use crate::registration::RegistrationFrame;

/// Keyframes among `stations` (positions into it), by [`super::loop_closure::LoopClosureConfig::keyframe_gate`];
/// the session keeps the same ones as it goes ([`KeyframeCache`]). Merged
/// sessions (`session` of a station: which) each start with a keyframe.
pub fn select_keyframes(
    stations: &[Station],
    gate: MotionGate,
    session: impl Fn(&Station) -> usize,
) -> Vec<usize> {
    let mut selector = MotionSelector::new(gate);
    let mut current = None;
    (0..stations.len())
        .filter(|&k| {
            // Each merged session's first station starts its own choice:
            // its poses are in its own frame.
            let s = Some(session(&stations[k]));
            if s != current {
                current = s;
                selector = MotionSelector::new(gate);
            }
            selector.offer(&stations[k].world_from_camera)
        })
        .collect()
}

/// Keyframes a session has already made ready, by frame index: whole
/// registration frames while they fit in three quarters of the budget, then
/// the features of the later ones while the whole budget lasts (a tenth of
/// a frame's size each). What does not fit is read from the recording
/// again after the session, so that memory stays bounded however long the
/// session runs over the same place.
#[derive(Debug, Default)]
pub struct KeyframeCache {
    pub features: FxHashMap<usize, Arc<FrameFeatures>>,
    pub frames: FxHashMap<usize, Arc<RegistrationFrame>>,
    budget: MemoryBudget,
}

/// The share of [`KeyframeCache`]'s budget whole frames may take.
const WHOLE_FRAMES_SHARE: f64 = 0.75;

impl KeyframeCache {
    pub fn new(budget_mb: usize) -> Self {
        Self {
            budget: MemoryBudget::megabytes(budget_mb),
            ..Self::default()
        }
    }

    /// Keeps keyframe `index`: the whole frame while three quarters of the
    /// budget last, else its features while the budget lasts.
    pub fn insert(&mut self, index: usize, frame: Arc<RegistrationFrame>) {
        let features = frame.shared_features();
        if self
            .budget
            .spend_within(frame.heap_bytes(), WHOLE_FRAMES_SHARE)
        {
            if let Some(f) = features {
                self.features.insert(index, f);
            }
            self.frames.insert(index, frame);
        } else if let Some(f) = features.filter(|f| self.budget.spend(f.heap_bytes())) {
            self.features.insert(index, f);
        }
    }

    /// The same keyframes under other numbers (`renumber` gives each
    /// index's new one, or None to leave it out).
    pub fn renumbered(&self, renumber: impl Fn(usize) -> Option<usize>) -> Self {
        Self {
            features: self
                .features
                .iter()
                .filter_map(|(i, f)| Some((renumber(*i)?, Arc::clone(f))))
                .collect(),
            frames: self
                .frames
                .iter()
                .filter_map(|(i, f)| Some((renumber(*i)?, Arc::clone(f))))
                .collect(),
            budget: self.budget,
        }
    }

    /// Memory held by the frames and features kept, bytes (approximate).
    pub fn frame_bytes(&self) -> usize {
        self.budget.used()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::{Preparer, RegistrationConfig, StageTimings};
    use crate::source::synthetic::{SyntheticConfig, SyntheticSource};

    /// Stations 1 cm apart: one keyframe each 15 cm, and each merged
    /// session's first station a keyframe wherever its own frame puts it.
    #[test]
    fn keyframes_every_gate_and_at_each_session_s_start() {
        let gate = crate::adjust::loop_closure::LoopClosureConfig::default().keyframe_gate();
        let stations: Vec<Station> = (0..60)
            .map(|k| Station {
                frame: k,
                timestamp: k as f64,
                world_from_camera: crate::geometry::Pose::translation(0.01 * k as f64, 0.0, 0.0),
            })
            .collect();
        assert_eq!(
            select_keyframes(&stations[..40], gate, |_| 0),
            vec![0, 15, 30]
        );
        // Frames 40.. a second session: its first station 10 cm from the
        // first session's last keyframe, but in a frame of its own.
        let by_session = select_keyframes(&stations, gate, |s| usize::from(s.frame >= 40));
        assert_eq!(by_session, vec![0, 15, 30, 40, 55]);
        assert_eq!(
            select_keyframes(&stations, gate, |_| 0),
            vec![0, 15, 30, 45]
        );
    }

    #[test]
    fn the_session_cache_keeps_whole_frames_and_then_features_within_its_budget() {
        let source = SyntheticSource::new(&SyntheticConfig::default()).unwrap();
        let mut preparer =
            Preparer::new(RegistrationConfig::default(), source.calibration().clone());
        let frames: Vec<Arc<RegistrationFrame>> = (0..3)
            .map(|k| {
                let f = source.render(k);
                Arc::new(preparer.registration_frame(&f, None, &mut StageTimings::default()))
            })
            .collect();
        // A frame holds its cloud: hundreds of kilobytes, not a few.
        let sizes: Vec<usize> = frames.iter().map(|f| f.heap_bytes()).collect();
        assert!(sizes.iter().all(|&b| b > 200_000), "{sizes:?}");
        let fill = |budget_mb: usize| {
            let mut cache = KeyframeCache::new(budget_mb);
            for (k, f) in frames.iter().enumerate() {
                cache.insert(k, Arc::clone(f));
            }
            cache
        };
        // No budget: nothing is kept (the post-session stage reads it all).
        let none = fill(0);
        assert_eq!(
            (none.features.len(), none.frames.len(), none.frame_bytes()),
            (0, 0, 0)
        );
        let all = fill(1024);
        assert_eq!((all.features.len(), all.frames.len()), (3, 3));
        assert_eq!(all.frame_bytes(), sizes.iter().sum::<usize>());
        // Whole frames take at most three quarters; the features of the
        // others fit in the rest, and nothing goes past the budget.
        for budget in [sizes[0] * 4 / 3 + 1, sizes[0] + sizes[1]] {
            let mut cache = KeyframeCache {
                budget: MemoryBudget {
                    used: 0,
                    limit: budget,
                },
                ..KeyframeCache::default()
            };
            for (k, f) in frames.iter().enumerate() {
                cache.insert(k, Arc::clone(f));
            }
            assert!(cache.frame_bytes() <= budget);
            assert!(cache.frames.contains_key(&0) && !cache.frames.contains_key(&2));
            assert_eq!(cache.features.len(), 3, "budget {budget}");
        }
        let features = |k: usize| frames[k].shared_features().unwrap().heap_bytes();
        let mut tight = KeyframeCache {
            budget: MemoryBudget {
                used: 0,
                limit: features(0) + features(1),
            },
            ..KeyframeCache::default()
        };
        for (k, f) in frames.iter().enumerate() {
            tight.insert(k, Arc::clone(f));
        }
        assert!(tight.frames.is_empty());
        assert_eq!(tight.features.len(), 2, "the third's features do not fit");
        let renumbered = all.renumbered(|k| (k != 1).then_some(k + 10));
        let mut keys: Vec<usize> = renumbered.frames.keys().copied().collect();
        keys.sort_unstable();
        assert_eq!(keys, [10, 12]);
        assert_eq!(renumbered.features.len(), 2);
    }
}
