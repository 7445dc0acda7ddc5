//! A worker thread that panicked, as an error that names its stage and
//! keeps the panic's message: never an empty result in its place.

use std::any::Any;

/// `stage` panicked with `message`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{stage} panicked: {message} (a kinectd bug; please report it with the log)")]
pub struct Panicked {
    pub stage: &'static str,
    pub message: String,
}

impl Panicked {
    /// The error of `stage`, from the payload `join` or `catch_unwind` gave.
    pub fn new(stage: &'static str, payload: &(dyn Any + Send)) -> Self {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".to_owned());
        Self { stage, message }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_message_and_the_stage_are_kept() {
        let payload = std::thread::spawn(|| panic!("index {} out of range", 7))
            .join()
            .unwrap_err();
        let e = Panicked::new("the prepare thread", payload.as_ref());
        assert_eq!(e.message, "index 7 out of range");
        assert!(e
            .to_string()
            .starts_with("the prepare thread panicked: index 7"));
        let payload = std::thread::spawn(|| std::panic::panic_any(3u8))
            .join()
            .unwrap_err();
        assert_eq!(Panicked::new("x", payload.as_ref()).message, "no message");
    }
}
