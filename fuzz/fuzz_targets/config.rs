//! The config file: never a panic; every error names the file.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("kinectd.toml");
    let text = String::from_utf8_lossy(data);
    if let Err(e) = kinectd::config::Config::parse(&text, path) {
        assert!(e.to_string().contains("kinectd.toml"), "{e}");
    }
});
