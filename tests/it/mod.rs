pub mod adjust;
pub mod architecture;
pub mod calibrate;
pub mod cli_errors;
pub mod crash;
pub mod demo;
pub mod eval_cli;
pub mod fakenect;
pub mod hostile;
pub mod parsers;
pub mod real_data;
pub mod report;
pub mod service;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs the kinectd binary with `args`.
pub fn kinectd(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_kinectd"))
        .args(args)
        .env("KINECTD_LOG", "warn")
        .output()
        .expect("kinectd runs")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The value of `key=` in the last line that has it.
pub fn metric(text: &str, key: &str) -> Option<f64> {
    let needle = format!("{key}=");
    text.lines().rev().find_map(|l| {
        let rest = &l[l.find(&needle)? + needle.len()..];
        rest.split_whitespace().next()?.parse().ok()
    })
}

/// The development recording `NAME` in the directory `KINECTD_DATA` names
/// (they are not committed: their licences differ). The tests that use it
/// are `#[ignore]`d, so that `cargo test` passes on any clone; they run with
/// `--include-ignored`, and then a missing variable or recording fails the
/// test loudly: it never passes untested.
pub fn dev_data(name: &str) -> PathBuf {
    let Some(root) = std::env::var_os("KINECTD_DATA") else {
        panic!(
            "KINECTD_DATA is not set: this test needs the development recordings \
             (KINECTD_DATA=DIR cargo test --release -- --include-ignored, DIR holding {name}/)"
        );
    };
    let p = Path::new(&root).join(name);
    assert!(
        p.is_dir(),
        "KINECTD_DATA={} has no {name}/: this test needs that recording",
        Path::new(&root).display()
    );
    p
}

/// A fakenect recording of the seeded synthetic walk (`frames` frames) in
/// a new temporary directory, with its calibration.toml.
pub fn synthetic_recording(frames: usize, seed: u64) -> tempfile::TempDir {
    use kinectd::source::FrameSource;
    let dir = tempfile::tempdir().unwrap();
    let mut source = kinectd::source::synthetic::SyntheticSource::new(
        &kinectd::source::synthetic::SyntheticConfig {
            frames,
            seed,
            ..Default::default()
        },
    )
    .unwrap();
    let mut writer = kinectd::recording::recorder::FakenectWriter::create(dir.path()).unwrap();
    while let Some(f) = source.next_frame().unwrap() {
        writer.write(&f).unwrap();
    }
    writer.finish().unwrap();
    std::fs::write(
        dir.path().join("calibration.toml"),
        source.calibration().to_toml(),
    )
    .unwrap();
    dir
}

/// Non-comment lines of a TUM trajectory.
pub fn poses(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .count()
}
