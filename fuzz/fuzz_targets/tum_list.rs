//! A TUM RGB-D file list (rgb.txt, depth.txt): never a panic; every error
//! names the file and its line.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("rgb.txt");
    if let Err(e) = kinectd::source::tum::parse_list_bytes(data, path) {
        let m = e.to_string();
        assert!(m.contains("rgb.txt, line "), "{m}");
    }
});
