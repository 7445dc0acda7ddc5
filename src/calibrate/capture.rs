//! `kinectd capture --calibration-views DIR`: captures a calibration-views
//! directory ([`super::views`]) from a live sensor.
//!
//! The Kinect streams one video format at a time, so each view is taken in
//! two halves: in RGB mode the board must be found in the colour image and
//! held still (its corners within [`CaptureOptions::still_px`] over
//! [`CaptureOptions::still_frames`] frames); then the video mode switches to
//! IR, where the board must be found again and held still. Depth streams in
//! both modes, so the depth on the board's IR outline before and after the
//! switch tells whether the board moved in between: then the view is
//! discarded. With the projector covered (for a clean IR image) there is no
//! depth to compare: the view is kept on the two halves' own stillness, and
//! the progress line says so. A view whose colour corners are close to an earlier view's is
//! not kept either (the calibration needs different poses). What is kept:
//! `color/NNN.png`, `ir/NNN.png` (8-bit, 640×488) and `depth/NNN.pgm` (the
//! raw disparity taken with the IR view).
//!
//! After each view the coverage of each image (the share of an 8 × 6 grid
//! of cells that some view's corners fall in) says where the board has not
//! been yet.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::Vector2;

use super::board::{find_corners, Grey};
use super::views::write_png;
use super::zhang::Board;
use crate::frame::pnm;
use crate::frame::RAW_DISPARITY_NO_DATA;
use crate::frame::{DepthImage, RgbImage};
use crate::source::acquisition::VideoMode;
use crate::source::{FrameSource, SourceError};

/// How views are taken.
#[derive(Debug, Clone, Copy)]
pub struct CaptureOptions {
    pub board: Board,
    /// Stop after this many views.
    pub views: usize,
    /// Largest corner motion, pixels, between frames of a still board.
    pub still_px: f64,
    /// Consecutive frames the board must be found and still in each mode.
    pub still_frames: usize,
    /// Frames after a mode switch before the board is looked for (exposure).
    pub settle_frames: usize,
    /// Frames to find the board in IR after the colour half before the
    /// view is given up.
    pub ir_patience_frames: usize,
    /// Largest median change of raw disparity on the board across the
    /// switch for the board to count as unmoved.
    pub depth_change: f64,
    /// Smallest mean corner distance, pixels, from every earlier view.
    pub new_pose_px: f64,
}

impl CaptureOptions {
    pub fn new(board: Board, views: usize) -> Self {
        Self {
            board,
            views,
            still_px: 1.0,
            still_frames: 3,
            settle_frames: 3,
            ir_patience_frames: 150,
            depth_change: 2.0,
            new_pose_px: 15.0,
        }
    }
}

/// Why capturing stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("cannot open the sensor in {mode} mode: {reason}")]
    Open { mode: String, reason: String },
    #[error("{} already holds calibration views; choose a new directory", dir.display())]
    NotEmpty { dir: PathBuf },
    #[error(transparent)]
    Write(#[from] crate::io::WriteError),
}

/// What was captured.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureSummary {
    pub views: usize,
    /// Share of the colour and the IR image the views' corners cover.
    pub coverage: [f64; 2],
    /// Views given up, with why.
    pub discarded: Vec<String>,
    /// The sensor ended (a recording's end, or an unplugged device): why.
    pub ended: Option<String>,
}

/// Cells of an image the views' corners have fallen in.
struct Coverage {
    width: usize,
    height: usize,
    cells: [[bool; 8]; 6],
}

impl Coverage {
    fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            cells: [[false; 8]; 6],
        }
    }

    fn add(&mut self, corners: &[Vector2<f64>]) {
        for c in corners {
            let col = (c.x / self.width as f64 * 8.0).floor().clamp(0.0, 7.0) as usize;
            let row = (c.y / self.height as f64 * 6.0).floor().clamp(0.0, 5.0) as usize;
            self.cells[row][col] = true;
        }
    }

    fn share(&self) -> f64 {
        self.cells.iter().flatten().filter(|c| **c).count() as f64 / 48.0
    }
}

/// A frame's depth and video images, and the board's corners in the video image.
type Found = (DepthImage, RgbImage, Vec<Vector2<f64>>);

/// The board found in `frame`'s video image, held still over
/// `still_frames` frames of `source`, and that frame; `None` when the
/// source ends, stop is set, or `patience` frames pass first.
fn still_board(
    source: &mut dyn FrameSource,
    options: &CaptureOptions,
    patience: Option<usize>,
    stop: &AtomicBool,
) -> Result<Option<Found>, SourceError> {
    for _ in 0..options.settle_frames {
        if source.next_frame()?.is_none() {
            return Ok(None);
        }
    }
    let mut previous: Option<Vec<Vector2<f64>>> = None;
    let mut still = 0;
    let mut seen = 0;
    while !stop.load(Ordering::Relaxed) {
        if patience.is_some_and(|p| seen >= p) {
            return Ok(None);
        }
        let Some(frame) = source.next_frame()? else {
            return Ok(None);
        };
        seen += 1;
        // A depth-only frame (the video stream stalled) shows no board.
        let Some(video) = frame.rgb else {
            previous = None;
            still = 0;
            continue;
        };
        let grey = Grey::from_rgb(video.width, video.height, &video.data);
        let Ok(corners) = find_corners(&grey, &options.board) else {
            previous = None;
            still = 0;
            continue;
        };
        still = match &previous {
            Some(p) if max_motion(p, &corners) <= options.still_px => still + 1,
            _ => 1,
        };
        previous = Some(corners.clone());
        if still >= options.still_frames {
            return Ok(Some((frame.depth, video, corners)));
        }
    }
    Ok(None)
}

fn max_motion(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).norm())
        .fold(0.0, f64::max)
}

fn mean_motion(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> f64 {
    a.iter().zip(b).map(|(p, q)| (p - q).norm()).sum::<f64>() / a.len().max(1) as f64
}

/// The median change of raw disparity between `a` and `b` inside the box
/// of `corners` (IR pixels; the depth image's offset of a few pixels does
/// not matter for a box), over pixels with data in both.
fn depth_change(a: &DepthImage, b: &DepthImage, corners: &[Vector2<f64>]) -> Option<f64> {
    let (mut lo, mut hi) = (
        Vector2::repeat(f64::INFINITY),
        Vector2::repeat(f64::NEG_INFINITY),
    );
    for c in corners {
        lo = lo.inf(c);
        hi = hi.sup(c);
    }
    let (w, h) = (a.width.min(b.width), a.height.min(b.height));
    let mut changes = Vec::new();
    for v in (lo.y.max(0.0) as usize..(hi.y.ceil() as usize).min(h)).step_by(2) {
        for u in (lo.x.max(0.0) as usize..(hi.x.ceil() as usize).min(w)).step_by(2) {
            let (da, db) = (a.data[v * a.width + u], b.data[v * b.width + u]);
            if da < RAW_DISPARITY_NO_DATA && db < RAW_DISPARITY_NO_DATA {
                changes.push((f64::from(da) - f64::from(db)).abs());
            }
        }
    }
    if changes.len() < 50 {
        return None;
    }
    changes.sort_by(f64::total_cmp);
    Some(changes[changes.len() / 2])
}

/// Captures views into `dir` until `options.views` are kept, the sensor
/// ends or `stop` is set. `open` opens the sensor in a video mode (closing
/// the previous source switches the mode); `progress` hears each event.
pub fn capture_views(
    open: &mut dyn FnMut(VideoMode) -> Result<Box<dyn FrameSource>, String>,
    dir: &Path,
    options: &CaptureOptions,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&str),
) -> Result<CaptureSummary, CaptureError> {
    let folders = ["color", "ir", "depth"].map(|f| dir.join(f));
    if folders.iter().any(|f| f.is_dir()) {
        return Err(CaptureError::NotEmpty {
            dir: dir.to_owned(),
        });
    }
    for f in &folders {
        std::fs::create_dir_all(f).map_err(|source| crate::io::WriteError {
            path: f.clone(),
            source,
        })?;
    }
    let opened = |open: &mut dyn FnMut(VideoMode) -> Result<Box<dyn FrameSource>, String>,
                  mode: VideoMode| {
        open(mode).map_err(|reason| CaptureError::Open {
            mode: String::from(mode),
            reason,
        })
    };
    let mut summary = CaptureSummary {
        views: 0,
        coverage: [0.0; 2],
        discarded: Vec::new(),
        ended: None,
    };
    let mut kept: Vec<Vec<Vector2<f64>>> = Vec::new();
    let mut coverage: Option<[Coverage; 2]> = None;
    let discard = |summary: &mut CaptureSummary, why: String, progress: &mut dyn FnMut(&str)| {
        progress(&format!("view not kept: {why}"));
        summary.discarded.push(why);
    };
    while summary.views < options.views && !stop.load(Ordering::Relaxed) {
        progress(&format!(
            "view {}: hold the board still in front of the sensor (colour)",
            summary.views + 1
        ));
        let color = {
            let mut source = opened(open, VideoMode::Rgb)?;
            still_board(source.as_mut(), options, None, stop)
        };
        let (color_depth, color_video, color_corners) = match color {
            Ok(Some(found)) => found,
            Ok(None) if stop.load(Ordering::Relaxed) => break,
            Ok(None) => {
                summary.ended = Some("the sensor's stream ended".into());
                break;
            }
            Err(e) => {
                summary.ended = Some(e.to_string());
                break;
            }
        };
        if let Some(d) = kept
            .iter()
            .map(|k| mean_motion(k, &color_corners))
            .reduce(f64::min)
        {
            if d < options.new_pose_px {
                discard(
                    &mut summary,
                    format!(
                        "the board is within {d:.0} px of an earlier view: move it to a new pose"
                    ),
                    progress,
                );
                continue;
            }
        }
        progress("  colour found; switching to IR: keep holding it still");
        let ir = {
            let mut source = opened(open, VideoMode::Ir)?;
            still_board(
                source.as_mut(),
                options,
                Some(options.ir_patience_frames),
                stop,
            )
        };
        let ir = match ir {
            Ok(found) => found,
            Err(e) => {
                summary.ended = Some(e.to_string());
                break;
            }
        };
        let Some((ir_depth, ir_video, ir_corners)) = ir else {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            discard(
                &mut summary,
                format!(
                    "the board was not found still in IR within {} frames (cover the projector and light the board with an IR lamp or daylight)",
                    options.ir_patience_frames
                ),
                progress,
            );
            continue;
        };
        match depth_change(&color_depth, &ir_depth, &ir_corners) {
            Some(change) if change <= options.depth_change => {}
            Some(change) => {
                discard(
                    &mut summary,
                    format!("the board moved during the switch (disparity changed by {change:.1} on it)"),
                    progress,
                );
                continue;
            }
            // The projector covered for the IR view: the view still serves
            // the cameras and the pair, and gives no depth samples.
            None => progress(
                "  no depth on the board (projector covered?): kept for the cameras, without the check that it stayed still across the switch",
            ),
        }
        let stem = format!("{:03}", summary.views);
        save_png(&folders[0].join(format!("{stem}.png")), &color_video, false)?;
        save_png(&folders[1].join(format!("{stem}.png")), &ir_video, true)?;
        pnm::write_disparity_pgm(&folders[2].join(format!("{stem}.pgm")), &ir_depth)?;
        let cov = coverage.get_or_insert_with(|| {
            [
                Coverage::new(color_video.width, color_video.height),
                Coverage::new(ir_video.width, ir_video.height),
            ]
        });
        cov[0].add(&color_corners);
        cov[1].add(&ir_corners);
        summary.coverage = [cov[0].share(), cov[1].share()];
        kept.push(color_corners);
        summary.views += 1;
        progress(&format!(
            "view {stem} kept ({} of {}): the views cover {:.0} % of the colour image and {:.0} % of the IR image",
            summary.views,
            options.views,
            100.0 * summary.coverage[0],
            100.0 * summary.coverage[1]
        ));
    }
    Ok(summary)
}

/// Writes a video image as PNG: RGB, or (IR, kept as grey RGB by the
/// driver) its first channel as 8-bit grey.
fn save_png(path: &Path, video: &RgbImage, grey: bool) -> Result<(), crate::io::WriteError> {
    let size = (video.width, video.height);
    if grey {
        let first: Vec<u8> = video.data.chunks_exact(3).map(|p| p[0]).collect();
        write_png(path, &first, size, true)
    } else {
        write_png(path, &video.data, size, false)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::super::render::{Renderer, Truth, View};
    use super::super::testkit::BOARD;
    use super::super::views::{read_color, read_ir};
    use super::*;
    use crate::frame::Frame;
    use crate::frame::{RgbImage, Timestamp};
    use crate::source::{SourceInfo, SourceKind};

    /// A sensor in front of a board that moves through `views`, holding
    /// each for `hold` frames; the clock runs on across mode switches, and
    /// a switch costs `switch` frames.
    struct Scene {
        views: Vec<View>,
        hold: usize,
        switch: usize,
        clock: usize,
    }

    struct Rendered {
        scene: Arc<Mutex<Scene>>,
        mode: VideoMode,
        info: SourceInfo,
    }

    impl FrameSource for Rendered {
        fn info(&self) -> &SourceInfo {
            &self.info
        }

        fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
            let mut scene = self.scene.lock().unwrap();
            let k = scene.clock / scene.hold;
            scene.clock += 1;
            let Some(view) = scene.views.get(k) else {
                return Ok(None);
            };
            let rgb = match self.mode {
                VideoMode::Rgb => view.color.clone(),
                VideoMode::Ir => RgbImage {
                    width: 640,
                    height: 488,
                    data: view
                        .ir
                        .iter()
                        .flat_map(|g| [*g; 3])
                        .collect::<Vec<u8>>()
                        .into(),
                },
            };
            Ok(Some(Frame {
                index: scene.clock,
                timestamp: Timestamp(scene.clock as f64 / 30.0),
                depth_ticks: None,
                rgb_ticks: None,
                rgb_timestamp: Timestamp(scene.clock as f64 / 30.0),
                rgb: Some(rgb),
                depth: view.disparity.clone(),
            }))
        }
    }

    fn run(scene: Scene, views: usize) -> (tempfile::TempDir, CaptureSummary, Vec<View>) {
        let truth: Vec<View> = scene.views.clone();
        let scene = Arc::new(Mutex::new(scene));
        let dir = tempfile::tempdir().unwrap();
        let mut open = |mode: VideoMode| -> Result<Box<dyn FrameSource>, String> {
            let s = Arc::clone(&scene);
            let switch = s.lock().unwrap().switch;
            s.lock().unwrap().clock += switch;
            Ok(Box::new(Rendered {
                scene: s,
                mode,
                info: SourceInfo {
                    kind: SourceKind::Synthetic,
                    path: None,
                    frames: None,
                    unpaired_rgb: 0,
                    unpaired_depth: 0,
                    depth_only: 0,
                    groundtruth: None,
                    live: true,
                    device_serial: None,
                },
            }))
        };
        let stop = AtomicBool::new(false);
        let mut lines = Vec::new();
        let summary = capture_views(
            &mut open,
            &dir.path().join("views"),
            &CaptureOptions::new(BOARD, views),
            &stop,
            &mut |l| lines.push(l.to_owned()),
        )
        .unwrap();
        (dir, summary, truth)
    }

    #[test]
    fn keeps_a_view_per_still_pose_with_both_cameras_of_that_pose() {
        let renderer = Renderer::new(Truth::kinect_like(), BOARD);
        let poses = renderer.random_poses(3, (0.7, 1.2), 11);
        let views: Vec<View> = poses
            .iter()
            .enumerate()
            .map(|(k, p)| renderer.view(p, k as u64))
            .collect();
        let (dir, summary, truth) = run(
            Scene {
                views,
                hold: 30,
                switch: 4,
                clock: 0,
            },
            5,
        );
        assert_eq!(summary.views, 3, "{summary:?}");
        assert!(summary.ended.is_some());
        assert!(
            summary.coverage[0] > 0.1 && summary.coverage[1] > 0.1,
            "{summary:?}"
        );
        let d = dir.path().join("views");
        for (k, view) in truth.iter().enumerate() {
            let stem = format!("{k:03}");
            let color = read_color(&d.join(format!("color/{stem}.png"))).unwrap();
            let ir = read_ir(&d.join(format!("ir/{stem}.png"))).unwrap();
            assert_eq!((ir.width, ir.height), (640, 488));
            // Both halves are of the same pose: the images are the renderer's.
            let expected_color = Grey::from_rgb(640, 480, &truth[k].color.data);
            assert_eq!(color, expected_color, "view {k} colour");
            assert_eq!(
                ir,
                Grey::from_samples(640, 488, &truth[k].ir),
                "view {k} IR"
            );
            let (depth, _) = pnm::read_disparity_pgm(&d.join(format!("depth/{stem}.pgm"))).unwrap();
            assert_eq!(depth.data, view.disparity.data);
        }
    }

    #[test]
    fn a_board_moved_during_the_switch_is_not_kept() {
        let renderer = Renderer::new(Truth::kinect_like(), BOARD);
        let poses = renderer.random_poses(2, (0.7, 1.4), 12);
        let views: Vec<View> = poses
            .iter()
            .enumerate()
            .map(|(k, p)| renderer.view(p, k as u64))
            .collect();
        // Each pose held just long enough for the colour half; the IR half
        // then sees the next pose: its depth differs, so nothing is kept.
        let (_dir, summary, _) = run(
            Scene {
                views,
                hold: 8,
                switch: 1,
                clock: 0,
            },
            5,
        );
        assert_eq!(summary.views, 0, "{summary:?}");
        assert!(
            summary
                .discarded
                .iter()
                .any(|d| d.contains("moved during the switch")),
            "{summary:?}"
        );
    }
}
