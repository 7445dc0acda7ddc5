//! `kinectd merge SESSION... --out DIR`: sessions joined into one map. The
//! post-session stage (`adjust::run`) runs once on them all, as on one
//! recording: their recordings read one after another in time order
//! ([`Concatenated`]), their odometries side by side (each graph's
//! stations and edges renumbered after the one before it; each session's
//! poses in its own frame). Loop closure then looks for places among all
//! the keyframes, so a place two sessions share becomes a loop edge
//! between them, verified as any loop is; the pose graph is held at the
//! first session's gauge (the first named), and every session a loop joins
//! to it is adjusted into its frame.
//!
//! A session that shares no verified place with the others is never forced
//! in: it is adjusted in its own frame, left out of the merged
//! trajectory.tum and map.ply, written apart (`sessions/NAME/trajectory.tum`
//! and `sessions/NAME/map.ply`) and listed as apart in report.json.
//!
//! It needs only what `kinectd adjust` needs: each session's odometry.tum,
//! graph.g2o and recording (a session directory, or a replay's output
//! directory whose report.json names its input).

use std::path::{Path, PathBuf};

use serde::Serialize;
use tracing::{info, warn};

use super::report::{input_json, write_merged_report};
use crate::adjust::graph::{Edge, PoseGraph, Vertex};
use crate::adjust::odometry::SessionOdometry;
use crate::adjust::{PostSession, PostSessionError, PostSessionInput};
use crate::calibration::Calibration;
use crate::config::Config;
use crate::error::AppError;
use crate::pipeline::frame_report::FrameReport;
use crate::progress::ProgressMode;
use crate::recording::layout::OutputDir;
use crate::recording::manifest::Manifest;
use crate::registration::Relocalisation;
use crate::source::concat::Concatenated;
use crate::source::{replay, FrameReader};
use crate::trajectory::{at_time, write_tum, Stamped};

/// One of the merged sessions, as report.json's `input.sessions` lists it.
#[derive(Debug, Clone, Serialize)]
pub struct MergedSession {
    pub name: String,
    pub dir: PathBuf,
    pub recording: PathBuf,
    /// Its frames in the merge, `[first, last]` (empty for a recording
    /// without frames: `null`).
    pub frames: Option<[usize; 2]>,
    pub first_time_s: Option<f64>,
    pub last_time_s: Option<f64>,
    /// Joined to the first session's frame by a verified place (the first
    /// session itself is).
    pub joined: bool,
    /// Its frames' poses: in the merge's frame when joined, else in its own.
    pub trajectory: PathBuf,
    /// Its own map, for a session apart.
    pub map: Option<PathBuf>,
    /// Its frames' lines from its report.json in the merged report
    /// (`null`: it has no report.json that could be read).
    pub frames_reported: Option<usize>,
}

/// What [`merge_sessions`] did.
pub struct Merged {
    pub post: PostSession,
    /// In the order named.
    pub sessions: Vec<MergedSession>,
}

/// A session to merge, opened.
struct Opened {
    dir: PathBuf,
    name: String,
    recording: PathBuf,
    reader: Box<dyn FrameReader>,
    calibration: Calibration,
    odometry: SessionOdometry,
}

/// Merges the sessions in `dirs` into `out_dir`; see the module docs.
pub fn merge_sessions(
    dirs: &[PathBuf],
    out_dir: &Path,
    calibration: Option<&Path>,
    config: &Config,
    progress: ProgressMode,
) -> Result<Merged, AppError> {
    if dirs.len() < 2 {
        return Err(AppError::Usage(format!(
            "merge needs two sessions or more (got {}); one session is adjusted with `kinectd adjust DIR`",
            dirs.len()
        )));
    }
    let out = OutputDir::new(out_dir);
    check_out_dir(dirs, &out)?;
    let sessions = dirs
        .iter()
        .map(|d| open_session(d, calibration, config))
        .collect::<Result<Vec<_>, _>>()?;
    check_names(&sessions)?;
    let calibration = one_calibration(&sessions)?;
    // In time order, the first named held fixed.
    let mut order: Vec<usize> = (0..sessions.len()).collect();
    order.sort_by(|&a, &b| first_time(&sessions[a]).total_cmp(&first_time(&sessions[b])));
    check_times(&sessions, &order)?;
    std::fs::create_dir_all(out_dir).map_err(|source| AppError::Output {
        path: out_dir.to_owned(),
        source,
    })?;
    let mut readers = Vec::with_capacity(sessions.len());
    let mut odometries = Vec::with_capacity(sessions.len());
    let mut opened: Vec<Option<Opened>> = sessions.into_iter().map(Some).collect();
    let mut named = Vec::with_capacity(opened.len());
    for &s in &order {
        let o = opened[s].take().expect("each session once");
        readers.push(o.reader);
        odometries.push((s == 0, o.odometry));
        named.push((s, o.dir, o.name, o.recording));
    }
    let reader = Concatenated::new(readers);
    let ranges = reader.ranges();
    let odometry = side_by_side(odometries);
    info!("merging {} sessions, {} frames", ranges.len(), reader.len());
    let input = PostSessionInput {
        reader: &reader,
        calibration: &calibration,
        registration: &config.registration,
        adjust: &config.adjust,
        map: &config.map,
        mesh: &config.mesh,
        closures: &[],
        out: &out,
        sessions: &ranges,
        progress,
    };
    let post = super::run::post_session(&input, odometry)?;
    let mut merged = Vec::with_capacity(named.len());
    let mut frames = Vec::new();
    for (position, (s, dir, name, recording)) in named.into_iter().enumerate() {
        let range = ranges[position].clone();
        let joined = !post.sessions_apart.contains(&position);
        let own = out.merged_session(&name);
        std::fs::create_dir_all(&own.root).map_err(|source| AppError::Output {
            path: own.root.clone(),
            source,
        })?;
        let poses: Vec<(usize, crate::geometry::Pose)> = post
            .trajectory
            .iter()
            .filter(|(k, _, _)| range.contains(k))
            .map(|&(k, _, p)| (k, p))
            .collect();
        let stamped: Vec<Stamped> = poses
            .iter()
            .map(|&(k, pose)| Stamped {
                timestamp: reader.timestamp(k),
                pose,
            })
            .collect();
        let note = match joined {
            true => format!("kinectd merge: the frames of {name}, in the merged map's frame (the first session's)"),
            false => format!("kinectd merge: the frames of {name}, in its own frame: it shares no verified place with the other sessions"),
        };
        write_tum(&own.trajectory(), &note, &stamped).map_err(PostSessionError::from)?;
        let map = if joined {
            remove_stale(&own.map())?;
            None
        } else {
            let (points, _) = crate::adjust::write_map_of(&input, &poses, &own.map())?;
            warn!(
                "{name} shares no verified place with {}: it is left out of the merged map, and written apart ({}, {points} points)",
                dirs[0].display(),
                own.root.display()
            );
            Some(own.map())
        };
        let reported = session_frames(&dir, range.start, &reader, range.clone());
        merged.push((
            s,
            MergedSession {
                name,
                dir: absolute(&dir),
                recording: absolute(&recording),
                frames: (!range.is_empty()).then(|| [range.start, range.end - 1]),
                first_time_s: (!range.is_empty()).then(|| reader.timestamp(range.start)),
                last_time_s: (!range.is_empty()).then(|| reader.timestamp(range.end - 1)),
                joined,
                trajectory: own.trajectory(),
                map,
                frames_reported: reported.as_ref().map(Vec::len),
            },
        ));
        frames.extend(reported.into_iter().flatten());
    }
    merged.sort_by_key(|(s, _)| *s);
    let sessions: Vec<MergedSession> = merged.into_iter().map(|(_, m)| m).collect();
    let mut input = input_json(&out, reader.info())?;
    input["sessions"] = serde_json::to_value(&sessions)
        .map_err(|e| AppError::Usage(format!("cannot describe the merged sessions: {e}")))?;
    write_merged_report(&out, input, &calibration, config, &post, frames)?;
    crate::report::write(out_dir, progress)?;
    Ok(Merged { post, sessions })
}

/// The output directory may not be one of the sessions, nor hold a recording.
fn check_out_dir(dirs: &[PathBuf], out: &OutputDir) -> Result<(), AppError> {
    let target = std::fs::canonicalize(&out.root).ok();
    if let Some(d) = dirs
        .iter()
        .find(|d| target.is_some() && std::fs::canonicalize(d).ok() == target)
    {
        return Err(AppError::Usage(format!(
            "--out {} is one of the sessions to merge ({}): merge into a new directory",
            out.root.display(),
            d.display()
        )));
    }
    if out.holds_recording() {
        return Err(crate::recording::recorder::RecorderError::Exists {
            dir: out.root.clone(),
        }
        .into());
    }
    Ok(())
}

/// A session's odometry, recording and calibration; an error naming what it lacks.
fn open_session(
    dir: &Path,
    calibration: Option<&Path>,
    config: &Config,
) -> Result<Opened, AppError> {
    if !dir.is_dir() {
        return Err(AppError::NoInput(format!(
            "{} is not a directory: merge takes session or replay output directories",
            dir.display()
        )));
    }
    let out = OutputDir::new(dir);
    if out.manifest().is_file() && !Manifest::load(&out.manifest())?.complete {
        return Err(AppError::NoInput(format!(
            "{} did not end cleanly: finish it first with `kinectd adjust {}`",
            dir.display(),
            dir.display()
        )));
    }
    if !out.odometry().is_file() {
        return Err(AppError::NoInput(format!(
            "{} has no odometry.tum: run `kinectd replay` or `kinectd capture` into it first",
            dir.display()
        )));
    }
    let recording = super::adjust::recording_of(dir)?;
    let kind = replay::detect(&recording)?;
    let calibration = super::calibration::resolve(calibration, Some(&recording), kind)?;
    let reader = replay::open_reader(&recording, &config.replay)?;
    let odometry = SessionOdometry::read(&out).map_err(PostSessionError::from)?;
    Ok(Opened {
        dir: dir.to_owned(),
        name: out.name(),
        recording,
        reader,
        calibration,
        odometry,
    })
}

/// Each session's outputs go to `sessions/NAME/`: names must differ.
fn check_names(sessions: &[Opened]) -> Result<(), AppError> {
    for (k, a) in sessions.iter().enumerate() {
        if let Some(b) = sessions[..k].iter().find(|b| b.name == a.name) {
            return Err(AppError::Usage(format!(
                "{} and {} are both named {}: each merged session's outputs go to sessions/NAME/ \
                 (a session named twice, or two sessions of one name: rename one)",
                b.dir.display(),
                a.dir.display(),
                a.name
            )));
        }
    }
    Ok(())
}

/// The post-session stage works through one sensor model: the sessions'
/// calibrations must be the same.
fn one_calibration(sessions: &[Opened]) -> Result<Calibration, AppError> {
    let first = &sessions[0];
    if let Some(other) = sessions[1..]
        .iter()
        .find(|s| !s.calibration.same_values(&first.calibration))
    {
        return Err(AppError::NoInput(format!(
            "{} and {} were made with different calibrations ({}; {}): merge joins sessions of \
             one sensor, calibrated once (--calibration FILE uses one file for all)",
            first.dir.display(),
            other.dir.display(),
            first.calibration.origin,
            other.calibration.origin
        )));
    }
    Ok(first.calibration.clone())
}

fn first_time(s: &Opened) -> f64 {
    match s.reader.len() {
        0 => f64::INFINITY,
        _ => s.reader.timestamp(0),
    }
}

/// The sessions, in time `order`, must follow each other: two that overlap
/// in time are not of one sensor, one after another (or are one session
/// given twice).
fn check_times(sessions: &[Opened], order: &[usize]) -> Result<(), AppError> {
    let span = |s: &Opened| {
        let n = s.reader.len();
        (n > 0).then(|| (s.reader.timestamp(0), s.reader.timestamp(n - 1)))
    };
    let spans: Vec<(usize, (f64, f64))> = order
        .iter()
        .filter_map(|&k| Some((k, span(&sessions[k])?)))
        .collect();
    for w in spans.windows(2) {
        let ((a, (a0, a1)), (b, (b0, b1))) = (w[0], w[1]);
        if b0 <= a1 + crate::trajectory::SAME_FRAME_S {
            return Err(AppError::NoInput(format!(
                "{} ({a0:.3}–{a1:.3} s) and {} ({b0:.3}–{b1:.3} s) overlap in time: merge joins \
                 sessions recorded one after another",
                sessions[a].dir.display(),
                sessions[b].dir.display()
            )));
        }
    }
    Ok(())
}

/// The sessions' odometries as one (in time order; `true` marks the first
/// named, whose gauge holds the merge): every pose as it is, each graph's
/// vertex ids moved past the ones before it. The other sessions' gauges
/// (a `FIX` of their own) are dropped: one gauge holds the whole.
fn side_by_side(odometries: Vec<(bool, SessionOdometry)>) -> SessionOdometry {
    let mut poses = Vec::new();
    let mut graph = PoseGraph::default();
    let mut offset = 0;
    for (first, o) in odometries {
        poses.extend(o.poses);
        let g = o.graph;
        if first {
            graph.fixed = g.gauge().map(|f| f + offset);
        }
        let next = g.vertices.iter().map(|v| v.id + 1).max().unwrap_or(0);
        graph.vertices.extend(g.vertices.iter().map(|v| Vertex {
            id: v.id + offset,
            ..*v
        }));
        graph.edges.extend(g.edges.iter().map(|e| Edge {
            from: e.from + offset,
            to: e.to + offset,
            ..*e
        }));
        offset += next;
    }
    poses.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp));
    graph
        .vertices
        .sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp));
    SessionOdometry {
        poses,
        graph,
        ..SessionOdometry::default()
    }
}

/// The frame lines of the session in `dir`'s report.json, renumbered to the
/// merge's frames (`start` + its frame in `range` of `reader`, by time); a
/// line of a frame the recording does not have is left out. `None` when it
/// has no report.json that can be read.
fn session_frames(
    dir: &Path,
    start: usize,
    reader: &dyn FrameReader,
    range: std::ops::Range<usize>,
) -> Option<Vec<FrameReport>> {
    let path = OutputDir::new(dir).report();
    let report = match crate::report::json::read(&path) {
        Ok(r) => r,
        Err(e) => {
            warn!(
                "{e}: the merged report has no frame lines of {}",
                dir.display()
            );
            return None;
        }
    };
    let times: Vec<f64> = range.clone().map(|k| reader.timestamp(k)).collect();
    let renumbered: rustc_hash::FxHashMap<usize, usize> = report
        .frames
        .iter()
        .filter_map(|f| Some((f.index, start + at_time(&times, |&t| t, f.timestamp)?)))
        .collect();
    Some(
        report
            .frames
            .into_iter()
            .filter_map(|mut f| {
                f.index = *renumbered.get(&f.index)?;
                f.reference = f.reference.and_then(|r| renumbered.get(&r).copied());
                if let Some(Relocalisation::Relocalised {
                    keyframe,
                    session: None,
                    ..
                }) = &mut f.relocalisation
                {
                    if let Some(&k) = renumbered.get(keyframe) {
                        *keyframe = k;
                    }
                }
                Some(f)
            })
            .collect(),
    )
}

/// A joined session's map from an earlier merge, apart then, is no longer one.
fn remove_stale(path: &Path) -> Result<(), AppError> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(AppError::Output {
            path: path.to_owned(),
            source: e,
        }),
        _ => Ok(()),
    }
}

fn absolute(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_owned())
}
