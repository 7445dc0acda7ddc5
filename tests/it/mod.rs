pub mod adjust;
pub mod architecture;
pub mod browser;
pub mod calibrate;
pub mod cli_errors;
pub mod continued;
pub mod crash;
pub mod demo;
pub mod eval_cli;
pub mod export;
pub mod fakenect;
pub mod hostile;
pub mod merge;
pub mod mesh;
pub mod parsers;
pub mod real_data;
pub mod report;
pub mod service;
pub mod view;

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

/// `kinectd ARGS...`, which must fail with exit `code` and say every one of `words`.
pub fn refused(args: &[&str], code: i32, words: &[&str]) {
    let o = kinectd(args);
    assert_eq!(o.status.code(), Some(code), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(words.iter().all(|w| e.contains(w)), "{e}");
}

/// `kinectd replay REC --out OUT EXTRA...`, which must succeed.
pub fn replay_into(rec: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "replay",
        rec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = kinectd(&args);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    o
}

/// An output directory's report.json.
pub fn report_json(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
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
///
/// Rendering is most of the suite's work (0.13 s a frame on two cores), and
/// frame k of a seed's walk is the same whatever the walk's length: each
/// seed's frames are rendered once, into a recording that grows as longer
/// walks are asked for, and every caller gets its own copy of the first
/// `frames` (byte for byte what recording those frames alone writes).
pub fn synthetic_recording(frames: usize, seed: u64) -> tempfile::TempDir {
    use std::collections::BTreeMap;
    use std::sync::Mutex;
    static RENDERED: Mutex<BTreeMap<u64, (tempfile::TempDir, usize)>> = Mutex::new(BTreeMap::new());
    let mut rendered = RENDERED
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let have = rendered.get(&seed).map_or(0, |r| r.1);
    if have < frames {
        let master = match rendered.remove(&seed) {
            Some((dir, _)) => dir,
            None => tempfile::tempdir().unwrap(),
        };
        render_frames(master.path(), seed, have, frames);
        rendered.insert(seed, (master, frames));
    }
    let master = rendered[&seed].0.path().to_owned();
    drop(rendered);
    let dir = tempfile::tempdir().unwrap();
    let index = std::fs::read_to_string(master.join("INDEX.txt")).unwrap();
    let mut listed = String::new();
    let mut depth_images = 0;
    for line in index.lines() {
        if line.starts_with("d-") {
            depth_images += 1;
            if depth_images > frames {
                break;
            }
        }
        std::fs::copy(master.join(line), dir.path().join(line)).unwrap();
        listed.push_str(line);
        listed.push('\n');
    }
    std::fs::write(dir.path().join("INDEX.txt"), listed).unwrap();
    std::fs::copy(
        master.join("calibration.toml"),
        dir.path().join("calibration.toml"),
    )
    .unwrap();
    dir
}

/// Renders frames `from..to` of `seed`'s walk into the recording `dir`
/// (creating it when `from` is 0), as the recorder writes them.
fn render_frames(dir: &Path, seed: u64, from: usize, to: usize) {
    use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
    let source = SyntheticSource::new(&SyntheticConfig {
        frames: to,
        seed,
        ..Default::default()
    })
    .unwrap();
    let part = tempfile::tempdir().unwrap();
    let mut writer = kinectd::recording::recorder::FakenectWriter::create(part.path()).unwrap();
    for k in from..to {
        writer.write(&source.render(k)).unwrap();
    }
    writer.finish().unwrap();
    let index = std::fs::read_to_string(part.path().join("INDEX.txt")).unwrap();
    for line in index.lines() {
        std::fs::rename(part.path().join(line), dir.join(line)).unwrap();
    }
    let mut all = std::fs::read_to_string(dir.join("INDEX.txt")).unwrap_or_default();
    all.push_str(&index);
    std::fs::write(dir.join("INDEX.txt"), all).unwrap();
    std::fs::write(dir.join("calibration.toml"), source.calibration().to_toml()).unwrap();
}

/// A recording of `seed`'s walk whose positions show the walk's frames in
/// `order` (`None`: the sensor covered), each at the time and device clock
/// of its position, as if the camera had gone back to an earlier place
/// while it was covered; with the true `world_from_depth` of each position
/// that shows a frame (by its time), the walk's first frame the origin, as
/// kinectd's world.
pub fn revisiting_recording(
    seed: u64,
    order: &[Option<usize>],
) -> (tempfile::TempDir, Vec<(f64, kinectd::geometry::Pose)>) {
    revisiting_recording_from(seed, order, 0)
}

/// [`revisiting_recording`], its positions from the walk's `first`
/// position on (a session recorded after another one of the same walk).
pub fn revisiting_recording_from(
    seed: u64,
    order: &[Option<usize>],
    first: usize,
) -> (tempfile::TempDir, Vec<(f64, kinectd::geometry::Pose)>) {
    use kinectd::source::synthetic::{SyntheticConfig, SyntheticSource};
    let frames = order.iter().flatten().max().map_or(2, |&m| m + 1).max(2);
    let master = synthetic_recording(frames, seed);
    let index = std::fs::read_to_string(master.path().join("INDEX.txt")).unwrap();
    let names = |kind: &str| -> Vec<String> {
        index
            .lines()
            .filter(|l| l.starts_with(kind))
            .map(str::to_owned)
            .collect()
    };
    // `d-SECONDS-TICKS.pgm`: position k at the walk's k-th time and clock.
    let stamp = |name: &str| -> (f64, u32) {
        let mut fields = name[2..name.len() - 4].split('-');
        let t = fields.next().unwrap().parse().unwrap();
        (t, fields.next().unwrap().parse().unwrap())
    };
    let (depth, rgb) = (names("d-"), names("r-"));
    let (t0, k0) = stamp(&depth[0]);
    let (t1, k1) = stamp(&depth[1]);
    let (r0, rk0) = stamp(&rgb[0]);
    let dir = tempfile::tempdir().unwrap();
    let mut listed = String::new();
    let mut truth = Vec::new();
    let walk = SyntheticSource::new(&SyntheticConfig {
        frames,
        seed,
        ..Default::default()
    })
    .unwrap();
    for (position, shown) in order.iter().enumerate() {
        let k = first + position;
        let s = shown.unwrap_or(0);
        let steps = k as u32;
        let t = t0 + k as f64 * (t1 - t0);
        let ticks = k0.wrapping_add(steps.wrapping_mul(k1.wrapping_sub(k0)));
        let d = format!("d-{t:.6}-{ticks}.pgm");
        let r = format!(
            "r-{:.6}-{}.ppm",
            t + (r0 - t0),
            ticks.wrapping_add(rk0.wrapping_sub(k0))
        );
        std::fs::copy(master.path().join(&depth[s]), dir.path().join(&d)).unwrap();
        std::fs::copy(master.path().join(&rgb[s]), dir.path().join(&r)).unwrap();
        listed += &format!("{d}\n{r}\n");
        if shown.is_some() {
            truth.push((t, walk.pose(0).inverse() * walk.pose(s)));
        }
    }
    std::fs::write(dir.path().join("INDEX.txt"), listed).unwrap();
    std::fs::copy(
        master.path().join("calibration.toml"),
        dir.path().join("calibration.toml"),
    )
    .unwrap();
    for (k, shown) in order.iter().enumerate() {
        if shown.is_none() {
            cover(dir.path(), k..=k);
        }
    }
    (dir, truth)
}

/// Non-comment lines of a TUM trajectory.
pub fn poses(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .count()
}

/// Covers the sensor for `frames`: depth with no data, a black colour image
/// (the fakenect files rewritten in place, their headers kept).
pub fn cover(rec: &Path, frames: std::ops::RangeInclusive<usize>) {
    let index = std::fs::read_to_string(rec.join("INDEX.txt")).unwrap();
    for kind in ["d-", "r-"] {
        for name in index
            .lines()
            .filter(|l| l.starts_with(kind))
            .skip(*frames.start())
            .take(frames.clone().count())
        {
            let path = rec.join(name);
            let bytes = std::fs::read(&path).unwrap();
            // The header ends after its fourth whitespace-separated field.
            let (mut fields, mut at) = (0, 0);
            while fields < 4 {
                while bytes[at].is_ascii_whitespace() {
                    at += 1;
                }
                while !bytes[at].is_ascii_whitespace() {
                    at += 1;
                }
                fields += 1;
            }
            at += 1;
            let mut covered = bytes[..at].to_vec();
            let body = bytes.len() - at;
            if kind == "d-" {
                // 2047: the Kinect's "no data", little-endian as fakenect writes it.
                covered.extend(std::iter::repeat_n([0xff, 0x07], body / 2).flatten());
            } else {
                covered.extend(std::iter::repeat_n(0u8, body));
            }
            std::fs::write(&path, covered).unwrap();
        }
    }
}
