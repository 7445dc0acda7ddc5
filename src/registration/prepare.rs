//! The per-frame work that needs no other frame ([`Preparer`]): the
//! registration cloud and its cells (§2.2.2), SIFT and the keypoints' 3D
//! points (§2.2.1.1, §2.2.1.4), so that it can run on its own thread a
//! frame ahead of the registration.

use std::time::Instant;

use super::*;

/// A frame made ready for registration: its cloud and cells, SIFT features
/// and the keypoints' 3D points. Independent of the registration state, so
/// that a [`Preparer`] can ready frame n + 1 while [`Registrar::register`]
/// works on frame n (nearest-neighbour index, matching, RANSAC, WLS, ICP): the two halves
/// of a frame's work cost about the same.
pub struct PreparedFrame {
    pub(crate) index: usize,
    pub(crate) cells: Vec<cells::Cell>,
    pub(crate) cloud: crate::cloud::Cloud,
    pub(crate) features: Option<std::sync::Arc<FrameFeatures>>,
    pub timings: StageTimings,
}

/// The per-frame work that needs no other frame: the registration cloud and
/// its cells (§2.2.2), SIFT and the keypoints' 3D points (§2.2.1.1,
/// §2.2.1.4). Keeps its buffers between frames.
pub struct Preparer {
    config: RegistrationConfig,
    calibration: Calibration,
    projector: Option<BackProjector>,
    projection: Option<association::ColorProjection>,
    sift: Sift,
    /// SIFT one octave up, for frames that must catch up (made when first needed).
    hurried: Option<Sift>,
}

/// The depths registration uses, metres.
fn depth_range(config: &RegistrationConfig) -> (f32, f32) {
    (config.min_depth_m as f32, config.max_depth_m as f32)
}

impl Preparer {
    pub fn new(config: RegistrationConfig, calibration: Calibration) -> Self {
        let sift = Sift::new(config.coarse.sift.clone());
        Self {
            config,
            calibration,
            projector: None,
            projection: None,
            sift,
            hurried: None,
        }
    }

    /// The frame's registration cloud and its cells (§2.2.2).
    fn geometry(
        &mut self,
        frame: &Frame,
        timings: &mut StageTimings,
    ) -> (Vec<cells::Cell>, crate::cloud::Cloud) {
        let t = Instant::now();
        let projector = BackProjector::reuse(
            &mut self.projector,
            &self.calibration,
            frame.depth.width,
            frame.depth.height,
        );
        let range = depth_range(&self.config);
        let cloud = projector.smoothed_cloud(
            &frame.depth,
            self.config.cloud_stride_px,
            range.0,
            range.1,
            self.config.smoothing_radius_px,
        );
        timings.cloud_ms = ms_since(t);
        let t = Instant::now();
        let noise_at_1m = self.calibration.disparity.depth_sigma_m(1.0);
        let cells = cells::cells(
            &cloud.points,
            self.config.icp.cell_size_m,
            self.config.icp.min_points_per_cell,
            self.config.icp.flatness(noise_at_1m),
            self.config.icp.subdivide_cells,
        );
        timings.cells_ms = ms_since(t);
        (cells, cloud)
    }

    /// SIFT features of the frame and the keypoints' 3D points (§2.2.1.1,
    /// §2.2.1.4); `None` when the coarse step is off, or the frame is
    /// depth-only (then registered by ICP alone, as with a reference
    /// without features).
    pub fn features(&mut self, frame: &Frame, timings: &mut StageTimings) -> Option<FrameFeatures> {
        self.features_with(frame, timings, false)
    }

    /// [`Self::features`]; when `hurry`, the SIFT pyramid starts one octave
    /// up (at most at +1: the image halved), about a third of the work.
    fn features_with(
        &mut self,
        frame: &Frame,
        timings: &mut StageTimings,
        hurry: bool,
    ) -> Option<FrameFeatures> {
        let rgb = frame.rgb.as_ref().filter(|_| self.config.coarse.enabled)?;
        let projector = BackProjector::reuse(
            &mut self.projector,
            &self.calibration,
            frame.depth.width,
            frame.depth.height,
        );
        let range = depth_range(&self.config);
        let t = Instant::now();
        let grey = Plane::from_rgb(rgb.width, rgb.height, &rgb.data);
        let configured = &self.config.coarse.sift;
        let sift = if hurry && configured.first_octave < 1 {
            self.hurried.get_or_insert_with(|| {
                Sift::new(sift::SiftConfig {
                    first_octave: configured.first_octave + 1,
                    ..configured.clone()
                })
            })
        } else {
            &mut self.sift
        };
        let features = sift.detect(&grey);
        timings.sift_ms = ms_since(t);
        let t = Instant::now();
        let color_size = (rgb.width, rgb.height);
        if !self
            .projection
            .as_ref()
            .is_some_and(|p| p.fits(&frame.depth, color_size))
        {
            self.projection = Some(association::ColorProjection::new(
                &self.calibration,
                projector,
                color_size,
            ));
        }
        let projection = self.projection.as_ref().expect("set just above");
        let points = association::keypoint_points(
            features.keypoints.iter().map(|k| (k.x, k.y)),
            &frame.depth,
            projector,
            projection,
            &self.calibration,
            color_size,
            self.config.smoothing_radius_px,
            range,
        );
        timings.association_ms = ms_since(t);
        let colors = features
            .keypoints
            .iter()
            .map(|k| {
                let (u, v) = (k.x.round().max(0.0) as usize, k.y.round().max(0.0) as usize);
                rgb.pixel(u.min(rgb.width - 1), v.min(rgb.height - 1))
            })
            .collect();
        Some(FrameFeatures {
            features,
            points,
            colors,
        })
    }

    /// The frame with its cloud and cells and the given features (computed
    /// earlier by [`Self::features`], or none).
    pub fn prepare_with(
        &mut self,
        frame: &Frame,
        features: Option<std::sync::Arc<FrameFeatures>>,
    ) -> PreparedFrame {
        let start = Instant::now();
        let mut timings = StageTimings::default();
        let (cells, cloud) = self.geometry(frame, &mut timings);
        timings.total_ms = ms_since(start);
        PreparedFrame {
            index: frame.index,
            cells,
            cloud,
            features,
            timings,
        }
    }

    /// One frame ready to be either side of [`register_pair`]: prepared
    /// with `features` when they were computed earlier, else with its own;
    /// the stage times go into `timings`.
    pub fn registration_frame(
        &mut self,
        frame: &Frame,
        features: Option<std::sync::Arc<FrameFeatures>>,
        timings: &mut StageTimings,
    ) -> RegistrationFrame {
        let prepared = match features {
            Some(f) => self.prepare_with(frame, Some(f)),
            None => self.prepare(frame),
        };
        *timings = prepared.timings.clone();
        RegistrationFrame::from_prepared(prepared, frame.timestamp.0, timings)
    }

    /// Makes one frame ready for [`Registrar::register`].
    pub fn prepare(&mut self, frame: &Frame) -> PreparedFrame {
        let half = self.features_of(frame);
        self.complete(frame, half)
    }

    /// The first half of [`Self::prepare`]: SIFT and the keypoints' 3D
    /// points, the part that needs the colour image.
    pub fn features_of(&mut self, frame: &Frame) -> HalfPrepared {
        self.features_of_with(frame, false)
    }

    /// [`Self::features_of`], in a hurry or not (see `Self::features_with`).
    pub fn features_of_with(&mut self, frame: &Frame, hurry: bool) -> HalfPrepared {
        let start = Instant::now();
        let mut timings = StageTimings::default();
        let features = self
            .features_with(frame, &mut timings, hurry)
            .map(std::sync::Arc::new);
        timings.total_ms = ms_since(start);
        HalfPrepared {
            index: frame.index,
            features,
            timings,
        }
    }

    /// The second half: the cloud and its cells. Either half can run on
    /// either stage of the pipeline (see [`crate::pipeline`]); the result
    /// does not depend on which.
    pub fn complete(&mut self, frame: &Frame, half: HalfPrepared) -> PreparedFrame {
        assert_eq!(half.index, frame.index, "features of another frame");
        let mut prepared = self.prepare_with(frame, half.features);
        prepared.timings.sift_ms = half.timings.sift_ms;
        prepared.timings.association_ms = half.timings.association_ms;
        prepared.timings.total_ms += half.timings.total_ms;
        prepared
    }
}

/// A frame with its SIFT features only ([`Preparer::features_of`]).
pub struct HalfPrepared {
    index: usize,
    features: Option<std::sync::Arc<FrameFeatures>>,
    timings: StageTimings,
}
