//! The weighting comparison (the paper's Figs. 11–13): each weighting's
//! keypoint RMSE, inliers, and its distance and angle from the unweighted
//! solution.

use super::*;

const WEIGHTINGS: [(Weighting, &str); 3] = [
    (Weighting::None, "unweighted"),
    (Weighting::Z, "Z (eq. 21)"),
    (Weighting::Xyz, "XYZ (eqs. 27–28)"),
];

fn weight_colour(k: usize) -> &'static str {
    [PALETTE[7], PALETTE[0], PALETTE[5]][k]
}

/// A per-pair chart of the weighting comparison: `value` of each mode.
fn weighting_chart(
    data: &SessionData,
    id: &'static str,
    title: &str,
    y_label: &str,
    modes: &[usize],
    value: impl Fn(&ModeResult) -> f64,
    unit: &str,
) -> Option<(Chart, usize)> {
    let w = data.report.weighting_comparison.as_ref()?;
    if w.rows.is_empty() {
        return None;
    }
    let values: Vec<f64> = w
        .rows
        .iter()
        .flat_map(|r| r.modes.iter())
        .filter(|m| modes.iter().any(|&k| WEIGHTINGS[k].0 == m.weights))
        .map(&value)
        .collect();
    let (_, hi) = range(values.iter().copied(), 0.08);
    let frames = &data.report.frames;
    let mut chart = Chart::new(per_frame_spec(
        id,
        title,
        y_label,
        frames,
        (0.0, hi.max(1e-9)),
    ));
    for &k in modes {
        let (weighting, label) = WEIGHTINGS[k];
        let name = weighting.name();
        let pts: Vec<(usize, f64, String)> = w
            .rows
            .iter()
            .filter_map(|r| {
                let m = r.modes.iter().find(|m| m.weights == weighting)?;
                let v = value(m);
                Some((
                    r.index,
                    v,
                    format!("pair {}: {label} {v:.3} {unit}", r.index),
                ))
            })
            .collect();
        series(
            &mut chart,
            &pts,
            weight_colour(k),
            &format!("weights-{name}"),
            label,
        );
    }
    Some((chart, w.rows.len()))
}

/// RMSE of the keypoint discrepancies per pair under each weighting (Fig. 11).
pub fn weighting_rmse(data: &SessionData) -> Option<Figure> {
    let (chart, pairs) = weighting_chart(
        data,
        "fig-weighting-rmse",
        "Fig. 11: RMSE per pair under each weighting",
        "RMSE (mm)",
        &[0, 1, 2],
        |m| m.rmse_m * 1e3,
        "mm",
    )?;
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-weighting-rmse",
        svg,
        width,
        caption: format!(
            "Unweighted RMS of the keypoint discrepancies of each of the {pairs} pairs under the pose each weighting solves for (the paper's Fig. 11)."
        ),
    })
}

/// RANSAC inliers per pair of the comparison (Fig. 12).
pub fn weighting_inliers(data: &SessionData) -> Option<Figure> {
    let w = data.report.weighting_comparison.as_ref()?;
    if w.rows.is_empty() {
        return None;
    }
    let top = w
        .rows
        .iter()
        .map(|r| r.ransac_inliers.max(r.correspondences) as f64)
        .fold(10.0, f64::max);
    let mut chart = Chart::new(per_frame_spec(
        "fig-weighting-inliers",
        "Fig. 12: inliers per pair",
        "pairs (count)",
        &data.report.frames,
        (0.0, top * 1.08),
    ));
    let inl: Vec<(usize, f64, String)> = w
        .rows
        .iter()
        .map(|r| {
            (
                r.index,
                r.ransac_inliers as f64,
                format!("pair {}: {} RANSAC inliers", r.index, r.ransac_inliers),
            )
        })
        .collect();
    let corr: Vec<(usize, f64, String)> = w
        .rows
        .iter()
        .map(|r| {
            (
                r.index,
                r.correspondences as f64,
                format!("pair {}: {} with depth", r.index, r.correspondences),
            )
        })
        .collect();
    series(
        &mut chart,
        &inl,
        PALETTE[0],
        "pair-inliers",
        "RANSAC inliers",
    );
    series(
        &mut chart,
        &corr,
        PALETTE[2],
        "pair-correspondences",
        "with depth in both",
    );
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-weighting-inliers",
        svg,
        width,
        caption: format!(
            "RANSAC inliers of each of the {} compared pairs and those with depth in both frames (the paper's Fig. 12).",
            w.rows.len()
        ),
    })
}

/// How far each weighting's solution is from the unweighted one (Fig. 13).
pub fn weighting_closure(data: &SessionData) -> Option<Figure> {
    let (chart, pairs) = weighting_chart(
        data,
        "fig-weighting-closure",
        "Fig. 13: distance from the unweighted solution",
        "distance (mm)",
        &[1, 2],
        |m| m.closure_distance_m * 1e3,
        "mm",
    )?;
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-weighting-closure",
        svg,
        width,
        caption: format!(
            "|Δt| between each weighting's pose and the unweighted pose, for the {pairs} pairs (the paper's Fig. 13, distance)."
        ),
    })
}

/// The angle between each weighting's solution and the unweighted one (Fig. 13).
pub fn weighting_angle(data: &SessionData) -> Option<Figure> {
    let (chart, pairs) = weighting_chart(
        data,
        "fig-weighting-angle",
        "Fig. 13: angle from the unweighted solution",
        "angle (°)",
        &[1, 2],
        |m| m.closure_angle_deg,
        "°",
    )?;
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-weighting-angle",
        svg,
        width,
        caption: format!(
            "Rotation angle between each weighting's pose and the unweighted pose, for the {pairs} pairs (the paper's Fig. 13, angle)."
        ),
    })
}
