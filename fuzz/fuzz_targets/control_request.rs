//! A control-socket request line: never a panic; a session a request
//! names stays a direct child of the storage folder.
#![no_main]
use libfuzzer_sys::fuzz_target;
use kinectd::daemon::protocol::{parse_request, session_name, Request};
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(Request::Start { label, .. }) = parse_request(data) {
        if let Ok(name) = session_name("20261217T120000Z", label.as_deref()) {
            let storage = Path::new("/var/lib/kinectd/sessions");
            let path = storage.join(&name);
            assert_eq!(path.parent(), Some(storage), "{name:?}");
            assert!(!name.starts_with('.') && !name.contains('/'), "{name:?}");
        }
    }
});
