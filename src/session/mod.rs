//! Sessions on disk: the directory layout ([`layout`]), the lossless
//! fakenect-layout recorder ([`recorder`]), the `session.toml` manifest
//! ([`manifest`]) and the run report ([`report`]).

pub mod layout;
pub mod manifest;
pub mod recorder;
pub mod report;
