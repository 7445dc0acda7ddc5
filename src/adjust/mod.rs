//! The post-session stage (§2.3): it reads only the session's recording and
//! the odometry the session wrote (`graph.g2o`, `odometry.tum`), so it can
//! be rerun offline (`kinectd adjust DIR`). In order:
//!
//! 1. [`recover`]: register the frames the live queue dropped;
//! 2. [`loop_closure`]: keyframes, the place index ([`vocabulary`]),
//!    candidates, verification by pairwise registration; and the pairs the
//!    user names (`--close A:B`);
//! 3. the adjustment, by `adjust.method`: none, the paper's adjustment of
//!    translations ([`lum`], eq. 35), or the 6-DoF pose graph ([`optimize`]);
//!    both on the sparse normal equations of [`sparse`], the graph in [`graph`];
//! 4. frames outside the graph (registration failed) follow their nearest
//!    station; frames that could not be registered at all are interpolated;
//! 5. outputs: `graph.g2o`, `trajectory.tum`, `odometry.tum` (now with the
//!    recovered frames), and the map ([`map`], fused on all cores).

pub mod graph;
pub mod initialize;
pub mod loop_closure;
pub mod lum;
pub mod map;
pub mod optimize;
pub mod parallel;
pub mod recover;
pub mod sparse;
pub mod vocabulary;

use std::collections::BTreeMap;
use std::time::Instant;

use rustc_hash::FxHashMap;

use crate::registration::ms_since;

use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use self::graph::{Edge, EdgeKind, GraphError, PoseGraph, Vertex};
use self::loop_closure::{LoopCandidate, LoopClosureConfig, Station};
use self::lum::{LumConfig, LumError};
use self::map::{FusionStats, MapConfig};
use self::optimize::{OptimizeError, PoseGraphConfig};
use self::recover::RecoveryStats;
use crate::calibration::Calibration;
use crate::geometry::Pose;
use crate::recording::layout::OutputDir;
use crate::registration::{register_pair, PairOptions, Preparer, RegistrationConfig, StageTimings};
use crate::source::{FrameReader, SourceError};
use crate::trajectory::{at_time, read_tum, write_tum, Stamped, TrajectoryError, SAME_FRAME_S};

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
    #[error("{0}")]
    Input(String),
}

/// Wall time of each step, milliseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PostTimings {
    /// Registering the frames the live queue dropped or that failed.
    pub recovery_ms: f64,
    pub loop_closure: loop_closure::LoopTimings,
    pub adjustment_ms: f64,
    /// Fusing the map's frames into voxels.
    pub map_ms: f64,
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
#[derive(Debug, Clone, Serialize)]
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
#[derive(Debug, Clone, Serialize)]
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
    pub timings_ms: PostTimings,
}

/// Keyframes whose SIFT features, and whose whole registration frames,
/// came from the session instead of being read again.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct FromSession {
    pub features: usize,
    pub frames: usize,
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

/// What the post-session stage reads.
pub struct PostSessionInput<'a> {
    /// The recording's frames.
    pub reader: &'a dyn FrameReader,
    pub calibration: &'a Calibration,
    pub registration: &'a RegistrationConfig,
    pub adjust: &'a AdjustConfig,
    pub map: &'a MapConfig,
    /// Pairs of frames to close (`--close A:B`), frame indices.
    pub closures: &'a [(usize, usize)],
    /// Keyframe features the session computed already, by the session's
    /// frame index (= vertex id in `graph.g2o`).
    pub keyframes: &'a loop_closure::KeyframeCache,
    /// Samples of the map's frames the session kept, by the session's frame index.
    pub map_samples: &'a FxHashMap<usize, std::sync::Arc<map::FrameSamples>>,
    /// Where `graph.g2o` and `odometry.tum` are, and the outputs go.
    pub out: &'a OutputDir,
    /// How the long steps (re-registration, loop closure, the map) show progress.
    pub progress: crate::progress::ProgressMode,
}

/// The recording's frame at time `t`, if any.
fn frame_at(times: &[f64], t: f64) -> Option<usize> {
    at_time(times, |&x| x, t)
}

/// Runs the post-session stage and writes its outputs.
pub fn run(input: &PostSessionInput<'_>) -> Result<PostSession, PostSessionError> {
    let start = Instant::now();
    let config = input.adjust;
    let threads = parallel::threads(config.threads);
    let workers = parallel::Workers {
        threads,
        progress: input.progress,
    };
    let reader = input.reader;
    let out = input.out;
    let times: Vec<f64> = (0..reader.len()).map(|i| reader.timestamp(i)).collect();
    if times.windows(2).any(|w| w[1] < w[0]) {
        return Err(PostSessionError::Input(
            "the recording's frames are not in time order".into(),
        ));
    }
    // The odometry: every processed frame's pose, and the graph's chain.
    // A session killed before its first pose was written has none.
    let odometry = match read_tum(&out.odometry()) {
        Err(crate::trajectory::TrajectoryError::Empty { .. }) => Vec::new(),
        r => r?,
    };
    let graph_path = out.graph();
    if !graph_path.is_file() {
        return Err(PostSessionError::Input(format!(
            "{} is missing: the odometry's pose graph is written during the session; \
             register the recording again with `kinectd replay`",
            graph_path.display()
        )));
    }
    let session_graph = graph::read_g2o(&graph_path)?;
    // Poses and stations after the recording's last frame are of frames the
    // live registration took but the recorder never wrote (the recording
    // stopped for disk space, or the process was killed with frames still
    // queued): left out, with a warning. Any other pose must be a frame's.
    let recording_end = times
        .last()
        .map_or(f64::NEG_INFINITY, |&t| t + SAME_FRAME_S);
    let mut past_the_end = 0;
    let mut unrecorded_poses = 0;
    let mut odo_pose: BTreeMap<usize, Pose> = BTreeMap::new();
    for s in &odometry {
        match frame_at(&times, s.timestamp) {
            Some(k) => {
                odo_pose.insert(k, s.pose);
            }
            None if s.timestamp > recording_end => past_the_end += 1,
            None => unrecorded_poses += 1,
        }
    }
    // Stations: the graph's vertices, renumbered by the recording's frames.
    let mut frame_of_vertex = rustc_hash::FxHashMap::default();
    let mut stations: BTreeMap<usize, Station> = BTreeMap::new();
    // A live session's recording can also miss frames inside its span:
    // those the record queue lost (counted in report.json). Their stations
    // are left out with a warning; a graph none of whose stations is in
    // the recording belongs to another one.
    let mut unrecorded = 0;
    for v in &session_graph.vertices {
        let Some(k) = frame_at(&times, v.timestamp) else {
            if v.timestamp <= recording_end {
                unrecorded += 1;
            }
            continue;
        };
        frame_of_vertex.insert(v.id, k);
        let pose = odo_pose.get(&k).copied().unwrap_or(v.world_from_camera);
        odo_pose.entry(k).or_insert(pose);
        stations.insert(
            k,
            Station {
                frame: k,
                timestamp: times[k],
                world_from_camera: pose,
            },
        );
    }
    if stations.is_empty() && !session_graph.vertices.is_empty() {
        return Err(PostSessionError::Input(format!(
            "{}: none of its {} stations is a frame of the recording (first at {:.6} s): \
             the graph is another recording's",
            graph_path.display(),
            session_graph.vertices.len(),
            session_graph.vertices[0].timestamp
        )));
    }
    if unrecorded > 0 || unrecorded_poses > 0 {
        warn!(
            "{}: {unrecorded_poses} poses ({unrecorded} stations) are of frames the recording \
             does not have (lost by the record queue): they are left out",
            out.odometry().display()
        );
    }
    // No station (the live registration had posed nothing yet): the first
    // recorded frame is the origin, as it would have been live, and the
    // others are registered from it as dropped frames are.
    if stations.is_empty() && !times.is_empty() {
        odo_pose.insert(0, Pose::identity());
        stations.insert(
            0,
            Station {
                frame: 0,
                timestamp: times[0],
                world_from_camera: Pose::identity(),
            },
        );
    }
    if past_the_end > 0 {
        warn!(
            "{}: {past_the_end} poses are of frames after the recording's last ({} frames): \
             registered live but never recorded, they are left out",
            out.odometry().display(),
            times.len()
        );
    }
    let mut edges: Vec<Edge> = session_graph
        .edges
        .iter()
        .filter(|e| !e.kind.is_loop())
        .filter_map(|e| {
            Some(Edge {
                from: *frame_of_vertex.get(&e.from)?,
                to: *frame_of_vertex.get(&e.to)?,
                ..*e
            })
        })
        // A frame delivered twice with one timestamp is one frame of the
        // recording: the edge between its two deliveries joins a station
        // to itself, and says nothing.
        .filter(|e| e.from != e.to)
        .collect();
    // 1. Frames the live registration dropped.
    let t = Instant::now();
    let missing: Vec<usize> = (0..times.len())
        .filter(|k| !odo_pose.contains_key(k))
        .collect();
    let retry: Vec<usize> = odo_pose
        .keys()
        .filter(|k| !stations.contains_key(k))
        .copied()
        .collect();
    let recovery = if config.recover_dropped && !(missing.is_empty() && retry.is_empty()) {
        let (new, new_edges, stats) = recover::recover(
            reader,
            &missing,
            &retry,
            &stations,
            input.registration,
            input.calibration,
            workers,
        );
        for s in new {
            stations.insert(s.frame, s);
            odo_pose.insert(s.frame, s.world_from_camera);
        }
        edges.extend(new_edges);
        stats
    } else {
        RecoveryStats {
            missing: missing.len(),
            ..RecoveryStats::default()
        }
    };
    let recovery_ms = ms_since(t);
    let station_list: Vec<Station> = stations.values().copied().collect();
    // The session's features, renumbered by the recording's frames.
    let keyframes = input
        .keyframes
        .renumbered(|id| frame_of_vertex.get(&id).copied());
    // 2. Loop closures, and the closures the user named.
    let loops = (config.loop_closure.enabled && config.method != AdjustMethod::None).then(|| {
        loop_closure::find_loops(
            reader,
            &station_list,
            &keyframes,
            input.registration,
            input.calibration,
            &config.loop_closure,
            workers,
        )
    });
    let mut closures = Vec::new();
    let mut closure_edges = Vec::new();
    for &(a, b) in input.closures {
        let (c, e) = close(input, &stations, &times, a, b)?;
        closures.push(c);
        closure_edges.push(e);
    }
    // 3. The adjustment.
    let t = Instant::now();
    let odometry_edges = edges.len();
    let mut graph = PoseGraph {
        vertices: station_list
            .iter()
            .map(|s| Vertex {
                id: s.frame,
                timestamp: s.timestamp,
                world_from_camera: s.world_from_camera,
            })
            .collect(),
        edges,
    };
    let keyframes_from_session = loops.as_ref().map(|l| l.from_session).unwrap_or_default();
    let (loop_edges, mut candidates, edge_candidate, keyframes, vocabulary_words, loop_timings) =
        match loops {
            Some(l) => (
                l.edges,
                l.candidates,
                l.edge_candidate,
                l.keyframes.len(),
                l.vocabulary_words,
                l.timings,
            ),
            None => (Vec::new(), Vec::new(), Vec::new(), 0, 0, Default::default()),
        };
    let first_loop = graph.edges.len();
    graph.edges.extend(loop_edges.iter().copied());
    let first_closure = graph.edges.len();
    graph.edges.extend(closure_edges.iter().copied());
    let fixed = graph.vertices.first().map(|v| v.id);
    let mut adjustment = AdjustmentReport::None;
    let mut loop_edges_kept = 0;
    let mut fate = |k: usize, chi2: Option<f64>, scale: Option<f64>, kept: bool| {
        let target = if k >= first_closure {
            closures.get_mut(k - first_closure)
        } else {
            edge_candidate
                .get(k - first_loop)
                .and_then(|&c| candidates.get_mut(c))
        };
        if let Some(c) = target {
            c.chi2 = chi2;
            c.kernel_scale = scale;
            c.kept = Some(kept);
        }
    };
    match (config.method, fixed) {
        (AdjustMethod::PoseGraph, Some(fixed)) => {
            let r = optimize::optimize(&mut graph, fixed, &config.pose_graph)?;
            for k in first_loop..graph.edges.len() {
                let kept =
                    r.edge_scale[k].is_some_and(|s| s >= config.pose_graph.reject_below_scale);
                loop_edges_kept += usize::from(kept);
                fate(k, r.edge_chi2[k], r.edge_scale[k], kept);
            }
            adjustment = AdjustmentReport::PoseGraph {
                iterations: r.iterations,
                converged: r.converged,
                initial_cost: r.initial_cost,
                final_cost: r.final_cost,
            };
        }
        (AdjustMethod::TranslationLum, Some(fixed)) => {
            let r = lum::adjust_translations(&mut graph, fixed, &config.lum)?;
            for k in first_loop..graph.edges.len() {
                let kept = r.loop_statistic[k].is_some() && !r.rejected.contains(&k);
                loop_edges_kept += usize::from(kept);
                fate(k, r.loop_statistic[k], None, kept);
            }
            adjustment = AdjustmentReport::TranslationLum {
                rejected_loops: r.rejected.len(),
                weighted_sum_of_squares: r.weighted_sum_of_squares,
                redundancy: r.redundancy,
            };
        }
        _ => {}
    }
    let adjustment_ms = ms_since(t);
    // 4. Every frame's pose: stations as adjusted; other frames with an
    // odometry pose follow the station before them (or after, at the start);
    // frames with none are interpolated between their neighbours.
    let adjusted: BTreeMap<usize, Pose> = graph
        .vertices
        .iter()
        .map(|v| (v.id, v.world_from_camera))
        .collect();
    let (mut largest_m, mut largest_deg) = (0.0f64, 0.0f64);
    for (k, p) in &adjusted {
        let d = odo_pose[k].inverse() * p;
        largest_m = largest_m.max(d.translation.vector.norm());
        largest_deg = largest_deg.max(d.rotation.angle().to_degrees());
    }
    let follow = |k: usize, pose: &Pose| -> Pose {
        let anchor = adjusted
            .range(..k)
            .next_back()
            .or_else(|| adjusted.range(k..).next());
        match anchor {
            Some((a, adj)) => {
                crate::geometry::se3::renormalized(&(adj * odo_pose[a].inverse() * pose))
            }
            None => *pose,
        }
    };
    let mut trajectory: BTreeMap<usize, Pose> = BTreeMap::new();
    for (&k, pose) in &odo_pose {
        let p = adjusted.get(&k).copied().unwrap_or_else(|| follow(k, pose));
        trajectory.insert(k, p);
    }
    let interpolated: Vec<usize> = (0..times.len())
        .filter(|k| !trajectory.contains_key(k))
        .collect();
    for &k in &interpolated {
        let fill = |poses: &BTreeMap<usize, Pose>| -> Option<Pose> {
            let before = poses.range(..k).next_back();
            let after = poses.range(k + 1..).next();
            Some(match (before, after) {
                (Some((&a, pa)), Some((&b, pb))) => {
                    recover::interpolate(pa, times[a], pb, times[b], times[k])
                }
                (Some((_, p)), None) | (None, Some((_, p))) => *p,
                (None, None) => return None,
            })
        };
        if let (Some(o), Some(p)) = (fill(&odo_pose), fill(&trajectory)) {
            odo_pose.insert(k, o);
            trajectory.insert(k, p);
        }
    }
    // 5. Outputs.
    let t = Instant::now();
    let stamped = |poses: &BTreeMap<usize, Pose>| -> Vec<Stamped> {
        poses
            .iter()
            .map(|(&k, p)| Stamped {
                timestamp: times[k],
                pose: *p,
            })
            .collect()
    };
    if recovery.registered + recovery.retried_registered > 0 || !interpolated.is_empty() {
        write_tum(
            &out.odometry(),
            "kinectd odometry: chained pairwise registrations, world_from_camera (frames the live queue dropped registered after the session)",
            &stamped(&odo_pose),
        )?;
    }
    let method = if fixed.is_some() {
        config.method
    } else {
        AdjustMethod::None
    };
    let note = match method {
        AdjustMethod::None => {
            "trajectory.tum equals odometry.tum: no global adjustment (adjust.method = \"none\")".to_owned()
        }
        AdjustMethod::TranslationLum => format!(
            "trajectory.tum: the paper's adjustment of the translations (eq. 35) over {} odometry and {} loop edges; rotations from the odometry",
            odometry_edges,
            graph.edges.len() - odometry_edges
        ),
        AdjustMethod::PoseGraph => format!(
            "trajectory.tum: 6-DoF pose graph over {} odometry and {} loop edges ({} kept by the robust kernel)",
            odometry_edges,
            graph.edges.len() - odometry_edges,
            loop_edges_kept
        ),
    };
    write_tum(&out.trajectory(), &note, &stamped(&trajectory))?;
    graph::write_g2o(&graph, &graph_path)?;
    let mut writing_ms = ms_since(t);
    let t = Instant::now();
    let failed_stations = odo_pose.len() - stations.len() - interpolated.len();
    // The map's frames picked on the odometry, as the session picked them
    // live, then fused at their adjusted poses.
    let odometry_stations: Vec<(usize, Pose)> = stations
        .values()
        .map(|s| (s.frame, s.world_from_camera))
        .collect();
    let map_frames: Vec<(usize, Pose)> = map::select_frames(&odometry_stations, input.map)
        .into_iter()
        .filter_map(|k| Some((k, *trajectory.get(&k)?)))
        .collect();
    let map_samples: FxHashMap<usize, std::sync::Arc<map::FrameSamples>> = input
        .map_samples
        .iter()
        .filter_map(|(id, s)| Some((*frame_of_vertex.get(id)?, std::sync::Arc::clone(s))))
        .collect();
    let (voxels, fusion) = map::fuse(
        reader,
        &map_frames,
        &map_samples,
        input.calibration,
        input.map,
        workers,
    );
    let map_ms = ms_since(t);
    let t = Instant::now();
    let map_points = voxels.write_ply(&out.map(), input.map.remove_isolated, threads)?;
    writing_ms += ms_since(t);
    info!(
        "map: {} points from {} frames at {} m voxels → {}",
        map_points,
        fusion.frames,
        input.map.voxel_m,
        out.map().display()
    );
    if failed_stations > 0 {
        info!("{failed_stations} frames whose registration failed follow their nearest station and stay out of the map");
    }
    let post = PostSession {
        method,
        adjusted: method != AdjustMethod::None,
        note,
        frames: times.len(),
        stations: stations.len(),
        interpolated_frames: interpolated.len(),
        recovery,
        keyframes,
        keyframes_from_session,
        vocabulary_words,
        odometry_edges,
        loop_edges: graph.edges.len() - odometry_edges,
        loop_edges_kept,
        adjustment,
        largest_correction_m: largest_m,
        largest_correction_deg: largest_deg,
        loop_candidates: candidates,
        closures,
        map_points,
        map_voxel_m: input.map.voxel_m,
        map: fusion,
        timings_ms: PostTimings {
            recovery_ms,
            loop_closure: loop_timings,
            adjustment_ms,
            map_ms,
            writing_ms,
            total_ms: ms_since(start),
        },
    };
    Ok(post)
}

/// Registers the pair the user named (`--close A:B`): frame `b` against
/// frame `a`, from the odometry's relative pose; an error when it does not
/// register, since the user asked for exactly this closure.
fn close(
    input: &PostSessionInput<'_>,
    stations: &BTreeMap<usize, Station>,
    times: &[f64],
    a: usize,
    b: usize,
) -> Result<(LoopCandidate, Edge), PostSessionError> {
    let n = times.len();
    let station = |k: usize| {
        stations.get(&k).copied().ok_or_else(|| {
            PostSessionError::Input(if k >= n {
                format!(
                    "--close {a}:{b}: the recording has frames 0 to {}",
                    n.saturating_sub(1)
                )
            } else {
                format!("--close {a}:{b}: frame {k} has no registered pose to close")
            })
        })
    };
    let (sa, sb) = (station(a)?, station(b)?);
    let mut preparer = Preparer::new(input.registration.clone(), input.calibration.clone());
    let ready = |k: usize, preparer: &mut Preparer| -> Result<_, PostSessionError> {
        let frame = input.reader.read(k)?;
        Ok(preparer.registration_frame(&frame, None, &mut StageTimings::default()))
    };
    let (ra, rb) = (ready(a, &mut preparer)?, ready(b, &mut preparer)?);
    let guess = sa.world_from_camera.inverse() * sb.world_from_camera;
    let pair = register_pair(
        &ra,
        &rb,
        &guess,
        PairOptions {
            frames_apart: a.abs_diff(b),
            min_coarse_correspondences: None,
            coarse: None,
        },
        input.registration,
        input.calibration,
        &mut StageTimings::default(),
    );
    let rel = pair.outcome.clone().map_err(|f| {
        PostSessionError::Input(format!(
            "--close {a}:{b}: frame {b} does not register against frame {a}: {f}"
        ))
    })?;
    let (edge, substituted) = graph::chain_edge(
        a,
        b,
        &rel.ref_from_cur,
        &rel.covariance,
        &input.registration.uncertainty,
        EdgeKind::Closure,
    );
    if let Some(why) = substituted {
        warn!("--close {a}:{b}: {why}; the closure gets the fallback information");
    }
    let d = guess.inverse() * rel.ref_from_cur;
    let candidate = LoopCandidate {
        from: a,
        to: b,
        sources: Vec::new(),
        odometry_distance_m: guess.translation.vector.norm(),
        odometry_angle_deg: guess.rotation.angle().to_degrees(),
        verified: true,
        failure: None,
        method: pair.method,
        coarse_correspondences: pair.coarse_correspondences(),
        icp_rmse_m: pair.icp.as_ref().map(|s| s.rmse_m),
        icp_iterations: pair.icp.as_ref().map(|s| s.iterations),
        correction_m: Some(d.translation.vector.norm()),
        correction_deg: Some(d.rotation.angle().to_degrees()),
        chi2: None,
        kernel_scale: None,
        kept: None,
    };
    Ok((candidate, edge))
}
