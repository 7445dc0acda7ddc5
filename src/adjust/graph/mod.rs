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

mod g2o;

pub use self::g2o::{from_g2o, read_g2o, to_g2o, write_g2o, G2oReader, G2oWriter, GraphError};

use nalgebra::{Matrix3, Matrix6, Vector3};
use rustc_hash::FxHashMap;
use serde::Serialize;

use crate::geometry::Pose;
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
    /// The vertex held fixed (the gauge, graph.g2o's `FIX`): the first when
    /// `None`. A session continued in an earlier session's map holds the
    /// frame that first relocalised into it, at its pose there.
    pub fixed: Option<usize>,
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
        Self {
            vertices,
            edges,
            fixed: None,
        }
    }

    /// The vertex held fixed: [`Self::fixed`] when it is one of the
    /// graph's, else the first.
    pub fn gauge(&self) -> Option<usize> {
        self.fixed
            .filter(|f| self.vertices.iter().any(|v| v.id == *f))
            .or_else(|| self.vertices.first().map(|v| v.id))
    }

    /// The vertex each component of the graph is held at: the gauge's
    /// component first, then each other component (a stretch where the
    /// odometry restarted in its own frame, a merged session that shares no
    /// place) at its earliest vertex, in the graph's order.
    pub fn component_gauges(&self) -> Result<Vec<usize>, StructureError> {
        let Some(gauge) = self.gauge() else {
            return Ok(Vec::new());
        };
        let (position, ends) = self.positions()?;
        let set = sets(self.vertices.len(), &ends);
        let mut seen = rustc_hash::FxHashSet::default();
        seen.insert(set[position[&gauge]]);
        let mut gauges = vec![gauge];
        for (k, v) in self.vertices.iter().enumerate() {
            if seen.insert(set[k]) {
                gauges.push(v.id);
            }
        }
        Ok(gauges)
    }

    /// The ids of the vertices linked by edges to the gauge (the world
    /// origin): those in the world frame. Empty for a graph without vertices.
    pub fn joined(&self) -> rustc_hash::FxHashSet<usize> {
        let Some(gauge) = self.gauge() else {
            return Default::default();
        };
        match self.component(gauge) {
            Ok(c) => self
                .vertices
                .iter()
                .enumerate()
                .filter(|(k, _)| *k == c.root || c.unknown[*k].is_some())
                .map(|(_, v)| v.id)
                .collect(),
            Err(_) => Default::default(),
        }
    }

    /// Each vertex's position in `vertices` by id, and each edge's ends as
    /// positions; an error for an edge that names a vertex the graph does
    /// not have.
    fn positions(&self) -> Result<Positions, StructureError> {
        let position: FxHashMap<usize, usize> = self
            .vertices
            .iter()
            .enumerate()
            .map(|(k, v)| (v.id, k))
            .collect();
        let ends = self
            .edges
            .iter()
            .map(|e| match (position.get(&e.from), position.get(&e.to)) {
                (Some(&a), Some(&b)) => Ok((a, b)),
                _ => Err(StructureError::DanglingEdge {
                    from: e.from,
                    to: e.to,
                }),
            })
            .collect::<Result<_, _>>()?;
        Ok((position, ends))
    }

    /// The vertices linked to vertex `fixed` by edges, numbered as unknowns.
    pub fn component(&self, fixed: usize) -> Result<Component, StructureError> {
        let (position, ends) = self.positions()?;
        let root = *position
            .get(&fixed)
            .ok_or(StructureError::NoSuchVertex(fixed))?;
        let set = sets(self.vertices.len(), &ends);
        let mut unknown = vec![None; self.vertices.len()];
        let mut unknowns = 0;
        for (k, slot) in unknown.iter_mut().enumerate() {
            if k != root && set[k] == set[root] {
                *slot = Some(unknowns);
                unknowns += 1;
            }
        }
        let active = (0..self.edges.len())
            .filter(|&k| set[ends[k].0] == set[root])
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

/// Each vertex's position in `vertices` by id, and each edge's ends as positions.
type Positions = (FxHashMap<usize, usize>, Vec<(usize, usize)>);

/// The connected set of each of `n` vertices linked by `ends` (union–find),
/// as one representative vertex per set.
fn sets(n: usize, ends: &[(usize, usize)]) -> Vec<usize> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for &(a, b) in ends {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        if ra != rb {
            parent[ra] = rb;
        }
    }
    (0..n).map(|k| find(&mut parent, k)).collect()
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se3::pose_from_params;
    use nalgebra::UnitQuaternion;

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
