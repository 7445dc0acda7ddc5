//! The per-frame figures: RANSAC inliers, ICP RMSE, the method kept and
//! the stage timings, with the failed, unregistered and depth-only
//! stretches shaded and the gaps in time marked.

use super::*;

/// RANSAC inliers and WLS correspondences per frame (paper, Fig. 12, per
/// frame of the session).
pub fn inliers(data: &SessionData) -> Option<Figure> {
    let frames = &data.report.frames;
    let with: Vec<&Frame> = frames.iter().filter(|f| f.coarse.is_some()).collect();
    if with.is_empty() {
        return None;
    }
    let inl: Vec<(usize, f64, String)> = with
        .iter()
        .map(|f| {
            let c = f
                .coarse
                .as_ref()
                .map(|c| {
                    let s = &c.stats;
                    (s.ransac_inliers, s.correspondences, s.matches, s.keypoints)
                })
                .unwrap_or_default();
            (
                f.index,
                c.0 as f64,
                format!(
                    "frame {}: {} RANSAC inliers of {} matches, {} with depth, {} keypoints ({})",
                    f.index, c.0, c.2, c.1, c.3, f.method
                ),
            )
        })
        .collect();
    let corr: Vec<(usize, f64, String)> = with
        .iter()
        .map(|f| {
            let c = f.coarse.as_ref().map_or(0, |c| c.stats.correspondences);
            (
                f.index,
                c as f64,
                format!("frame {}: {c} correspondences with depth", f.index),
            )
        })
        .collect();
    let top = inl.iter().chain(&corr).map(|v| v.1).fold(10.0, f64::max);
    let mut chart = Chart::new(per_frame_spec(
        "fig-inliers",
        "Keypoint matches kept per frame",
        "pairs (count)",
        frames,
        (0.0, top * 1.08),
    ));
    shade(&mut chart, &stretches(frames));
    series(&mut chart, &inl, PALETTE[0], "inliers", "RANSAC inliers");
    series(
        &mut chart,
        &corr,
        PALETTE[2],
        "correspondences",
        "with depth in both (WLS)",
    );
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-inliers",
        svg,
        width,
        caption: format!(
            "RANSAC inliers of the fundamental matrix and, of them, the pairs with depth in both frames that the weighted least squares uses (§2.2.1), for the {} frames with a coarse step. {}",
            with.len(),
            dots_note(with.len())
        ),
    })
}

/// The ICP's final RMSE per frame (§2.2.2).
pub fn icp_rmse(data: &SessionData) -> Option<Figure> {
    let frames = &data.report.frames;
    let values: Vec<(usize, f64, String)> = frames
        .iter()
        .filter_map(|f| {
            let icp = f.icp.as_ref()?;
            let mm = icp.rmse_m * 1e3;
            Some((
                f.index,
                mm,
                format!(
                    "frame {}: ICP RMSE {mm:.2} mm after {} iterations ({})",
                    f.index, icp.iterations, f.method
                ),
            ))
        })
        .collect();
    if values.is_empty() {
        return None;
    }
    let (_, hi) = range(values.iter().map(|v| v.1), 0.08);
    let mut chart = Chart::new(per_frame_spec(
        "fig-icp-rmse",
        "ICP RMSE per frame",
        "RMSE (mm)",
        frames,
        (0.0, hi),
    ));
    shade(&mut chart, &stretches(frames));
    series(&mut chart, &values, PALETTE[0], "icp", "ICP RMSE");
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-icp-rmse",
        svg,
        width,
        caption: format!(
            "RMSE of the ICP's final point-to-plane correspondences (§2.2.2) for the {} frames where ICP ran. {}",
            values.len(),
            dots_note(values.len())
        ),
    })
}

/// The methods a frame's pose can come from, in the order drawn.
const METHODS: [(Method, &str); 5] = [
    (Method::Failed, "failed"),
    (Method::Icp, "ICP only"),
    (Method::Coarse, "coarse"),
    (Method::CoarseIcp, "coarse+ICP"),
    (Method::First, "first"),
];

/// The rows after [`METHODS`]: how tracking came back (report.json's
/// `relocalisation`), drawn in [`RELOCALISED`].
const TRACKING_BACK: [&str; 2] = ["restarted", "relocalised"];
const RELOCALISED: &str = "#8e44ad";

/// Which method each frame's pose was kept from.
pub fn methods(data: &SessionData) -> Option<Figure> {
    let frames = &data.report.frames;
    if frames.is_empty() {
        return None;
    }
    let mut spec = per_frame_spec(
        "fig-methods",
        "Method kept per frame",
        "method kept",
        frames,
        (-0.6, METHODS.len() as f64 - 0.4),
    );
    spec.height = 150.0;
    spec.y_categories = METHODS
        .iter()
        .map(|m| m.1.to_owned())
        .chain(TRACKING_BACK.iter().map(|t| (*t).to_owned()))
        .collect();
    spec.y_range.1 += TRACKING_BACK.len() as f64;
    let mut chart = Chart::new(spec);
    shade(&mut chart, &stretches(frames));
    let mut counts = Vec::new();
    for (k, (name, label)) in METHODS.iter().enumerate() {
        let values: Vec<(f64, f64, String)> = frames
            .iter()
            .filter(|f| f.method == *name)
            .map(|f| {
                let why = f
                    .failure
                    .as_ref()
                    .map(|x| format!(": {}", x.message))
                    .unwrap_or_default();
                (
                    f.index as f64,
                    k as f64,
                    format!("frame {}: {label}{why}", f.index),
                )
            })
            .collect();
        if values.is_empty() {
            continue;
        }
        let colour = if *name == Method::Failed {
            "#c0392b"
        } else {
            PALETTE[k % PALETTE.len()]
        };
        counts.push(format!("{label} {}", values.len()));
        let step = dot_step(values.len());
        let dots: Vec<_> = values.into_iter().step_by(step).collect();
        chart.dots(&dots, colour, &format!("method-{name}"), 2.2);
    }
    // How tracking came back after it was lost (live relocalisation).
    for (k, label) in TRACKING_BACK.iter().enumerate() {
        let row = (METHODS.len() + k) as f64;
        let values: Vec<(f64, f64, String)> = frames
            .iter()
            .filter_map(|f| {
                let text = match (&f.relocalisation, k) {
                    (Some(Relocalisation::Restarted { lost_s }), 0) => format!(
                        "frame {}: the odometry restarted in its own frame after {lost_s:.1} s lost",
                        f.index
                    ),
                    (
                        Some(Relocalisation::Relocalised {
                            keyframe,
                            lost_s,
                            checks,
                            ..
                        }),
                        1,
                    ) => format!(
                        "frame {}: relocalised against keyframe {keyframe} after {lost_s:.1} s ({checks} places checked)",
                        f.index
                    ),
                    _ => return None,
                };
                Some((f.index as f64, row, text))
            })
            .collect();
        if !values.is_empty() {
            counts.push(format!("{label} {}", values.len()));
            chart.dots(&values, RELOCALISED, &format!("tracking-{label}"), 3.0);
        }
    }
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-methods",
        svg,
        width,
        caption: format!(
            "Where each frame's pose came from: the coarse SIFT + WLS step, ICP refined from it, ICP alone from the motion prediction, or the prediction itself when registration failed; and where tracking came back after it was lost: relocalised against an earlier keyframe found through the place index, or restarted in the odometry's own frame. Frames: {}.",
            counts.join(", ")
        ),
    })
}

/// How the figure calls the stages of [`StageTimings::stages`], in its order.
const STAGES: [&str; 10] = [
    "cloud",
    "cells",
    "nearest-neighbour index",
    "SIFT",
    "association",
    "matching",
    "RANSAC",
    "WLS",
    "ICP",
    "relocalisation",
];

const STAGE_COLOURS: [&str; 11] = [
    "#56B4E9", "#0072B2", "#009E73", "#E69F00", "#F0E442", "#CC79A7", "#D55E00", "#882255",
    "#332288", "#8e44ad", "#BBBBBB",
];

/// Per-frame stage timings, stacked.
pub fn timings(data: &SessionData) -> Option<Figure> {
    let frames = &data.report.frames;
    let timed: Vec<&Frame> = frames
        .iter()
        .filter(|f| f.timings_ms.total_ms > 0.0)
        .collect();
    if timed.is_empty() {
        return None;
    }
    let per_bin = timed.len().div_ceil(MAX_BARS).max(1);
    // Each bin's mean per stage, then "other" (the rest of the total).
    let bins: Vec<(usize, usize, Vec<f64>)> = timed
        .chunks(per_bin)
        .map(|bin| {
            let n = bin.len() as f64;
            let mut v: Vec<f64> = (0..STAGES.len())
                .map(|s| bin.iter().map(|f| f.timings_ms.stages()[s].1).sum::<f64>() / n)
                .collect();
            let total = bin.iter().map(|f| f.timings_ms.total_ms).sum::<f64>() / n;
            v.push((total - v.iter().sum::<f64>()).max(0.0));
            (bin[0].index, bin[bin.len() - 1].index, v)
        })
        .collect();
    let top = bins
        .iter()
        .map(|b| b.2.iter().sum::<f64>())
        .fold(1.0, f64::max);
    let mut chart = Chart::new(per_frame_spec(
        "fig-timings",
        "Registration time per frame, by stage",
        "wall time (ms)",
        frames,
        (0.0, top * 1.08),
    ));
    shade(&mut chart, &stretches(frames));
    let names: Vec<&str> = STAGES.iter().copied().chain(["other"]).collect();
    for (first, last, v) in &bins {
        let frames_text = if first == last {
            format!("frame {first}")
        } else {
            format!("frames {first}–{last} (mean)")
        };
        let detail: Vec<String> = names
            .iter()
            .zip(v)
            .filter(|(_, ms)| **ms > 0.0)
            .map(|(n, ms)| format!("{n} {ms:.1}"))
            .collect();
        let title = format!(
            "{frames_text}: {:.1} ms — {} (ms)",
            v.iter().sum::<f64>(),
            detail.join(", ")
        );
        let mut y = 0.0;
        for (k, ms) in v.iter().enumerate() {
            if *ms <= 0.0 {
                continue;
            }
            chart.rect(
                (*first as f64 - 0.45, *last as f64 + 0.45),
                (y, y + ms),
                STAGE_COLOURS[k],
                "bar",
                &title,
            );
            y += ms;
        }
    }
    for (k, name) in names.iter().enumerate() {
        chart.legend(name, STAGE_COLOURS[k], Mark::Block);
    }
    let note = if per_bin == 1 {
        "one bar per frame".to_owned()
    } else {
        format!("each bar the mean of {per_bin} frames")
    };
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-timings",
        svg,
        width,
        caption: format!(
            "Wall time of each registration stage, stacked ({note}); \"other\" is the rest of the frame's total. The stages overlap across the two threads, so a frame's total can exceed the time between frames without a drop. Hover a bar for its numbers."
        ),
    })
}
