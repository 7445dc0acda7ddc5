//! The pose graph (§2.3 and beyond): one SE(3) vertex per registered frame
//! (`world_from_camera`), one edge per relative pose with its 6×6 information
//! matrix, and `graph.g2o`, the file that holds it between runs.
//!
//! # Conventions
//! - Vertex ids are frame indices of the recording. An edge `from → to`
//!   measures `from_from_to` (the pose of `to` in `from`'s camera frame), as
//!   g2o's `EDGE_SE3:QUAT` does, which for an odometry edge is the
//!   registration's `ref_from_cur`.
//! - The error of an edge, for vertices `T_i = (R_i, t_i)`, `T_j`, and
//!   measurement `Z = (R_z, t_z)`, is `e = (e_t, e_θ)` with
//!   `e_t = R_zᵀ (R_iᵀ (t_j − t_i) − t_z)` and `e_θ = Log(R_zᵀ R_iᵀ R_j)`:
//!   translation first, rotation as a rotation vector. Information matrices
//!   are in these coordinates. This is g2o's `EdgeSE3` error except that g2o
//!   writes the rotation as the vector part of the error quaternion, which is
//!   `e_θ / 2` to first order: in `graph.g2o` the rotation rows and columns
//!   of the information are scaled accordingly ([`to_g2o_information`]),
//!   so the file means in g2o what it means here. (GTSAM's and Ceres'
//!   readers take the rotation block as rotation-vector information; for
//!   them the rotation weights read 4× too high.)
//! - The registration's covariance is over `(ω, φ, κ, tx, ty, tz)` of eq. 15
//!   (`R = Rz(κ)·Ry(φ)·Rx(ω)`); [`information_from_registration`] is the one
//!   place that carries it into the edge's error coordinates.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix6, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::geometry::Pose;
use crate::io::{write_atomically, WriteError};
use crate::trajectory::Stamped;

/// Where an edge comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeKind {
    /// Frame against its reference, registered live (the odometry).
    Odometry,
    /// A frame the live registration dropped, registered after the session.
    Recovered,
    /// Found by loop closure and verified by pairwise registration.
    Loop,
    /// A pair of stations the user named (`kinectd adjust --close A:B`).
    Closure,
}

impl EdgeKind {
    /// Odometry and recovered edges form the chain; loop and closure edges close circuits.
    pub fn is_loop(self) -> bool {
        matches!(self, EdgeKind::Loop | EdgeKind::Closure)
    }

    fn tag(self) -> &'static str {
        match self {
            EdgeKind::Odometry => "odometry",
            EdgeKind::Recovered => "recovered",
            EdgeKind::Loop => "loop",
            EdgeKind::Closure => "closure",
        }
    }

    fn from_tag(tag: &str) -> Option<Self> {
        [
            EdgeKind::Odometry,
            EdgeKind::Recovered,
            EdgeKind::Loop,
            EdgeKind::Closure,
        ]
        .into_iter()
        .find(|k| k.tag() == tag)
    }
}

/// One station: a frame's `world_from_camera` and its time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vertex {
    pub id: usize,
    pub timestamp: f64,
    pub world_from_camera: Pose,
}

/// One relative pose between two stations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    pub from: usize,
    pub to: usize,
    /// The pose of `to` in `from`'s frame.
    pub from_from_to: Pose,
    /// Information of the error `(e_t, e_θ)` (see the module docs).
    pub information: Matrix6<f64>,
    pub kind: EdgeKind,
}

/// Stations and the relative poses between them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseGraph {
    pub vertices: Vec<Vertex>,
    pub edges: Vec<Edge>,
}

/// Why a graph cannot be adjusted as it is.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StructureError {
    #[error("the graph has no vertex {0} to hold fixed")]
    NoSuchVertex(usize),
    #[error("edge {from} → {to} names a vertex the graph does not have")]
    DanglingEdge { from: usize, to: usize },
}

/// Which vertices an adjustment moves: those linked to the fixed one.
pub struct Component {
    /// Position of the fixed vertex in `vertices`.
    pub root: usize,
    /// Each edge's ends as positions in `vertices`.
    pub ends: Vec<(usize, usize)>,
    /// Unknown number of each vertex (`None`: the fixed one, or not linked to it).
    pub unknown: Vec<Option<usize>>,
    /// Number of unknowns.
    pub unknowns: usize,
    /// Edges within the component, by index into `edges`.
    pub active: Vec<usize>,
}

impl PoseGraph {
    /// The stations' poses at their times, as a trajectory file holds them.
    pub fn trajectory(&self) -> Vec<Stamped> {
        self.vertices
            .iter()
            .map(|v| Stamped {
                timestamp: v.timestamp,
                pose: v.world_from_camera,
            })
            .collect()
    }

    /// A graph of stations `0..=n` placed by chaining its chain edges
    /// (odometry, recovered) from `start`: the odometry's own trajectory.
    /// Station k is `timestamp_s(k)` in time; a station no chain edge
    /// reaches is left out.
    pub fn chained(start: Pose, edges: Vec<Edge>, timestamp_s: impl Fn(usize) -> f64) -> Self {
        let n = edges
            .iter()
            .map(|e| e.from.max(e.to))
            .max()
            .map_or(1, |m| m + 1);
        let mut poses = vec![None; n];
        poses[0] = Some(start);
        let mut chain: Vec<&Edge> = edges.iter().filter(|e| !e.kind.is_loop()).collect();
        chain.sort_by_key(|e| e.to);
        for e in chain {
            if let Some(p) = poses[e.from] {
                poses[e.to] = Some(crate::geometry::se3::renormalized(&(p * e.from_from_to)));
            }
        }
        let vertices = poses
            .into_iter()
            .enumerate()
            .filter_map(|(k, p)| {
                Some(Vertex {
                    id: k,
                    timestamp: timestamp_s(k),
                    world_from_camera: p?,
                })
            })
            .collect();
        Self { vertices, edges }
    }

    /// The vertices linked to vertex `fixed` by edges (union–find), numbered as unknowns.
    pub fn component(&self, fixed: usize) -> Result<Component, StructureError> {
        let position: rustc_hash::FxHashMap<usize, usize> = self
            .vertices
            .iter()
            .enumerate()
            .map(|(k, v)| (v.id, k))
            .collect();
        let root = *position
            .get(&fixed)
            .ok_or(StructureError::NoSuchVertex(fixed))?;
        let mut ends = Vec::with_capacity(self.edges.len());
        for e in &self.edges {
            match (position.get(&e.from), position.get(&e.to)) {
                (Some(&a), Some(&b)) => ends.push((a, b)),
                _ => {
                    return Err(StructureError::DanglingEdge {
                        from: e.from,
                        to: e.to,
                    })
                }
            }
        }
        let mut parent: Vec<usize> = (0..self.vertices.len()).collect();
        fn find(parent: &mut [usize], mut x: usize) -> usize {
            while parent[x] != x {
                parent[x] = parent[parent[x]];
                x = parent[x];
            }
            x
        }
        for &(a, b) in &ends {
            let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
            if ra != rb {
                parent[ra] = rb;
            }
        }
        let root_set = find(&mut parent, root);
        let mut unknown = vec![None; self.vertices.len()];
        let mut unknowns = 0;
        for (k, slot) in unknown.iter_mut().enumerate() {
            if k != root && find(&mut parent, k) == root_set {
                *slot = Some(unknowns);
                unknowns += 1;
            }
        }
        let active = (0..self.edges.len())
            .filter(|&k| find(&mut parent, ends[k].0) == root_set)
            .collect();
        Ok(Component {
            root,
            ends,
            unknown,
            unknowns,
            active,
        })
    }
}

/// The right Jacobian of `R = Rz(κ)·Ry(φ)·Rx(ω)`: with `R(p + δp) ≈ R(p)·Exp(J δp)`,
/// `J = [e_x, Rxᵀ e_y, (Ry·Rx)ᵀ e_z]` for `δp = (δω, δφ, δκ)`.
fn opk_right_jacobian(omega: f64, phi: f64) -> Matrix3<f64> {
    let rx = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), omega);
    let ry = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), phi);
    Matrix3::from_columns(&[
        Vector3::x(),
        rx.inverse() * Vector3::y(),
        (ry * rx).inverse() * Vector3::z(),
    ])
}

/// The covariance of an edge's error `(e_t, e_θ)` from the registration's
/// covariance of `(ω, φ, κ, tx, ty, tz)` of `from_from_to`: to first order
/// the measurement's noise enters the error as `e_t = −R_zᵀ δt` and
/// `e_θ = −J δ(ω, φ, κ)` (`opk_right_jacobian`), so the error covariance is
/// `M Σ Mᵀ` with `M = [[0, −R_zᵀ], [−J, 0]]`.
pub fn error_covariance(from_from_to: &Pose, covariance: &Matrix6<f64>) -> Matrix6<f64> {
    let [omega, phi, _] =
        crate::geometry::se3::opk_from_rotation(&from_from_to.rotation.to_rotation_matrix());
    let j = opk_right_jacobian(omega, phi);
    let rz_t = from_from_to
        .rotation
        .to_rotation_matrix()
        .into_inner()
        .transpose();
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-rz_t));
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-j));
    let c = m * covariance * m.transpose();
    (c + c.transpose()) * 0.5
}

/// Why a covariance cannot become an edge's information.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum InformationError {
    #[error("the covariance has a non-finite entry")]
    NotFinite,
    #[error("the covariance is not positive definite (smallest eigenvalue {smallest:.3e})")]
    NotPositiveDefinite { smallest: f64 },
    #[error("the covariance is ill-conditioned (condition {condition:.2e})")]
    IllConditioned { condition: f64 },
}

/// The error covariance the registration's own covariance does not show:
/// `σ_θ = rotation_floor + rotation_fraction·θ` and `σ_t = translation_floor +
/// translation_fraction·|t| + lever_m·σ_θ` per axis, for an edge that turns
/// by θ and moves by t (see [`crate::registration::EdgeUncertainty`]).
pub fn model_covariance(
    from_from_to: &Pose,
    u: &crate::registration::EdgeUncertainty,
) -> Matrix6<f64> {
    let angle = from_from_to.rotation.angle();
    let sigma_r = u.rotation_floor_deg.to_radians() + u.rotation_fraction * angle;
    let sigma_t = u.translation_floor_m
        + u.translation_fraction * from_from_to.translation.vector.norm()
        + u.lever_m * sigma_r;
    let mut m = Matrix6::zeros();
    for k in 0..3 {
        m[(k, k)] = sigma_t * sigma_t;
        m[(k + 3, k + 3)] = sigma_r * sigma_r;
    }
    m
}

/// Information of the edge `(e_t, e_θ)`: the inverse of the registration's
/// covariance of `(ω, φ, κ, tx, ty, tz)` carried into the error coordinates
/// ([`error_covariance`]) plus the errors it does not show
/// ([`model_covariance`]). The registration's covariance is first checked
/// for being finite, positive definite and of condition below
/// `max_condition` (a degenerate registration is not an edge).
pub fn information_from_registration(
    from_from_to: &Pose,
    covariance: &Matrix6<f64>,
    uncertainty: &crate::registration::EdgeUncertainty,
    max_condition: f64,
) -> Result<Matrix6<f64>, InformationError> {
    if covariance.iter().any(|v| !v.is_finite()) {
        return Err(InformationError::NotFinite);
    }
    let c = error_covariance(from_from_to, covariance);
    let eigen = c.symmetric_eigen();
    let smallest = eigen.eigenvalues.min();
    let largest = eigen.eigenvalues.max();
    if smallest.is_nan() || smallest <= 0.0 {
        return Err(InformationError::NotPositiveDefinite { smallest });
    }
    let condition = largest / smallest;
    if condition > max_condition {
        return Err(InformationError::IllConditioned { condition });
    }
    let total = c + model_covariance(from_from_to, uncertainty);
    let eigen = total.symmetric_eigen();
    let inverse_values = eigen.eigenvalues.map(|v| 1.0 / v);
    let information = eigen.eigenvectors
        * Matrix6::from_diagonal(&inverse_values)
        * eigen.eigenvectors.transpose();
    Ok((information + information.transpose()) * 0.5)
}

/// The error of `edge` at vertex poses `world_from_i`, `world_from_j`:
/// `(e_t, e_θ)` as in the module docs.
pub fn edge_error(
    from_from_to: &Pose,
    world_from_i: &Pose,
    world_from_j: &Pose,
) -> nalgebra::Vector6<f64> {
    let rz = from_from_to.rotation;
    let ri = world_from_i.rotation;
    let d = ri.inverse() * (world_from_j.translation.vector - world_from_i.translation.vector);
    let e_t = rz.inverse() * (d - from_from_to.translation.vector);
    let e_r = (rz.inverse() * ri.inverse() * world_from_j.rotation).scaled_axis();
    nalgebra::Vector6::new(e_t.x, e_t.y, e_t.z, e_r.x, e_r.y, e_r.z)
}

/// `D Λ D` with `D = diag(1, 1, 1, s, s, s)`: rescales the rotation rows
/// and columns of an information matrix.
fn scale_rotation(information: &Matrix6<f64>, s: f64) -> Matrix6<f64> {
    Matrix6::from_fn(|r, c| {
        let f = |k: usize| if k < 3 { 1.0 } else { s };
        information[(r, c)] * f(r) * f(c)
    })
}

/// Our information (rotation as a rotation vector) in g2o's coordinates
/// (rotation as the error quaternion's vector part, `θ/2`): `e_g2o = D e`
/// with `D = diag(1, 1, 1, ½, ½, ½)`, so `Λ_g2o = D⁻¹ Λ D⁻¹`.
pub fn to_g2o_information(information: &Matrix6<f64>) -> Matrix6<f64> {
    scale_rotation(information, 2.0)
}

/// The inverse of [`to_g2o_information`].
pub fn from_g2o_information(information: &Matrix6<f64>) -> Matrix6<f64> {
    scale_rotation(information, 0.5)
}

/// Errors reading or writing `graph.g2o`.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("cannot read pose graph {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("{}, line {line}: {message}", path.display())]
    Format {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// The file's header: what the numbers mean.
const G2O_HEADER: &str = "\
# kinectd pose graph (DESIGN.md, graph.g2o). Vertex ids are frame indices of the recording;
# VERTEX_SE3:QUAT id x y z qx qy qz qw is world_from_camera (metres), the first frame is the origin.
# EDGE_SE3:QUAT i j x y z qx qy qz qw + 21 numbers: the pose of j in i's frame and the upper
# triangle (row-major) of the information of g2o's EdgeSE3 error (dx dy dz dqx dqy dqz).
# kinectd's own lines (comments to other tools): '# kinectd time ID T' gives a vertex's time
# in seconds; '# kinectd edge KIND' marks the next edge (odometry, recovered, loop, closure).
";

/// Text of `graph` in g2o's format, with kinectd's annotations as comments.
pub fn to_g2o(graph: &PoseGraph) -> String {
    let mut out = String::from(G2O_HEADER);
    for (k, v) in graph.vertices.iter().enumerate() {
        out.push_str(&vertex_lines(v, k == 0));
    }
    for e in &graph.edges {
        out.push_str(&edge_lines(e));
    }
    out
}

/// The seven numbers `x y z qx qy qz qw` of a pose, exactly as stored.
fn tum_numbers(pose: &Pose) -> [f64; 7] {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

/// A pose from `x y z qx qy qz qw`; a quaternion already of unit length (as
/// written by [`to_g2o`]) is taken as it is, so that a graph round-trips exactly.
fn pose_of(v: &[f64]) -> Option<Pose> {
    let q = Quaternion::new(v[6], v[3], v[4], v[5]);
    let norm = q.norm();
    if !norm.is_finite() || norm < 1e-9 {
        return None;
    }
    let rotation = if (norm - 1.0).abs() < 1e-12 {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::from_quaternion(q)
    };
    Some(Pose::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        rotation,
    ))
}

/// Reads a graph written by [`to_g2o`], or any g2o file of `VERTEX_SE3:QUAT`
/// and `EDGE_SE3:QUAT` lines (edges without a kinectd mark are odometry;
/// vertices without a time get their id as time). `FIX` and comments are
/// skipped; any other line is an error naming the line.
pub fn from_g2o(text: &str, path: &Path) -> Result<PoseGraph, GraphError> {
    let mut reader = G2oReader::new(path);
    for line in text.lines() {
        reader.line(line)?;
    }
    reader.finish()
}

/// [`from_g2o`] line by line: `kinectd adjust` feeds it a file's lines,
/// the live [`G2oWriter`] the lines it writes, so that both hand the
/// post-session stage the same graph.
#[derive(Debug)]
pub struct G2oReader {
    path: PathBuf,
    graph: PoseGraph,
    times: Vec<(usize, f64)>,
    next_kind: Option<EdgeKind>,
    lines: usize,
}

impl G2oReader {
    /// A reader for the file `path` (named in its errors).
    pub fn new(path: &Path) -> Self {
        Self {
            path: path.to_owned(),
            graph: PoseGraph::default(),
            times: Vec::new(),
            next_kind: None,
            lines: 0,
        }
    }

    /// Takes the file's next line (without its newline).
    pub fn line(&mut self, raw: &str) -> Result<(), GraphError> {
        self.lines += 1;
        let line = raw.trim();
        let bad = |message: String| GraphError::Format {
            path: self.path.clone(),
            line: self.lines,
            message,
        };
        if line.is_empty() {
            return Ok(());
        }
        if let Some(rest) = line.strip_prefix("# kinectd ") {
            let words: Vec<&str> = rest.split_whitespace().collect();
            match words.as_slice() {
                ["time", id, t] => {
                    let id = id
                        .parse()
                        .map_err(|_| bad(format!("vertex id {id:?} is not an integer")))?;
                    let t: f64 = t
                        .parse()
                        .ok()
                        .filter(|t: &f64| t.is_finite())
                        .ok_or_else(|| bad(format!("time {t:?} is not a number")))?;
                    self.times.push((id, t));
                }
                ["edge", kind] => {
                    self.next_kind = Some(EdgeKind::from_tag(kind).ok_or_else(|| {
                        bad(format!(
                            "edge kind {kind:?} is not odometry, recovered, loop or closure"
                        ))
                    })?);
                }
                _ => {}
            }
            return Ok(());
        }
        if line.starts_with('#') {
            return Ok(());
        }
        let mut words = line.split_whitespace();
        let tag = words.next().unwrap_or_default();
        let words: Vec<&str> = words.collect();
        let numbers = |expected: usize, what: &str| -> Result<Vec<f64>, GraphError> {
            let values: Vec<f64> = words
                .iter()
                .filter_map(|w| w.parse::<f64>().ok().filter(|v| v.is_finite()))
                .collect();
            if words.len() != expected || values.len() != expected {
                return Err(bad(format!(
                    "{tag} needs {expected} numbers ({what}), found {:?}",
                    words.join(" ")
                )));
            }
            Ok(values)
        };
        let id = |v: f64| -> Result<usize, GraphError> {
            if v >= 0.0 && v.fract() == 0.0 && v < 1e15 {
                Ok(v as usize)
            } else {
                Err(bad(format!("{v} is not a vertex id")))
            }
        };
        match tag {
            "VERTEX_SE3:QUAT" => {
                let v = numbers(8, "id x y z qx qy qz qw")?;
                let pose = pose_of(&v[1..8]).ok_or_else(|| bad("zero quaternion".into()))?;
                self.graph.vertices.push(Vertex {
                    id: id(v[0])?,
                    timestamp: v[0],
                    world_from_camera: pose,
                });
            }
            "EDGE_SE3:QUAT" => {
                let v = numbers(30, "i j x y z qx qy qz qw and 21 information entries")?;
                let pose = pose_of(&v[2..9]).ok_or_else(|| bad("zero quaternion".into()))?;
                let mut info = Matrix6::zeros();
                let mut k = 9;
                for r in 0..6 {
                    for c in r..6 {
                        info[(r, c)] = v[k];
                        info[(c, r)] = v[k];
                        k += 1;
                    }
                }
                let (from, to) = (id(v[0])?, id(v[1])?);
                self.graph.edges.push(Edge {
                    from,
                    to,
                    from_from_to: pose,
                    information: from_g2o_information(&info),
                    kind: self.next_kind.take().unwrap_or(EdgeKind::Odometry),
                });
            }
            "FIX" => {}
            other => {
                return Err(bad(format!(
                    "{other:?} is not a line kinectd reads (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, FIX, # comments)"
                )))
            }
        }
        Ok(())
    }

    /// The graph: each vertex given its time, every edge's ends checked.
    pub fn finish(self) -> Result<PoseGraph, GraphError> {
        let Self {
            path,
            mut graph,
            times,
            ..
        } = self;
        let mut position = rustc_hash::FxHashMap::default();
        for (k, v) in graph.vertices.iter().enumerate() {
            if position.insert(v.id, k).is_some() {
                return Err(GraphError::Format {
                    path,
                    line: 0,
                    message: format!("vertex {} is defined twice", v.id),
                });
            }
        }
        for (id, t) in times {
            if let Some(&k) = position.get(&id) {
                graph.vertices[k].timestamp = t;
            }
        }
        for e in &graph.edges {
            for end in [e.from, e.to] {
                if !position.contains_key(&end) {
                    return Err(GraphError::Format {
                        path,
                        line: 0,
                        message: format!(
                            "edge {} → {} names vertex {end}, which is not defined",
                            e.from, e.to
                        ),
                    });
                }
            }
        }
        Ok(graph)
    }
}

/// σ of the information an edge gets when its registration covariance
/// cannot be inverted (1 cm and 1°): weak, so the edge links the stations
/// without claiming a precision nobody measured.
pub const FALLBACK_SIGMA_M: f64 = 0.01;
pub const FALLBACK_SIGMA_RAD: f64 = 0.017_453_292_519_943_295;

/// The information of [`FALLBACK_SIGMA_M`] and [`FALLBACK_SIGMA_RAD`].
pub fn fallback_information() -> Matrix6<f64> {
    let mut m = Matrix6::zeros();
    for k in 0..3 {
        m[(k, k)] = 1.0 / (FALLBACK_SIGMA_M * FALLBACK_SIGMA_M);
        m[(k + 3, k + 3)] = 1.0 / (FALLBACK_SIGMA_RAD * FALLBACK_SIGMA_RAD);
    }
    m
}

/// The odometry-chain edge of a registered pair. When its covariance
/// cannot become an information matrix the edge gets the
/// [`fallback_information`] and the reason is returned with it, so that
/// the chain stays connected and the substitution is counted.
pub fn chain_edge(
    from: usize,
    to: usize,
    from_from_to: &Pose,
    covariance: &Matrix6<f64>,
    uncertainty: &crate::registration::EdgeUncertainty,
    kind: EdgeKind,
) -> (Edge, Option<InformationError>) {
    // 1e12: a pair whose best direction is known a million times better
    // than its worst is degenerate; its worst direction is left to the loops.
    let (information, substituted) =
        match information_from_registration(from_from_to, covariance, uncertainty, 1e12) {
            Ok(i) => (i, None),
            Err(e) => (fallback_information(), Some(e)),
        };
    (
        Edge {
            from,
            to,
            from_from_to: *from_from_to,
            information,
            kind,
        },
        substituted,
    )
}

/// Appends stations and edges to `graph.g2o` as the odometry produces them,
/// each line flushed, so that a session that ends abruptly keeps its graph
/// up to its last registered frame. (The post-session stage then rewrites
/// the file whole, atomically, with the loop edges and the adjusted stations.)
///
/// It also reads back, with [`G2oReader`], every line it writes: [`Self::finish`]
/// returns the graph exactly as the file holds it (the information matrix
/// from its upper triangle), so that the post-session stage, given it in
/// memory, computes what `kinectd adjust` computes from the file.
pub struct G2oWriter {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    fixed: bool,
    reader: G2oReader,
    /// The first line the reader refused, returned by [`Self::finish`]
    /// (the file is written on, as `kinectd adjust` would then refuse it).
    unreadable: Option<GraphError>,
}

impl G2oWriter {
    pub fn create(path: &Path) -> Result<Self, GraphError> {
        let err = |source| WriteError {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::create(path).map_err(err)?;
        let mut w = Self {
            path: path.to_owned(),
            out: std::io::BufWriter::new(file),
            fixed: false,
            reader: G2oReader::new(path),
            unreadable: None,
        };
        w.write(G2O_HEADER)?;
        Ok(w)
    }

    fn write(&mut self, text: &str) -> Result<(), GraphError> {
        use std::io::Write;
        let path = &self.path;
        self.out
            .write_all(text.as_bytes())
            .and_then(|_| self.out.flush())
            .map_err(|source| {
                GraphError::from(WriteError {
                    path: path.clone(),
                    source,
                })
            })?;
        for line in text.lines() {
            if let Err(e) = self.reader.line(line) {
                self.unreadable.get_or_insert(e);
            }
        }
        Ok(())
    }

    /// A station and the edge that reaches it, in one write: killed at any
    /// instant, the file holds both or neither. The first station is fixed.
    pub fn push_station(&mut self, v: &Vertex, edge: Option<&Edge>) -> Result<(), GraphError> {
        let mut text = vertex_lines(v, !self.fixed);
        self.fixed = true;
        if let Some(e) = edge {
            text += &edge_lines(e);
        }
        self.write(&text)
    }

    /// Syncs the file; the graph it holds.
    pub fn finish(mut self) -> Result<PoseGraph, GraphError> {
        self.write("")?;
        self.out.get_ref().sync_all().map_err(|source| {
            GraphError::from(WriteError {
                path: self.path.clone(),
                source,
            })
        })?;
        match self.unreadable {
            Some(e) => Err(e),
            None => self.reader.finish(),
        }
    }
}

/// The `VERTEX_SE3:QUAT` line of a station, its time, and `FIX` for the first.
fn vertex_lines(v: &Vertex, fixed: bool) -> String {
    let mut out = String::new();
    let [x, y, z, qx, qy, qz, qw] = tum_numbers(&v.world_from_camera);
    // `{}` writes the shortest text that reads back to the same f64.
    let _ = writeln!(
        out,
        "VERTEX_SE3:QUAT {} {x} {y} {z} {qx} {qy} {qz} {qw}",
        v.id
    );
    let _ = writeln!(out, "# kinectd time {} {}", v.id, v.timestamp);
    if fixed {
        let _ = writeln!(out, "FIX {}", v.id);
    }
    out
}

/// The kinectd mark and the `EDGE_SE3:QUAT` line of one edge.
fn edge_lines(e: &Edge) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "# kinectd edge {}", e.kind.tag());
    let [x, y, z, qx, qy, qz, qw] = tum_numbers(&e.from_from_to);
    let _ = write!(
        out,
        "EDGE_SE3:QUAT {} {} {x} {y} {z} {qx} {qy} {qz} {qw}",
        e.from, e.to
    );
    let info = to_g2o_information(&e.information);
    for r in 0..6 {
        for c in r..6 {
            let _ = write!(out, " {}", info[(r, c)]);
        }
    }
    out.push('\n');
    out
}

/// Writes `graph` to `path` atomically.
pub fn write_g2o(graph: &PoseGraph, path: &Path) -> Result<(), GraphError> {
    Ok(write_atomically(path, to_g2o(graph).as_bytes())?)
}

/// Reads `graph.g2o`.
pub fn read_g2o(path: &Path) -> Result<PoseGraph, GraphError> {
    let text = std::fs::read_to_string(path).map_err(|source| GraphError::Read {
        path: path.to_owned(),
        source,
    })?;
    from_g2o(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se3::pose_from_params;

    fn sample_graph() -> PoseGraph {
        let poses: Vec<Pose> = (0..4)
            .map(|k| {
                let k = f64::from(k);
                pose_from_params(&[0.1 * k, -0.05 * k, 0.3 * k, k, 0.5 * k, -0.2])
            })
            .collect();
        let info = |s: f64| {
            let a = Matrix6::from_fn(|r, c| ((r * 7 + c * 3) % 5) as f64 * 0.1 * s);
            a * a.transpose() + Matrix6::identity() * s
        };
        let kinds = [
            EdgeKind::Odometry,
            EdgeKind::Recovered,
            EdgeKind::Odometry,
            EdgeKind::Loop,
            EdgeKind::Closure,
        ];
        let pairs = [(0, 1), (1, 2), (2, 3), (0, 3), (3, 0)];
        PoseGraph {
            vertices: poses
                .iter()
                .enumerate()
                .map(|(k, p)| Vertex {
                    id: k * 2,
                    timestamp: 1_700_000_000.123456 + k as f64 / 30.0,
                    world_from_camera: *p,
                })
                .collect(),
            edges: pairs
                .iter()
                .zip(kinds)
                .enumerate()
                .map(|(n, (&(a, b), kind))| Edge {
                    from: a * 2,
                    to: b * 2,
                    from_from_to: poses[a].inverse() * poses[b],
                    information: info(1.0 + n as f64 * 1e3),
                    kind,
                })
                .collect(),
        }
    }

    #[test]
    fn g2o_round_trips_exactly() {
        let graph = sample_graph();
        let text = to_g2o(&graph);
        let back = from_g2o(&text, Path::new("graph.g2o")).unwrap();
        assert_eq!(back, graph);
        // And again through the file functions.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("graph.g2o");
        write_g2o(&graph, &path).unwrap();
        assert_eq!(read_g2o(&path).unwrap(), graph);
    }

    #[test]
    fn plain_g2o_reads_and_bad_lines_are_named() {
        let text = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n\
                    EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 4 0 0 4 0 4\n";
        let g = from_g2o(text, Path::new("x.g2o")).unwrap();
        assert_eq!(g.vertices.len(), 2);
        assert_eq!(g.edges[0].kind, EdgeKind::Odometry);
        // g2o's rotation information 4 is 1 in rotation-vector units.
        assert!((g.edges[0].information[(3, 3)] - 1.0).abs() < 1e-12);
        let err = from_g2o("VERTEX_SE3:QUAT 0 0 0\n", Path::new("x.g2o"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("x.g2o, line 1") && err.contains("8 numbers"),
            "{err}"
        );
        let err = from_g2o("EDGE_SE2 0 1 0 0 0\n", Path::new("x.g2o"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("EDGE_SE2"), "{err}");
        let err = from_g2o(
            "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1\n",
            Path::new("x.g2o"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("vertex 5"), "{err}");
    }

    #[test]
    fn opk_right_jacobian_matches_finite_differences() {
        let p = [0.3, -0.4, 1.1];
        let j = opk_right_jacobian(p[0], p[1]);
        let r0 = crate::geometry::se3::rotation_from_opk(p[0], p[1], p[2]);
        let h = 1e-6;
        for k in 0..3 {
            let mut q = p;
            q[k] += h;
            let r1 = crate::geometry::se3::rotation_from_opk(q[0], q[1], q[2]);
            // Through the quaternion: a rotation matrix's angle from its trace
            // loses precision near the identity.
            let w = UnitQuaternion::from_rotation_matrix(&(r0.inverse() * r1)).scaled_axis() / h;
            for row in 0..3 {
                assert!(
                    (w[row] - j[(row, k)]).abs() < 1e-5,
                    "column {k}: {w} vs {j}"
                );
            }
        }
    }

    #[test]
    fn error_covariance_matches_sampled_measurement_noise() {
        // First-order propagation against the error of perturbed measurements.
        let z = pose_from_params(&[0.2, -0.1, 0.7, 0.3, -0.2, 0.1]);
        let sigma = [1e-3, 2e-3, 3e-3, 1e-3, 4e-3, 2e-3];
        let mut cov = Matrix6::zeros();
        for k in 0..6 {
            cov[(k, k)] = sigma[k] * sigma[k];
        }
        let c = error_covariance(&z, &cov);
        // Vertices at the truth: e = edge_error(z + δ, I, z); each parameter's
        // effect, scaled by its σ, summed as outer products.
        let mut sampled = Matrix6::zeros();
        let p0 = crate::geometry::se3::params_from_pose(&z);
        for k in 0..6 {
            let mut p = p0;
            p[k] += sigma[k] * 1e-3;
            let e = edge_error(&pose_from_params(&p), &Pose::identity(), &z) / 1e-3;
            sampled += e * e.transpose();
        }
        assert!((c - sampled).norm() < 1e-4 * c.norm(), "{c}\n{sampled}");
        let none = crate::registration::EdgeUncertainty::NONE;
        let info = information_from_registration(&z, &cov, &none, 1e12).unwrap();
        assert!((info * c - Matrix6::identity()).norm() < 1e-9);
        // The model adds its variances to the error covariance.
        let u = crate::registration::EdgeUncertainty::default();
        let with_model = information_from_registration(&z, &cov, &u, 1e12).unwrap();
        let total = c + model_covariance(&z, &u);
        assert!((with_model * total - Matrix6::identity()).norm() < 1e-9);
        assert!(matches!(
            information_from_registration(&z, &Matrix6::zeros(), &none, 1e12),
            Err(InformationError::NotPositiveDefinite { .. })
        ));
    }
}
