//! The trajectory from above and from the side: the odometry, the
//! adjusted path, the aligned ground truth and the loop edges.

use super::*;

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
