//! PPM and 16-bit PGM decoding: never a panic; a decoded image has the
//! samples its header promises.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.pnm");
    if let Ok(img) = kinectd::frame::pnm::decode_ppm(data, path) {
        assert_eq!(img.data.len(), img.width * img.height * 3);
    }
    if let Ok((img, _)) = kinectd::frame::pnm::decode_disparity_pgm(data, path) {
        assert_eq!(img.data.len(), img.width * img.height);
    }
    let _ = kinectd::frame::pnm::decode_grey_pgm(data, path);
});
