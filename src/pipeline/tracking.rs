//! The live tracker: the odometry ([`Registrar`]) and, when it loses its
//! way, live relocalisation ([`Relocaliser`]), on the registration thread.
//!
//! - **Lost.** A frame whose registration against the reference failed. A
//!   frame without usable data (a covered sensor: no depth, a black image)
//!   cannot register against anything: it stays lost, and looks for
//!   nothing.
//! - **Looking for a place.** A frame with data looks, within the live
//!   budget (`[pipeline.relocalise] checks_per_frame`), when it is lost;
//!   when tracking has been weak for `weak_after_s`; and, every
//!   `restarted_interval_s`, while the odometry runs in its own frame.
//! - **Relocalised.** A place verifies: the frame's pose is the keyframe's
//!   times the verified relative pose, so the odometry continues in the
//!   session's world frame from this frame; its graph edge is from that
//!   keyframe. report.json, the status and the live view mark it.
//! - **Restarted.** Lost for `restart_after_s` on frames with data and no
//!   known place found (the camera came back somewhere the session has not
//!   seen): the odometry starts again from this frame, at the last pose
//!   held, as a new station with no edge (the graph's second component),
//!   and keeps looking for a known place; when it finds one, the rest of
//!   the session is in the world frame again, and the post-session stage
//!   joins the stretch in between through that edge (or through a loop it
//!   finds). Frames placed in the restarted frame are not places.

use std::sync::Arc;

use tracing::{info, warn};

use super::live::TrackingThresholds;
use crate::adjust::loop_closure::LoopClosureConfig;
use crate::adjust::relocalise::{PriorPlaces, RelocaliseConfig, Relocaliser};
use crate::calibration::Calibration;
use crate::events::TrackingState;
use crate::frame::Frame;
use crate::geometry::se3::renormalized;
use crate::registration::{
    FrameRegistration, HalfPrepared, Method, PreparedFrame, Registrar, RegistrationConfig,
    RegistrationFrame, Relocalisation,
};

/// What the tracker needs besides the registration's own settings.
pub(super) struct TrackingSettings<'a> {
    pub relocalise: &'a RelocaliseConfig,
    pub loop_closure: &'a LoopClosureConfig,
    pub thresholds: TrackingThresholds,
    /// An earlier session's keyframes, to continue in its map
    /// (`--continue`): the odometry runs in its own frame until a frame
    /// relocalises against one of them, and in that session's from there.
    pub prior: Option<PriorPlaces>,
}

/// The odometry and its relocalisation; see the module docs.
pub(super) struct Tracker {
    registrar: Registrar,
    relocaliser: Option<Relocaliser>,
    registration: RegistrationConfig,
    thresholds: TrackingThresholds,
    /// The first failed frame since tracking last held, and the first of
    /// them with data, s.
    failed_since: Option<f64>,
    data_since: Option<f64>,
    /// Since when tracking has been weak, s.
    weak_since: Option<f64>,
    /// Since when the odometry has run in its own frame, s.
    restarted: Option<f64>,
    last_look: f64,
    /// Continuing an earlier session's map, not joined to it yet.
    continuing: bool,
    first: bool,
}

impl Tracker {
    pub fn new(
        registration: &RegistrationConfig,
        calibration: &Calibration,
        settings: TrackingSettings<'_>,
    ) -> Self {
        let continuing = settings.prior.is_some();
        // Continuing needs the places even with relocalisation off.
        let relocaliser = (settings.relocalise.enabled || continuing).then(|| {
            let mut r = Relocaliser::new(
                settings.relocalise,
                settings.loop_closure,
                registration,
                calibration,
            );
            if let Some(prior) = settings.prior {
                r.add_prior(prior);
            }
            r
        });
        Self {
            registrar: Registrar::new(registration.clone(), calibration.clone()),
            relocaliser,
            registration: registration.clone(),
            thresholds: settings.thresholds,
            failed_since: None,
            data_since: None,
            weak_since: None,
            restarted: None,
            last_look: f64::NEG_INFINITY,
            continuing,
            first: true,
        }
    }

    /// [`Registrar::complete`].
    pub fn complete(&mut self, frame: &Frame, half: HalfPrepared) -> PreparedFrame {
        self.registrar.complete(frame, half)
    }

    /// Registers `frame` against the reference and, when tracking is lost
    /// or weak, against the places found for it.
    pub fn register(&mut self, frame: &Frame, prepared: PreparedFrame) -> FrameRegistration {
        let exclude = self.registrar.reference_index();
        let mut r = self.registrar.register(frame, prepared);
        let (Some(places), Some(current)) = (self.relocaliser.as_mut(), r.frame.clone()) else {
            return r;
        };
        let t = r.timestamp;
        if std::mem::take(&mut self.first) && self.continuing {
            // Its own frame until it sees a place of the earlier session.
            self.restarted = Some(t);
        }
        let usable = current.has_usable_data(&self.registration);
        let failed = r.method == Method::Failed;
        if failed {
            self.failed_since.get_or_insert(t);
            if usable {
                self.data_since.get_or_insert(t);
            }
        } else {
            self.failed_since = None;
            self.data_since = None;
        }
        if !failed && self.thresholds.state(&r) == TrackingState::Weak {
            self.weak_since.get_or_insert(t);
        } else {
            self.weak_since = None;
        }
        let config = places.config();
        let (weak_after_s, restart_after_s, restarted_interval_s) = (
            config.weak_after_s,
            config.restart_after_s,
            config.restarted_interval_s,
        );
        let looking = usable
            && (failed
                || self.weak_since.is_some_and(|s| t - s >= weak_after_s)
                || (self.restarted.is_some() && t - self.last_look >= restarted_interval_s));
        if looking {
            self.last_look = t;
            let started = std::time::Instant::now();
            let found = places.find(&current, &r.world_from_camera, exclude);
            let ms = started.elapsed().as_secs_f64() * 1e3;
            r.timings.relocalise_ms = ms;
            r.timings.total_ms += ms;
            if let Some(found) = found {
                let since = [self.failed_since, self.weak_since, self.restarted]
                    .into_iter()
                    .flatten()
                    .fold(t, f64::min);
                let world_from_camera =
                    renormalized(&(found.world_from_keyframe * found.verified.ref_from_cur));
                r.relocalisation = Some(Relocalisation::Relocalised {
                    keyframe: found.keyframe,
                    lost_s: t - since,
                    checks: places.checks(),
                    session: found.session.clone(),
                });
                match &found.session {
                    // Joined to the earlier session's map: this frame holds
                    // its frame (the gauge). Its keyframe is no station of
                    // this graph, so the frame keeps its own edge when it
                    // registered (the frames before are then adjusted into
                    // that map too), and starts the graph there when not.
                    Some(session) => {
                        info!(
                            frame = r.index,
                            keyframe = found.keyframe,
                            "continuing {session}'s map: frame {} is at its keyframe {}'s place",
                            r.index,
                            found.keyframe
                        );
                        if failed {
                            r.reference = None;
                            r.ref_from_camera = None;
                            r.covariance = None;
                        }
                        self.continuing = false;
                    }
                    None => {
                        info!(
                            frame = r.index,
                            keyframe = found.keyframe,
                            "relocalised after {:.2} s ({} places checked)",
                            t - since,
                            places.checks()
                        );
                        r.reference = Some(found.keyframe);
                        r.ref_from_camera = Some(found.verified.ref_from_cur);
                        r.covariance = Some(found.verified.covariance);
                    }
                }
                if failed || found.session.is_none() {
                    r.method = found.method;
                    r.failure = None;
                }
                r.world_from_camera = world_from_camera;
                places.reset();
                places.offer(&current, &world_from_camera);
                self.resume(current, &r);
                return r;
            }
        }
        if failed && self.data_since.is_some_and(|s| t - s >= restart_after_s) {
            let lost_s = t - self.failed_since.unwrap_or(t);
            warn!(
                frame = r.index,
                "tracking lost for {lost_s:.1} s and no known place found: the odometry starts \
                 again from this frame in its own frame, until a known place joins it"
            );
            r.relocalisation = Some(Relocalisation::Restarted { lost_s });
            r.method = Method::First;
            r.failure = None;
            r.reference = None;
            r.ref_from_camera = None;
            r.covariance = None;
            places.reset();
            self.resume(current, &r);
            self.restarted = Some(t);
            return r;
        }
        if !failed && self.restarted.is_none() {
            places.offer(&current, &r.world_from_camera);
        }
        r
    }

    /// Tracking continues from `current` at `r`'s pose.
    fn resume(&mut self, current: Arc<RegistrationFrame>, r: &FrameRegistration) {
        self.registrar
            .resume_at(current, r.world_from_camera, r.timestamp);
        self.failed_since = None;
        self.data_since = None;
        self.weak_since = None;
        self.restarted = None;
        self.last_look = r.timestamp;
    }
}
