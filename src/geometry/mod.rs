//! Geometry shared by every stage: rigid transforms (SE(3)) with the paper's
//! Euler-angle convention, the pinhole camera with Brown distortion (§2.1),
//! and the closed-form alignment of two point sets ([`rigid::kabsch`]).

pub mod camera;
pub mod rigid;
pub mod se3;

pub use camera::{Distortion, Intrinsics};
pub use se3::Pose;
