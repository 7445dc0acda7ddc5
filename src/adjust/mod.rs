//! The post-session stage (§2.3). It takes the session's odometry
//! ([`odometry::SessionOdometry`]: handed over in memory by the live stage,
//! or read from `graph.g2o` and `odometry.tum` by `kinectd adjust DIR`) and
//! reads frames from the recording again where it needs them. In order
//! ([`run`]):
//!
//! 1. [`stations`]: the odometry put on the recording's frames; the frames
//!    the live queue dropped, or whose registration failed, registered
//!    ([`recover`]);
//! 2. [`loop_closure`]: keyframes, the place index
//!    ([`vocabulary`]), candidates, verification by pairwise registration;
//!    and the pairs the user names ([`closure`], `--close A:B`);
//! 3. [`solve`]: the adjustment by `adjust.method`: none, the paper's
//!    adjustment of translations ([`lum`], eq. 35), or the 6-DoF pose graph
//!    ([`optimize`]); both on the sparse normal equations of [`sparse`], the
//!    graph in [`graph`];
//! 4. every frame's pose: the stations as adjusted; frames whose
//!    registration failed live and again here are lost and get none (a
//!    covered sensor: any pose would be a guess); frames never tried (the
//!    queue dropped them, recovery off) are interpolated;
//! 5. outputs: `graph.g2o`, `trajectory.tum`, `odometry.tum` (now with the
//!    recovered frames), and the map ([`map`], fused on all cores).
//!
//! `kinectd merge` runs the same stage over several sessions' recordings
//! one after another (`PostSessionInput::sessions`): see
//! `session/merge.rs`.

pub mod bundle;
pub mod closure;
pub mod graph;
pub mod initialize;
pub mod keyframes;
pub mod loop_closure;
pub mod lum;
pub mod map;
pub mod mesh;
pub mod odometry;
pub mod optimize;
pub mod recover;
pub mod relocalise;
pub mod solve;
pub mod sparse;
pub mod stations;
pub mod vocabulary;

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use self::graph::{GraphError, PoseGraph};
use self::loop_closure::{LoopCandidate, LoopClosureConfig};
use self::lum::{LumConfig, LumError};
use self::map::{FusionStats, MapConfig};
use self::odometry::{OdometryError, SessionOdometry};
use self::optimize::{OptimizeError, PoseGraphConfig};
use self::recover::RecoveryStats;
use crate::calibration::Calibration;
use crate::geometry::Pose;
use crate::parallel;
use crate::recording::layout::OutputDir;
use crate::registration::{ms_since, RegistrationConfig};
use crate::source::{FrameReader, SourceError};
use crate::trajectory::{write_tum, Stamped, TrajectoryError};

/// Which global adjustment the post-session stage runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AdjustMethod {
    /// None: `trajectory.tum` is the odometry.
    #[serde(rename = "none")]
    None,
    /// The paper's adjustment of the translations (eq. 35), rotations kept.
    #[serde(rename = "translation-lum")]
    TranslationLum,
    /// The 6-DoF pose graph with a robust kernel on the loop edges.
    #[serde(rename = "pose-graph")]
    PoseGraph,
}

impl AdjustMethod {
    pub fn name(self) -> &'static str {
        match self {
            AdjustMethod::None => "none",
            AdjustMethod::TranslationLum => "translation-lum",
            AdjustMethod::PoseGraph => "pose-graph",
        }
    }
}

/// Post-session settings (`[adjust]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdjustConfig {
    pub method: AdjustMethod,
    /// Threads for reading frames, loop verification and the map (0: all cores).
    pub threads: usize,
    /// Register the frames the live registration dropped, and retry those it failed.
    pub recover_dropped: bool,
    pub loop_closure: LoopClosureConfig,
    pub pose_graph: PoseGraphConfig,
    /// Bundle adjustment over the SIFT landmarks after the pose graph.
    pub bundle: bool,
    pub bundle_adjustment: bundle::BundleConfig,
    pub lum: LumConfig,
}

impl Default for AdjustConfig {
    fn default() -> Self {
        Self {
            method: AdjustMethod::PoseGraph,
            threads: 0,
            recover_dropped: true,
            loop_closure: LoopClosureConfig::default(),
            pose_graph: PoseGraphConfig::default(),
            bundle: true,
            bundle_adjustment: bundle::BundleConfig::default(),
            lum: LumConfig::default(),
        }
    }
}

impl AdjustConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.threads > 256 {
            return Err(format!("adjust.threads = {} must be 0..=256", self.threads));
        }
        self.loop_closure.validate()?;
        self.pose_graph.validate()?;
        self.bundle_adjustment.validate()?;
        self.lum.validate()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PostSessionError {
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Write(#[from] crate::io::WriteError),
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error("pose graph: {0}")]
    Optimize(#[from] OptimizeError),
    #[error("translation adjustment: {0}")]
    Lum(#[from] LumError),
    #[error(transparent)]
    Odometry(#[from] OdometryError),
    #[error("{0}")]
    Input(String),
}

/// Wall time of each step, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct PostTimings {
    /// Registering the frames the live queue dropped or that failed.
    pub recovery_ms: f64,
    pub loop_closure: loop_closure::LoopTimings,
    pub adjustment_ms: f64,
    /// The bundle adjustment over the landmarks, every weighting it solved
    /// (absent in reports from before it).
    #[serde(default)]
    pub bundle_ms: f64,
    /// Fusing the map's frames into voxels.
    pub map_ms: f64,
    /// The mesh: fusion and isosurface (absent in reports from before it).
    #[serde(default)]
    pub mesh_ms: f64,
    /// Writing trajectory.tum, graph.g2o (and odometry.tum when frames
    /// were recovered) and map.ply.
    pub writing_ms: f64,
    pub total_ms: f64,
}

impl PostTimings {
    /// The loop closure's wall time: features, vocabulary, candidates and
    /// their verification.
    pub fn loop_closure_ms(&self) -> f64 {
        let l = &self.loop_closure;
        l.features_ms + l.vocabulary_ms + l.candidates_ms + l.verification_ms
    }
}

/// The adjustment's own figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum AdjustmentReport {
    None,
    TranslationLum {
        rejected_loops: usize,
        weighted_sum_of_squares: f64,
        redundancy: usize,
    },
    PoseGraph {
        iterations: usize,
        converged: bool,
        initial_cost: f64,
        final_cost: f64,
    },
}

/// What the post-session stage did (report.json `post_session`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PostSession {
    pub method: AdjustMethod,
    /// True when trajectory.tum differs from the odometry by an adjustment.
    pub adjusted: bool,
    pub note: String,
    /// Recorded frames, and of them stations of the graph.
    pub frames: usize,
    pub stations: usize,
    /// Frames posed without registration (interpolated between neighbours).
    pub interpolated_frames: usize,
    /// Frames whose registration failed live and after the session: no
    /// pose, left out of trajectory.tum and odometry.tum; as `[first, last]`
    /// runs of frame indices.
    #[serde(default)]
    pub lost_frames: usize,
    #[serde(default)]
    pub lost: Vec<[usize; 2]>,
    /// Stations no edge links to the world origin: after tracking was lost
    /// and no known place was found, the odometry restarted in its own
    /// frame, and neither live relocalisation nor loop closure joined it
    /// back. trajectory.tum keeps them adjusted in their own frame (held
    /// at the pose held when it restarted, so they are off by however far
    /// the camera moved while lost); the map leaves them out. A merged
    /// session that nothing joins is not listed here but in
    /// [`Self::sessions_apart`]. As
    /// `[first, last]` runs of frame indices.
    #[serde(default)]
    pub unjoined_frames: usize,
    #[serde(default)]
    pub unjoined: Vec<[usize; 2]>,
    /// Merged sessions (`PostSessionInput::sessions`, by position) none of
    /// whose stations is joined to the first session's frame: left out of
    /// trajectory.tum, each adjusted in its own frame. For the merge's own
    /// report, not `post_session`.
    #[serde(skip)]
    pub sessions_apart: Vec<usize>,
    pub recovery: RecoveryStats,
    pub keyframes: usize,
    pub keyframes_from_session: FromSession,
    pub vocabulary_words: usize,
    pub odometry_edges: usize,
    pub loop_edges: usize,
    pub loop_edges_kept: usize,
    pub adjustment: AdjustmentReport,
    /// The largest move of a station by the adjustment.
    pub largest_correction_m: f64,
    pub largest_correction_deg: f64,
    /// Every loop candidate, with its verification and its fate in the adjustment.
    pub loop_candidates: Vec<LoopCandidate>,
    /// The pairs named with `--close A:B`.
    pub closures: Vec<LoopCandidate>,
    pub map_points: usize,
    pub map_voxel_m: f64,
    pub map: FusionStats,
    /// mesh.ply: `null` when `[mesh] enabled = false` (absent in reports
    /// from before it).
    #[serde(default)]
    pub mesh: Option<mesh::MeshStats>,
    /// The bundle adjustment (`null` when `[adjust] bundle = false` or the
    /// method is not the pose graph).
    #[serde(default)]
    pub bundle: Option<bundle::BundleReport>,
    pub timings_ms: PostTimings,
    /// Every frame's pose as trajectory.tum holds it, by frame index, with
    /// its timestamp: for the live view's `adjusted` event, not the report.
    #[serde(skip)]
    pub trajectory: Vec<(usize, f64, Pose)>,
}

/// Keyframes whose SIFT features, and whose whole registration frames,
/// came from the session instead of being read again.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct FromSession {
    pub features: usize,
    pub frames: usize,
}

/// The first of `values` (`section.name`, value) that is not a finite
/// number of zero or more, as a config error.
pub(crate) fn zero_or_positive(section: &str, values: &[(&str, f64)]) -> Result<(), String> {
    match values.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
        Some((name, v)) => Err(format!("{section}.{name} = {v} must be zero or positive")),
        None => Ok(()),
    }
}

/// Memory a session may spend on what it keeps for this stage.
#[derive(Debug, Clone, Copy, Default)]
pub struct MemoryBudget {
    used: usize,
    limit: usize,
}

impl MemoryBudget {
    pub fn megabytes(mb: usize) -> Self {
        Self {
            used: 0,
            limit: mb.saturating_mul(1 << 20),
        }
    }

    /// Spends `bytes` if they fit; false (nothing spent) if not.
    pub fn spend(&mut self, bytes: usize) -> bool {
        let fits = self.used.saturating_add(bytes) <= self.limit;
        if fits {
            self.used += bytes;
        }
        fits
    }

    /// Spends `bytes` if they fit within `share` (0..=1) of the limit.
    pub fn spend_within(&mut self, bytes: usize, share: f64) -> bool {
        let fits = self.used.saturating_add(bytes) as f64 <= self.limit as f64 * share;
        fits && self.spend(bytes)
    }

    pub fn used(&self) -> usize {
        self.used
    }
}

/// A station of the pose graph, a registered frame the odometry placed:
/// the keyframe choice, the loop guesses and the adjustment use these.
#[derive(Debug, Clone, Copy)]
pub struct Station {
    /// Frame index in the recording (= vertex id).
    pub frame: usize,
    pub timestamp: f64,
    pub world_from_camera: Pose,
}

/// What the post-session stage reads besides the session's odometry.
pub struct PostSessionInput<'a> {
    /// The recording's frames.
    pub reader: &'a dyn FrameReader,
    pub calibration: &'a Calibration,
    pub registration: &'a RegistrationConfig,
    pub adjust: &'a AdjustConfig,
    pub map: &'a MapConfig,
    pub mesh: &'a mesh::MeshConfig,
    /// Pairs of frames to close (`--close A:B`), frame indices.
    pub closures: &'a [(usize, usize)],
    /// Where the outputs go.
    pub out: &'a OutputDir,
    /// `kinectd merge`: the frames of each session in the recording (the
    /// sessions one after another, each odometry in its own frame). A
    /// session nothing joins to the first one's frame is left out of
    /// trajectory.tum, and odometry.tum is not written (the sessions'
    /// odometries share no frame). Empty for one session.
    pub sessions: &'a [std::ops::Range<usize>],
    /// How the long steps (re-registration, loop closure, the map) show progress.
    pub progress: crate::progress::ProgressMode,
}

/// Runs the post-session stage (§2.3) on the session's `odometry` and
/// writes its outputs.
pub fn run(
    input: &PostSessionInput<'_>,
    odometry: SessionOdometry,
) -> Result<PostSession, PostSessionError> {
    let start = Instant::now();
    let threads = parallel::threads(input.adjust.threads);
    let workers = parallel::Workers {
        threads,
        progress: input.progress,
    };
    let times = stations::recording_times(input.reader)?;
    let mut session = stations::on_recording(odometry, &times, input.out)?;
    // 1. The frames the live registration dropped or failed.
    let t = Instant::now();
    let recovery = stations::recover_dropped(&mut session, input, &times, workers);
    let recovery_ms = ms_since(t);
    // 2. Loop closures found among the keyframes, and the pairs the user named.
    let station_list = session.station_list();
    let mut loops = find_loops(input, &session, &station_list, workers);
    let (mut closures, closure_edges) = closure::close_named(input, &session.stations, &times)?;
    // 3. The adjustment.
    let t = Instant::now();
    let mut candidates = std::mem::take(&mut loops.candidates);
    let solved = solve::adjust(
        input.adjust,
        (&station_list, session.fixed),
        std::mem::take(&mut session.edges),
        solve::Loops {
            edges: &loops.edges,
            edge_candidate: &loops.edge_candidate,
            candidates: &mut candidates,
            closure_edges: &closure_edges,
            closures: &mut closures,
        },
    )?;
    let adjustment_ms = ms_since(t);
    // 3b. The bundle adjustment over the landmarks, from the pose graph's
    // solution; graph.g2o keeps the pose graph's.
    let t = Instant::now();
    let mut solved = solved;
    let pose_graph = solved.graph.clone();
    let (bundle, landmarks) = bundle_adjust(input, &mut solved, &loops);
    let bundle_ms = ms_since(t);
    // 4. Every frame's pose.
    let recovery_failed: Vec<usize> = recovery.failed.iter().map(|f| f.frame).collect();
    let poses = stations::every_frame(&times, &session, &solved.graph, &recovery_failed);
    // 5. The outputs: the trajectories and the graph, then the map (§2.3.1).
    let t = Instant::now();
    let note = solved.note();
    let joined = solved.graph.joined();
    let apart: Vec<usize> = sessions_apart(input.sessions, &joined).collect();
    write_trajectories(
        input,
        &times,
        &recovery,
        (&poses, &apart),
        &note,
        &pose_graph,
    )?;
    if bundle.as_ref().is_some_and(|b| b.applied) {
        bundle::write_landmarks_ply(&input.out.landmarks(), &landmarks)?;
    }
    let mut writing_ms = ms_since(t);
    let t = Instant::now();
    // A merged session apart is the merge's to report, not a restart.
    let in_apart = |k: &usize| apart.iter().any(|&s| input.sessions[s].contains(k));
    let unjoined: Vec<usize> = session
        .stations
        .keys()
        .filter(|k| !joined.contains(k) && !in_apart(k))
        .copied()
        .collect();
    if !unjoined.is_empty() {
        warn!(
            "{} frames after a restart of the odometry were never joined to the session's frame (no known place seen again): they stay out of the map",
            unjoined.len()
        );
    }
    let (voxels, fusion) = fuse_map(input, &session, &poses, &joined, workers);
    let map_ms = ms_since(t);
    let t = Instant::now();
    let map_points = voxels.write_ply(&input.out.map(), input.map.remove_isolated, threads)?;
    writing_ms += ms_since(t);
    info!(
        "map: {} points from {} frames at {} m voxels → {}",
        map_points,
        fusion.frames,
        input.map.voxel_m,
        input.out.map().display()
    );
    // What the session kept (keyframes ready for registration, the map's
    // samples) and the map's voxels are done with: the mesh's volume
    // takes their place instead of adding to them.
    let stations = session.stations.len();
    drop(session);
    drop(voxels);
    // The mesh, from trajectory.tum as written (so that `kinectd mesh`
    // rebuilds it byte for byte).
    let t = Instant::now();
    let mesh = match input.mesh.enabled {
        true => Some(write_mesh(input, input.mesh, &input.out.mesh())?),
        false => None,
    };
    let mesh_ms = ms_since(t);
    if !poses.lost.is_empty() {
        info!(
            "{} frames whose registration failed, live and after the session, are lost: no pose in {}",
            poses.lost.len(),
            input.out.trajectory().display()
        );
    }
    Ok(PostSession {
        method: solved.method,
        adjusted: solved.method != AdjustMethod::None,
        note,
        frames: times.len(),
        stations,
        interpolated_frames: poses.interpolated.len(),
        lost_frames: poses.lost.len(),
        lost: runs(&poses.lost),
        unjoined_frames: unjoined.len(),
        unjoined: runs(&unjoined),
        sessions_apart: apart,
        recovery,
        keyframes: loops.keyframes,
        keyframes_from_session: loops.from_session,
        vocabulary_words: loops.vocabulary_words,
        odometry_edges: solved.odometry_edges,
        loop_edges: solved.graph.edges.len() - solved.odometry_edges,
        loop_edges_kept: solved.loop_edges_kept,
        adjustment: solved.adjustment,
        largest_correction_m: poses.largest_correction_m,
        largest_correction_deg: poses.largest_correction_deg,
        loop_candidates: candidates,
        closures,
        map_points,
        map_voxel_m: input.map.voxel_m,
        map: fusion,
        mesh,
        bundle,
        timings_ms: PostTimings {
            recovery_ms,
            loop_closure: loops.timings,
            adjustment_ms,
            bundle_ms,
            map_ms,
            mesh_ms,
            writing_ms,
            total_ms: ms_since(start),
        },
        trajectory: poses
            .trajectory
            .iter()
            .filter_map(|(&k, p)| times.get(k).map(|&t| (k, t, *p)))
            .collect(),
    })
}

/// The bundle adjustment of `solved`'s graph in place, when `[adjust]
/// bundle` is on and the pose graph ran (the landmarks' report, and the
/// landmarks for landmarks.ply).
fn bundle_adjust(
    input: &PostSessionInput<'_>,
    solved: &mut solve::Solved,
    loops: &FoundLoops,
) -> (Option<bundle::BundleReport>, Vec<bundle::Landmark>) {
    if !input.adjust.bundle || solved.method != AdjustMethod::PoseGraph {
        return (None, Vec::new());
    }
    let truth =
        input.reader.info().groundtruth.as_ref().and_then(
            |path| match crate::trajectory::read_tum(path) {
                Ok(t) => Some(t),
                Err(e) => {
                    warn!("bundle adjustment: the ground truth is left out: {e}");
                    None
                }
            },
        );
    let bundle_input = bundle::BundleInput {
        keyframes: &loops.keyframe_frames,
        features: &loops.features,
        matches: &loops.matches,
        calibration: input.calibration,
        keypoint_sigma_px: input.registration.coarse.keypoint_sigma_px,
        ground_truth: truth.as_deref(),
        threads: parallel::threads(input.adjust.threads),
    };
    let (report, landmarks) = bundle::adjust(
        &mut solved.graph,
        &solved.edge_scale,
        &bundle_input,
        &input.adjust.bundle_adjustment,
    );
    match &report.fallback {
        Some(why) => warn!("bundle adjustment not applied: {why}"),
        None => info!(
            "bundle adjustment ({} weighting): {} landmarks, {} observations over {} keyframes",
            report.weighting.name(),
            report.landmarks,
            report.observations,
            report.keyframes
        ),
    }
    (Some(report), landmarks)
}

/// The map of `frames` alone (frame indices with their poses: the map's
/// frames are picked among them as the session picks them), written to
/// `path`: the number of points, and the fusion's figures. The map of a
/// merged session that shares no place with the others, in its own frame.
pub fn write_map_of(
    input: &PostSessionInput<'_>,
    frames: &[(usize, Pose)],
    path: &std::path::Path,
) -> Result<(usize, FusionStats), PostSessionError> {
    let threads = parallel::threads(input.adjust.threads);
    let workers = parallel::Workers {
        threads,
        progress: input.progress,
    };
    let picked: rustc_hash::FxHashSet<usize> =
        map::select_frames(frames, input.map).into_iter().collect();
    let map_frames: Vec<(usize, Pose)> = frames
        .iter()
        .filter(|(k, _)| picked.contains(k))
        .copied()
        .collect();
    let (voxels, fusion) = map::fuse(
        input.reader,
        &map_frames,
        &Default::default(),
        input.calibration,
        input.map,
        workers,
    );
    let points = voxels.write_ply(path, input.map.remove_isolated, threads)?;
    Ok((points, fusion))
}

/// The mesh of the frames `input.out`'s trajectory.tum poses (those that
/// moved past `config`'s gate from the last one picked), by `config`.
pub fn mesh_of_trajectory(
    input: &PostSessionInput<'_>,
    config: &mesh::MeshConfig,
) -> Result<(mesh::Mesh, mesh::MeshStats), PostSessionError> {
    let trajectory = crate::trajectory::read_tum(&input.out.trajectory())?;
    let times: Vec<f64> = (0..input.reader.len())
        .map(|k| input.reader.timestamp(k))
        .collect();
    let posed: Vec<(usize, Pose)> = trajectory
        .iter()
        .filter_map(|s| {
            Some((
                crate::trajectory::at_time(&times, |&t| t, s.timestamp)?,
                s.pose,
            ))
        })
        .collect();
    let mut gate = crate::geometry::se3::MotionSelector::new(config.frame_gate());
    let frames: Vec<(usize, Pose)> = posed.into_iter().filter(|(_, p)| gate.offer(p)).collect();
    let workers = parallel::Workers {
        threads: parallel::threads(input.adjust.threads),
        progress: input.progress,
    };
    Ok(mesh::build(
        input.reader,
        &frames,
        input.calibration,
        config,
        workers,
    ))
}

/// [`mesh_of_trajectory`] written to `path`.
pub fn write_mesh(
    input: &PostSessionInput<'_>,
    config: &mesh::MeshConfig,
    path: &std::path::Path,
) -> Result<mesh::MeshStats, PostSessionError> {
    let (built, stats) = mesh_of_trajectory(input, config)?;
    built.write_ply(path, config.voxel_m)?;
    info!(
        "mesh: {} vertices, {} triangles from {} frames at {} m voxels → {}",
        stats.vertices,
        stats.triangles,
        stats.frames,
        config.voxel_m,
        path.display()
    );
    Ok(stats)
}

/// Sorted frame indices as `[first, last]` runs.
fn runs(frames: &[usize]) -> Vec<[usize; 2]> {
    let mut out: Vec<[usize; 2]> = Vec::new();
    for &k in frames {
        match out.last_mut() {
            Some(run) if run[1] + 1 == k => run[1] = k,
            _ => out.push([k, k]),
        }
    }
    out
}

/// What loop closure found, or nothing when it is off (or there is no
/// adjustment to use it).
struct FoundLoops {
    keyframes: usize,
    /// The keyframes' frame indices, their features and the verified
    /// pairs' matches (the bundle adjustment's landmarks).
    keyframe_frames: Vec<usize>,
    features: Vec<Option<std::sync::Arc<crate::registration::coarse::FrameFeatures>>>,
    matches: Vec<loop_closure::KeyframeMatches>,
    from_session: FromSession,
    vocabulary_words: usize,
    candidates: Vec<LoopCandidate>,
    edges: Vec<graph::Edge>,
    edge_candidate: Vec<usize>,
    timings: loop_closure::LoopTimings,
}

fn find_loops(
    input: &PostSessionInput<'_>,
    session: &stations::OnRecording,
    station_list: &[Station],
    workers: parallel::Workers,
) -> FoundLoops {
    let config = input.adjust;
    if !(config.loop_closure.enabled && config.method != AdjustMethod::None) {
        return FoundLoops {
            keyframes: 0,
            keyframe_frames: Vec::new(),
            features: Vec::new(),
            matches: Vec::new(),
            from_session: FromSession::default(),
            vocabulary_words: 0,
            candidates: Vec::new(),
            edges: Vec::new(),
            edge_candidate: Vec::new(),
            timings: Default::default(),
        };
    }
    let l = loop_closure::find_loops(
        input.reader,
        (station_list, input.sessions),
        &session.keyframes,
        input.registration,
        input.calibration,
        &config.loop_closure,
        workers,
    );
    FoundLoops {
        keyframes: l.keyframes.len(),
        keyframe_frames: l.keyframes,
        features: l.features,
        matches: l.matches,
        from_session: l.from_session,
        vocabulary_words: l.vocabulary_words,
        candidates: l.candidates,
        edges: l.edges,
        edge_candidate: l.edge_candidate,
        timings: l.timings,
    }
}

/// The positions in `sessions` of those none of whose frames is `joined`.
fn sessions_apart<'a>(
    sessions: &'a [std::ops::Range<usize>],
    joined: &'a rustc_hash::FxHashSet<usize>,
) -> impl Iterator<Item = usize> + 'a {
    (0..sessions.len()).filter(|&s| !joined.iter().any(|k| sessions[s].contains(k)))
}

/// Writes trajectory.tum and graph.g2o, and odometry.tum again when frames
/// were registered or interpolated after the session, or are lost. Merged
/// sessions: trajectory.tum leaves out the sessions `apart` (none of whose
/// stations is joined to the world origin), and there is no odometry.tum.
fn write_trajectories(
    input: &PostSessionInput<'_>,
    times: &[f64],
    recovery: &RecoveryStats,
    (poses, apart): (&stations::FramePoses, &[usize]),
    note: &str,
    graph: &PoseGraph,
) -> Result<(), PostSessionError> {
    let out = input.out;
    let apart: Vec<&std::ops::Range<usize>> = apart.iter().map(|&s| &input.sessions[s]).collect();
    let stamped = |poses: &BTreeMap<usize, Pose>| -> Vec<Stamped> {
        poses
            .iter()
            .filter(|(k, _)| !apart.iter().any(|r| r.contains(k)))
            .map(|(&k, p)| Stamped {
                timestamp: times[k],
                pose: *p,
            })
            .collect()
    };
    if input.sessions.is_empty()
        && (recovery.registered + recovery.retried_registered > 0
            || !poses.interpolated.is_empty()
            || !poses.lost.is_empty())
    {
        write_tum(
            &out.odometry(),
            "kinectd odometry: chained pairwise registrations, world_from_camera (frames the live queue dropped registered after the session; lost frames left out)",
            &stamped(&poses.odometry),
        )?;
    }
    write_tum(&out.trajectory(), note, &stamped(&poses.trajectory))?;
    graph::write_g2o(graph, &out.graph())?;
    Ok(())
}

/// The map's frames picked on the odometry, as the session picked them
/// live, fused at their adjusted poses; only frames `joined` to the world
/// origin (a stretch the odometry restarted in its own frame is elsewhere).
fn fuse_map(
    input: &PostSessionInput<'_>,
    session: &stations::OnRecording,
    poses: &stations::FramePoses,
    joined: &rustc_hash::FxHashSet<usize>,
    workers: parallel::Workers,
) -> (map::VoxelMap, FusionStats) {
    let odometry_stations: Vec<(usize, Pose)> = session
        .stations
        .values()
        .map(|s| (s.frame, s.world_from_camera))
        .collect();
    let map_frames: Vec<(usize, Pose)> = map::select_frames(&odometry_stations, input.map)
        .into_iter()
        .filter(|k| joined.contains(k))
        .filter_map(|k| Some((k, *poses.trajectory.get(&k)?)))
        .collect();
    map::fuse(
        input.reader,
        &map_frames,
        &session.map_samples,
        input.calibration,
        input.map,
        workers,
    )
}
