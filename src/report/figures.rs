//! One function per figure of `report.html`. Each takes the session's data
//! and returns a [`Figure`] (its SVG and caption), or `None` when the
//! session has nothing for it (no ground truth, no weighting comparison,
//! no map).

use base64::Engine;
use nalgebra::Vector3;

use super::data::{Frame, SessionData, Track};
use super::map_view::{self, View, ViewFrame};
use super::plot::{range, Chart, ChartSpec, Mark, PALETTE};
use crate::pipeline::weighting::ModeResult;
use crate::registration::weights::Weighting;
use crate::registration::Method;

/// One figure of the page.
#[derive(Debug, Clone)]
pub struct Figure {
    pub id: &'static str,
    pub svg: String,
    /// The SVG's width, pixels (the caption wraps to it).
    pub width: f64,
    pub caption: String,
}

/// Frames drawn with a hover dot each, at most: beyond this every k-th frame
/// gets one (the lines still pass through every frame).
pub const MAX_DOTS: usize = 3000;

/// Columns of the stacked timing bars, at most: beyond this, frames are
/// averaged in bins.
const MAX_BARS: usize = 600;

const WIDE: f64 = 860.0;
const SHORT: f64 = 200.0;

const ODOMETRY: &str = PALETTE[1];
const ADJUSTED: &str = PALETTE[0];
const TRUTH_HALO: &str = "#bbbbbb";
const LOOP: &str = PALETTE[5];
const FAILED_BAND: &str = "#f4c7c3";
const MISSING_BAND: &str = "#dddddd";
const GAP_BAND: &str = "#9ec5e8";
const DEPTH_ONLY_BAND: &str = "#fbe3b0";

/// A stretch of frames the trajectory did not track.
#[derive(Debug, Clone, PartialEq)]
pub struct Stretch {
    /// First and last frame index, inclusive.
    pub first: usize,
    pub last: usize,
    pub kind: StretchKind,
    pub reason: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StretchKind {
    /// Registration failed (tracking lost): the pose is the prediction.
    Failed,
    /// No registration at all: dropped from the queue or unreadable.
    Missing,
    /// No frame at all for a while, between frames `first` and `last`: the
    /// sensor sent one stream without the other (its images are unpaired,
    /// not frames), or nothing.
    Gap,
    /// Frames of depth alone (the colour stream stalled): ICP alone
    /// registered them, and they give the map no points.
    DepthOnly,
}

/// An interval between two frames longer than this, and than
/// [`GAP_INTERVALS`] times the session's median interval, is a gap: past
/// the default `registration.max_prediction_s`, no motion is predicted
/// through it.
const GAP_S: f64 = 0.5;
const GAP_INTERVALS: f64 = 3.0;

/// The failed and the missing stretches of the session's frames, and the
/// gaps in time between them.
pub fn stretches(frames: &[Frame]) -> Vec<Stretch> {
    let median = crate::registration::pair::median_interval(
        frames.windows(2).map(|w| w[1].timestamp - w[0].timestamp),
    );
    let gap = GAP_S.max(GAP_INTERVALS * median.unwrap_or(0.0));
    let mut out: Vec<Stretch> = Vec::new();
    let mut push =
        |first: usize, last: usize, kind: StretchKind, reason: String| match out.last_mut() {
            Some(s) if s.kind == kind && s.last + 1 == first => s.last = last,
            _ => out.push(Stretch {
                first,
                last,
                kind,
                reason,
            }),
        };
    let mut previous: Option<(usize, f64)> = None;
    for f in frames {
        if let Some((p, t)) = previous {
            let dt = f.timestamp - t;
            if dt > gap {
                push(
                    p,
                    f.index,
                    StretchKind::Gap,
                    format!(
                        "{dt:.1} s without a frame (RGB or depth missing: their images are counted as unpaired)"
                    ),
                );
            }
            if f.index > p + 1 {
                push(
                    p + 1,
                    f.index - 1,
                    StretchKind::Missing,
                    "not registered live (dropped from the registration queue or unreadable)"
                        .into(),
                );
            }
        }
        if f.method == Method::Failed {
            let reason = f
                .failure
                .as_ref()
                .map(|x| x.message.clone())
                .unwrap_or_default();
            push(f.index, f.index, StretchKind::Failed, reason);
        } else if f.depth_only {
            push(
                f.index,
                f.index,
                StretchKind::DepthOnly,
                format!(
                    "no colour image within {:.0} ms: registered by ICP alone, no points in the map",
                    crate::source::pairing::DEPTH_ONLY_AFTER_S * 1e3
                ),
            );
        }
        previous = Some((f.index, f.timestamp));
    }
    out
}

/// Shades the stretches across a per-frame chart.
fn shade(chart: &mut Chart, stretches: &[Stretch]) {
    for s in stretches {
        if s.kind == StretchKind::Gap {
            // Between two frames: a narrow band where the time jumps.
            chart.band(
                s.first as f64 + 0.2,
                s.last as f64 - 0.2,
                GAP_BAND,
                "band-gap",
                &format!("between frames {} and {}: {}", s.first, s.last, s.reason),
            );
            continue;
        }
        let (colour, class, what) = match s.kind {
            StretchKind::Failed => (
                FAILED_BAND,
                "band-failed",
                "registration failed (tracking lost)",
            ),
            StretchKind::Missing | StretchKind::Gap => {
                (MISSING_BAND, "band-missing", "no registration")
            }
            StretchKind::DepthOnly => (DEPTH_ONLY_BAND, "band-depth-only", "depth only"),
        };
        let frames = if s.first == s.last {
            format!("frame {}", s.first)
        } else {
            format!("frames {}–{}", s.first, s.last)
        };
        let reason = if s.reason.is_empty() {
            String::new()
        } else {
            format!(": {}", s.reason)
        };
        chart.band(
            s.first as f64 - 0.5,
            s.last as f64 + 0.5,
            colour,
            class,
            &format!("{frames}: {what}{reason}"),
        );
    }
    if stretches.iter().any(|s| s.kind == StretchKind::Failed) {
        chart.legend("failed (tracking lost)", FAILED_BAND, Mark::Block);
    }
    if stretches.iter().any(|s| s.kind == StretchKind::Missing) {
        chart.legend("not registered", MISSING_BAND, Mark::Block);
    }
    if stretches.iter().any(|s| s.kind == StretchKind::Gap) {
        chart.legend("no frame for a while", GAP_BAND, Mark::Block);
    }
    if stretches.iter().any(|s| s.kind == StretchKind::DepthOnly) {
        chart.legend("depth only (no colour)", DEPTH_ONLY_BAND, Mark::Block);
    }
}

fn frame_range(frames: &[Frame]) -> (f64, f64) {
    let last = frames.last().map_or(1, |f| f.index.max(1));
    (-0.5, last as f64 + 0.5)
}

/// Every frame gets a dot up to [`MAX_DOTS`], else every k-th.
fn dot_step(n: usize) -> usize {
    n.div_ceil(MAX_DOTS).max(1)
}

fn per_frame_spec(
    id: &str,
    title: &str,
    y_label: &str,
    frames: &[Frame],
    y: (f64, f64),
) -> ChartSpec {
    ChartSpec {
        id: id.to_owned(),
        title: title.to_owned(),
        x_label: "frame (index in the recording)".to_owned(),
        y_label: y_label.to_owned(),
        x_range: frame_range(frames),
        y_range: y,
        width: WIDE,
        height: SHORT,
        equal_aspect: false,
        y_categories: Vec::new(),
    }
}

/// A per-frame series: a line through every value and a hover dot on each
/// (or every k-th) frame, `class` naming the dots' group.
fn series(
    chart: &mut Chart,
    values: &[(usize, f64, String)],
    colour: &str,
    class: &str,
    label: &str,
) {
    let line: Vec<(f64, f64)> = values.iter().map(|(k, v, _)| (*k as f64, *v)).collect();
    chart.line(&line, colour, &format!("{class}-line"), false);
    let step = dot_step(values.len());
    let dots: Vec<(f64, f64, String)> = values
        .iter()
        .step_by(step)
        .map(|(k, v, t)| (*k as f64, *v, t.clone()))
        .collect();
    chart.dots(&dots, colour, class, 2.2);
    chart.legend(label, colour, Mark::Dot);
}

fn dots_note(n: usize) -> String {
    let step = dot_step(n);
    if step == 1 {
        "Hover a dot for its frame and values.".into()
    } else {
        format!("Hover a dot for its frame and values (every {step}th frame has one).")
    }
}

/// The figure's SVG and width.
fn drawn(chart: Chart) -> (String, f64) {
    let width = chart.size().0;
    (chart.finish().to_string(), width)
}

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
    spec.height = 130.0;
    spec.y_categories = METHODS.iter().map(|m| m.1.to_owned()).collect();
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
    let (svg, width) = drawn(chart);
    Some(Figure {
        id: "fig-methods",
        svg,
        width,
        caption: format!(
            "Where each frame's pose came from: the coarse SIFT + WLS step, ICP refined from it, ICP alone from the motion prediction, or the prediction itself when registration failed. Frames: {}.",
            counts.join(", ")
        ),
    })
}

/// How the figure calls the stages of [`StageTimings::stages`], in its order.
const STAGES: [&str; 9] = [
    "cloud",
    "cells",
    "nearest-neighbour index",
    "SIFT",
    "association",
    "matching",
    "RANSAC",
    "WLS",
    "ICP",
];

const STAGE_COLOURS: [&str; 10] = [
    "#56B4E9", "#0072B2", "#009E73", "#E69F00", "#F0E442", "#CC79A7", "#D55E00", "#882255",
    "#332288", "#BBBBBB",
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

/// Positions of a track in the view frame's `(along, across, up)`.
fn projected(track: &Track, frame: &ViewFrame) -> Vec<[f64; 3]> {
    track
        .poses
        .iter()
        .map(|s| frame.project(&s.pose.translation.vector))
        .collect()
}

/// The two coordinates a view draws.
fn pick(view: View, p: &[f64; 3]) -> (f64, f64) {
    match view {
        View::Top => (p[0], p[1]),
        View::Side => (p[0], p[2]),
    }
}

fn view_labels(view: View) -> (&'static str, &'static str) {
    match view {
        View::Top => ("along (m)", "across (m)"),
        View::Side => ("along (m)", "up (m)"),
    }
}

/// Draws the session's paths (odometry, adjusted, ground truth) and its
/// loop edges into `chart`.
fn draw_paths(chart: &mut Chart, data: &SessionData, frame: &ViewFrame, view: View) {
    if let Some(truth) = &data.truth {
        let pts: Vec<(f64, f64)> = truth
            .aligned
            .iter()
            .map(|(_, p)| pick(view, &frame.project(p)))
            .collect();
        chart.halo(&pts, TRUTH_HALO, "truth");
        chart.legend("ground truth (aligned)", TRUTH_HALO, Mark::Line);
    }
    if let Some(odo) = &data.odometry {
        let pts: Vec<(f64, f64)> = projected(odo, frame)
            .iter()
            .map(|p| pick(view, p))
            .collect();
        chart.line(&pts, ODOMETRY, "odometry", true);
        chart.legend("odometry", ODOMETRY, Mark::Dashed);
    }
    let main = data.trajectory.as_ref().or(data.odometry.as_ref());
    if let (Some(track), Some(post)) = (main, &data.report.post_session) {
        let mut drawn = 0;
        for c in post
            .loop_candidates
            .iter()
            .chain(&post.closures)
            .filter(|c| c.verified)
        {
            let (Some(a), Some(b)) = (
                data.position_of(track, c.from),
                data.position_of(track, c.to),
            ) else {
                continue;
            };
            let kept = c.kept.unwrap_or(false);
            let title = format!(
                "loop {} → {}: {}, correction {:.1} mm / {:.2}°",
                c.from,
                c.to,
                if kept {
                    "kept by the adjustment"
                } else {
                    "verified, rejected by the adjustment"
                },
                c.correction_m.unwrap_or(0.0) * 1e3,
                c.correction_deg.unwrap_or(0.0)
            );
            chart.segment(
                pick(view, &frame.project(&a)),
                pick(view, &frame.project(&b)),
                LOOP,
                if kept { "loop" } else { "loop-rejected" },
                !kept,
                &title,
            );
            drawn += 1;
        }
        if drawn > 0 {
            chart.legend("loop edges", LOOP, Mark::Line);
        }
    }
    if let Some(track) = main {
        let pts3 = projected(track, frame);
        let pts: Vec<(f64, f64)> = pts3.iter().map(|p| pick(view, p)).collect();
        let name = if data.trajectory.is_some() {
            "adjusted"
        } else {
            "odometry"
        };
        chart.line(&pts, ADJUSTED, "adjusted", false);
        let step = dot_step(pts.len());
        let dots: Vec<(f64, f64, String)> = (0..pts.len())
            .step_by(step)
            .map(|i| {
                let p = track.poses[i].pose.translation.vector;
                let which = data.frame_of_pose(track, i).map_or_else(
                    || format!("t = {:.3} s", track.poses[i].timestamp),
                    |k| format!("frame {k}"),
                );
                (
                    pts[i].0,
                    pts[i].1,
                    format!(
                        "{which} ({name}): x {:.3}, y {:.3}, z {:.3} m",
                        p.x, p.y, p.z
                    ),
                )
            })
            .collect();
        chart.dots(&dots, ADJUSTED, "poses", 1.6);
        chart.legend(name, ADJUSTED, Mark::Line);
        if let Some(first) = pts.first() {
            chart.dots(
                &[(first.0, first.1, "start".to_owned())],
                "#000",
                "start",
                4.0,
            );
        }
    }
}

fn all_path_points(data: &SessionData, frame: &ViewFrame, view: View) -> Vec<(f64, f64)> {
    let mut pts: Vec<(f64, f64)> = Vec::new();
    for t in [&data.trajectory, &data.odometry].into_iter().flatten() {
        pts.extend(projected(t, frame).iter().map(|p| pick(view, p)));
    }
    if let Some(truth) = &data.truth {
        pts.extend(
            truth
                .aligned
                .iter()
                .map(|(_, p)| pick(view, &frame.project(p))),
        );
    }
    pts
}

fn trajectory_view(data: &SessionData, frame: &ViewFrame, view: View) -> Option<Figure> {
    let pts = all_path_points(data, frame, view);
    if pts.len() < 2 {
        return None;
    }
    let (x_label, y_label) = view_labels(view);
    let (id, title) = match view {
        View::Top => ("fig-trajectory-top", "Trajectory from above"),
        View::Side => ("fig-trajectory-side", "Trajectory from the side"),
    };
    let mut chart = Chart::new(ChartSpec {
        id: id.to_owned(),
        title: title.to_owned(),
        x_label: x_label.to_owned(),
        y_label: y_label.to_owned(),
        x_range: range(pts.iter().map(|p| p.0), 0.06),
        y_range: range(pts.iter().map(|p| p.1), 0.06),
        width: 390.0,
        height: 320.0,
        equal_aspect: true,
        y_categories: Vec::new(),
    });
    draw_paths(&mut chart, data, frame, view);
    let truth = data.truth.as_ref().map_or(String::new(), |t| {
        format!(
            " The ground truth ({}) is aligned to the trajectory by the ATE's rigid transform.",
            t.path.display()
        )
    });
    let up = match frame.levelled_deg {
        Some(deg) => format!("up is the normal of the map's horizontal surfaces ({deg:.1}° from the sensor's mean up)"),
        None => "up is the sensor's mean up (the map shows no horizontal surface)".to_owned(),
    };
    let caption = match view {
        View::Side => "The same paths seen from the side: along and up, metres, equal scales.".to_owned(),
        View::Top => format!(
            "The sensor's path, odometry (dashed) and after the global adjustment (solid), with the loop edges the adjustment used (solid: kept; dashed: rejected by its robust kernel).{truth} Axes: {up}; along is the map's long horizontal axis (squared to its walls), across the third; metres, equal scales. Hover a dot for its frame and position in the first camera's frame."
        ),
    };
    let (svg, width) = drawn(chart);
    Some(Figure {
        id,
        svg,
        width,
        caption,
    })
}

/// The trajectory seen from above (paper, Figs. 8–9).
pub fn trajectory_top(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    trajectory_view(data, frame, View::Top)
}

/// The trajectory seen from the side.
pub fn trajectory_side(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    trajectory_view(data, frame, View::Side)
}

fn map_view(data: &SessionData, frame: &ViewFrame, view: View) -> Option<Figure> {
    let map = data.map.as_ref()?;
    let main = data.trajectory.as_ref().or(data.odometry.as_ref());
    let path: Vec<Vector3<f64>> = main
        .map(|t| t.poses.iter().map(|s| s.pose.translation.vector).collect())
        .unwrap_or_default();
    let picture = map_view::render(map, frame, &path, view)?;
    let (x_label, y_label) = view_labels(view);
    let (id, title) = match view {
        View::Top => ("fig-map-top", "Map from above"),
        View::Side => ("fig-map-side", "Map from the side"),
    };
    let scale = 760.0 / f64::from(picture.width.max(picture.height));
    let scale = scale.min(2.0);
    let mut chart = Chart::new(ChartSpec {
        id: id.to_owned(),
        title: title.to_owned(),
        x_label: x_label.to_owned(),
        y_label: y_label.to_owned(),
        x_range: picture.x_range,
        y_range: picture.y_range,
        width: f64::from(picture.width) * scale,
        height: f64::from(picture.height) * scale,
        equal_aspect: true,
        y_categories: Vec::new(),
    });
    let href = format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&picture.png)
    );
    chart.image(&href, picture.x_range, picture.y_range);
    if let Some(track) = main {
        let pts: Vec<(f64, f64)> = projected(track, frame)
            .iter()
            .map(|p| pick(view, p))
            .collect();
        chart.line(&pts, "#000", "map-path", false);
        chart.legend("sensor path", "#000", Mark::Line);
    }
    let (svg, width) = drawn(chart);
    Some(Figure {
        id,
        svg,
        width,
        caption: format!(
            "The fused map (map.ply, {} points at {} voxels) rendered by kinectd, each pixel the colour of the visible voxel: {} px, {} pixels drawn; {} ({} points). Axes as the trajectory's, metres.",
            map.points.len(),
            map.voxel_m.map_or("unknown".to_owned(), |v| format!("{:.0} mm", v * 1e3)),
            format_args!("{}×{}", picture.width, picture.height),
            picture.drawn,
            picture.cutaway,
            picture.cut
        ),
    })
}

/// The map seen from above (paper, Fig. 10).
pub fn map_top(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    map_view(data, frame, View::Top)
}

/// The map seen from the side.
pub fn map_side(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    map_view(data, frame, View::Side)
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::frame_report::FrameReport;

    fn frame(index: usize, method: &str) -> Frame {
        let method = [
            Method::First,
            Method::Icp,
            Method::Coarse,
            Method::CoarseIcp,
            Method::Failed,
        ]
        .into_iter()
        .find(|m| m.name() == method)
        .unwrap();
        FrameReport::example(index, method)
    }

    #[test]
    fn stretches_join_failed_runs_and_find_gaps() {
        let frames: Vec<Frame> = [
            (0, "first"),
            (1, "coarse_icp"),
            (2, "failed"),
            (3, "failed"),
            (4, "coarse"),
            (7, "coarse"),
            (8, "failed"),
        ]
        .iter()
        .map(|(k, m)| frame(*k, m))
        .collect();
        let s = stretches(&frames);
        assert_eq!(s.len(), 3, "{s:?}");
        // Frames at 30 Hz, then a second without any (RGB missing).
        let mut timed: Vec<Frame> = (0..6).map(|k| frame(k, "coarse")).collect();
        for (k, f) in timed.iter_mut().enumerate() {
            f.timestamp = 100.0 + k as f64 / 30.0 + if k >= 3 { 1.0 } else { 0.0 };
        }
        let g = stretches(&timed);
        assert_eq!(g.len(), 1, "{g:?}");
        assert_eq!((g[0].first, g[0].last, g[0].kind), (2, 3, StretchKind::Gap));
        assert!(
            g[0].reason.starts_with("1.0 s without a frame"),
            "{}",
            g[0].reason
        );
        // The same rate with no gap: none; nor for the frames above (no times).
        timed
            .iter_mut()
            .enumerate()
            .for_each(|(k, f)| f.timestamp = k as f64 / 30.0);
        assert!(stretches(&timed).is_empty());
        // Depth-only frames in a row are one stretch.
        for f in &mut timed[2..5] {
            f.depth_only = true;
        }
        let d = stretches(&timed);
        assert_eq!(d.len(), 1, "{d:?}");
        assert_eq!(
            (d[0].first, d[0].last, d[0].kind),
            (2, 4, StretchKind::DepthOnly)
        );
        assert_eq!(
            (s[0].first, s[0].last, s[0].kind),
            (2, 3, StretchKind::Failed)
        );
        assert_eq!(s[0].reason, "ICP: diverged");
        assert_eq!(
            (s[1].first, s[1].last, s[1].kind),
            (5, 6, StretchKind::Missing)
        );
        assert_eq!(
            (s[2].first, s[2].last, s[2].kind),
            (8, 8, StretchKind::Failed)
        );
    }

    #[test]
    fn long_sessions_get_every_kth_dot() {
        assert_eq!(dot_step(10), 1);
        assert_eq!(dot_step(MAX_DOTS), 1);
        assert_eq!(dot_step(MAX_DOTS + 1), 2);
    }
}
