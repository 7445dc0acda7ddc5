//! TUM RGB-D benchmark folders: `rgb.txt` and `depth.txt` list
//! `timestamp filename` per line (`#` comments); RGB images are 8-bit PNG,
//! depth images 16-bit PNG with value = depth_m × 5000 (0 = no data), already
//! registered to the colour camera. An optional `groundtruth.txt` holds the
//! true trajectory. RGB and depth are associated by nearest timestamp within
//! the tolerance (20 ms, as the benchmark's `associate.py`); a depth image
//! far from every RGB image is a depth-only frame ([`super::pairing::frames`]).

use std::path::{Path, PathBuf};

use super::pairing::DEPTH_ONLY_AFTER_S;
use super::{FrameSource, SourceError, SourceInfo, SourceKind};
use crate::frame::image::{read_depth_png, read_rgb_image};
use crate::frame::{Frame, Timestamp};

pub const RGB_LIST: &str = "rgb.txt";
pub const DEPTH_LIST: &str = "depth.txt";
/// TUM depth PNG units per metre.
pub const TUM_DEPTH_PER_METRE: f64 = 5000.0;

/// True when `dir` looks like a TUM folder.
pub fn is_tum_folder(dir: &Path) -> bool {
    dir.join(RGB_LIST).is_file() && dir.join(DEPTH_LIST).is_file()
}

/// Parses a TUM file list (`timestamp filename`), sorted by time.
pub fn parse_list(path: &Path) -> Result<Vec<(f64, String)>, SourceError> {
    let bytes = std::fs::read(path).map_err(|source| SourceError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse_list_bytes(&bytes, path)
}

/// Parses the bytes of a TUM file list read from `path` (named in errors,
/// with the line), sorted by time.
pub fn parse_list_bytes(bytes: &[u8], path: &Path) -> Result<Vec<(f64, String)>, SourceError> {
    let mut out = Vec::new();
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let bad = || SourceError::Index {
            path: path.to_owned(),
            line: i + 1,
            expected: "`timestamp filename` (UTF-8)".into(),
            found: String::from_utf8_lossy(raw).trim().to_owned(),
        };
        let line = std::str::from_utf8(raw).map_err(|_| bad())?.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let entry = match (it.next().map(str::parse::<f64>), it.next(), it.next()) {
            (Some(Ok(t)), Some(name), None) if t.is_finite() => (t, name.to_owned()),
            _ => return Err(bad()),
        };
        out.push(entry);
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

/// A list entry: time and file name.
type Listed = (f64, String);

pub struct TumSource {
    dir: PathBuf,
    info: SourceInfo,
    depth_per_metre: f64,
    /// (depth time, depth file, rgb time and file; none for a depth-only frame)
    pairs: Vec<(f64, String, Option<Listed>)>,
    next: usize,
}

impl TumSource {
    pub fn open(dir: &Path, tolerance_s: f64, depth_per_metre: f64) -> Result<Self, SourceError> {
        let depth = parse_list(&dir.join(DEPTH_LIST))?;
        let rgb = parse_list(&dir.join(RGB_LIST))?;
        let dt: Vec<f64> = depth.iter().map(|d| d.0).collect();
        let rt: Vec<f64> = rgb.iter().map(|r| r.0).collect();
        let pairs: Vec<_> = super::pairing::frames(&dt, &rt, tolerance_s)
            .into_iter()
            .map(|(d, r)| (depth[d].0, depth[d].1.clone(), r.map(|r| rgb[r].clone())))
            .collect();
        let paired = pairs.iter().filter(|p| p.2.is_some()).count();
        if pairs.is_empty() {
            return Err(SourceError::NotARecording {
                path: dir.to_owned(),
                reason: format!(
                    "{DEPTH_LIST} lists {} and {RGB_LIST} {} images, and no pair is within {:.0} ms \
                     (nor is a depth image {:.0} ms from every RGB image, which would make it a \
                     depth-only frame)",
                    depth.len(),
                    rgb.len(),
                    tolerance_s * 1e3,
                    DEPTH_ONLY_AFTER_S * 1e3
                ),
            });
        }
        // Check the first pair's files now, so a folder with the wrong paths
        // fails before processing starts; later missing files are bad frames.
        let first_rgb = pairs.iter().find_map(|p| p.2.as_ref().map(|r| &r.1));
        for (list, name) in [(DEPTH_LIST, Some(&pairs[0].1)), (RGB_LIST, first_rgb)] {
            let Some(name) = name else { continue };
            if !dir.join(name).is_file() {
                return Err(SourceError::NotARecording {
                    path: dir.to_owned(),
                    reason: format!("{list} names {name}, which does not exist"),
                });
            }
        }
        let groundtruth = Some(dir.join("groundtruth.txt")).filter(|p| p.is_file());
        let info = SourceInfo {
            kind: SourceKind::Tum,
            path: Some(dir.to_owned()),
            frames: Some(pairs.len()),
            unpaired_rgb: rgb.len() - paired,
            unpaired_depth: depth.len() - pairs.len(),
            depth_only: pairs.len() - paired,
            groundtruth,
            live: false,
            device_serial: None,
        };
        Ok(Self {
            dir: dir.to_owned(),
            info,
            depth_per_metre,
            pairs,
            next: 0,
        })
    }

    fn read(
        dir: &Path,
        depth_per_metre: f64,
        pairs: &[(f64, String, Option<Listed>)],
        index: usize,
    ) -> Result<Frame, String> {
        let (dt, dname, r) = &pairs[index];
        let depth = read_depth_png(&dir.join(dname), depth_per_metre).map_err(|e| e.to_string())?;
        let rgb = match r {
            Some((_, rname)) => Some(read_rgb_image(&dir.join(rname)).map_err(|e| e.to_string())?),
            None => None,
        };
        Ok(Frame {
            index,
            timestamp: Timestamp(*dt),
            depth_ticks: None,
            rgb_ticks: None,
            rgb_timestamp: Timestamp(r.as_ref().map_or(*dt, |r| r.0)),
            rgb,
            depth,
        })
    }
}

impl super::FrameReader for TumSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn timestamp(&self, index: usize) -> f64 {
        self.pairs[index].0
    }

    fn read(&self, index: usize) -> Result<Frame, SourceError> {
        Self::read(&self.dir, self.depth_per_metre, &self.pairs, index)
            .map_err(|reason| SourceError::BadFrame { index, reason })
    }
}

impl FrameSource for TumSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        super::next_indexed(&mut self.next, self.pairs.len(), |i| {
            Self::read(&self.dir, self.depth_per_metre, &self.pairs, i)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::image::{encode_png, PngSamples};
    use crate::frame::DepthUnits;

    fn write_folder(dir: &Path) {
        std::fs::create_dir_all(dir.join("rgb")).unwrap();
        std::fs::create_dir_all(dir.join("depth")).unwrap();
        let mut rgb_list = String::from("# color images\n");
        let mut depth_list = String::from("# depth images\n");
        for k in 0..3 {
            let t = 10.0 + f64::from(k) / 30.0;
            let d: Vec<u16> = (0..12).map(|i| 5000 + i % 4).collect();
            std::fs::write(
                dir.join(format!("depth/{t:.6}.png")),
                encode_png(PngSamples::Grey16(&d), 4, 3),
            )
            .unwrap();
            let r: Vec<u8> = (0..12u8).flat_map(|i| [i % 4, i / 4, 7]).collect();
            // RGB 5 ms later than depth.
            std::fs::write(
                dir.join(format!("rgb/{:.6}.png", t + 0.005)),
                encode_png(PngSamples::Rgb8(&r), 4, 3),
            )
            .unwrap();
            depth_list.push_str(&format!("{t:.6} depth/{t:.6}.png\n"));
            rgb_list.push_str(&format!("{:.6} rgb/{:.6}.png\n", t + 0.005, t + 0.005));
        }
        std::fs::write(dir.join(RGB_LIST), rgb_list).unwrap();
        std::fs::write(dir.join(DEPTH_LIST), depth_list).unwrap();
    }

    #[test]
    fn reads_and_associates_a_folder() {
        let dir = tempfile::tempdir().unwrap();
        write_folder(dir.path());
        assert!(is_tum_folder(dir.path()));
        let mut src = TumSource::open(dir.path(), 0.02, TUM_DEPTH_PER_METRE).unwrap();
        let f = src.next_frame().unwrap().unwrap();
        assert_eq!(f.depth.data[1], 5001);
        assert_eq!(f.rgb.expect("paired").pixel(1, 2), [1, 2, 7]);
        assert!((f.rgb_timestamp.0 - f.timestamp.0 - 0.005).abs() < 1e-9);
        assert_eq!(f.depth.units, DepthUnits::Scaled { per_metre: 5000.0 });
        assert!(src.next_frame().unwrap().is_some());
        assert!(src.next_frame().unwrap().is_some());
        assert!(src.next_frame().unwrap().is_none());
    }

    #[test]
    fn malformed_list_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        write_folder(dir.path());
        std::fs::write(
            dir.path().join(DEPTH_LIST),
            "# x\n10.0 depth/a.png\nnot-a-time depth/b.png\n",
        )
        .unwrap();
        let msg = TumSource::open(dir.path(), 0.02, 5000.0)
            .err()
            .unwrap()
            .to_string();
        assert!(msg.contains("depth.txt, line 3"), "{msg}");
    }

    #[test]
    fn eight_bit_depth_is_rejected_with_file_name() {
        let dir = tempfile::tempdir().unwrap();
        write_folder(dir.path());
        std::fs::write(
            dir.path().join("depth/10.000000.png"),
            encode_png(PngSamples::Grey8(&[3; 12]), 4, 3),
        )
        .unwrap();
        let mut src = TumSource::open(dir.path(), 0.02, 5000.0).unwrap();
        let err = src.next_frame().unwrap_err();
        assert!(err.is_recoverable());
        assert!(
            err.to_string().contains("10.000000.png") && err.to_string().contains("16-bit"),
            "{err}"
        );
    }
}
