//! session.toml: never a panic; every error names the file.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("session.toml");
    let text = String::from_utf8_lossy(data);
    if let Err(e) = kinectd::recording::manifest::Manifest::parse(&text, path) {
        assert!(e.to_string().contains("session.toml"), "{e}");
    }
});
