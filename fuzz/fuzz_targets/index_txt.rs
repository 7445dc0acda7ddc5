//! INDEX.txt: never a panic; every error names INDEX.txt and its line.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let dir = std::env::temp_dir();
    if let Err(e) = kinectd::source::fakenect::parse_index_bytes(data, &dir) {
        let m = e.to_string();
        assert!(m.contains("INDEX.txt, line "), "{m}");
    }
});
