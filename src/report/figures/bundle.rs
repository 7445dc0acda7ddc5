//! The bundle adjustment under each weighting (`post_session.bundle`): the
//! ATE of its stations against the ground truth beside the pose graph's,
//! or, without ground truth, its final cost per observation.

use super::*;

/// One bar per weighting solved, the pose graph's ATE as a dashed line.
pub fn bundle_weightings(data: &SessionData) -> Option<Figure> {
    let bundle = data.report.post_session.as_ref()?.bundle.as_ref()?;
    if bundle.runs.is_empty() {
        return None;
    }
    let names = [
        (Weighting::None, "unweighted"),
        (Weighting::Z, "Z (eq. 21)"),
        (Weighting::Xyz, "XYZ (eqs. 27–28)"),
    ];
    let with_truth = bundle.runs.iter().all(|r| r.ate_m.is_some());
    let value = |r: &crate::adjust::bundle::BundleRun| match (with_truth, r.ate_m) {
        (true, Some(a)) => a * 1e3,
        _ => r.final_cost / r.observations.max(1) as f64,
    };
    let reference = bundle
        .pose_graph_ate_m
        .filter(|_| with_truth)
        .map(|a| a * 1e3);
    let hi = bundle
        .runs
        .iter()
        .map(value)
        .chain(reference)
        .fold(0.0, f64::max)
        * 1.15;
    let (title, x_label) = if with_truth {
        (
            "Bundle adjustment: ATE under each weighting",
            "ATE RMSE (mm)",
        )
    } else {
        (
            "Bundle adjustment: final cost under each weighting",
            "robust cost per observation (χ²)",
        )
    };
    let mut chart = Chart::new(ChartSpec {
        id: "fig-bundle".to_owned(),
        title: title.to_owned(),
        x_label: x_label.to_owned(),
        y_label: "weighting".to_owned(),
        x_range: (0.0, hi.max(1e-9)),
        y_range: (-0.5, 2.5),
        width: WIDE * 0.6,
        height: 110.0,
        equal_aspect: false,
        y_categories: names.iter().map(|(_, n)| (*n).to_owned()).collect(),
    });
    for (k, (weighting, label)) in names.iter().enumerate() {
        let Some(run) = bundle.runs.iter().find(|r| r.weighting == *weighting) else {
            continue;
        };
        let v = value(run);
        let kept = if *weighting == bundle.weighting && bundle.applied {
            " (kept)"
        } else {
            ""
        };
        chart.rect(
            (0.0, v),
            (k as f64 - 0.3, k as f64 + 0.3),
            [PALETTE[7], PALETTE[0], PALETTE[5]][k],
            &format!("bundle-{}", weighting.name()),
            &format!(
                "{label}{kept}: {v:.3}; {} landmarks, {} observations, cost {:.0} → {:.0}, {:.0} ms",
                run.landmarks, run.observations, run.initial_cost, run.final_cost, run.time_ms
            ),
        );
    }
    if let Some(r) = reference {
        chart.line(&[(r, -0.5), (r, 2.5)], ADJUSTED, "bundle-pose-graph", true);
        chart.legend("pose graph", ADJUSTED, Mark::Dashed);
    }
    let (svg, width) = drawn(chart);
    let runs = bundle.runs.len();
    let caption = match (with_truth, bundle.applied) {
        (true, true) => format!(
            "The stations' ATE after the bundle adjustment over {} landmarks ({} observations), under each of the {runs} weightings of the paper's error model, against the pose graph's (dashed); trajectory.tum holds the {} weighting's.",
            bundle.landmarks, bundle.observations, bundle.weighting.name()
        ),
        (false, true) => format!(
            "The bundle adjustment's final robust cost per observation under each of the {runs} weightings ({} landmarks); trajectory.tum holds the {} weighting's. No ground truth for an ATE.",
            bundle.landmarks, bundle.weighting.name()
        ),
        (_, false) => format!(
            "The bundle adjustment under each weighting; its solution was not kept: {}",
            bundle.fallback.as_deref().unwrap_or("")
        ),
    };
    Some(Figure {
        id: "fig-bundle",
        svg,
        width,
        caption,
    })
}
