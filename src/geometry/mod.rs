//! Geometry shared by every stage: rigid transforms (SE(3)) with the paper's
//! Euler-angle convention, and the pinhole camera with Brown distortion (§2.1).

pub mod camera;
pub mod se3;

pub use camera::{Distortion, Intrinsics};
pub use se3::Pose;
