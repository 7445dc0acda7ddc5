//! Integration tests: the real `kinectd` binary, end to end. One test binary
//! with modules.

mod it;
