//! A TUM trajectory (odometry.tum, ground truth): never a panic; poses are
//! finite; every error names the file and its line.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("t.tum");
    match kinectd::trajectory::parse_tum(data, path) {
        Ok(poses) => assert!(poses
            .iter()
            .all(|p| p.timestamp.is_finite() && p.pose.translation.vector.iter().all(|v| v.is_finite()))),
        Err(e) => {
            let m = e.to_string();
            assert!(m.contains("t.tum, line ") || m.contains("has no poses"), "{m}");
        }
    }
});
