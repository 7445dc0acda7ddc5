//! The live view's events: what a running session publishes for someone
//! watching it (`--view`, `kinectd view`). They are a contract (listed in
//! ARCHITECTURE.md): the page reads them as Server-Sent Events, the
//! service's control socket streams them to `kinectd view` as JSON lines
//! (`{"event": "frame", "data": {...}}`), and other tools may read either.
//!
//! Every event is built from what the session already has (the pose and the
//! registration's statistics; the keyframe's map samples, decimated): none
//! makes a pass of its own over the images but the small pictures, which
//! sample a sixteenth of the colour image's pixels twice a second.

use serde::{Deserialize, Serialize};

/// One event. Serialised with its type apart from its data
/// (`{"event": "frame", "data": {...}}`), as SSE carries them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", content = "data", rename_all = "snake_case")]
pub enum Event {
    /// A session starts: the page clears what it drew.
    Begin(Begin),
    /// A frame registration finished with.
    Frame(FrameEvent),
    /// A keyframe's decimated coloured points, in its camera's frame.
    Points(PointsEvent),
    /// The latest colour or depth picture, small.
    Image(ImageEvent),
    /// The session's and the device's state.
    Status(StatusEvent),
    /// The path so far, one entry per frame: what a late joiner gets
    /// instead of every frame event before it.
    Path(PathEvent),
    /// Every frame's pose after the post-session stage, and the loop edges
    /// it kept.
    Adjusted(AdjustedEvent),
    /// The session has ended (its outputs are written, or it failed).
    End(EndEvent),
}

impl Event {
    /// The SSE `event:` type.
    pub fn kind(&self) -> &'static str {
        match self {
            Event::Begin(_) => "begin",
            Event::Frame(_) => "frame",
            Event::Points(_) => "points",
            Event::Image(_) => "image",
            Event::Status(_) => "status",
            Event::Path(_) => "path",
            Event::Adjusted(_) => "adjusted",
            Event::End(_) => "end",
        }
    }

    /// The event's data alone, as JSON (the SSE `data:` line). Non-finite
    /// numbers cannot occur: every float here is checked where it is made
    /// ([`finite`]).
    pub fn data_json(&self) -> String {
        let data = match self {
            Event::Begin(e) => serde_json::to_string(e),
            Event::Frame(e) => serde_json::to_string(e),
            Event::Points(e) => serde_json::to_string(e),
            Event::Image(e) => serde_json::to_string(e),
            Event::Status(e) => serde_json::to_string(e),
            Event::Path(e) => serde_json::to_string(e),
            Event::Adjusted(e) => serde_json::to_string(e),
            Event::End(e) => serde_json::to_string(e),
        };
        // Plain structs of numbers and strings: serde_json cannot fail on them.
        data.unwrap_or_else(|e| format!("{{\"error\":{:?}}}", e.to_string()))
    }
}

/// How registration is doing, by its last frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingState {
    /// Registered, with enough RANSAC inliers and a small ICP residual.
    #[default]
    Tracking,
    /// Registered, but on few inliers, a large ICP residual, or ICP alone
    /// (thresholds: `[pipeline] weak_inliers`, `weak_icp_rmse_mm`).
    Weak,
    /// Registration failed: the pose is the last one held.
    Lost,
    /// Tracking came back at this frame against an earlier keyframe found
    /// through the place index (live relocalisation): the pose is in the
    /// session's world frame again.
    Relocalised,
}

impl TrackingState {
    pub fn name(self) -> &'static str {
        match self {
            TrackingState::Tracking => "tracking",
            TrackingState::Weak => "weak",
            TrackingState::Lost => "lost",
            TrackingState::Relocalised => "relocalised",
        }
    }
}

/// A pose, world_from_camera: translation in metres, unit quaternion
/// `x y z w`. The camera is the depth camera, as in trajectory.tum.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Placed {
    pub t: [f64; 3],
    pub q: [f64; 4],
}

impl Placed {
    /// `pose`, with its numbers rounded to what the page can use (0.1 mm,
    /// 1e-6) so that the events stay small.
    pub fn of(pose: &nalgebra::Isometry3<f64>) -> Self {
        let t = pose.translation.vector;
        let q = pose.rotation.coords; // x y z w
        Self {
            t: [t.x, t.y, t.z].map(|v| round(finite(v), 1e4)),
            q: [q.x, q.y, q.z, q.w].map(|v| round(finite(v), 1e6)),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Begin {
    /// The session's (or output directory's) name.
    pub session: String,
    /// A live sensor, not a recording.
    pub live: bool,
    /// The recording's length, when known.
    pub frames: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEvent {
    pub index: usize,
    /// The frame's timestamp, seconds.
    pub time: f64,
    pub state: TrackingState,
    #[serde(flatten)]
    pub pose: Placed,
    /// RANSAC inliers of the coarse step; `null` when it did not run.
    pub inliers: Option<usize>,
    /// ICP's final RMSE, millimetres; `null` when ICP did not run.
    pub icp_rmse_mm: Option<f64>,
    /// The method whose pose was kept (report.json's `method`).
    pub method: String,
    /// Frames registered per second so far.
    pub fps: f64,
    /// Frames dropped so far (registration and record queues).
    pub drops: u64,
    /// Frames the source delivered so far, and seconds since the start.
    pub frames_in: u64,
    pub elapsed_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointsEvent {
    /// The keyframe's frame index.
    pub index: usize,
    /// Its pose by the odometry, world_from_camera.
    #[serde(flatten)]
    pub pose: Placed,
    /// Points in the keyframe's camera frame, millimetres, `x y z` after
    /// one another.
    pub xyz_mm: Vec<i32>,
    /// Their colours, `r g b` after one another.
    pub rgb: Vec<u8>,
}

impl PointsEvent {
    pub fn len(&self) -> usize {
        self.xyz_mm.len() / 3
    }

    pub fn is_empty(&self) -> bool {
        self.xyz_mm.is_empty()
    }

    /// Every other point: what is kept of an old keyframe when the points
    /// held exceed their budget.
    pub fn thinned(&self) -> Self {
        let keep = |v: &[i32], w: &[u8]| -> (Vec<i32>, Vec<u8>) {
            let xyz = v.chunks(3).step_by(2).flatten().copied().collect();
            let rgb = w.chunks(3).step_by(2).flatten().copied().collect();
            (xyz, rgb)
        };
        let (xyz_mm, rgb) = keep(&self.xyz_mm, &self.rgb);
        Self {
            index: self.index,
            pose: self.pose,
            xyz_mm,
            rgb,
        }
    }
}

/// Which picture an [`ImageEvent`] holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageKind {
    Colour,
    /// The depth image as grey, near bright, no data black.
    Depth,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageEvent {
    pub kind: ImageKind,
    pub index: usize,
    pub width: usize,
    pub height: usize,
    /// The picture as a PNG, base64.
    pub png: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusEvent {
    /// The session running now, if any.
    pub session: Option<String>,
    /// What the sensor side is doing (`recording`, `replaying`,
    /// `adjusting`, `idle`, `waiting_for_device`, `finishing`, `ended`,
    /// `unreachable`).
    pub state: String,
    /// The Kinect's serial; `null` for a recording or no device.
    pub device: Option<String>,
    pub disk_free_mb: Option<u64>,
    pub last_error: Option<String>,
}

/// One frame of the path.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathEntry {
    pub index: usize,
    pub time: f64,
    pub state: TrackingState,
    #[serde(flatten)]
    pub pose: Placed,
}

impl From<&FrameEvent> for PathEntry {
    fn from(f: &FrameEvent) -> Self {
        Self {
            index: f.index,
            time: f.time,
            state: f.state,
            pose: f.pose,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PathEvent {
    pub frames: Vec<PathEntry>,
}

/// A frame's adjusted pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdjustedPose {
    pub index: usize,
    pub time: f64,
    #[serde(flatten)]
    pub pose: Placed,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdjustedEvent {
    pub session: String,
    /// Every frame's pose in trajectory.tum, by frame index.
    pub poses: Vec<AdjustedPose>,
    /// Loop edges the adjustment kept, as frame index pairs `[earlier, later]`.
    pub loops: Vec<[usize; 2]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EndEvent {
    pub session: String,
    /// Frames registration finished with.
    pub frames: usize,
    /// How the frames ended (`end_of_input`, `stopped`, `interrupted`,
    /// `device_lost`, `disk_full`: report.json's `ending`), or `failed`.
    pub ending: String,
    /// Why it failed, when it did.
    pub error: Option<String>,
}

/// `v`, or 0 when it is not finite (JSON cannot hold it; the page would
/// draw nothing useful with it). Poses and statistics from registration are
/// finite; this is the last guard.
pub fn finite(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

/// `v` rounded to `1 / scale`.
pub fn round(v: f64, scale: f64) -> f64 {
    (v * scale).round() / scale
}

/// `v` when finite, else `None`.
pub fn finite_or_none(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_carry_their_type_apart_from_their_data_and_read_back() {
        let e = Event::Frame(FrameEvent {
            index: 3,
            time: 1.5,
            state: TrackingState::Weak,
            pose: Placed::of(&nalgebra::Isometry3::translation(0.1, -0.2, 0.3)),
            inliers: Some(12),
            icp_rmse_mm: None,
            method: "coarse_icp".into(),
            fps: 29.9,
            drops: 0,
            frames_in: 4,
            elapsed_s: 0.13,
        });
        assert_eq!(e.kind(), "frame");
        let data: serde_json::Value = serde_json::from_str(&e.data_json()).unwrap();
        assert_eq!(data["state"], "weak");
        assert_eq!(data["t"], serde_json::json!([0.1, -0.2, 0.3]));
        assert_eq!(data["q"], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
        assert_eq!(data["icp_rmse_mm"], serde_json::Value::Null);
        let line = serde_json::to_string(&e).unwrap();
        let back: Event = serde_json::from_str(&line).unwrap();
        assert_eq!(back, e);
        let wrapped: serde_json::Value = serde_json::from_str(&line).unwrap();
        assert_eq!(wrapped["event"], "frame");
        assert_eq!(wrapped["data"], data);
    }

    #[test]
    fn thinning_keeps_every_other_point_with_its_colour() {
        let p = PointsEvent {
            index: 0,
            pose: Placed::of(&nalgebra::Isometry3::identity()),
            xyz_mm: (0..15).collect(),
            rgb: (0..15).map(|v| v as u8).collect(),
        };
        let t = p.thinned();
        assert_eq!(t.len(), 3);
        assert_eq!(t.xyz_mm, vec![0, 1, 2, 6, 7, 8, 12, 13, 14]);
        assert_eq!(t.rgb, vec![0, 1, 2, 6, 7, 8, 12, 13, 14]);
    }

    #[test]
    fn a_pose_that_is_not_finite_cannot_reach_json() {
        let mut pose = nalgebra::Isometry3::<f64>::identity();
        pose.translation.vector.x = f64::NAN;
        let p = Placed::of(&pose);
        assert_eq!(p.t[0], 0.0);
        assert!(serde_json::to_string(&p).unwrap().contains("0.0"));
    }
}
