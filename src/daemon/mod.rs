//! The service (`kinectd run`): a Kinect plugged into a capture laptop is
//! recorded and registered session after session, driven through a control
//! socket, under systemd.
//!
//! - [`supervisor`]: one thread that owns the device's life: it waits for a
//!   Kinect (polling with back-off), opens it for a session, watches free
//!   disk space, and hands each recorded session's post-session stage to its
//!   own thread so the next session can start.
//! - [`control`]: the Unix socket, newline-delimited JSON ([`protocol`]); the
//!   only place tokio runs. Frame work never touches the runtime.
//! - [`systemd`]: READY=1, STATUS=, WATCHDOG=1 and STOPPING=1.
//! - [`client`]: `kinectd status|start|stop|sessions`.

pub mod client;
pub mod control;
pub mod protocol;
pub mod shared;
pub mod supervisor;
pub mod systemd;
