//! The pairs the user names (`--close A:B`, as in the paper's
//! experiments): each registered by [`register_pair`] from the odometry's
//! relative pose, an error when it does not register, since the user asked
//! for exactly this closure.

use std::collections::BTreeMap;

use tracing::warn;

use super::graph::{self, Edge, EdgeKind};
use super::loop_closure::LoopCandidate;
use super::Station;
use super::{PostSessionError, PostSessionInput};
use crate::registration::{register_pair, PairOptions, Preparer, StageTimings};

/// Every pair of `input.closures` closed: its candidate (for the report)
/// and its edge.
pub fn close_named(
    input: &PostSessionInput<'_>,
    stations: &BTreeMap<usize, Station>,
    times: &[f64],
) -> Result<(Vec<LoopCandidate>, Vec<Edge>), PostSessionError> {
    let mut closures = Vec::new();
    let mut edges = Vec::new();
    for &(a, b) in input.closures {
        let (c, e) = close(input, stations, times, a, b)?;
        closures.push(c);
        edges.push(e);
    }
    Ok((closures, edges))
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
