//! The live sensor: libfreenect through bindgen ([`ffi`], the one place with
//! `unsafe`), the driver thread ([`driver`]) and the pairing of RGB and depth
//! by device timestamp with decimation to the target rate ([`pairing`]).

pub mod driver;
pub mod ffi;
pub mod pairing;
