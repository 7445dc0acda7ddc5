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
//!  FrameSource (source thread)      prepare thread            registration thread        writer (caller's thread)
//!  ───────────────────────────      ──────────────            ───────────────────        ────────────────────────
//!  live: FreenectSource     frame   cloud (eqs. 12–14)        image-grid NN index  pose  OdometryLog: odometry.tum,
//!  replay: fakenect / TUM / ─queue─▶ cells + centroids (29) ─▶ SIFT matches, RANSAC ─queue▶ graph.g2o, keyframes and
//!    session               (bounded, SIFT (§2.2.1.1)          on F, WLS (§2.2.1)   (bounded map samples kept; the
//!  synthetic: rendered room block or keypoints → 3D            ICP (§2.2.2) from    lossless) frame log; the status
//!                        │ drop-oldest (§2.2.1.4)              the coarse pose
//!                        │ when live,
//!                        │ counted)
//!                        └──▶ record queue ──▶ recorder thread: fakenect layout, INDEX.txt
//!                             (replay waits for it; live counts any overflow as an ERROR)
//!
//!  post-session (after the threads end), on the SessionOdometry handed over in memory
//!  (`kinectd adjust DIR` reads the same from graph.g2o and odometry.tum; loop checks and
//!  the map on every core):
//!      dropped / failed frames ─register_pair─▶ stations      (adjust::stations, adjust::recover)
//!      keyframes ─vocabulary + pose─▶ candidates ─register_pair─▶ loop edges (adjust::loop_closure)
//!      pose graph, sparse LM + DCS (adjust::optimize) | translations, eq. 35 (adjust::lum)
//!          → trajectory.tum, graph.g2o → map.ply (1/Z⁴-weighted voxels, §2.3.1)
//!          → mesh.ply (a sparse TSDF weighted by σ_Z, adjust::mesh) → report.json
//! ```
//!
//! The rooms, bottom up, and what each may import: ARCHITECTURE.md (a test
//! holds the code to it). In short:
//!
//! - [`geometry`], [`io`], [`progress`], [`panicked`], [`parallel`]: the ground floor.
//! - [`frame`], [`trajectory`], [`calibration`], [`cloud`], [`eval`]: frames and
//!   their files, trajectories and time, the sensor model (§2.1, §2.2.1.3), ATE/RPE.
//! - [`source`]: the [`source::FrameSource`] trait and its implementations;
//!   all `unsafe` is in [`source::freenect::ffi`], beside the bindings.
//! - [`registration`]: pairwise registration ([`registration::register_pair`]):
//!   the coarse SIFT + weighted least squares step (§2.2.1) and the ICP
//!   refinement (§2.2.2).
//! - [`recording`]: a session on disk: layout, recorder, manifest, repair.
//! - [`export`]: kinectd's PLY files read back, and `kinectd export` (E57, LAS, PCD, OBJ, PLY).
//! - [`calibrate`]: the checkerboard calibration, `kinectd calibrate`.
//! - [`adjust`]: the post-session stage: the hand-over, recovery, loop
//!   closure, the global adjustment (§2.3) and the map.
//! - [`pipeline`]: the live stage: the threads and queues above.
//! - [`report`]: report.json's types and report.html.
//! - [`config`], [`error`]: every stage's settings and errors.
//! - [`session`]: the session-level jobs the commands and the service share.
//! - [`daemon`]: the service (`kinectd run`): supervisor, control socket, systemd.
//! - [`commands`]: one file per subcommand.

pub mod adjust;
pub mod calibrate;
pub mod calibration;
pub mod cloud;
pub mod commands;
pub mod config;
pub mod daemon;
pub mod error;
pub mod eval;
pub mod events;
pub mod export;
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
pub mod view;
