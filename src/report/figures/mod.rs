//! One function per figure of `report.html`. Each takes the session's data
//! and returns a [`Figure`] (its SVG and caption), or `None` when the
//! session has nothing for it (no ground truth, no weighting comparison,
//! no map).
//!
//! Five families, a file each: per frame ([`frames`]), the trajectory from
//! above and the side ([`trajectory`]), the fused map ([`map`]), the
//! weighting comparison of the paper's Figs. 11–13 ([`weighting`]), and the
//! bundle adjustment under each weighting ([`bundle`]).

mod bundle;
mod frames;
mod map;
mod trajectory;
mod weighting;

pub use self::bundle::bundle_weightings;
pub use self::frames::{icp_rmse, inliers, methods, timings};
pub use self::map::{map_side, map_top, mesh_side, mesh_top};
pub use self::trajectory::{trajectory_side, trajectory_top};
pub use self::weighting::{weighting_angle, weighting_closure, weighting_inliers, weighting_rmse};

use base64::Engine;
use nalgebra::Vector3;

use super::data::{Frame, SessionData, Track};
use super::map_view::{self, View, ViewFrame};
use super::plot::{range, Chart, ChartSpec, Mark, PALETTE};
use crate::pipeline::weighting::ModeResult;
use crate::registration::weights::Weighting;
use crate::registration::{Method, Relocalisation};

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
