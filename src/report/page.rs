//! The page: a summary, then the figures in sections, in one HTML file with
//! its style inline and nothing fetched from anywhere.

use super::data::SessionData;
use super::figures::{self, Figure};
use super::map_view::ViewFrame;
use super::plot::escape_html;
use crate::pipeline::Ending;
use crate::progress::Progress;

const STYLE: &str = "body{font-family:sans-serif;margin:24px auto;max-width:1040px;color:#111;line-height:1.4}\
h1{font-size:22px;margin-bottom:4px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ccc}\
.summary{font-size:15px;background:#f4f6f8;padding:10px 14px;border-radius:4px}\
.summary b{font-weight:600}.bad{color:#b00}.ok{color:#075}\
figure{margin:14px 0}figcaption{font-size:13px;color:#333;max-width:940px}\
.pair{display:flex;flex-wrap:wrap;gap:8px}.pair figure{flex:0 1 auto}\
table{border-collapse:collapse;font-size:13px;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}\
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}#session td{text-align:left}\
.notes{font-size:13px;color:#555}svg .pt:hover{stroke:#000;stroke-width:1.5}";

fn figure_html(f: &Figure) -> String {
    format!(
        "<figure data-figure=\"{}\" style=\"max-width:{:.0}px\">{}<figcaption>{}</figcaption></figure>\n",
        f.id,
        f.width.max(420.0),
        f.svg,
        escape_html(&f.caption)
    )
}

fn row(cells: &[String], header: bool) -> String {
    let tag = if header { "th" } else { "td" };
    let inner: String = cells
        .iter()
        .map(|c| format!("<{tag}>{}</{tag}>", escape_html(c)))
        .collect();
    format!("<tr>{inner}</tr>")
}

/// The summary line: frames, registered, failed, fps, drops, and the error
/// against the ground truth when there is one.
fn summary(data: &SessionData) -> String {
    let t = &data.report.totals;
    let d = &t.drops;
    let drops = d.registration_queue + d.record_queue + d.record_errors + d.bad_frames;
    let mut parts = vec![
        format!("<b id=\"s-frames\">{}</b> frames in", t.frames_in),
        format!("<b id=\"s-registered\">{}</b> registered", t.registered),
        format!(
            "<b id=\"s-failed\" class=\"{}\">{}</b> failed",
            if t.failed > 0 { "bad" } else { "ok" },
            t.failed
        ),
        format!("<b id=\"s-fps\">{:.1}</b> fps", t.fps),
        format!(
            "<b id=\"s-drops\" class=\"{}\">{drops}</b> dropped (registration queue {}, record queue {}, record errors {}, unreadable {})",
            if drops > 0 { "bad" } else { "ok" },
            d.registration_queue,
            d.record_queue,
            d.record_errors,
            d.bad_frames
        ),
    ];
    if let Some(truth) = &data.truth {
        let e = &truth.evaluation;
        // Three significant digits down to 1 mm, two decimals below.
        let ate_mm = e.ate_m.rmse * 1e3;
        let ate = if ate_mm < 10.0 {
            format!("{ate_mm:.2}")
        } else {
            format!("{ate_mm:.1}")
        };
        parts.push(format!(
            "ATE <b id=\"s-ate\">{ate}</b> mm over {} poses",
            e.pairs
        ));
        if let Some(r) = &e.rpe_frame {
            parts.push(format!(
                "RPE per frame <b id=\"s-rpe\">{:.2}</b> mm / {:.3}°",
                r.translation_m.rmse * 1e3,
                r.rotation_deg.rmse
            ));
        }
        if let Some(r) = &e.rpe_second {
            parts.push(format!(
                "per second {:.1} mm / {:.2}°",
                r.translation_m.rmse * 1e3,
                r.rotation_deg.rmse
            ));
        }
    }
    format!(
        "<p class=\"summary\" id=\"summary\">{}</p>",
        parts.join(" · ")
    )
}

fn session_table(data: &SessionData) -> String {
    let r = &data.report;
    let mut rows = Vec::new();
    let input = &r.input;
    let text = |v: &serde_json::Value| match v {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Null => "—".into(),
        v => v.to_string(),
    };
    let source = match input["path"].as_str() {
        Some(path) => format!("{} {path}", text(&input["kind"])),
        None => text(&input["kind"]),
    };
    rows.push(row(&["input".into(), source], false));
    rows.push(row(
        &["ended".into(), r.ending.kind().replace('_', " ")],
        false,
    ));
    rows.push(row(&["software".into(), r.software.clone()], false));
    if let Some(p) = &r.post_session {
        let verified = p.loop_candidates.iter().filter(|c| c.verified).count();
        rows.push(row(&["adjustment".into(), p.note.clone()], false));
        rows.push(row(
            &[
                "loop closure".into(),
                format!(
                    "{} keyframes, {} candidates, {verified} verified, {} kept; largest correction {:.1} mm / {:.2}°",
                    p.keyframes,
                    p.loop_candidates.len(),
                    p.loop_edges_kept,
                    p.largest_correction_m * 1e3,
                    p.largest_correction_deg
                ),
            ],
            false,
        ));
        rows.push(row(
            &[
                "map".into(),
                format!(
                    "{} points at {:.0} mm voxels",
                    p.map_points,
                    p.map_voxel_m * 1e3
                ),
            ],
            false,
        ));
    } else {
        rows.push(row(
            &[
                "post-session".into(),
                "not run (the session was not registered)".into(),
            ],
            false,
        ));
    }
    let phases = &r.totals.phases_s;
    if phases.total > 0.0 {
        rows.push(row(&["wall time".into(), phases.line()], false));
    }
    format!("<table id=\"session\">{}</table>", rows.join(""))
}

fn weighting_table(data: &SessionData) -> Option<String> {
    let w = data.report.weighting_comparison.as_ref()?;
    let mut rows = vec![row(
        &[
            "weighting".into(),
            "mean RMSE (mm)".into(),
            "mean / max distance (mm)".into(),
            "mean / max angle (°)".into(),
            "chained to the end (mm / °)".into(),
        ],
        true,
    )];
    for s in &w.summary {
        rows.push(row(
            &[
                s.weights.name().to_owned(),
                format!("{:.3}", s.mean_rmse_m * 1e3),
                format!(
                    "{:.2} / {:.2}",
                    s.mean_closure_distance_m * 1e3,
                    s.max_closure_distance_m * 1e3
                ),
                format!(
                    "{:.3} / {:.3}",
                    s.mean_closure_angle_deg, s.max_closure_angle_deg
                ),
                format!(
                    "{:.1} / {:.2}",
                    s.chained_distance_m * 1e3,
                    s.chained_angle_deg
                ),
            ],
            false,
        ));
    }
    Some(format!(
        "<p>{} pairs solved under every weighting; the trajectory used <b>{}</b>.</p><table id=\"weighting\">{}</table>",
        w.pairs,
        w.used.map_or("—", |u| u.name()),
        rows.join("")
    ))
}

/// Figures [`render`] tries to draw (the progress bar's length).
pub const FIGURES: usize = 14;

/// The whole page, and the ids of the figures on it; `progress` counts
/// the figures as they are drawn.
pub fn render(data: &SessionData, progress: &Progress) -> (String, Vec<&'static str>) {
    let step = |f: Option<Figure>| {
        progress.inc(1);
        f
    };
    let main = data.trajectory.as_ref().or(data.odometry.as_ref());
    let frame = ViewFrame::of(main.map_or(&[][..], |t| &t.poses[..]), data.map.as_ref());
    let mut ids = Vec::new();
    let mut body = String::new();
    let mut section =
        |title: &str, figures: Vec<Option<Figure>>, extra: Option<String>, pair: bool| {
            let figures: Vec<Figure> = figures.into_iter().flatten().collect();
            if figures.is_empty() && extra.is_none() {
                return;
            }
            body.push_str(&format!("<h2>{}</h2>\n", escape_html(title)));
            if let Some(e) = extra {
                body.push_str(&e);
            }
            if pair {
                body.push_str("<div class=\"pair\">");
            }
            for f in &figures {
                ids.push(f.id);
                body.push_str(&figure_html(f));
            }
            if pair {
                body.push_str("</div>");
            }
        };
    section(
        "Trajectory",
        vec![
            step(figures::trajectory_top(data, &frame)),
            step(figures::trajectory_side(data, &frame)),
        ],
        None,
        true,
    );
    section(
        "Per frame",
        vec![
            step(figures::inliers(data)),
            step(figures::icp_rmse(data)),
            step(figures::methods(data)),
            step(figures::timings(data)),
        ],
        None,
        false,
    );
    section(
        "Weighting of the coarse step (paper, Figs. 11–13)",
        vec![
            step(figures::weighting_rmse(data)),
            step(figures::weighting_inliers(data)),
            step(figures::weighting_closure(data)),
            step(figures::weighting_angle(data)),
        ],
        weighting_table(data),
        false,
    );
    section(
        "Bundle adjustment over the landmarks",
        vec![step(figures::bundle_weightings(data))],
        None,
        false,
    );
    section(
        "Map and mesh",
        vec![
            step(figures::map_top(data, &frame)),
            step(figures::map_side(data, &frame)),
            step(figures::mesh_top(data, &frame)),
            step(figures::mesh_side(data, &frame)),
        ],
        None,
        false,
    );
    let mut notes: Vec<String> = data.notes.clone();
    if data.report.ending == Ending::Interrupted {
        notes.push(
            "the session did not end (the process was killed, or the power cut): `kinectd adjust` \
             finished it from the files on disk; the per-frame statistics, live timings and drop \
             counts died with the process, so their figures are left out"
                .into(),
        );
    }
    if data.map.is_none() {
        notes.push("no map.ply in this directory: the map figures are left out".into());
    }
    if data.mesh.is_none() && !data.notes.iter().any(|n| n.starts_with("mesh not drawn")) {
        notes.push(
            "no mesh.ply in this directory (`[mesh] enabled = false`, or made before kinectd had meshes): the mesh figures are left out"
                .into(),
        );
    }
    if data.truth.is_none() {
        notes.push("no ground truth for this input: no ATE or RPE".into());
    }
    let notes_html = if notes.is_empty() {
        String::new()
    } else {
        let items: String = notes
            .iter()
            .map(|n| format!("<li>{}</li>", escape_html(n)))
            .collect();
        format!("<ul class=\"notes\" id=\"notes\">{items}</ul>")
    };
    let title = format!("kinectd report: {}", data.dir.display());
    let html = format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n<h1>{}</h1>\n{}\n{}\n{notes_html}\n{body}</body>\n</html>\n",
        escape_html(&title),
        escape_html(&title),
        summary(data),
        session_table(data),
    );
    (html, ids)
}
