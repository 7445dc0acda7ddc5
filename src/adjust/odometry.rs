//! The hand-over from the live stage to the post-session stage: what the
//! odometry found, frame by frame, and what the session kept for the
//! stage after it.
//!
//! While a session runs, [`OdometryLog`] takes each frame's registration:
//! it appends the frame's line to `odometry.tum` and its station and edge
//! to `graph.g2o` (flushed, so that a killed session keeps them), keeps the
//! keyframes ready for loop closure and the samples of the map's frames,
//! up to their memory budgets. When the frames stop it gives a
//! [`SessionOdometry`], which the post-session stage takes directly.
//! `kinectd adjust DIR` builds the same [`SessionOdometry`] from the two
//! files ([`SessionOdometry::read`]), without the kept frames.
//!
//! The poses and the graph in memory are those the files hold, read back
//! line by line by the files' own readers as they are written (positions
//! to the micrometre, as `odometry.tum` keeps them): the post-session stage
//! computes the same outputs from either, and a session adjusted again
//! gives them byte for byte.

use std::sync::Arc;

use rustc_hash::FxHashMap;
use tracing::warn;

use super::graph::{chain_edge, read_g2o, EdgeKind, G2oWriter, GraphError, PoseGraph, Vertex};
use super::keyframes::KeyframeCache;
use super::loop_closure::LoopClosureConfig;
use super::map::{FrameSamples, MapConfig, SessionSamples};
use crate::calibration::Calibration;
use crate::frame::Frame;
use crate::geometry::se3::MotionSelector;
use crate::recording::layout::OutputDir;
use crate::registration::{EdgeUncertainty, FrameRegistration, Method, Relocalisation};
use crate::trajectory::{read_tum, Stamped, TrajectoryError, TumWriter};

/// What the odometry of a session gives the post-session stage.
#[derive(Debug, Default)]
pub struct SessionOdometry {
    /// Every frame's odometry pose, in time order, as `odometry.tum` holds it.
    pub poses: Vec<Stamped>,
    /// The stations (registered frames) and odometry edges, as `graph.g2o`
    /// holds them; vertex ids are the session's frame indices.
    pub graph: PoseGraph,
    /// Keyframes the session made ready, by the session's frame index.
    pub keyframes: KeyframeCache,
    /// Samples of the map's frames the session kept, by the session's frame index.
    pub map_samples: FxHashMap<usize, Arc<FrameSamples>>,
}

/// `odometry.tum` or `graph.g2o` could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum OdometryError {
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error(
        "{} is missing: the odometry's pose graph is written during the session; \
         register the recording again with `kinectd replay`",
        path.display()
    )]
    NoGraph { path: std::path::PathBuf },
}

impl SessionOdometry {
    /// The odometry of the session in `out`, from its `odometry.tum` (a
    /// session killed before its first pose has none: no poses) and its
    /// `graph.g2o` (required).
    pub fn read(out: &OutputDir) -> Result<Self, OdometryError> {
        let poses = match read_tum(&out.odometry()) {
            Err(TrajectoryError::Empty { .. }) => Vec::new(),
            r => r?,
        };
        let path = out.graph();
        if !path.is_file() {
            return Err(OdometryError::NoGraph { path });
        }
        Ok(Self {
            poses,
            graph: read_g2o(&path)?,
            ..Self::default()
        })
    }
}

/// What [`OdometryLog::push`] made of a frame, for the live view.
#[derive(Debug, Default)]
pub struct Pushed {
    /// The frame is a keyframe (loop closure's rule, `keyframe_gate`).
    pub keyframe: bool,
    /// Its map samples, when it is one of the map's frames and they were kept.
    pub samples: Option<Arc<FrameSamples>>,
}

/// Takes a session's registrations one by one; see the module docs.
pub struct OdometryLog {
    tum: TumWriter,
    g2o: G2oWriter,
    poses: Vec<Stamped>,
    uncertainty: EdgeUncertainty,
    keyframes: MotionSelector,
    kept: KeyframeCache,
    samples: SessionSamples,
    substituted_information: usize,
    /// A session continued in an earlier one's map: the gauge is the first
    /// frame that relocalises into it, not the first frame.
    continuing: bool,
}

impl OdometryLog {
    /// Creates `odometry.tum` and `graph.g2o` in `out`.
    pub fn create(
        out: &OutputDir,
        uncertainty: &EdgeUncertainty,
        loop_closure: &LoopClosureConfig,
        map: &MapConfig,
        calibration: &Calibration,
        continuing: bool,
    ) -> Result<Self, OdometryError> {
        Ok(Self {
            tum: TumWriter::create(
                &out.odometry(),
                "kinectd odometry: chained pairwise registrations, world_from_camera",
            )?,
            g2o: G2oWriter::create(&out.graph())?,
            poses: Vec::new(),
            uncertainty: uncertainty.clone(),
            keyframes: MotionSelector::new(loop_closure.keyframe_gate()),
            kept: KeyframeCache::new(loop_closure.session_cache_mb),
            samples: SessionSamples::new(map, calibration),
            substituted_information: 0,
            continuing,
        })
    }

    /// Takes the registration `r` of `frame`: its odometry.tum line, its
    /// station and edge in graph.g2o (a failed frame, its pose only a
    /// prediction, is no station), and, when it is a keyframe or one of
    /// the map's frames, what the post-session stage would read again.
    pub fn push(
        &mut self,
        frame: &Frame,
        r: &mut FrameRegistration,
    ) -> Result<Pushed, OdometryError> {
        let prepared = r.frame.take();
        let registered = r.method != Method::Failed;
        let keyframe = registered && self.keyframes.offer(&r.world_from_camera);
        if keyframe {
            if let Some(f) = prepared {
                self.kept.insert(r.index, f);
            }
        }
        let samples = if registered {
            self.samples.offer(frame, &r.world_from_camera)
        } else {
            None
        };
        let recorded = self.tum.push(&Stamped {
            timestamp: r.timestamp,
            pose: r.world_from_camera,
        })?;
        self.poses.push(recorded);
        if registered {
            self.push_station(r)?;
        }
        Ok(Pushed { keyframe, samples })
    }

    /// The frame's station and the odometry edge that reaches it; an edge
    /// whose covariance cannot be inverted gets the fallback information,
    /// and is counted.
    fn push_station(&mut self, r: &FrameRegistration) -> Result<(), GraphError> {
        let vertex = Vertex {
            id: r.index,
            timestamp: r.timestamp,
            world_from_camera: r.world_from_camera,
        };
        let anchor = matches!(
            &r.relocalisation,
            Some(Relocalisation::Relocalised {
                session: Some(_),
                ..
            })
        );
        let fix = (self.continuing, anchor);
        let (Some(reference), Some(rel), Some(cov)) =
            (r.reference, r.ref_from_camera, r.covariance)
        else {
            return self.g2o.push_station(&vertex, None, fix);
        };
        let (edge, substituted) = chain_edge(
            reference,
            r.index,
            &rel,
            &cov,
            &self.uncertainty,
            EdgeKind::Odometry,
        );
        if let Some(why) = &substituted {
            warn!(
                frame = r.index,
                "odometry covariance: {why}; its edge in graph.g2o gets the fallback information"
            );
            self.substituted_information += 1;
        }
        self.g2o.push_station(&vertex, Some(&edge), fix)
    }

    /// Odometry edges that got the fallback information so far.
    pub fn substituted_information(&self) -> usize {
        self.substituted_information
    }

    /// Syncs both files; the session's odometry.
    pub fn finish(self) -> Result<SessionOdometry, OdometryError> {
        self.tum.finish()?;
        let graph = self.g2o.finish()?;
        let mut poses = self.poses;
        // In time order, as `read_tum` sorts them.
        poses.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp));
        Ok(SessionOdometry {
            poses,
            graph,
            keyframes: self.kept,
            map_samples: self.samples.samples,
        })
    }
}
