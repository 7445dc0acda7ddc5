//! The paper's global adjustment (§2.3, eqs. 30–35; `adjust.method =
//! "translation-lum"`): a variation of Lu & Milios (1997) that adjusts only
//! the stations' positions. Each edge `i → j` observes the difference of two
//! stations' positions, `L̄_ij = X_j − X_i` (eq. 31), from its registered
//! translation carried into the world frame by station i's rotation, which is
//! kept from the registration (the odometry). With A the incidence matrix of
//! the edges (1, −1, 0; eq. 33) and C the block-diagonal covariance of L̄,
//! the positions minimising eq. 34 are `X = (AᵀC⁻¹A)⁻¹ AᵀC⁻¹ L̄` (eq. 35),
//! solved here on the sparse normal equations (`AᵀC⁻¹A` has a 3 × 3 block
//! per station and per linked pair).
//!
//! What the paper leaves open, and what we chose:
//! - **C.** The paper takes "the MVC of the translation parameters of the
//!   registration". The edge's covariance in its own frame is the marginal
//!   translation block of the registration covariance (the translation block
//!   of the inverse information, not the inverse of the information's
//!   block); rotated into the world frame with station i's rotation.
//! - **The datum.** The first station (the world origin) is held fixed.
//! - **Gross errors.** The paper closes circuits it chose by hand. Loop edges
//!   found automatically can be wrong, so, as in the coarse step's WLS, the
//!   adjustment is followed by data snooping (Baarda): for every loop edge
//!   the test statistic `T = vᵀ Q_vv⁻¹ v` (χ² with 3 degrees of freedom under
//!   the a-priori variance factor), `Q_vv = C − A Q_xx Aᵀ` its residual's
//!   cofactor; the loop edge with the largest T goes while T exceeds
//!   `snooping_chi2`, and the rest is adjusted again. T costs three solves
//!   per edge, so it is computed for the eight edges ranked highest by its
//!   lower bound `vᵀC⁻¹v` (`Q_vv ≤ C`); the others report the bound. Odometry edges are not
//!   tested: they span the stations, and without them nothing is determined.

use nalgebra::{Matrix3, SVector, Vector3};
use serde::{Deserialize, Serialize};

use super::graph::{PoseGraph, StructureError};
use super::sparse::{BlockSystem, SolveError};

/// Settings of the paper's adjustment (`[adjust.lum]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LumConfig {
    /// Test loop edges for gross errors after the adjustment.
    pub snooping: bool,
    /// A loop edge whose statistic `T` (χ², 3 dof) exceeds this is removed.
    pub snooping_chi2: f64,
}

impl Default for LumConfig {
    fn default() -> Self {
        Self {
            snooping: true,
            snooping_chi2: 100.0,
        }
    }
}

impl LumConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.snooping_chi2 > 0.0 && self.snooping_chi2.is_finite()) {
            return Err(format!(
                "adjust.lum.snooping_chi2 = {} must be positive",
                self.snooping_chi2
            ));
        }
        Ok(())
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LumError {
    #[error(transparent)]
    Structure(#[from] StructureError),
    #[error(transparent)]
    Solve(#[from] SolveError),
    #[error("edge {from} → {to} has an information matrix that cannot be inverted")]
    BadInformation { from: usize, to: usize },
}

/// What the adjustment did.
#[derive(Debug, Clone, Serialize)]
pub struct LumResult {
    /// Stations adjusted (those linked to the fixed one).
    pub adjusted_vertices: usize,
    /// Per edge, in the graph's order: the statistic T of loop edges at the
    /// final adjustment (or when they were removed); `None` for others.
    pub loop_statistic: Vec<Option<f64>>,
    /// Loop edges removed by data snooping, by index into the graph's edges.
    pub rejected: Vec<usize>,
    /// `Σ vᵀC⁻¹v` of the final adjustment, and its redundancy `3(m − n)`.
    pub weighted_sum_of_squares: f64,
    pub redundancy: usize,
}

/// One observation of eq. 31, in the world frame.
struct Observation {
    /// Vertex positions of the ends.
    from: usize,
    to: usize,
    difference: Vector3<f64>,
    covariance: Matrix3<f64>,
    weight: Matrix3<f64>,
}

/// Adjusts the positions of the stations linked to vertex `fixed` in place
/// (rotations are left as they are), by eq. 35 with data snooping on loop edges.
pub fn adjust_translations(
    graph: &mut PoseGraph,
    fixed: usize,
    config: &LumConfig,
) -> Result<LumResult, LumError> {
    let component = graph.component(fixed)?;
    let mut observations = Vec::with_capacity(component.active.len());
    for &k in &component.active {
        let e = &graph.edges[k];
        let (a, b) = component.ends[k];
        let ri = graph.vertices[a].world_from_camera.rotation;
        let covariance_e = e
            .information
            .try_inverse()
            .ok_or(LumError::BadInformation {
                from: e.from,
                to: e.to,
            })?;
        // e_t = R_zᵀ(R_iᵀ(t_j − t_i) − t_z): world noise = R_i R_z e_t.
        let rot = (ri * e.from_from_to.rotation)
            .to_rotation_matrix()
            .into_inner();
        let covariance = rot * covariance_e.fixed_view::<3, 3>(0, 0) * rot.transpose();
        let covariance = (covariance + covariance.transpose()) * 0.5;
        let weight = covariance.try_inverse().ok_or(LumError::BadInformation {
            from: e.from,
            to: e.to,
        })?;
        observations.push(Observation {
            from: a,
            to: b,
            difference: ri * e.from_from_to.translation.vector,
            covariance,
            weight,
        });
    }
    let unknown = &component.unknown;
    let known: Vec<Vector3<f64>> = graph
        .vertices
        .iter()
        .map(|v| v.world_from_camera.translation.vector)
        .collect();
    let mut used: Vec<bool> = vec![true; observations.len()];
    let mut result = LumResult {
        adjusted_vertices: component.unknowns,
        loop_statistic: vec![None; graph.edges.len()],
        rejected: Vec::new(),
        weighted_sum_of_squares: 0.0,
        redundancy: 0,
    };
    let n = component.unknowns;
    // The pattern of every edge, once: a removed edge leaves its (zero)
    // blocks, so the ordering and the symbolic factorisation are reused.
    let links = observations
        .iter()
        .filter_map(|o| Some((unknown[o.from]?, unknown[o.to]?)));
    let mut system = BlockSystem::<3>::new(n, links)?;
    let loop_observations: Vec<usize> = (0..observations.len())
        .filter(|&o| graph.edges[component.active[o]].kind.is_loop())
        .collect();
    loop {
        system.clear();
        for (o, _) in observations.iter().zip(&used).filter(|(_, u)| **u) {
            let w = o.weight;
            match (unknown[o.from], unknown[o.to]) {
                (Some(i), Some(j)) => {
                    system.add_diagonal(i, &w);
                    system.add_diagonal(j, &w);
                    system.add_off_diagonal(i, j, &(-w));
                    system.add_rhs(j, &(w * o.difference));
                    system.add_rhs(i, &(-(w * o.difference)));
                }
                (None, Some(j)) => {
                    system.add_diagonal(j, &w);
                    system.add_rhs(j, &(w * (o.difference + known[o.from])));
                }
                (Some(i), None) => {
                    system.add_diagonal(i, &w);
                    system.add_rhs(i, &(w * (known[o.to] - o.difference)));
                }
                (None, None) => {}
            }
        }
        let factor = system.factor(0.0, 0.0)?;
        let x = if n > 0 {
            factor.solve(&system.rhs_blocks())?
        } else {
            Vec::new()
        };
        let position = |k: usize| match unknown[k] {
            Some(u) => x[u],
            None => known[k],
        };
        let residual = |o: &Observation| position(o.to) - position(o.from) - o.difference;
        result.weighted_sum_of_squares = observations
            .iter()
            .zip(&used)
            .filter(|(_, u)| **u)
            .map(|(o, _)| {
                let v = residual(o);
                (v.transpose() * o.weight * v)[(0, 0)]
            })
            .sum();
        let m = used.iter().filter(|u| **u).count();
        result.redundancy = 3 * m.saturating_sub(n);
        // T = vᵀ Q_vv⁻¹ v is at least vᵀ C⁻¹ v (Q_vv ≤ C): rank the loop
        // edges by that bound, and compute T itself (three solves each) for
        // the `EXACT` highest. The largest T among them is the one tested.
        const EXACT: usize = 8;
        let mut ranked: Vec<(usize, f64)> = loop_observations
            .iter()
            .filter(|&&o| used[o])
            .map(|&o| {
                let v = residual(&observations[o]);
                (o, (v.transpose() * observations[o].weight * v)[(0, 0)])
            })
            .collect();
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        let mut worst: Option<(usize, f64)> = None;
        for (rank, &(o_index, bound)) in ranked.iter().enumerate() {
            let edge = component.active[o_index];
            if rank >= EXACT || !config.snooping {
                result.loop_statistic[edge] = Some(bound);
                continue;
            }
            let o = &observations[o_index];
            let v = residual(o);
            // A Q_xx Aᵀ = Q_jj + Q_ii − Q_ij − Q_ji, from N Y = Aᵀ.
            let a_q_at = if n > 0 {
                let columns: Vec<Vec<SVector<f64, 3>>> = (0..3)
                    .map(|c| {
                        let mut col = vec![SVector::<f64, 3>::zeros(); n];
                        if let Some(j) = unknown[o.to] {
                            col[j][c] = 1.0;
                        }
                        if let Some(i) = unknown[o.from] {
                            col[i][c] -= 1.0;
                        }
                        col
                    })
                    .collect();
                let y = factor.solve_columns(&columns)?;
                Matrix3::from_fn(|r, c| {
                    let at = |k: Option<usize>| k.map_or(0.0, |k| y[c][k][r]);
                    at(unknown[o.to]) - at(unknown[o.from])
                })
            } else {
                Matrix3::zeros()
            };
            let q_vv = o.covariance - a_q_at;
            let t = (q_vv + q_vv.transpose())
                .scale(0.5)
                .try_inverse()
                .map(|q| (v.transpose() * q * v)[(0, 0)])
                .filter(|t| t.is_finite() && *t >= 0.0)
                .unwrap_or(bound);
            result.loop_statistic[edge] = Some(t);
            if worst.is_none_or(|(_, w)| t > w) {
                worst = Some((o_index, t));
            }
        }
        match worst {
            Some((o_index, t)) if config.snooping && t > config.snooping_chi2 => {
                used[o_index] = false;
                result.rejected.push(component.active[o_index]);
                // Removing a loop edge must leave the stations determined.
                let mut trial = graph.clone();
                let dropped: std::collections::HashSet<usize> =
                    result.rejected.iter().copied().collect();
                let mut k = 0;
                trial.edges.retain(|_| {
                    k += 1;
                    !dropped.contains(&(k - 1))
                });
                if trial.component(fixed)?.unknowns != n {
                    used[o_index] = true;
                    result.rejected.pop();
                    apply(graph, unknown, &x);
                    return Ok(result);
                }
            }
            _ => {
                apply(graph, unknown, &x);
                return Ok(result);
            }
        }
    }
}

fn apply(graph: &mut PoseGraph, unknown: &[Option<usize>], x: &[SVector<f64, 3>]) {
    for (v, u) in graph.vertices.iter_mut().zip(unknown) {
        if let Some(u) = u {
            v.world_from_camera.translation.vector = x[*u];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adjust::graph::{Edge, EdgeKind};
    use crate::geometry::se3::pose_from_params;
    use crate::geometry::Pose;
    use nalgebra::Matrix6;

    /// A square circuit of 4 stations, odometry with a 4 cm error on one leg,
    /// and the closure from the last station to the first.
    fn square(closure: Option<Pose>) -> PoseGraph {
        let truth = [
            pose_from_params(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
            pose_from_params(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]),
            pose_from_params(&[0.0, 0.0, 0.0, 1.0, 1.0, 0.0]),
            pose_from_params(&[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]),
        ];
        let info = Matrix6::identity() * 1e4; // σ = 1 cm, 0.57°
        let mut edges: Vec<Edge> = (0..3)
            .map(|k| Edge {
                from: k,
                to: k + 1,
                from_from_to: truth[k].inverse() * truth[k + 1],
                information: info,
                kind: EdgeKind::Odometry,
            })
            .collect();
        edges[1].from_from_to.translation.vector.y += 0.04;
        edges.push(Edge {
            from: 3,
            to: 0,
            from_from_to: closure.unwrap_or(truth[3].inverse() * truth[0]),
            information: info,
            kind: EdgeKind::Loop,
        });
        PoseGraph::chained(Pose::identity(), edges, |k| k as f64)
    }

    #[test]
    fn eq_35_spreads_the_misclosure_evenly_over_equal_edges() {
        let mut g = square(None);
        let r = adjust_translations(&mut g, 0, &LumConfig::default()).unwrap();
        // Misclosure 4 cm in y over 4 equal edges: each takes 1 cm back.
        let p = |k: usize| g.vertices[k].world_from_camera.translation.vector;
        assert!((p(1).y - -0.01).abs() < 1e-9, "{}", p(1));
        assert!((p(2).y - (1.0 + 0.04 - 0.02)).abs() < 1e-9, "{}", p(2));
        assert!((p(3).y - (1.0 + 0.04 - 0.03)).abs() < 1e-9, "{}", p(3));
        assert!(r.rejected.is_empty());
        assert_eq!(r.redundancy, 3);
        // v = −1 cm on each of 4 edges at σ 1 cm: Σ vᵀC⁻¹v = 4; T of the loop
        // edge = misclosure²/(4σ²) = 4.
        assert!((r.weighted_sum_of_squares - 4.0).abs() < 1e-6);
        assert!((r.loop_statistic[3].unwrap() - 4.0).abs() < 1e-6);
    }

    #[test]
    fn a_gross_loop_edge_is_snooped_out() {
        let wrong = Pose::translation(0.5, -1.5, 0.0);
        let mut g = square(Some(wrong));
        let odometry: Vec<Vector3<f64>> = g
            .vertices
            .iter()
            .map(|v| v.world_from_camera.translation.vector)
            .collect();
        let r = adjust_translations(&mut g, 0, &LumConfig::default()).unwrap();
        assert_eq!(r.rejected, vec![3]);
        // Without the closure the odometry stands.
        for (v, o) in g.vertices.iter().zip(&odometry) {
            assert!((v.world_from_camera.translation.vector - o).norm() < 1e-9);
        }
    }
}
