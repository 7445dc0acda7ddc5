//! Live relocalisation (beyond the paper): the place index of loop closure
//! ([`super::vocabulary`]) grown from the keyframes the live odometry
//! registers, so that a frame registered after tracking was lost is tried
//! against any earlier place, not only the last reference.
//!
//! - **Places.** The keyframes of loop closure's rule
//!   ([`LoopClosureConfig::keyframe_gate`]) among the frames registered in
//!   the session's world frame (not those of an odometry restarted in its
//!   own frame, which would place a frame in the wrong one), each kept whole
//!   (cloud, index, SIFT features) while three quarters of
//!   `adjust.loop_closure.session_cache_mb` last: the same frames the
//!   session keeps for loop closure, shared, not copied. Past that budget
//!   no new place is added (said once in the log).
//! - **The index.** A vocabulary tree trained on the places' descriptors
//!   (loop closure's `[adjust.loop_closure.vocabulary]`) the first time a
//!   frame looks for its place, and trained again when the places have
//!   doubled since (at most log₂ of the keyframes times: a few hundred
//!   milliseconds each); the bags of words are added as places come.
//! - **Candidates.** For a frame with data, the `appearance_candidates`
//!   best places by bag-of-words score, then the `proximity_candidates`
//!   nearest the last pose held whose viewing direction is within
//!   `adjust.loop_closure.proximity_angle_deg`; the reference the odometry
//!   has just failed against is left out. They are queued: each frame
//!   verifies at most `checks_per_frame` of them (the live budget), and the
//!   queue is filled again from the frame that finds it empty.
//! - **Verification** as loop closure's ([`check_place`]): the coarse step
//!   on the two frames' features first (most wrong places fail there, in a
//!   few milliseconds), then [`crate::registration::register_pair`] with
//!   the coarse result required, the registration's gates and a
//!   well-conditioned information.

use std::collections::VecDeque;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tracing::{debug, info, warn};

use super::loop_closure::{check_place, LoopClosureConfig, VerifiedPose};
use super::vocabulary::{Database, Vocabulary};
use super::MemoryBudget;
use crate::calibration::Calibration;
use crate::geometry::se3::MotionSelector;
use crate::geometry::Pose;
use crate::registration::{
    CoarseStep, Method, RegistrationConfig, RegistrationFrame, StageTimings,
};

/// Live relocalisation settings (`[pipeline.relocalise]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RelocaliseConfig {
    pub enabled: bool,
    /// Candidate places verified per frame, at most (1 or 2: each is a
    /// registration, and the frame's own budget is one).
    pub checks_per_frame: usize,
    /// Candidates by appearance (bag-of-words score) per query.
    pub appearance_candidates: usize,
    /// Candidates by the last pose held per query.
    pub proximity_candidates: usize,
    /// A frame that registers, but weakly, looks for its place too once
    /// tracking has been weak for this long, s.
    pub weak_after_s: f64,
    /// Lost this long on frames with data, with no known place found, the
    /// odometry starts again from the current frame in its own frame (its
    /// pose the last one held), s; a known place joins it to the session's
    /// frame later.
    pub restart_after_s: f64,
    /// While the odometry runs in its own frame after a restart, frames
    /// look for a known place at most this often, s.
    pub restarted_interval_s: f64,
}

impl Default for RelocaliseConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            checks_per_frame: 2,
            appearance_candidates: 3,
            proximity_candidates: 2,
            weak_after_s: 1.0,
            restart_after_s: 1.0,
            restarted_interval_s: 0.25,
        }
    }
}

impl RelocaliseConfig {
    pub fn validate(&self) -> Result<(), String> {
        let key = |k: &str| format!("pipeline.relocalise.{k}");
        if !(1..=2).contains(&self.checks_per_frame) {
            return Err(format!(
                "{} = {} must be 1 or 2 (the live budget)",
                key("checks_per_frame"),
                self.checks_per_frame
            ));
        }
        if self.appearance_candidates + self.proximity_candidates == 0 {
            return Err(format!(
                "{} and {} cannot both be 0 (set enabled = false instead)",
                key("appearance_candidates"),
                key("proximity_candidates")
            ));
        }
        super::zero_or_positive(
            "pipeline.relocalise",
            &[
                ("weak_after_s", self.weak_after_s),
                ("restart_after_s", self.restart_after_s),
                ("restarted_interval_s", self.restarted_interval_s),
            ],
        )
    }
}

/// Keyframes of an earlier session, placed in its world frame (its
/// trajectory.tum), for a session that continues in its map (`--continue`).
pub struct PriorPlaces {
    /// The earlier session's name (its directory's).
    pub session: String,
    pub frames: Vec<(Arc<RegistrationFrame>, Pose)>,
}

/// A keyframe the live odometry placed in the session's world frame, or
/// one of an earlier session's (`prior`).
struct Place {
    frame: Arc<RegistrationFrame>,
    world_from_camera: Pose,
    prior: bool,
    /// Its words, by the vocabulary the index was last trained with.
    histogram: Vec<(u32, u32)>,
}

/// The vocabulary, the places it was trained on, and the database of the
/// places' bags of words (rebuilt when places were added since).
struct Index {
    vocabulary: Vocabulary,
    trained_on: usize,
    database: Database,
    documents: usize,
}

/// A place found for a frame.
#[derive(Debug, Clone)]
pub struct Found {
    /// The keyframe's frame index and where it is.
    pub keyframe: usize,
    pub world_from_keyframe: Pose,
    /// The frame in the keyframe's frame, verified.
    pub verified: VerifiedPose,
    pub method: Method,
    /// The earlier session the keyframe is of (`--continue`), if it is.
    pub session: Option<String>,
}

/// The live place index and its queue of candidates; see the module docs.
pub struct Relocaliser {
    config: RelocaliseConfig,
    loop_closure: LoopClosureConfig,
    registration: RegistrationConfig,
    calibration: Calibration,
    places: Vec<Place>,
    selector: MotionSelector,
    budget: MemoryBudget,
    full: bool,
    index: Option<Index>,
    /// Candidates still to verify, positions into `places`.
    queue: VecDeque<usize>,
    /// Candidates verified since [`Self::reset`].
    checks: usize,
    /// The earlier session of the prior places, when there are any.
    prior_session: Option<String>,
}

/// The share of `session_cache_mb` the places may hold (as the session's
/// keyframe cache holds whole frames).
const PLACES_SHARE: f64 = 0.75;

impl Relocaliser {
    pub fn new(
        config: &RelocaliseConfig,
        loop_closure: &LoopClosureConfig,
        registration: &RegistrationConfig,
        calibration: &Calibration,
    ) -> Self {
        Self {
            config: config.clone(),
            loop_closure: loop_closure.clone(),
            registration: registration.clone(),
            calibration: calibration.clone(),
            places: Vec::new(),
            selector: MotionSelector::new(loop_closure.keyframe_gate()),
            budget: MemoryBudget::megabytes(loop_closure.session_cache_mb),
            full: false,
            index: None,
            queue: VecDeque::new(),
            checks: 0,
            prior_session: None,
        }
    }

    /// Adds an earlier session's keyframes as places (within the same
    /// budget), in that session's world frame.
    pub fn add_prior(&mut self, prior: PriorPlaces) {
        for (frame, world_from_camera) in prior.frames {
            if frame.features().is_none() {
                continue;
            }
            if !self.budget.spend_within(frame.heap_bytes(), PLACES_SHARE) {
                warn!(
                    "relocalisation: {}'s keyframes fill three quarters of adjust.loop_closure.session_cache_mb; {} of them are places",
                    prior.session,
                    self.places.len()
                );
                break;
            }
            self.places.push(Place {
                frame,
                world_from_camera,
                prior: true,
                histogram: Vec::new(),
            });
        }
        self.prior_session = Some(prior.session);
    }

    pub fn config(&self) -> &RelocaliseConfig {
        &self.config
    }

    /// Candidates verified since the last [`Self::reset`].
    pub fn checks(&self) -> usize {
        self.checks
    }

    /// Takes a frame registered in the session's world frame at
    /// `world_from_camera`: a new place when it is a keyframe with features.
    pub fn offer(&mut self, frame: &Arc<RegistrationFrame>, world_from_camera: &Pose) {
        if !self.selector.offer(world_from_camera) || frame.features().is_none() || self.full {
            return;
        }
        if !self.budget.spend_within(frame.heap_bytes(), PLACES_SHARE) {
            self.full = true;
            warn!(
                places = self.places.len(),
                "relocalisation: the places fill three quarters of adjust.loop_closure.session_cache_mb; later keyframes are not added"
            );
            return;
        }
        let histogram = self
            .index
            .as_ref()
            .map(|i| i.vocabulary.histogram(descriptors(frame)))
            .unwrap_or_default();
        self.places.push(Place {
            frame: Arc::clone(frame),
            world_from_camera: *world_from_camera,
            prior: false,
            histogram,
        });
    }

    /// Forgets the queue and the count of checks: tracking is back.
    pub fn reset(&mut self) {
        self.queue.clear();
        self.checks = 0;
    }

    /// Tries `current` (held at `world_from_camera`, not registered to
    /// `exclude`) against at most `checks_per_frame` queued places; the
    /// first that verifies.
    pub fn find(
        &mut self,
        current: &RegistrationFrame,
        world_from_camera: &Pose,
        exclude: Option<usize>,
    ) -> Option<Found> {
        let features = current.features()?;
        if current.keypoints_with_depth() < self.loop_closure.min_correspondences {
            return None;
        }
        if self.queue.is_empty() {
            self.fill_queue(current, world_from_camera, exclude);
        }
        for _ in 0..self.config.checks_per_frame {
            let p = self.queue.pop_front()?;
            self.checks += 1;
            let place = &self.places[p];
            let reference_features = place.frame.features()?;
            let coarse = CoarseStep::run(
                reference_features,
                features,
                &self.registration,
                &self.calibration,
                &mut StageTimings::default(),
            );
            if let Err(why) = coarse.require(self.loop_closure.min_correspondences) {
                debug!(
                    frame = current.index,
                    place = place.frame.index,
                    "relocalisation: {why}"
                );
                continue;
            }
            let guess = place.world_from_camera.inverse() * world_from_camera;
            let check = check_place(
                (&place.frame, current),
                &guess,
                current.index.saturating_sub(place.frame.index).max(1),
                coarse,
                (&self.registration, &self.calibration, &self.loop_closure),
            );
            match check.outcome {
                Ok(verified) => {
                    return Some(Found {
                        keyframe: place.frame.index,
                        world_from_keyframe: place.world_from_camera,
                        verified,
                        method: check.method,
                        session: place.prior.then(|| self.prior_session.clone()).flatten(),
                    })
                }
                Err(why) => {
                    debug!(
                        frame = current.index,
                        place = place.frame.index,
                        "relocalisation: {why}"
                    );
                }
            }
        }
        None
    }

    /// Queues the candidates of `current`: by appearance, then by the pose held.
    fn fill_queue(&mut self, current: &RegistrationFrame, here: &Pose, exclude: Option<usize>) {
        let appearance = self.config.appearance_candidates > 0 && !self.places.is_empty();
        if appearance {
            self.update_index();
        }
        let allowed = |p: usize| Some(self.places[p].frame.index) != exclude;
        let mut queued: Vec<usize> = Vec::new();
        if let Some(index) = self.index.as_ref().filter(|_| appearance) {
            let histogram = index.vocabulary.histogram(descriptors(current));
            queued.extend(
                index
                    .database
                    .query_histogram(&histogram, allowed)
                    .into_iter()
                    .take(self.config.appearance_candidates)
                    .map(|(p, _)| p),
            );
        }
        let axis = here.rotation * nalgebra::Vector3::z();
        let cos_max = self.loop_closure.proximity_angle_deg.to_radians().cos();
        let mut near: Vec<(f64, usize)> = (0..self.places.len())
            .filter(|&p| allowed(p) && !queued.contains(&p))
            .filter(|&p| {
                (self.places[p].world_from_camera.rotation * nalgebra::Vector3::z()).dot(&axis)
                    >= cos_max
            })
            .map(|p| {
                let d =
                    self.places[p].world_from_camera.translation.vector - here.translation.vector;
                (d.norm(), p)
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        queued.extend(
            near.iter()
                .take(self.config.proximity_candidates)
                .map(|n| n.1),
        );
        self.queue.extend(queued);
    }

    /// The index over every place: trained the first time, again when the
    /// places have doubled since; the new places' words added.
    fn update_index(&mut self) {
        let n = self.places.len();
        let stale = self.index.as_ref().is_none_or(|i| n >= 2 * i.trained_on);
        if stale {
            let started = std::time::Instant::now();
            let images: Vec<&[[u8; 128]]> =
                self.places.iter().map(|p| descriptors(&p.frame)).collect();
            let vocabulary = self.loop_closure.vocabulary.train(&images);
            for p in &mut self.places {
                p.histogram = vocabulary.histogram(descriptors(&p.frame));
            }
            info!(
                places = n,
                words = vocabulary.words(),
                "relocalisation: place index trained in {:.0} ms",
                started.elapsed().as_secs_f64() * 1e3
            );
            self.index = Some(Index {
                vocabulary,
                trained_on: n,
                database: Database::new(&[], 0),
                documents: usize::MAX,
            });
        }
        let Some(index) = self.index.as_mut() else {
            return;
        };
        if index.documents != n {
            let histograms: Vec<Vec<(u32, u32)>> =
                self.places.iter().map(|p| p.histogram.clone()).collect();
            index.database = Database::new(&histograms, index.vocabulary.words());
            index.documents = n;
        }
    }
}

fn descriptors(frame: &RegistrationFrame) -> &[[u8; 128]] {
    frame
        .features()
        .map_or(&[], |f| f.features.descriptors.as_slice())
}
