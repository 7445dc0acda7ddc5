//! Generates the libfreenect bindings from the system header (Debian:
//! libfreenect-dev, found with pkg-config; bindgen needs libclang-dev) and
//! links libfreenect dynamically, so that libfreenect's `fakenect` can stand
//! in for it at run time.

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let library = match pkg_config::Config::new()
        .atleast_version("0.5")
        .probe("libfreenect")
    {
        Ok(lib) => lib,
        Err(e) => panic!(
            "libfreenect not found through pkg-config ({e}).\n\
             Install the system packages first: sudo apt-get install libfreenect-dev libclang-dev"
        ),
    };
    let header = library
        .include_paths
        .iter()
        .map(|p| p.join("libfreenect.h"))
        .find(|p| p.is_file())
        .unwrap_or_else(|| PathBuf::from("/usr/include/libfreenect.h"));
    println!("cargo:rerun-if-changed={}", header.display());
    // The registration block's layout (factory calibration data) is in its
    // own header, next to libfreenect.h.
    let registration = header.with_file_name("libfreenect_registration.h");
    println!("cargo:rerun-if-changed={}", registration.display());
    let mut builder = bindgen::Builder::default().header(header.to_string_lossy());
    if registration.is_file() {
        builder = builder.header(registration.to_string_lossy());
    }
    let bindings = builder
        .clang_args(
            library
                .include_paths
                .iter()
                .map(|p| format!("-I{}", p.display())),
        )
        .allowlist_function("freenect_.*")
        .allowlist_type("freenect_.*")
        .allowlist_var("FREENECT_.*")
        .bitfield_enum("freenect_device_flags")
        .newtype_enum("freenect_.*")
        .derive_default(true)
        .layout_tests(false)
        .generate()
        .unwrap_or_else(|e| panic!("bindgen could not process {}: {e}", header.display()));
    let out =
        PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("freenect.rs");
    bindings
        .write_to_file(&out)
        .unwrap_or_else(|e| panic!("cannot write {}: {e}", out.display()));
}
