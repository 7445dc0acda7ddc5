//! The live view's events, built in the writer from what each registration
//! and the odometry log already hold (see [`crate::events`]); only when the
//! status sink says someone may watch.
//!
//! - `frame`: the pose and the registration's statistics, its tracking
//!   state by [`TrackingThresholds`];
//! - `points`: each keyframe (loop closure's rule) as its map samples,
//!   decimated to `view_points_stride_px`; a keyframe that is not one of
//!   the map's kept frames is sampled at that stride directly (1/64 of its
//!   pixels at the default 8);
//! - `image`: the colour and the depth image at a quarter of their size,
//!   every `view_image_interval_s`.

use std::time::{Duration, Instant};

use crate::adjust::map::{FrameSamples, MapConfig};
use crate::adjust::odometry::Pushed;
use crate::calibration::Calibration;
use crate::cloud::BackProjector;
use crate::events::{
    finite_or_none, round, Event, FrameEvent, ImageEvent, ImageKind, Placed, PointsEvent,
    TrackingState,
};
use crate::frame::image::{encode_png, PngSamples};
use crate::frame::Frame;
use crate::progress::{Status, StatusSink};
use crate::registration::{FrameRegistration, Method, Relocalisation};

/// When a registered frame counts as weak rather than tracking.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingThresholds {
    /// Fewer RANSAC inliers than this.
    pub weak_inliers: usize,
    /// An ICP RMSE above this, millimetres.
    pub weak_icp_rmse_mm: f64,
}

impl TrackingThresholds {
    /// The state `r` leaves tracking in: relocalised when it came back
    /// against an earlier keyframe; lost when registration failed (or the
    /// odometry restarted at it);
    /// weak on few inliers, a large ICP residual, or ICP alone (no coarse
    /// pose: SIFT found too little); tracking otherwise.
    pub fn state(&self, r: &FrameRegistration) -> TrackingState {
        match r.relocalisation {
            Some(Relocalisation::Relocalised { .. }) => return TrackingState::Relocalised,
            Some(Relocalisation::Restarted { .. }) => return TrackingState::Lost,
            None => {}
        }
        if r.method == Method::Failed {
            return TrackingState::Lost;
        }
        if r.method == Method::First {
            return TrackingState::Tracking;
        }
        let few_inliers = r
            .coarse
            .as_ref()
            .is_some_and(|c| c.stats.ransac_inliers < self.weak_inliers);
        let loose = r
            .icp
            .as_ref()
            .is_some_and(|i| i.rmse_m * 1e3 > self.weak_icp_rmse_mm);
        if few_inliers || loose || r.method == Method::Icp {
            TrackingState::Weak
        } else {
            TrackingState::Tracking
        }
    }
}

/// The small pictures' size: a quarter of the image's in each direction.
const PICTURE_STEP: usize = 4;

/// Builds and sends the events of each registered frame.
pub(super) struct LiveEvents {
    thresholds: TrackingThresholds,
    calibration: Calibration,
    map: MapConfig,
    points_stride: usize,
    image_interval: Duration,
    last_image: Option<Instant>,
    projector: Option<BackProjector>,
}

impl LiveEvents {
    pub(super) fn new(
        config: &super::PipelineConfig,
        calibration: &Calibration,
        map: &MapConfig,
    ) -> Self {
        Self {
            thresholds: config.tracking(),
            calibration: calibration.clone(),
            map: map.clone(),
            points_stride: config.view_points_stride_px,
            image_interval: Duration::from_secs_f64(config.view_image_interval_s),
            last_image: None,
            projector: None,
        }
    }

    /// The events of `frame`, registered as `r` and taken by the odometry log as `pushed`.
    pub(super) fn send(
        &mut self,
        frame: &Frame,
        r: &FrameRegistration,
        pushed: &Pushed,
        status: &Status,
        sink: &dyn StatusSink,
    ) {
        let pose = Placed::of(&r.world_from_camera);
        sink.event(&Event::Frame(FrameEvent {
            index: r.index,
            time: r.timestamp,
            state: self.thresholds.state(r),
            pose,
            inliers: r.coarse.as_ref().map(|c| c.stats.ransac_inliers),
            icp_rmse_mm: r
                .icp
                .as_ref()
                .and_then(|i| finite_or_none(round(i.rmse_m * 1e3, 100.0))),
            method: r.method.name().to_owned(),
            fps: round(status.fps_registered(), 10.0),
            drops: status.drops,
            frames_in: status.frames_in,
            elapsed_s: round(status.elapsed.as_secs_f64(), 100.0),
        }));
        if pushed.keyframe && frame.rgb.is_some() {
            let points = self.points(frame, pushed.samples.as_deref());
            sink.event(&Event::Points(PointsEvent {
                index: r.index,
                pose,
                xyz_mm: points
                    .iter()
                    .flat_map(|(p, _)| p.map(|v| (v * 1e3).round() as i32))
                    .collect(),
                rgb: points.iter().flat_map(|(_, c)| *c).collect(),
            }));
        }
        if self
            .last_image
            .is_none_or(|t| t.elapsed() >= self.image_interval)
        {
            self.last_image = Some(Instant::now());
            for picture in self.pictures(frame) {
                sink.event(&Event::Image(picture));
            }
        }
    }

    /// A keyframe's points: its map samples decimated when the stride
    /// divides, else sampled at the view's stride.
    fn points(&mut self, frame: &Frame, kept: Option<&FrameSamples>) -> Vec<([f32; 3], [u8; 3])> {
        let (w, h) = (frame.depth.width, frame.depth.height);
        let stride = self.points_stride.max(1);
        let p = BackProjector::reuse(&mut self.projector, &self.calibration, w, h);
        if let Some(s) = kept.filter(|s| stride % s.stride() == 0) {
            return s.camera_points(stride / s.stride(), p.rays());
        }
        let config = MapConfig {
            stride_px: stride,
            ..self.map.clone()
        };
        FrameSamples::of(frame, &self.calibration, &config, &mut self.projector)
            .camera_points(1, self.projector.as_ref().expect("made above").rays())
    }

    /// The colour image and the depth image at a quarter of their size.
    fn pictures(&mut self, frame: &Frame) -> Vec<ImageEvent> {
        let mut pictures = Vec::with_capacity(2);
        let base64 = |png: Vec<u8>| {
            use base64::Engine;
            base64::engine::general_purpose::STANDARD.encode(png)
        };
        if let Some(rgb) = &frame.rgb {
            let (w, h) = (
                rgb.width.div_ceil(PICTURE_STEP),
                rgb.height.div_ceil(PICTURE_STEP),
            );
            let mut data = Vec::with_capacity(w * h * 3);
            for v in (0..rgb.height).step_by(PICTURE_STEP) {
                for u in (0..rgb.width).step_by(PICTURE_STEP) {
                    data.extend_from_slice(&rgb.pixel(u, v));
                }
            }
            pictures.push(ImageEvent {
                kind: ImageKind::Colour,
                index: frame.index,
                width: w,
                height: h,
                png: base64(encode_png(PngSamples::Rgb8(&data), w, h)),
            });
        }
        let depth = &frame.depth;
        let p = BackProjector::reuse(
            &mut self.projector,
            &self.calibration,
            depth.width,
            depth.height,
        );
        let (near, far) = (self.map.min_depth_m as f32, self.map.max_depth_m as f32);
        let (w, h) = (
            depth.width.div_ceil(PICTURE_STEP),
            depth.height.div_ceil(PICTURE_STEP),
        );
        let mut grey = Vec::with_capacity(w * h);
        for v in (0..depth.height).step_by(PICTURE_STEP) {
            for u in (0..depth.width).step_by(PICTURE_STEP) {
                let z = p.depth_m(depth, v * depth.width + u);
                // Near bright, far dim, nothing black.
                let shade = if z > 0.0 {
                    let f = ((z - near) / (far - near).max(1e-3)).clamp(0.0, 1.0);
                    (255.0 - 200.0 * f) as u8
                } else {
                    0
                };
                grey.push(shade);
            }
        }
        pictures.push(ImageEvent {
            kind: ImageKind::Depth,
            index: frame.index,
            width: w,
            height: h,
            png: base64(encode_png(PngSamples::Grey8(&grey), w, h)),
        });
        pictures
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adjust::map::SessionSamples;

    fn synthetic_frame() -> (Frame, Calibration) {
        let source = crate::source::synthetic::SyntheticSource::new(
            &crate::source::synthetic::SyntheticConfig {
                frames: 1,
                ..Default::default()
            },
        )
        .unwrap();
        (source.render(0), source.calibration().clone())
    }

    #[test]
    fn a_keyframe_s_decimated_samples_are_its_points_at_the_view_stride() {
        let (frame, calibration) = synthetic_frame();
        let map = MapConfig::default();
        let mut session = SessionSamples::new(&map, &calibration);
        let kept = session
            .offer(&frame, &nalgebra::Isometry3::identity())
            .expect("the first frame is one of the map's");
        let config = super::super::PipelineConfig::default();
        let mut live = LiveEvents::new(&config, &calibration, &map);
        let decimated = live.points(&frame, Some(&kept));
        let direct = live.points(&frame, None);
        assert!(decimated.len() > 1000, "{} points", decimated.len());
        assert_eq!(decimated, direct, "the same pixels, the same points");
        // In the camera's frame, in front of it and within the map's range.
        assert!(decimated
            .iter()
            .all(|(p, _)| p[2] >= map.min_depth_m as f32 && p[2] <= map.max_depth_m as f32));
    }

    #[test]
    fn pictures_are_a_quarter_of_the_images_and_decode() {
        let (frame, calibration) = synthetic_frame();
        let config = super::super::PipelineConfig::default();
        let mut live = LiveEvents::new(&config, &calibration, &MapConfig::default());
        let pictures = live.pictures(&frame);
        assert_eq!(pictures.len(), 2);
        for p in &pictures {
            assert_eq!((p.width, p.height), (160, 120));
            use base64::Engine;
            let png = base64::engine::general_purpose::STANDARD
                .decode(&p.png)
                .unwrap();
            let decoder = png::Decoder::new(std::io::Cursor::new(png));
            let info = decoder.read_info().unwrap();
            assert_eq!((info.info().width, info.info().height), (160, 120));
        }
    }

    #[test]
    fn a_frame_back_at_an_earlier_keyframe_is_relocalised_and_a_restart_is_lost() {
        let (frame, calibration) = synthetic_frame();
        let mut r = crate::registration::Registrar::new(
            crate::registration::RegistrationConfig::default(),
            calibration,
        )
        .process(&frame);
        let thresholds = super::super::PipelineConfig::default().tracking();
        assert_eq!(thresholds.state(&r), TrackingState::Tracking);
        r.relocalisation = Some(Relocalisation::Relocalised {
            keyframe: 3,
            lost_s: 2.0,
            checks: 1,
            session: None,
        });
        assert_eq!(thresholds.state(&r), TrackingState::Relocalised);
        r.relocalisation = Some(Relocalisation::Restarted { lost_s: 1.0 });
        assert_eq!(thresholds.state(&r), TrackingState::Lost);
        // The frame event's name for it, as the page colours it.
        assert_eq!(
            serde_json::to_string(&TrackingState::Relocalised).unwrap(),
            "\"relocalised\""
        );
    }
}
