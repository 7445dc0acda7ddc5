//! Sessions: the run report ([`report`]) and the lifecycle every command
//! shares ([`runner`]).

pub mod report;
pub mod runner;
