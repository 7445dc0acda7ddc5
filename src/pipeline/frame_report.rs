//! One frame's line of `report.json`: what its registration found.

use serde::{Deserialize, Serialize};

use crate::geometry::se3::tum_from_pose;
use crate::registration::{
    CoarseReport, FrameRegistration, IcpStats, Method, RegistrationFailure, Relocalisation,
    StageTimings,
};

/// One frame's line in the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FrameReport {
    pub index: usize,
    pub timestamp: f64,
    pub method: Method,
    /// No colour image came with the depth image (the colour stream
    /// stalled): ICP alone registered the frame, and it gives the map no
    /// points. Absent when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub depth_only: bool,
    /// The frame this one was registered against.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub reference: Option<usize>,
    pub points: usize,
    pub centroids: usize,
    /// The coarse step (§2.2.1): keypoints, matches, RANSAC inliers,
    /// correspondences with depth; absent for the first frame or when disabled.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub coarse: Option<CoarseReport>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub icp: Option<IcpStats>,
    /// Present when registration failed; the pose is then the prediction.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub failure: Option<FailureReport>,
    /// `reference_from_camera` as TUM numbers `tx ty tz qx qy qz qw`: the
    /// edge the global adjustment will use.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub relative_pose: Option<[f64; 7]>,
    /// Its 6×6 covariance, row-major, parameters (ω, φ, κ, tx, ty, tz) in rad and m.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub covariance: Option<Vec<f64>>,
    /// σ of the relative rotation (rad) and translation (m): the covariance's diagonal.
    #[serde(deserialize_with = "crate::io::json::required")]
    pub sigma_rotation_rad: Option<[f64; 3]>,
    #[serde(deserialize_with = "crate::io::json::required")]
    pub sigma_translation_m: Option<[f64; 3]>,
    pub timings_ms: StageTimings,
    /// How tracking came back at this frame after it was lost: relocalised
    /// against an earlier keyframe, or restarted in the odometry's own
    /// frame. Absent for a frame tracked as usual.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relocalisation: Option<Relocalisation>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FailureReport {
    pub message: String,
    #[serde(flatten)]
    pub detail: RegistrationFailure,
}

impl FrameReport {
    pub fn from_registration(r: &FrameRegistration) -> Self {
        let sigma = |c: &nalgebra::Matrix6<f64>, k0: usize| {
            [0, 1, 2].map(|k| c[(k0 + k, k0 + k)].max(0.0).sqrt())
        };
        let sigma_rotation_rad = r.covariance.as_ref().map(|c| sigma(c, 0));
        let sigma_translation_m = r.covariance.as_ref().map(|c| sigma(c, 3));
        Self {
            index: r.index,
            timestamp: r.timestamp,
            method: r.method,
            depth_only: r.depth_only,
            reference: r.reference,
            points: r.points,
            centroids: r.centroids,
            coarse: r.coarse.clone(),
            icp: r.icp.clone(),
            relative_pose: r.ref_from_camera.as_ref().map(tum_from_pose),
            covariance: r.covariance.map(|c| c.transpose().as_slice().to_vec()),
            failure: r.failure.clone().map(|f| FailureReport {
                message: f.to_string(),
                detail: f,
            }),
            sigma_translation_m,
            sigma_rotation_rad,
            timings_ms: r.timings.clone(),
            relocalisation: r.relocalisation.clone(),
        }
    }
}

#[cfg(test)]
impl FrameReport {
    /// A frame `index` kept from `method`, with nothing else measured; a
    /// failed one fails with "ICP: diverged".
    pub(crate) fn example(index: usize, method: Method) -> Self {
        Self {
            index,
            timestamp: 0.0,
            method,
            depth_only: false,
            reference: None,
            points: 0,
            centroids: 0,
            coarse: None,
            icp: None,
            failure: (method == Method::Failed).then(|| FailureReport {
                message: "ICP: diverged".into(),
                detail: RegistrationFailure::RmseTooHigh {
                    rmse_m: 0.1,
                    limit_m: 0.05,
                },
            }),
            relative_pose: None,
            covariance: None,
            sigma_rotation_rad: None,
            sigma_translation_m: None,
            timings_ms: StageTimings::default(),
            relocalisation: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::coarse::CoarseFailure;

    /// A frame whose coarse step was degenerate (a singular normal matrix,
    /// condition ∞), in both places a report line carries it: its line
    /// passes the check that guards report.json and reads back the same.
    #[test]
    fn a_line_with_an_infinite_condition_number_is_written_and_read_back() {
        let degenerate = CoarseFailure::Degenerate {
            condition: f64::INFINITY,
        };
        let mut line = FrameReport::example(7, Method::Failed);
        line.failure = Some(FailureReport {
            message: "coarse required".into(),
            detail: RegistrationFailure::CoarseRequired {
                correspondences: 3,
                needed: 3,
                failure: Some(degenerate.clone()),
            },
        });
        crate::io::json::check(&line).expect("nothing JSON cannot hold");
        let text = serde_json::to_string(&line).unwrap();
        assert!(text.contains(r#""condition":"inf""#), "{text}");
        let back: FrameReport = serde_json::from_str(&text).unwrap();
        match back.failure.map(|f| f.detail) {
            Some(RegistrationFailure::CoarseRequired {
                failure: Some(f), ..
            }) => assert_eq!(f, degenerate),
            other => panic!("{other:?}"),
        }
    }

    /// Degenerate frames after a normal one, registered as the live stage
    /// does: no texture (uniform grey), one plane (every pixel at the same
    /// disparity, textured), no depth at all, and a black plane. Every
    /// report line holds only what JSON can hold, and reads back.
    #[test]
    fn degenerate_frames_give_report_lines_json_can_hold() {
        use crate::frame::RAW_DISPARITY_NO_DATA;
        use crate::registration::{Registrar, RegistrationConfig};
        use crate::source::synthetic::{SyntheticConfig, SyntheticSource};
        let source = SyntheticSource::new(&SyntheticConfig {
            frames: 9,
            width: 320,
            height: 240,
            ..Default::default()
        })
        .unwrap();
        let mut registrar =
            Registrar::new(RegistrationConfig::default(), source.calibration().clone());
        let mut methods = Vec::new();
        for k in 0..9 {
            let mut f = source.render(k);
            let rgb = f.rgb.as_mut().unwrap();
            match k {
                1 | 2 => rgb.data.fill(128),
                3 | 4 => f.depth.data.fill(700),
                5 | 6 => f.depth.data.fill(RAW_DISPARITY_NO_DATA),
                7 => {
                    rgb.data.fill(0);
                    f.depth.data.fill(700);
                }
                _ => {}
            }
            let r = registrar.process(&f);
            methods.push(r.method);
            let line = FrameReport::from_registration(&r);
            crate::io::json::check(&line).unwrap_or_else(|e| panic!("frame {k}: {e}"));
            let text = serde_json::to_string(&line).unwrap();
            let back: FrameReport = serde_json::from_str(&text).unwrap();
            assert_eq!(back.index, k);
        }
        // The frames with no depth cannot register.
        assert_eq!(methods[5], Method::Failed, "{methods:?}");
    }
}
