//! Where the pose-graph optimisation starts: the chordal initialisation of
//! Martinec & Pajdla (CVPR 2007), as evaluated by Carlone, Tron, Daniilidis &
//! Dellaert ("Initialization techniques for 3D SLAM", ICRA 2015) and used by
//! GTSAM's `InitializePose3`.
//!
//! Chained odometry is a poor start for Levenberg–Marquardt when it has
//! drifted in rotation: the error of a loop edge is then far from linear in
//! the stations, and each step only goes part of the way (on a 10,000-station
//! walk, ten iterations to settle from the odometry). Both steps here are
//! linear least squares on the graph's own sparsity pattern:
//!
//! 1. **Rotations**, relaxed to any 3×3 matrices: every edge asks
//!    `R_j = R_i R_z`, i.e. for each row `r` of the matrices
//!    `x_j = R_zᵀ x_i` with `x = (row r)ᵀ`, weighted by the edge's rotation
//!    information (the mean of its diagonal: the relaxation has one scalar
//!    per edge). The three rows share one normal matrix (one factorisation,
//!    three right-hand sides); each station's matrix is then projected onto
//!    SO(3) (`U Vᵀ` of its SVD, Hartley & Zisserman's nearest rotation).
//! 2. **Translations** with those rotations held: `e_t` of
//!    [`super::graph::edge_error`] is linear in the translations, so one
//!    solve with each edge's translation information gives their optimum.
//!
//! Every edge counts fully here, loop edges included: this is the start of
//! the optimisation's first stage, which is plain least squares too (its
//! graduated non-convexity starts with Φ above every loop edge's χ²); the
//! robust kernel judges the loop edges from there.

use nalgebra::{Matrix3, Rotation3, SVector, UnitQuaternion, Vector3};

use super::graph::{Component, PoseGraph};
use super::sparse::{BlockSystem, SolveError};
use crate::geometry::Pose;

/// Places the unknown stations of `component` (`poses` in the graph's vertex
/// order; the fixed station and those outside the component stay as they are).
pub fn chordal(
    graph: &PoseGraph,
    component: &Component,
    poses: &mut [Pose],
) -> Result<(), SolveError> {
    let Component {
        ends,
        unknown,
        unknowns: n,
        active,
        ..
    } = component;
    if *n == 0 {
        return Ok(());
    }
    let links = active.iter().filter_map(|&k| {
        let (a, b) = ends[k];
        Some((unknown[a]?, unknown[b]?))
    });
    let mut system = BlockSystem::<3>::new(*n, links)?;
    let rotation = |p: &Pose| p.rotation.to_rotation_matrix().into_inner();

    // 1. Rotations: three right-hand sides, one per row of the matrices.
    let mut rhs = vec![vec![SVector::<f64, 3>::zeros(); *n]; 3];
    for &k in active {
        let e = &graph.edges[k];
        let (a, b) = ends[k];
        let w = e.information.fixed_view::<3, 3>(3, 3).trace() / 3.0;
        let rz = rotation(&e.from_from_to);
        let identity = Matrix3::identity() * w;
        match (unknown[a], unknown[b]) {
            (Some(ua), Some(ub)) => {
                system.add_diagonal(ua, &identity);
                system.add_diagonal(ub, &identity);
                system.add_off_diagonal(ua, ub, &(-rz * w));
            }
            // `min w‖x_b − R_zᵀ x_a‖²` over the unknown end, the other known.
            (Some(ua), None) => {
                system.add_diagonal(ua, &identity);
                let rb = rotation(&poses[b]);
                for (r, column) in rhs.iter_mut().enumerate() {
                    column[ua] += rz * rb.row(r).transpose() * w;
                }
            }
            (None, Some(ub)) => {
                system.add_diagonal(ub, &identity);
                let ra = rotation(&poses[a]);
                for (r, column) in rhs.iter_mut().enumerate() {
                    column[ub] += rz.transpose() * ra.row(r).transpose() * w;
                }
            }
            (None, None) => {}
        }
    }
    let rows = system.factor(0.0, 0.0)?.solve_columns(&rhs)?;
    let mut rotations = vec![None; poses.len()];
    for (v, u) in unknown.iter().enumerate() {
        if let Some(u) = *u {
            let m = Matrix3::from_rows(&[
                rows[0][u].transpose(),
                rows[1][u].transpose(),
                rows[2][u].transpose(),
            ]);
            rotations[v] = Some(nearest_rotation(&m).ok_or(SolveError::NotPositiveDefinite)?);
        }
    }
    for (pose, r) in poses.iter_mut().zip(&rotations) {
        if let Some(r) = r {
            pose.rotation = UnitQuaternion::from_rotation_matrix(r);
        }
    }

    // 2. Translations, rotations held: e_t = A (t_j − t_i) − R_zᵀ t_z with
    //    A = R_zᵀ R_iᵀ; one Gauss–Newton step is the exact optimum.
    system.clear();
    for &k in active {
        let e = &graph.edges[k];
        let (a, b) = ends[k];
        let info = e.information.fixed_view::<3, 3>(0, 0).into_owned();
        let rz_t = rotation(&e.from_from_to).transpose();
        let big_a = rz_t * rotation(&poses[a]).transpose();
        let residual = big_a * (poses[b].translation.vector - poses[a].translation.vector)
            - rz_t * e.from_from_to.translation.vector;
        let h = big_a.transpose() * info * big_a;
        let g = big_a.transpose() * info * residual;
        if let Some(ua) = unknown[a] {
            system.add_diagonal(ua, &h);
            system.add_rhs(ua, &g);
        }
        if let Some(ub) = unknown[b] {
            system.add_diagonal(ub, &h);
            system.add_rhs(ub, &(-g));
        }
        if let (Some(ua), Some(ub)) = (unknown[a], unknown[b]) {
            system.add_off_diagonal(ua, ub, &(-h));
        }
    }
    let delta = system.solve()?;
    for (pose, u) in poses.iter_mut().zip(unknown) {
        if let Some(u) = *u {
            pose.translation.vector += Vector3::new(delta[u][0], delta[u][1], delta[u][2]);
        }
    }
    Ok(())
}

/// The rotation nearest to `m` in the Frobenius norm, `U diag(1, 1, det(UVᵀ)) Vᵀ`;
/// `None` when `m` is not finite.
fn nearest_rotation(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = m.svd(true, true);
    let (mut u, v_t) = (svd.u?, svd.v_t?);
    if (u * v_t).determinant() < 0.0 {
        u.column_mut(2).neg_mut();
    }
    Some(Rotation3::from_matrix_unchecked(u * v_t))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adjust::graph::{Edge, EdgeKind};
    use crate::geometry::se3::pose_from_params;
    use nalgebra::Matrix6;

    fn information() -> Matrix6<f64> {
        Matrix6::from_diagonal(&nalgebra::Vector6::new(1e4, 1e4, 1e4, 1e3, 1e3, 1e3))
    }

    /// Exact edges from `truth`: the initialisation must give `truth` back
    /// from any start, however far the start has drifted.
    #[test]
    fn exact_edges_give_the_true_stations_from_a_drifted_start() {
        let truth: Vec<Pose> = (0..40)
            .map(|k| {
                let a = std::f64::consts::TAU * f64::from(k) / 40.0;
                pose_from_params(&[0.3 * a.sin(), 0.1, a, 3.0 * a.cos(), 3.0 * a.sin(), 0.2 * a])
            })
            .collect();
        let mut edges: Vec<Edge> = (1..truth.len())
            .map(|k| Edge {
                from: k - 1,
                to: k,
                from_from_to: truth[k - 1].inverse() * truth[k],
                information: information(),
                kind: EdgeKind::Odometry,
            })
            .collect();
        edges.push(Edge {
            from: 39,
            to: 0,
            from_from_to: truth[39].inverse() * truth[0],
            information: information(),
            kind: EdgeKind::Loop,
        });
        // Start: each station turned by up to 40° and moved by metres.
        let mut graph = PoseGraph::chained(truth[0], edges, |k| k as f64);
        for (k, v) in graph.vertices.iter_mut().enumerate().skip(1) {
            let s = k as f64 / 40.0;
            v.world_from_camera *= pose_from_params(&[0.7 * s, -0.4 * s, 0.5, 2.0, -1.0, s]);
        }
        let component = graph.component(0).unwrap();
        let mut poses: Vec<Pose> = graph.vertices.iter().map(|v| v.world_from_camera).collect();
        chordal(&graph, &component, &mut poses).unwrap();
        for (p, t) in poses.iter().zip(&truth) {
            assert!((p.translation.vector - t.translation.vector).norm() < 1e-9);
            assert!(p.rotation.angle_to(&t.rotation) < 1e-9);
        }
    }

    #[test]
    fn the_nearest_rotation_keeps_a_proper_rotation() {
        let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let noisy = r.matrix() * 1.7 + Matrix3::from_element(1e-3);
        let n = nearest_rotation(&noisy).unwrap();
        assert!(n.angle_to(&r) < 1e-3);
        assert!((n.matrix().determinant() - 1.0).abs() < 1e-12);
        // A reflection comes back as the nearest proper rotation.
        let mirrored = r.matrix() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!((nearest_rotation(&mirrored).unwrap().matrix().determinant() - 1.0).abs() < 1e-12);
        assert!(nearest_rotation(&Matrix3::from_element(f64::NAN)).is_none());
    }
}
