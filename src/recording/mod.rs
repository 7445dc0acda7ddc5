//! A session on disk: its directory layout ([`layout`]: a fakenect
//! recording plus `session.toml` and the outputs), the lossless recorder
//! that writes the frames ([`recorder`]), the manifest ([`manifest`]), and
//! the repair of a session that did not end ([`recovery`]).

pub mod layout;
pub mod manifest;
pub mod recorder;
pub mod recovery;
