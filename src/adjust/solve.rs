//! The global adjustment (§2.3) of the stations over the odometry, loop
//! and named-closure edges, by `adjust.method`: the 6-DoF pose graph
//! ([`super::optimize`]), the paper's adjustment of the translations
//! ([`super::lum`], eq. 35), or none. Each loop edge's fate (its χ², kernel
//! weight, kept or not) is written back to the candidate it came from.

use super::graph::{Edge, PoseGraph, Vertex};
use super::loop_closure::LoopCandidate;
use super::Station;
use super::{lum, optimize, AdjustConfig, AdjustMethod, AdjustmentReport, PostSessionError};

/// The loop edges found and the pairs named, with the candidates their
/// fates go to.
pub struct Loops<'a> {
    pub edges: &'a [Edge],
    /// `edge_candidate[k]` is the candidate of `edges[k]`.
    pub edge_candidate: &'a [usize],
    pub candidates: &'a mut [LoopCandidate],
    pub closure_edges: &'a [Edge],
    pub closures: &'a mut [LoopCandidate],
}

/// The adjusted graph and what the adjustment did.
pub struct Solved {
    pub graph: PoseGraph,
    /// The method run: `none` when there is no station to fix.
    pub method: AdjustMethod,
    pub adjustment: AdjustmentReport,
    pub odometry_edges: usize,
    pub loop_edges_kept: usize,
    /// Each edge's final robust-kernel weight in the pose graph (`None`:
    /// no kernel, or not adjusted by it).
    pub edge_scale: Vec<Option<f64>>,
}

/// Adjusts `stations` over the odometry `edges` and `loops`, the station
/// `fixed` held (the gauge: the first when `None`). A component of the
/// graph that nothing links to the gauge is adjusted in its own frame, held
/// at its earliest station.
pub fn adjust(
    config: &AdjustConfig,
    (stations, fixed): (&[Station], Option<usize>),
    edges: Vec<Edge>,
    loops: Loops<'_>,
) -> Result<Solved, PostSessionError> {
    let odometry_edges = edges.len();
    let mut graph = PoseGraph {
        vertices: stations
            .iter()
            .map(|s| Vertex {
                id: s.frame,
                timestamp: s.timestamp,
                world_from_camera: s.world_from_camera,
            })
            .collect(),
        edges,
        fixed,
    };
    let first_loop = graph.edges.len();
    graph.edges.extend(loops.edges.iter().copied());
    let first_closure = graph.edges.len();
    graph.edges.extend(loops.closure_edges.iter().copied());
    let fixed = graph.gauge();
    let Loops {
        edge_candidate,
        candidates,
        closures,
        ..
    } = loops;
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
    // Every component at its own gauge: the world origin's, then each
    // stretch or session nothing joins to it, in its own frame.
    let gauges = graph
        .component_gauges()
        .map_err(optimize::OptimizeError::from)?;
    let mut adjustment = AdjustmentReport::None;
    let mut loop_edges_kept = 0;
    let mut edge_scale = vec![None; graph.edges.len()];
    match config.method {
        AdjustMethod::PoseGraph if !gauges.is_empty() => {
            let (mut iterations, mut converged, mut initial_cost, mut final_cost) =
                (0, true, 0.0, 0.0);
            for &gauge in &gauges {
                let r = optimize::optimize(&mut graph, gauge, &config.pose_graph)?;
                for (to, from) in edge_scale.iter_mut().zip(&r.edge_scale) {
                    if from.is_some() {
                        *to = *from;
                    }
                }
                for k in first_loop..graph.edges.len() {
                    if r.edge_scale[k].is_none() {
                        continue;
                    }
                    let kept =
                        r.edge_scale[k].is_some_and(|s| s >= config.pose_graph.reject_below_scale);
                    loop_edges_kept += usize::from(kept);
                    fate(k, r.edge_chi2[k], r.edge_scale[k], kept);
                }
                iterations = iterations.max(r.iterations);
                converged &= r.converged;
                initial_cost += r.initial_cost;
                final_cost += r.final_cost;
            }
            adjustment = AdjustmentReport::PoseGraph {
                iterations,
                converged,
                initial_cost,
                final_cost,
            };
        }
        AdjustMethod::TranslationLum if !gauges.is_empty() => {
            let (mut rejected_loops, mut weighted_sum_of_squares, mut redundancy) = (0, 0.0, 0);
            for &gauge in &gauges {
                let r = lum::adjust_translations(&mut graph, gauge, &config.lum)?;
                for k in first_loop..graph.edges.len() {
                    if r.loop_statistic[k].is_none() && !r.rejected.contains(&k) {
                        continue;
                    }
                    let kept = r.loop_statistic[k].is_some() && !r.rejected.contains(&k);
                    loop_edges_kept += usize::from(kept);
                    fate(k, r.loop_statistic[k], None, kept);
                }
                rejected_loops += r.rejected.len();
                weighted_sum_of_squares += r.weighted_sum_of_squares;
                redundancy += r.redundancy;
            }
            adjustment = AdjustmentReport::TranslationLum {
                rejected_loops,
                weighted_sum_of_squares,
                redundancy,
            };
        }
        _ => {}
    }
    Ok(Solved {
        graph,
        method: if fixed.is_some() {
            config.method
        } else {
            AdjustMethod::None
        },
        adjustment,
        odometry_edges,
        loop_edges_kept,
        edge_scale,
    })
}

impl Solved {
    /// What trajectory.tum is, for its header and the report.
    pub fn note(&self) -> String {
        let loops = self.graph.edges.len() - self.odometry_edges;
        match self.method {
            AdjustMethod::None => {
                "trajectory.tum equals odometry.tum: no global adjustment (adjust.method = \"none\")".to_owned()
            }
            AdjustMethod::TranslationLum => format!(
                "trajectory.tum: the paper's adjustment of the translations (eq. 35) over {} odometry and {loops} loop edges; rotations from the odometry",
                self.odometry_edges,
            ),
            AdjustMethod::PoseGraph => format!(
                "trajectory.tum: 6-DoF pose graph over {} odometry and {loops} loop edges ({} kept by the robust kernel)",
                self.odometry_edges,
                self.loop_edges_kept
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adjust::optimize::tests::{position_rmse, ring};

    /// Two rings no edge links (a merged session that shares no place): the
    /// first is held at its first station, the second at its own, and each
    /// is adjusted as it would be alone, by its own loop.
    #[test]
    fn a_component_nothing_joins_is_adjusted_in_its_own_frame() {
        let (first, truth) = ring(60, 3);
        let (second, _) = ring(60, 4);
        let offset = 1000;
        let stations: Vec<Station> = first
            .vertices
            .iter()
            .chain(&second.vertices)
            .enumerate()
            .map(|(k, v)| Station {
                frame: if k < 60 { v.id } else { v.id + offset },
                timestamp: k as f64,
                world_from_camera: v.world_from_camera,
            })
            .collect();
        let edges: Vec<Edge> = first
            .edges
            .iter()
            .copied()
            .chain(second.edges.iter().map(|e| Edge {
                from: e.from + offset,
                to: e.to + offset,
                ..*e
            }))
            .collect();
        let solved = adjust(
            &AdjustConfig::default(),
            (&stations, None),
            edges,
            Loops {
                edges: &[],
                edge_candidate: &[],
                candidates: &mut [],
                closure_edges: &[],
                closures: &mut [],
            },
        )
        .unwrap();
        assert_eq!(solved.graph.component_gauges().unwrap(), vec![0, offset]);
        for (k, alone) in [first.clone(), second].into_iter().enumerate() {
            let mut alone = alone;
            optimize::optimize(&mut alone, 0, &AdjustConfig::default().pose_graph).unwrap();
            let together = &solved.graph.vertices[60 * k..60 * (k + 1)];
            for (a, b) in alone.vertices.iter().zip(together) {
                let d = a.world_from_camera.inverse() * b.world_from_camera;
                assert!(d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9);
            }
        }
        // And the adjustment is one: the first ring nearer the truth.
        let first_adjusted = PoseGraph {
            vertices: solved.graph.vertices[..60].to_vec(),
            ..PoseGraph::default()
        };
        assert!(position_rmse(&first_adjusted, &truth) < position_rmse(&first, &truth));
        assert!(matches!(
            solved.adjustment,
            AdjustmentReport::PoseGraph {
                converged: true,
                ..
            }
        ));
    }
}
