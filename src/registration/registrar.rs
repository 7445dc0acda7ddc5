//! The odometry ([`Registrar`]): each frame registered against the
//! reference, the chained pose, the constant-velocity prediction, and the
//! next reference chosen by the motion gate.

use std::time::Instant;

use super::*;

struct Reference {
    frame: std::sync::Arc<RegistrationFrame>,
    world_from_ref: Pose,
}

/// Frame-to-frame registration state.
pub struct Registrar {
    config: RegistrationConfig,
    calibration: Calibration,
    preparer: Preparer,
    reference: Option<Reference>,
    /// Pose and time of the last frame seen (registered or predicted).
    last: Option<(Pose, f64)>,
    /// Poses and times of the frames registered in the velocity window,
    /// oldest first: the velocity is the motion from the first to the last.
    recent: std::collections::VecDeque<(Pose, f64)>,
    /// The last intervals between frames, s: their median is the stream's
    /// frame interval.
    intervals: std::collections::VecDeque<f64>,
    /// Time of the last frame that registered.
    last_registered_t: Option<f64>,
}

impl Registrar {
    pub fn new(config: RegistrationConfig, calibration: Calibration) -> Self {
        let preparer = Preparer::new(config.clone(), calibration.clone());
        Self {
            config,
            calibration,
            preparer,
            reference: None,
            last: None,
            recent: std::collections::VecDeque::new(),
            intervals: std::collections::VecDeque::new(),
            last_registered_t: None,
        }
    }

    /// The stream's frame interval, s: the median of the last intervals
    /// between frames, taking the one that ends at `t`.
    fn frame_interval(&mut self, t: f64) -> Option<f64> {
        const KEPT: usize = 31;
        if let Some((_, t_last)) = self.last {
            let dt = t - t_last;
            if dt > 0.0 && dt.is_finite() {
                if self.intervals.len() == KEPT {
                    self.intervals.pop_front();
                }
                self.intervals.push_back(dt);
            }
        }
        pair::median_interval(self.intervals.iter().copied())
    }

    /// Takes the registered pose `world_from_camera` at `t` into the
    /// velocity window: the registered frames of the last
    /// `velocity_window_s`, and the one before them.
    fn update_velocity(&mut self, world_from_camera: Pose, t: f64) {
        if self.recent.back().is_some_and(|&(_, last)| t <= last) {
            return;
        }
        self.recent.push_back((world_from_camera, t));
        let window = self.config.velocity_window_s;
        while self.recent.len() > 2 && t - self.recent[1].1 >= window {
            self.recent.pop_front();
        }
    }

    /// The motion over the velocity window (`oldest_from_newest`) and its
    /// length, s; none before two frames have registered.
    fn velocity(&self) -> Option<(Pose, f64)> {
        let (&(oldest, t0), &(newest, t1)) = (self.recent.front()?, self.recent.back()?);
        (t1 > t0).then(|| (renormalized(&(oldest.inverse() * newest)), t1 - t0))
    }

    /// The predicted `world_from_camera` at time `t`: the last motion
    /// extrapolated, up to `max_prediction_s` past the last registered
    /// frame; the last pose from there on, and for a time that goes back.
    fn predict(&self, t: f64) -> Pose {
        let Some((world_from_last, t_last)) = self.last else {
            return Pose::identity();
        };
        let horizon = self.last_registered_t.map_or(t_last, |r| r) + self.config.max_prediction_s;
        match (self.config.initial_guess, self.velocity()) {
            (InitialGuess::ConstantVelocity, Some((motion, dt))) if dt > 0.0 && t > t_last => {
                let until = t.min(horizon);
                if until <= t_last {
                    return world_from_last;
                }
                renormalized(&(world_from_last * scale_motion(&motion, (until - t_last) / dt)))
            }
            _ => world_from_last,
        }
    }

    /// The cloud and cells of a frame whose features were found elsewhere
    /// ([`Preparer::complete`] with this registrar's own preparer).
    pub fn complete(&mut self, frame: &Frame, half: HalfPrepared) -> PreparedFrame {
        self.preparer.complete(frame, half)
    }

    /// Tracking continues from `current`, placed at `world_from_camera` at
    /// time `t`, as if it had just registered there: it becomes the
    /// reference, and the motion before it is forgotten (after a
    /// relocalisation, or a restart in the odometry's own frame).
    pub fn resume_at(
        &mut self,
        current: std::sync::Arc<RegistrationFrame>,
        world_from_camera: Pose,
        t: f64,
    ) {
        self.reference = Some(Reference {
            frame: current,
            world_from_ref: world_from_camera,
        });
        self.last = Some((world_from_camera, t));
        self.last_registered_t = Some(t);
        self.recent.clear();
        self.update_velocity(world_from_camera, t);
    }

    /// The frame the next one is registered against.
    pub fn reference_index(&self) -> Option<usize> {
        self.reference.as_ref().map(|r| r.frame.index)
    }

    /// Prepares and registers one frame.
    pub fn process(&mut self, frame: &Frame) -> FrameRegistration {
        let prepared = self.preparer.prepare(frame);
        self.register(frame, prepared)
    }

    /// Registers `frame`, its features readied by a [`Preparer`] with the
    /// same configuration and calibration, against the reference frame by
    /// [`register_pair`]. `timings.total_ms` is the sum of both steps' wall
    /// times.
    pub fn register(&mut self, frame: &Frame, prepared: PreparedFrame) -> FrameRegistration {
        let start = Instant::now();
        assert_eq!(prepared.index, frame.index, "features of another frame");
        let mut timings = prepared.timings.clone();
        let prepare_ms = timings.total_ms;
        let t = frame.timestamp.0;
        let current =
            std::sync::Arc::new(RegistrationFrame::from_prepared(prepared, t, &mut timings));
        let mut out = FrameRegistration {
            index: current.index,
            timestamp: t,
            method: Method::First,
            depth_only: frame.is_depth_only(),
            world_from_camera: Pose::identity(),
            reference: None,
            ref_from_camera: None,
            covariance: None,
            coarse: None,
            icp: None,
            failure: None,
            weighting: None,
            points: current.points,
            centroids: current.centroids(),
            timings: StageTimings::default(),
            frame: Some(std::sync::Arc::clone(&current)),
            relocalisation: None,
        };
        let Some(reference) = self.reference.take() else {
            self.last = Some((Pose::identity(), t));
            self.reference = Some(Reference {
                frame: current,
                world_from_ref: Pose::identity(),
            });
            timings.total_ms = prepare_ms + ms_since(start);
            out.timings = timings;
            return out;
        };
        out.reference = Some(reference.frame.index);
        let predicted = self.predict(t);
        let guess = reference.world_from_ref.inverse() * predicted;
        let interval = self.frame_interval(t);
        let options = PairOptions {
            frames_apart: pair::frames_apart(
                current.index.saturating_sub(reference.frame.index),
                t - reference.frame.timestamp,
                interval,
            ),
            // The guess is stale once the last registered frame is past
            // the prediction's horizon.
            min_coarse_correspondences: self
                .config
                .required_coarse(t - self.last_registered_t.unwrap_or(t)),
            coarse: None,
        };
        let pair = register_pair(
            &reference.frame,
            &current,
            &guess,
            options,
            &self.config,
            &self.calibration,
            &mut timings,
        );
        out.coarse = pair.coarse;
        out.icp = pair.icp;
        out.weighting = pair.weighting;
        let t_last = self.last.map_or(t, |(_, t_last)| t_last);
        match pair.outcome {
            Ok(relative) => {
                let ref_from_cur = relative.ref_from_cur;
                let world_from_camera = renormalized(&(reference.world_from_ref * ref_from_cur));
                out.method = pair.method;
                out.world_from_camera = world_from_camera;
                out.ref_from_camera = Some(ref_from_cur);
                out.covariance = Some(relative.covariance);
                // After the prediction held still (tracking lost for longer
                // than `max_prediction_s`), the motion since the last
                // predicted pose is not a velocity: start afresh.
                let resumed = self
                    .last_registered_t
                    .is_some_and(|r| t_last - r > self.config.max_prediction_s);
                self.last_registered_t = Some(t);
                if resumed {
                    self.recent.clear();
                }
                self.update_velocity(world_from_camera, t);
                let moved = MotionGate {
                    translation_m: self.config.keyframe_translation_m,
                    rotation_deg: self.config.keyframe_rotation_deg,
                }
                .passed_by(&ref_from_cur);
                self.reference = if moved {
                    Some(Reference {
                        frame: current,
                        world_from_ref: world_from_camera,
                    })
                } else {
                    Some(reference)
                };
            }
            Err(failure) => {
                out.method = Method::Failed;
                out.world_from_camera = predicted;
                out.failure = Some(failure);
                self.reference = Some(reference);
            }
        }
        self.last = Some((out.world_from_camera, t));
        timings.total_ms = prepare_ms + ms_since(start);
        out.timings = timings;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    /// A registrar fed registered poses moving 1 cm a frame along x at
    /// 30 Hz, the fifth 13 mm off (one noisy registration, as at 320×240):
    /// its prediction for the next frame, and the true next pose.
    fn predicted_after_a_noisy_pose(window_s: f64) -> (Pose, Pose) {
        let config = RegistrationConfig {
            velocity_window_s: window_s,
            ..RegistrationConfig::default()
        };
        let mut r = Registrar::new(config, Calibration::kinect_default());
        let at = |k: usize| {
            Pose::from_parts(
                Vector3::new(0.01 * k as f64, 0.0, 0.0).into(),
                UnitQuaternion::identity(),
            )
        };
        let dt = 1.0 / 30.0;
        for k in 0..=5 {
            let mut pose = at(k);
            if k == 5 {
                pose.translation.vector.y += 0.013;
            }
            let t = k as f64 * dt;
            r.update_velocity(pose, t);
            r.last = Some((pose, t));
            r.last_registered_t = Some(t);
        }
        (r.predict(6.0 * dt), at(6))
    }

    #[test]
    fn one_noisy_registration_skews_the_windowed_velocity_by_a_fraction_of_its_error() {
        let skew = |window_s| {
            let (predicted, truth) = predicted_after_a_noisy_pose(window_s);
            (predicted.translation.vector - truth.translation.vector).norm()
        };
        // The last interval alone carries the 13 mm into the next frame
        // (26 mm off); the window over 0.2 s (5 intervals here) a fifth of it.
        let (last_interval, windowed) = (skew(0.0), skew(0.2));
        assert!((last_interval - 0.026).abs() < 1e-9, "{last_interval}");
        assert!((windowed - 0.013 * 1.2).abs() < 1e-9, "{windowed}");
        // A frame with no newer time (delivered twice) leaves it as it was.
        let config = RegistrationConfig::default();
        let mut r = Registrar::new(config, Calibration::kinect_default());
        r.update_velocity(Pose::identity(), 1.0);
        r.update_velocity(Pose::identity(), 1.0);
        assert!(r.velocity().is_none() && r.recent.len() == 1);
    }

    #[test]
    fn a_lost_track_extrapolates_for_max_prediction_s_then_holds_the_pose() {
        let config = RegistrationConfig::default();
        let horizon = config.max_prediction_s;
        let mut r = Registrar::new(config, Calibration::kinect_default());
        let dt = 1.0 / 30.0;
        for k in 0..=5u8 {
            // 1 cm a frame along x: 0.3 m/s.
            let pose = Pose::from_parts(
                Vector3::new(0.01 * f64::from(k), 0.0, 0.0).into(),
                UnitQuaternion::identity(),
            );
            let t = f64::from(k) * dt;
            r.update_velocity(pose, t);
            r.last = Some((pose, t));
            r.last_registered_t = Some(t);
        }
        let t5 = 5.0 * dt;
        let x = |t: f64| r.predict(t).translation.vector.x;
        assert!((x(t5 + horizon) - (0.05 + 0.3 * horizon)).abs() < 1e-9);
        // Ten seconds covered: no flight along the last velocity.
        assert!((x(t5 + 10.0) - x(t5 + horizon)).abs() < 1e-12);
    }
}
