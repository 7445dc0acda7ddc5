//! kinectd turns a Microsoft Kinect v1 into a 3D mapping instrument: a
//! registered sensor trajectory and a coloured point-cloud map, from a live
//! sensor or a recording. The method is Oliveira Junior, dos Santos, Dalmolin
//! & Khoshelham (2015), *Análise da ponderação do erro randômico teórico das
//! coordenadas 3D no registro de dados RGB-D*; section and equation numbers
//! in the docs refer to it.
//!
//! # Threads and data flow
//!
//! ```text
//!  Kinect ─libfreenect─▶ driver thread: callbacks copy into pooled buffers,
//!                        pair depth+video by device ticks, decimate to target fps
//!                                  │ (bounded, counted drops)
//!                                  ▼
//!  FrameSource (source thread)           prepare thread           registration thread         session writer (caller's thread)
//!  ─────────────────────────             ──────────────           ───────────────────         ────────────────────────────────
//!  live: FreenectSource          frame   cloud (eqs. 12–14)       k-d tree (kiddo)     pose   odometry.tum line per frame
//!  replay: fakenect / TUM / ────▶ queue ─▶ cells + centroids (29) ─▶ SIFT matches, RANSAC ─queue─▶ report entries, progress/status
//!    session                (bounded,    SIFT (§2.2.1.1)          on F, WLS (§2.2.1)  (bounded,
//!  synthetic: rendered room  block, or   keypoints → 3D           ICP (§2.2.2) from    lossless)
//!                         │  drop-oldest (§2.2.1.4)               the coarse pose
//!                         │  when live,
//!                         │  counted)
//!                         └──▶ record queue ──▶ recorder thread: fakenect layout, INDEX.txt
//!                              (replay waits for it; live counts any overflow as an ERROR)
//!
//!  (the registration thread also appends each station and odometry edge to graph.g2o,
//!   and keeps for the stage below, up to a memory budget each, the keyframes made ready
//!   for registration and the map's samples of the frames the map will fuse)
//!
//!  post-session (after the threads end; reads graph.g2o, odometry.tum and the recording,
//!  so `kinectd adjust DIR` reruns it, reading again what a session kept; loop checks and
//!  the map on every core):
//!      dropped / failed frames ─register_pair─▶ stations      (adjust::recover)
//!      keyframes ─vocabulary + pose─▶ candidates ─register_pair─▶ loop edges (adjust::loop_closure)
//!      pose graph, sparse LM + DCS (adjust::optimize) | translations, eq. 35 (adjust::lum)
//!          → trajectory.tum, graph.g2o → map.ply (1/Z⁴-weighted voxels, §2.3.1) → report.json
//! ```
//!
//! - [`source`]: the [`source::FrameSource`] trait and its implementations;
//!   all `unsafe` is in [`source::freenect::ffi`], beside the bindings.
//! - [`registration`]: pairwise registration ([`registration::register_pair`]):
//!   the coarse SIFT + weighted least squares step (§2.2.1) and the ICP
//!   refinement (§2.2.2).
//! - [`adjust`]: the post-session stage: recovery, loop closure, the global
//!   adjustment (§2.3) and the map.
//! - [`session`]: directory layout, recorder, manifest, report.
//! - [`pipeline`]: the threads and queues above.
//! - [`daemon`]: the service (`kinectd run`): supervisor, control socket, systemd.
//! - [`eval`]: ATE/RPE as the TUM benchmark defines them.
//! - [`calibration`], [`geometry`], [`cloud`]: the sensor model (§2.1, §2.2.1.3).

pub mod adjust;
pub mod calibrate;
pub mod calibration;
pub mod cloud;
pub mod commands;
pub mod config;
pub mod daemon;
pub mod error;
pub mod eval;
pub mod frame;
pub mod geometry;
pub mod io;
pub mod panicked;
pub mod parallel;
pub mod pipeline;
pub mod progress;
pub mod recording;
pub mod registration;
pub mod report;
pub mod session;
pub mod source;
pub mod trajectory;
