//! Sessions: the lifecycle every command shares ([`runner`]).

pub mod runner;
