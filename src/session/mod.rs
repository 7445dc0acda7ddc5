//! Session-level operations, below the commands and the service, which
//! both call them: the lifecycle of a session ([`run`]: record, register,
//! finish), its report ([`report`]), where its calibration comes from
//! ([`calibration`]), and the whole jobs: replay a recording
//! ([`replay`]), render and run the demo ([`demo`]), capture from the
//! Kinect ([`capture`]), finish or adjust a session already on disk
//! ([`adjust`]), load an earlier session's places to continue in its
//! map ([`continuation`]), merge sessions into one map ([`merge`]), and
//! rebuild a directory's mesh ([`mesh`]).

pub mod adjust;
pub mod calibration;
pub mod capture;
pub mod continuation;
pub mod demo;
pub mod merge;
pub mod mesh;
pub mod replay;
pub mod report;
pub mod run;
