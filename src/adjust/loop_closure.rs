//! Loop closure (beyond the paper, whose §2.3 leaves revisits out): find
//! pairs of keyframes that see the same place, verify each by the pairwise
//! registration the odometry uses ([`register_pair`]), and hand the
//! verified ones to the adjustment as loop edges.
//!
//! 1. **Keyframes** from the odometry: the first station, then each station
//!    that has moved `keyframe_translation_m` or turned `keyframe_rotation_deg`
//!    from the last keyframe.
//! 2. **Candidates** for each keyframe among earlier ones:
//!    - *local*: the `local_keyframes` keyframes before it, which ties the
//!      chain of frame-to-frame edges to frame-to-keyframe ones; only those
//!      at least `local_min_frames` frames back (nearer, the pair repeats the
//!      odometry's own edges: a keyframe one frame back *is* an odometry
//!      pair, and counting it twice would only overweight it);
//!    - *appearance*: the best `appearance_candidates` of the keyframes at
//!      least `min_separation_s` older, by the bag-of-words score of
//!      [`super::vocabulary`] normalised by the score with the keyframe just
//!      before (DBoW2's η: how much this place resembles that one compared
//!      with how much it resembles itself a moment ago), kept when
//!      η ≥ `min_normalized_score`;
//!    - *proximity*: the `proximity_candidates` nearest of the keyframes at
//!      least `min_separation_s` older whose odometry position is within
//!      `proximity_radius_m` plus `proximity_growth` per metre travelled
//!      between the two (the odometry's uncertainty grows with the path) and
//!      whose viewing direction is within `proximity_angle_deg`.
//! 3. **Verification** by [`register_pair`] with the odometry's relative
//!    pose as the guess and the coarse step required with at least
//!    `min_correspondences` correspondences (the keypoints are the evidence
//!    of the same place; ICP alone from a drifted guess proves nothing); the
//!    registration's own gates apply, and the covariance must give a
//!    finite, positive-definite information of condition below
//!    `max_information_condition`.
//!
//! After a session, the keyframes come from the session itself: the
//! pipeline keeps each keyframe it registered, made ready for registration
//! (SIFT features, cloud, k-d tree, cells), in a [`KeyframeCache`] of at
//! most `session_cache_mb`: whole frames in three quarters of it, then only
//! the features of later keyframes until it is full. Keyframes that
//! are not kept (all of them under `kinectd adjust`) are read from the
//! recording: once for their SIFT features (all of them are needed before
//! the vocabulary exists), and again, only for keyframes that take part in a
//! verification, for their clouds.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use crate::registration::ms_since;

use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};
use tracing::{debug, warn};

use super::graph::{information_from_registration, Edge, EdgeKind};
use super::keyframes::{select_keyframes, KeyframeCache};
use super::vocabulary::{Database, Vocabulary};
use super::{FromSession, Station};
use crate::calibration::Calibration;
use crate::geometry::se3::MotionGate;
use crate::geometry::Pose;
use crate::parallel::map_indexed;
use crate::registration::coarse::FrameFeatures;
use crate::registration::{
    register_pair, CoarseStep, Method, PairOptions, Preparer, RegistrationConfig,
    RegistrationFailure, RegistrationFrame, StageTimings,
};
use crate::source::FrameReader;

/// Vocabulary settings (`[adjust.loop_closure.vocabulary]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VocabularyConfig {
    pub branching: usize,
    pub depth: usize,
    pub iterations: usize,
    /// Descriptors the vocabulary is trained on, at most (evenly sampled).
    pub max_training_descriptors: usize,
    pub seed: u64,
}

impl Default for VocabularyConfig {
    fn default() -> Self {
        Self {
            branching: 10,
            depth: 4,
            iterations: 5,
            max_training_descriptors: 20_000,
            seed: 1,
        }
    }
}

impl VocabularyConfig {
    /// A vocabulary trained by these settings on the descriptors of `images`.
    pub fn train(&self, images: &[&[[u8; 128]]]) -> Vocabulary {
        Vocabulary::train(
            images,
            self.branching,
            self.depth,
            self.iterations,
            self.max_training_descriptors,
            self.seed,
        )
    }
}

/// Loop-closure settings (`[adjust.loop_closure]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopClosureConfig {
    pub enabled: bool,
    pub keyframe_translation_m: f64,
    pub keyframe_rotation_deg: f64,
    /// Appearance and proximity candidates are at least this much older.
    pub min_separation_s: f64,
    /// Local candidates: the keyframes just before. Two, not one: each
    /// keyframe is then tied to the chain twice (pose graph ATE on
    /// fr1/rpy 23.4 → 23.0 mm, 7-Scenes 8.4 → 7.8, SUN3D 11.3 → 11.0, the
    /// demo 2.5 → 1.8), and the bundle adjustment's tracks run across three
    /// keyframes (21.2 → 19.9, 9.1 → 8.4, 11.3 → 10.5, 1.4 → 1.1), for
    /// 0.3 s more loop closure on fr1/rpy's 101 keyframes.
    pub local_keyframes: usize,
    /// A local candidate is at least this many frames before its keyframe.
    pub local_min_frames: usize,
    pub appearance_candidates: usize,
    pub min_normalized_score: f64,
    pub proximity_candidates: usize,
    pub proximity_radius_m: f64,
    /// Radius added per metre of path between the two keyframes.
    pub proximity_growth: f64,
    pub proximity_angle_deg: f64,
    /// Appearance and proximity candidates verified per keyframe, at most:
    /// after this many succeed, the rest are not tried (neighbouring
    /// keyframes close the same loop again).
    pub max_loops_per_keyframe: usize,
    /// Coarse correspondences a loop needs (after data snooping).
    pub min_correspondences: usize,
    pub max_information_condition: f64,
    /// Memory for the keyframes the session keeps ready for verification:
    /// whole frames in three quarters of it, then only their features;
    /// past it, nothing more is kept and the rest is read again.
    pub session_cache_mb: usize,
    pub vocabulary: VocabularyConfig,
}

impl Default for LoopClosureConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            keyframe_translation_m: 0.15,
            keyframe_rotation_deg: 10.0,
            min_separation_s: 2.0,
            local_keyframes: 2,
            local_min_frames: 3,
            appearance_candidates: 3,
            min_normalized_score: 0.3,
            proximity_candidates: 2,
            proximity_radius_m: 0.3,
            proximity_growth: 0.05,
            proximity_angle_deg: 30.0,
            max_loops_per_keyframe: 1,
            min_correspondences: 20,
            max_information_condition: 1e10,
            session_cache_mb: 512,
            vocabulary: VocabularyConfig::default(),
        }
    }
}

impl LoopClosureConfig {
    pub fn validate(&self) -> Result<(), String> {
        let key = |k: &str| format!("adjust.loop_closure.{k}");
        for (name, v) in [
            ("keyframe_translation_m", self.keyframe_translation_m),
            ("keyframe_rotation_deg", self.keyframe_rotation_deg),
            ("proximity_radius_m", self.proximity_radius_m),
            ("proximity_angle_deg", self.proximity_angle_deg),
            ("max_information_condition", self.max_information_condition),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{} = {v} must be positive", key(name)));
            }
        }
        super::zero_or_positive(
            "adjust.loop_closure",
            &[
                ("min_separation_s", self.min_separation_s),
                ("min_normalized_score", self.min_normalized_score),
                ("proximity_growth", self.proximity_growth),
            ],
        )?;
        if self.min_correspondences < 3 {
            return Err(format!(
                "{} = {} must be at least 3",
                key("min_correspondences"),
                self.min_correspondences
            ));
        }
        let v = &self.vocabulary;
        if !(2..=64).contains(&v.branching) || !(1..=8).contains(&v.depth) {
            return Err(format!(
                "{}: branching = {} must be 2..=64 and depth = {} 1..=8",
                key("vocabulary"),
                v.branching,
                v.depth
            ));
        }
        if v.iterations == 0 || v.max_training_descriptors < 100 {
            return Err(format!(
                "{}: iterations must be ≥ 1 and max_training_descriptors ≥ 100",
                key("vocabulary")
            ));
        }
        Ok(())
    }
}

/// How a candidate was found.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CandidateSource {
    Local,
    Appearance { score: f64, normalized_score: f64 },
    Proximity { distance_m: f64, radius_m: f64 },
}

/// One candidate pair and what its verification found (report.json).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopCandidate {
    /// The earlier keyframe (reference) and the later one, frame indices.
    pub from: usize,
    pub to: usize,
    pub sources: Vec<CandidateSource>,
    /// Distance and angle between the two by the odometry.
    pub odometry_distance_m: f64,
    pub odometry_angle_deg: f64,
    pub verified: bool,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub failure: Option<String>,
    pub method: Method,
    pub coarse_correspondences: usize,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub icp_rmse_m: Option<f64>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub icp_iterations: Option<usize>,
    /// How far the verified pose is from the odometry's relative pose.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub correction_m: Option<f64>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub correction_deg: Option<f64>,
    /// Filled after the adjustment: the edge's χ² there, the robust kernel's
    /// weight, and whether it shaped the solution.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub chi2: Option<f64>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub kernel_scale: Option<f64>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub kept: Option<bool>,
}

/// What loop closure found.
pub struct LoopClosures {
    pub keyframes: Vec<usize>,
    pub candidates: Vec<LoopCandidate>,
    /// The verified edges; `edge_candidate[k]` is the candidate of `edges[k]`.
    pub edges: Vec<Edge>,
    pub edge_candidate: Vec<usize>,
    /// The verified pairs' matches, `matches[k]` of `edges[k]`.
    pub matches: Vec<KeyframeMatches>,
    /// Each keyframe's features (`None`: unreadable or depth-only), in
    /// `keyframes`' order.
    pub features: Vec<Option<Arc<FrameFeatures>>>,
    pub vocabulary_words: usize,
    pub unreadable_keyframes: usize,
    /// Keyframes whose features, and whose registration frames in a
    /// verification, came from the session.
    pub from_session: FromSession,
    pub timings: LoopTimings,
}

/// The keypoints two keyframes share by a verified loop or local pair:
/// positions into [`LoopClosures::keyframes`], and the pairs of keypoint
/// indices (in the reference, in the current) the coarse step kept.
#[derive(Debug, Clone)]
pub struct KeyframeMatches {
    pub reference: usize,
    pub current: usize,
    pub keypoints: Vec<(u32, u32)>,
}

/// Wall time of each step, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LoopTimings {
    pub features_ms: f64,
    pub vocabulary_ms: f64,
    pub candidates_ms: f64,
    pub verification_ms: f64,
    /// Where the verification's time went, summed over its threads.
    pub verification_cpu: VerificationCpu,
}

/// Thread time of the verification's parts, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct VerificationCpu {
    /// Reading and decoding keyframes.
    pub read_ms: f64,
    /// Their clouds, cells and k-d trees.
    pub prepare_ms: f64,
    /// The coarse step on the stored features (and its gate), every pair.
    pub coarse_ms: f64,
    pub icp_ms: f64,
}

impl VerificationCpu {
    fn add(&mut self, other: &Self) {
        self.read_ms += other.read_ms;
        self.prepare_ms += other.prepare_ms;
        self.coarse_ms += other.coarse_ms;
        self.icp_ms += other.icp_ms;
    }
}

impl LoopClosureConfig {
    /// When a station is a new keyframe: it moved or turned this far from the last.
    pub fn keyframe_gate(&self) -> MotionGate {
        MotionGate {
            translation_m: self.keyframe_translation_m,
            rotation_deg: self.keyframe_rotation_deg,
        }
    }
}

/// Finds and verifies loop closures among the keyframes of `stations` (in
/// time order), reading frames from `reader` on `threads` threads; features
/// and frames in `cached` are taken from there. `sessions`: the frames of
/// each merged session (`kinectd merge`; empty for one session).
pub fn find_loops(
    reader: &dyn FrameReader,
    (stations, sessions): (&[Station], &[std::ops::Range<usize>]),
    cached: &KeyframeCache,
    registration: &RegistrationConfig,
    calibration: &Calibration,
    config: &LoopClosureConfig,
    workers: crate::parallel::Workers,
) -> LoopClosures {
    let crate::parallel::Workers { threads, progress } = workers;
    let mut timings = LoopTimings::default();
    let session_of = |s: &Station| sessions.iter().position(|r| r.contains(&s.frame));
    let keyframes = select_keyframes(stations, config.keyframe_gate(), |s| {
        session_of(s).unwrap_or(0)
    });
    let kf_station: Vec<&Station> = keyframes.iter().map(|&k| &stations[k]).collect();
    let kf_session: Vec<usize> = kf_station
        .iter()
        .map(|s| session_of(s).unwrap_or(0))
        .collect();
    // 1. SIFT features of every keyframe.
    let t = Instant::now();
    let bar = progress.start(
        "loop closure: keyframe features",
        kf_station.len(),
        "keyframes",
    );
    // A keyframe without features is unreadable (an error), or depth-only.
    let (read, _) = map_indexed(
        kf_station.len(),
        threads,
        || Preparer::new(registration.clone(), calibration.clone()),
        |preparer, i| {
            bar.inc(1);
            let frame = kf_station[i].frame;
            if let Some(f) = cached.features.get(&frame) {
                return Ok(Some(Arc::clone(f)));
            }
            match reader.read(frame) {
                Ok(frame) => Ok(preparer
                    .features(&frame, &mut StageTimings::default())
                    .map(Arc::new)),
                Err(e) => {
                    warn!("loop closure: keyframe {frame}: {e}");
                    Err(())
                }
            }
        },
    );
    let unreadable_keyframes = read.iter().filter(|f| f.is_err()).count();
    let features: Vec<Option<Arc<FrameFeatures>>> =
        read.into_iter().map(|f| f.ok().flatten()).collect();
    let reused = kf_station
        .iter()
        .filter(|s| cached.features.contains_key(&s.frame))
        .count();
    bar.finish();
    timings.features_ms = ms_since(t);
    // 2. The vocabulary and the bags of words.
    let t = Instant::now();
    let images: Vec<&[[u8; 128]]> = features
        .iter()
        .flatten()
        .map(|f| f.features.descriptors.as_slice())
        .collect();
    let vocabulary = config.vocabulary.train(&images);
    let histograms: Vec<_> = features
        .iter()
        .map(|f| {
            f.as_ref()
                .map(|f| vocabulary.histogram(&f.features.descriptors))
                .unwrap_or_default()
        })
        .collect();
    let database = Database::new(&histograms, vocabulary.words());
    timings.vocabulary_ms = ms_since(t);
    // 3. Candidates.
    let t = Instant::now();
    let candidates = candidates((&kf_station, &kf_session), &database, config);
    timings.candidates_ms = ms_since(t);
    // 4. Verification, keyframe by keyframe in parallel: every local
    // candidate, then the others in rank order until `max_loops_per_keyframe`
    // of them verified (the rest say why they were not tried).
    let t = Instant::now();
    let pairs: Vec<(usize, usize)> = candidates
        .iter()
        .enumerate()
        .flat_map(|(k, c)| c.iter().map(move |(j, _)| (*j, k)))
        .collect();
    let cache = FrameCache::new(&pairs);
    let build_cpu = Mutex::new(VerificationCpu::default());
    let reused_frames: Vec<AtomicBool> = (0..kf_station.len())
        .map(|_| AtomicBool::new(false))
        .collect();
    let build = |k: usize, preparer: &mut Preparer| -> Option<Arc<RegistrationFrame>> {
        cache.get_or_build(k, || {
            features[k].as_ref()?;
            let station = kf_station[k];
            if let Some(f) = cached.frames.get(&station.frame) {
                reused_frames[k].store(true, Ordering::Relaxed);
                return Some(Arc::clone(f));
            }
            let t = Instant::now();
            let frame = reader.read(station.frame).ok()?;
            let read_ms = ms_since(t);
            let mut timings = StageTimings::default();
            let frame = preparer.registration_frame(&frame, features[k].clone(), &mut timings);
            let mut cpu = build_cpu
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            cpu.read_ms += read_ms;
            cpu.prepare_ms += timings.total_ms + timings.kdtree_ms;
            Some(Arc::new(frame))
        })
    };
    let check = |a: usize, b: usize, preparer: &mut Preparer| -> Option<Verified> {
        // The coarse step on the stored features first, and its gate: most
        // candidates that fail, fail here, before any cloud is built.
        let (fa, fb) = (features[a].as_ref()?, features[b].as_ref()?);
        let t = Instant::now();
        let coarse = CoarseStep::run(
            fa,
            fb,
            registration,
            calibration,
            &mut StageTimings::default(),
        );
        let coarse_ms = ms_since(t);
        if let Err(f) = coarse.require(config.min_correspondences) {
            let correspondences = match &f {
                RegistrationFailure::CoarseRequired {
                    correspondences, ..
                } => *correspondences,
                _ => 0,
            };
            return Some(Verified {
                method: Method::Failed,
                correspondences,
                keypoints: Vec::new(),
                icp_rmse_m: None,
                icp_iterations: None,
                edge: Err(f.to_string()),
                cpu: VerificationCpu {
                    coarse_ms,
                    ..VerificationCpu::default()
                },
            });
        }
        let reference = build(a, preparer)?;
        let current = build(b, preparer)?;
        let keypoints = coarse.kept_keypoints().to_vec();
        let mut v = verify(
            (&reference, &current),
            (kf_station[a], kf_station[b]),
            coarse,
            registration,
            calibration,
            config,
        );
        v.cpu.coarse_ms = coarse_ms;
        v.keypoints = keypoints;
        Some(v)
    };
    let bar = progress.start("loop closure: verification", candidates.len(), "keyframes");
    let (verified, _) = map_indexed(
        candidates.len(),
        threads,
        || Preparer::new(registration.clone(), calibration.clone()),
        |preparer, k| {
            bar.inc(1);
            let mut loops = 0;
            candidates[k]
                .iter()
                .map(|(j, sources)| {
                    let local = sources.contains(&CandidateSource::Local);
                    let out = if local || loops < config.max_loops_per_keyframe {
                        let v = check(*j, k, preparer);
                        if !local && v.as_ref().is_some_and(|v| v.edge.is_ok()) {
                            loops += 1;
                        }
                        Tried::Yes(v.map(Box::new))
                    } else {
                        Tried::Skipped
                    };
                    cache.release(*j);
                    cache.release(k);
                    out
                })
                .collect::<Vec<_>>()
        },
    );
    timings.verification_ms = ms_since(t);
    timings.verification_cpu = build_cpu
        .into_inner()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    for v in verified.iter().flatten() {
        if let Tried::Yes(Some(v)) = v {
            timings.verification_cpu.add(&v.cpu);
        }
    }
    let candidates: Vec<(usize, usize, Vec<CandidateSource>)> = candidates
        .into_iter()
        .enumerate()
        .flat_map(|(k, c)| c.into_iter().map(move |(j, s)| (j, k, s)))
        .collect();
    bar.finish();
    let verified: Vec<Tried> = verified.into_iter().flatten().collect();
    let mut report = Vec::with_capacity(candidates.len());
    let mut edges = Vec::new();
    let mut edge_candidate = Vec::new();
    let mut matches = Vec::new();
    for ((a, b, sources), result) in candidates.into_iter().zip(verified) {
        let (sa, sb) = (kf_station[a], kf_station[b]);
        let odo = sa.world_from_camera.inverse() * sb.world_from_camera;
        let mut c = LoopCandidate {
            from: sa.frame,
            to: sb.frame,
            sources,
            odometry_distance_m: odo.translation.vector.norm(),
            odometry_angle_deg: odo.rotation.angle().to_degrees(),
            verified: false,
            failure: Some("a keyframe could not be read".into()),
            method: Method::Failed,
            coarse_correspondences: 0,
            icp_rmse_m: None,
            icp_iterations: None,
            correction_m: None,
            correction_deg: None,
            chi2: None,
            kernel_scale: None,
            kept: None,
        };
        let result = match result {
            Tried::Yes(v) => v.map(|v| *v),
            Tried::Skipped => {
                c.failure = Some(format!(
                    "not tried: the keyframe had {} verified loop(s) already (adjust.loop_closure.max_loops_per_keyframe)",
                    config.max_loops_per_keyframe
                ));
                None
            }
        };
        if let Some(v) = result {
            c.method = v.method;
            c.coarse_correspondences = v.correspondences;
            c.icp_rmse_m = v.icp_rmse_m;
            c.icp_iterations = v.icp_iterations;
            match v.edge {
                Ok(edge) => {
                    let d = odo.inverse() * edge.from_from_to;
                    c.correction_m = Some(d.translation.vector.norm());
                    c.correction_deg = Some(d.rotation.angle().to_degrees());
                    c.verified = true;
                    c.failure = None;
                    edge_candidate.push(report.len());
                    edges.push(edge);
                    matches.push(KeyframeMatches {
                        reference: a,
                        current: b,
                        keypoints: v.keypoints,
                    });
                }
                Err(why) => c.failure = Some(why),
            }
        }
        debug!(
            from = c.from,
            to = c.to,
            verified = c.verified,
            "loop candidate: {:?}",
            c.failure
        );
        report.push(c);
    }
    LoopClosures {
        keyframes: keyframes.iter().map(|&k| stations[k].frame).collect(),
        candidates: report,
        edges,
        edge_candidate,
        matches,
        features,
        vocabulary_words: vocabulary.words(),
        unreadable_keyframes,
        from_session: FromSession {
            features: reused,
            frames: reused_frames
                .iter()
                .filter(|r| r.load(Ordering::Relaxed))
                .count(),
        },
        timings,
    }
}

/// Per keyframe, its candidates `(earlier keyframe, why)` in the order to
/// try them (positions into the keyframe list). Merged sessions (`session`
/// of each keyframe): a keyframe of another session is always old enough
/// (no odometry links the two), and a local one at any distance in frames;
/// proximity looks only within a session, whose poses share a frame.
fn candidates(
    (keyframes, session): (&[&Station], &[usize]),
    database: &Database,
    config: &LoopClosureConfig,
) -> Vec<Vec<(usize, Vec<CandidateSource>)>> {
    // Path length and turn along the keyframes.
    let mut path = vec![0.0; keyframes.len()];
    for k in 1..keyframes.len() {
        let rel = keyframes[k - 1].world_from_camera.inverse() * keyframes[k].world_from_camera;
        path[k] = path[k - 1] + rel.translation.vector.norm();
    }
    let mut out: Vec<Vec<(usize, Vec<CandidateSource>)>> = Vec::new();
    for k in 0..keyframes.len() {
        // In the order they are to be tried: local ones, then the others
        // by rank; a keyframe found both ways once, with both reasons.
        let mut found: Vec<(usize, Vec<CandidateSource>)> = Vec::new();
        let mut add = |j: usize, source: CandidateSource| match found.iter_mut().find(|f| f.0 == j)
        {
            Some(f) => f.1.push(source),
            None => found.push((j, vec![source])),
        };
        for j in k.saturating_sub(config.local_keyframes)..k {
            if keyframes[k].frame >= keyframes[j].frame + config.local_min_frames
                || session[j] != session[k]
            {
                add(j, CandidateSource::Local);
            }
        }
        let t = keyframes[k].timestamp;
        let old_enough = |j: usize| {
            j < k
                && (t - keyframes[j].timestamp >= config.min_separation_s
                    || session[j] != session[k])
        };
        if config.appearance_candidates > 0 && k > 0 {
            let own = database.score(k, k - 1).max(1e-6);
            for (j, score) in database
                .query(k, old_enough)
                .into_iter()
                .take(config.appearance_candidates)
            {
                let normalized = f64::from(score / own);
                if normalized < config.min_normalized_score {
                    break;
                }
                add(
                    j,
                    CandidateSource::Appearance {
                        score: f64::from(score),
                        normalized_score: normalized,
                    },
                );
            }
        }
        if config.proximity_candidates > 0 {
            let here = &keyframes[k].world_from_camera;
            let axis = here.rotation * nalgebra::Vector3::z();
            let cos_max = config.proximity_angle_deg.to_radians().cos();
            let mut near: Vec<(f64, usize, f64, f64)> = (0..k)
                .filter(|&j| old_enough(j) && session[j] == session[k])
                .filter_map(|j| {
                    let there = &keyframes[j].world_from_camera;
                    let d = (there.translation.vector - here.translation.vector).norm();
                    let radius =
                        config.proximity_radius_m + config.proximity_growth * (path[k] - path[j]);
                    let facing = (there.rotation * nalgebra::Vector3::z()).dot(&axis) >= cos_max;
                    (d <= radius && facing).then_some((d / radius, j, d, radius))
                })
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for &(_, j, d, radius) in near.iter().take(config.proximity_candidates) {
                add(
                    j,
                    CandidateSource::Proximity {
                        distance_m: d,
                        radius_m: radius,
                    },
                );
            }
        }
        out.push(found);
    }
    out
}

/// Whether a candidate was verified (`None` inside: a keyframe could not be read).
enum Tried {
    Yes(Option<Box<Verified>>),
    Skipped,
}

/// The verification of one pair.
struct Verified {
    method: Method,
    correspondences: usize,
    /// The coarse step's kept keypoint pairs (reference, current).
    keypoints: Vec<(u32, u32)>,
    icp_rmse_m: Option<f64>,
    icp_iterations: Option<usize>,
    edge: Result<Edge, String>,
    cpu: VerificationCpu,
}

/// Registers the keyframe pair `(reference, current)` at stations `(a, b)`,
/// its coarse step already run and passed.
fn verify(
    (reference, current): (&RegistrationFrame, &RegistrationFrame),
    (a, b): (&Station, &Station),
    coarse: CoarseStep,
    registration: &RegistrationConfig,
    calibration: &Calibration,
    config: &LoopClosureConfig,
) -> Verified {
    let guess = a.world_from_camera.inverse() * b.world_from_camera;
    let check = check_place(
        (reference, current),
        &guess,
        b.frame.saturating_sub(a.frame),
        coarse,
        (registration, calibration, config),
    );
    Verified {
        method: check.method,
        correspondences: check.correspondences,
        keypoints: Vec::new(),
        icp_rmse_m: check.icp_rmse_m,
        icp_iterations: check.icp_iterations,
        edge: check.outcome.map(|p| Edge {
            from: a.frame,
            to: b.frame,
            from_from_to: p.ref_from_cur,
            information: p.information,
            kind: EdgeKind::Loop,
        }),
        cpu: VerificationCpu {
            icp_ms: check.icp_ms,
            ..VerificationCpu::default()
        },
    }
}

/// A place seen again, verified: where the current frame is in the
/// reference's frame, with its covariance and the information the pose
/// graph gives it.
#[derive(Debug, Clone)]
pub struct VerifiedPose {
    pub ref_from_cur: Pose,
    pub covariance: nalgebra::Matrix6<f64>,
    pub information: nalgebra::Matrix6<f64>,
}

/// What the verification of one place found.
pub struct PlaceCheck {
    pub method: Method,
    pub correspondences: usize,
    pub icp_rmse_m: Option<f64>,
    pub icp_iterations: Option<usize>,
    pub icp_ms: f64,
    pub outcome: Result<VerifiedPose, String>,
}

/// The verification of loop closure, shared with live relocalisation: the
/// pair `(reference, current)` registered by [`register_pair`] from `guess`
/// (`reference_from_current`), its coarse step already run and passed,
/// with the coarse result required with at least `min_correspondences`
/// correspondences after data snooping, and an information of condition
/// below `max_information_condition`. `frames_apart` sets the motion gate.
pub fn check_place(
    (reference, current): (&RegistrationFrame, &RegistrationFrame),
    guess: &Pose,
    frames_apart: usize,
    coarse: CoarseStep,
    (registration, calibration, config): (&RegistrationConfig, &Calibration, &LoopClosureConfig),
) -> PlaceCheck {
    let options = PairOptions {
        frames_apart,
        min_coarse_correspondences: Some(config.min_correspondences),
        coarse: Some(coarse),
    };
    let mut timings = StageTimings::default();
    let pair = register_pair(
        reference,
        current,
        guess,
        options,
        registration,
        calibration,
        &mut timings,
    );
    let correspondences = pair.coarse_correspondences();
    let outcome = match pair.outcome {
        Err(f) => Err(f.to_string()),
        Ok(_) if correspondences < config.min_correspondences => Err(format!(
            "{correspondences} coarse correspondences after data snooping, at least {} needed",
            config.min_correspondences
        )),
        Ok(rel) => information_from_registration(
            &rel.ref_from_cur,
            &rel.covariance,
            &registration.uncertainty,
            config.max_information_condition,
        )
        .map(|information| VerifiedPose {
            ref_from_cur: rel.ref_from_cur,
            covariance: rel.covariance,
            information,
        })
        .map_err(|e| format!("information: {e}")),
    };
    PlaceCheck {
        method: pair.method,
        correspondences,
        icp_rmse_m: pair.icp.as_ref().map(|s| s.rmse_m),
        icp_iterations: pair.icp.as_ref().map(|s| s.iterations),
        icp_ms: timings.icp_ms,
        outcome,
    }
}

/// Registration frames of keyframes shared by the verification threads,
/// each kept while a pair that needs it is still to come.
struct FrameCache {
    frames: Mutex<FxHashMap<usize, Arc<RegistrationFrame>>>,
    /// Pairs still to come that use each keyframe.
    pending: Mutex<FxHashMap<usize, usize>>,
}

impl FrameCache {
    fn new(pairs: &[(usize, usize)]) -> Self {
        let mut pending: FxHashMap<usize, usize> = FxHashMap::default();
        for &(a, b) in pairs {
            *pending.entry(a).or_default() += 1;
            *pending.entry(b).or_default() += 1;
        }
        Self {
            frames: Mutex::new(FxHashMap::default()),
            pending: Mutex::new(pending),
        }
    }

    fn get_or_build(
        &self,
        k: usize,
        build: impl FnOnce() -> Option<Arc<RegistrationFrame>>,
    ) -> Option<Arc<RegistrationFrame>> {
        if let Some(f) = self.frames.lock().ok()?.get(&k) {
            return Some(Arc::clone(f));
        }
        // Built outside the lock; two threads may build the same frame once each.
        let frame = build()?;
        if let Ok(mut frames) = self.frames.lock() {
            frames.entry(k).or_insert_with(|| Arc::clone(&frame));
        }
        Some(frame)
    }

    fn release(&self, k: usize) {
        let done = self.pending.lock().is_ok_and(|mut p| {
            let n = p.entry(k).or_default();
            *n = n.saturating_sub(1);
            *n == 0
        });
        if done {
            if let Ok(mut frames) = self.frames.lock() {
                frames.remove(&k);
            }
        }
    }
}
