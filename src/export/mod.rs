//! `kinectd export`: the map, or the mesh, in the formats other tools open.
//! One file per format, each writing through `io`'s atomic writer, each
//! reading kinectd's own outputs through [`ply`]:
//!
//! | format | from | written by |
//! | --- | --- | --- |
//! | `e57` | map.ply | the `e57` crate: one point cloud, float x y z, 8-bit colour |
//! | `las` | map.ply | the `las` crate: LAS 1.2, point format 2 (x y z, 16-bit colour), 0.1 mm |
//! | `pcd` | map.ply | here ([`pcd`]): PCD 0.7, binary, x y z float and packed rgb |
//! | `obj` | mesh.ply | here ([`obj`]): Wavefront OBJ, `v x y z r g b`, 1-based `f` |
//! | `ply` | mesh.ply | the mesh as kinectd wrote it, checked whole first |

pub mod e57;
pub mod las;
pub mod obj;
pub mod pcd;
pub mod ply;

use std::path::{Path, PathBuf};

use crate::io::WriteError;
use crate::recording::layout::OutputDir;

/// A format `kinectd export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    E57,
    Las,
    Pcd,
    Obj,
    Ply,
}

impl Format {
    pub const ALL: [Format; 5] = [
        Format::E57,
        Format::Las,
        Format::Pcd,
        Format::Obj,
        Format::Ply,
    ];

    /// Its name on the command line and its file extension.
    pub fn name(self) -> &'static str {
        match self {
            Format::E57 => "e57",
            Format::Las => "las",
            Format::Pcd => "pcd",
            Format::Obj => "obj",
            Format::Ply => "ply",
        }
    }

    /// Whether it holds the mesh (else the map's points).
    pub fn is_mesh(self) -> bool {
        matches!(self, Format::Obj | Format::Ply)
    }

    /// Where it goes without `--out`: `DIR/export/map.FORMAT` or
    /// `DIR/export/mesh.FORMAT`.
    pub fn default_out(self, dir: &Path) -> PathBuf {
        let stem = if self.is_mesh() { "mesh" } else { "map" };
        OutputDir::new(dir)
            .exports()
            .join(format!("{stem}.{}", self.name()))
    }
}

impl std::str::FromStr for Format {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Format::ALL
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                let names: Vec<_> = Format::ALL.iter().map(|f| f.name()).collect();
                format!(
                    "`{s}` is not a format kinectd exports: {}",
                    names.join(", ")
                )
            })
    }
}

/// Why an export did not happen. Nothing is written then: the output is
/// as it was.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The map or mesh it reads is not there.
    #[error("{} has no {}: {hint}", dir.display(), file.display())]
    Missing {
        dir: PathBuf,
        file: PathBuf,
        hint: &'static str,
    },
    /// The map or mesh holds nothing to export.
    #[error("{}: {what} is empty, nothing to export", path.display())]
    Empty { path: PathBuf, what: &'static str },
    #[error(transparent)]
    Read(#[from] ply::PlyError),
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// What one export wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub path: PathBuf,
    pub format: Format,
    /// Points (the map) or vertices (the mesh).
    pub points: usize,
    pub triangles: usize,
}

/// Writes `dir`'s map (or mesh) as `format` to `out` (or its
/// [`Format::default_out`]).
pub fn export(dir: &Path, format: Format, out: Option<&Path>) -> Result<Exported, ExportError> {
    let layout = OutputDir::new(dir);
    let (source, what, hint) = if format.is_mesh() {
        (
            layout.mesh(),
            "the mesh",
            "run `kinectd mesh` on it first (or check `[mesh] enabled`)",
        )
    } else {
        (
            layout.map(),
            "the map",
            "run `kinectd replay`, `capture` or `adjust` into it first",
        )
    };
    if !source.is_file() {
        return Err(ExportError::Missing {
            dir: dir.to_owned(),
            file: source.file_name().map(PathBuf::from).unwrap_or_default(),
            hint,
        });
    }
    let ply = ply::read(&source)?;
    if ply.positions.is_empty() || (format.is_mesh() && ply.triangles.is_empty()) {
        return Err(ExportError::Empty { path: source, what });
    }
    let path = out.map_or_else(|| format.default_out(dir), Path::to_path_buf);
    if out.is_none() {
        std::fs::create_dir_all(layout.exports()).map_err(|source| WriteError {
            path: layout.exports(),
            source,
        })?;
    }
    let name = dir
        .file_name()
        .map_or_else(|| "kinectd".into(), |n| n.to_string_lossy().into_owned());
    match format {
        Format::E57 => e57::write(&path, &ply, &name)?,
        Format::Las => las::write(&path, &ply)?,
        Format::Pcd => pcd::write(&path, &ply)?,
        Format::Obj => obj::write(&path, &ply, &name)?,
        // Checked whole above; the bytes kinectd wrote, through the writer.
        Format::Ply => crate::io::write_atomically_with(&path, |w| {
            std::io::copy(&mut std::fs::File::open(&source)?, w).map(drop)
        })?,
    }
    Ok(Exported {
        path,
        format,
        points: ply.positions.len(),
        triangles: ply.triangles.len(),
    })
}

/// An error of a format's crate as the writer's I/O error.
pub(crate) fn io_error(e: impl std::fmt::Display) -> std::io::Error {
    std::io::Error::other(e.to_string())
}

/// A stable identifier of an export's contents, in the GUID layout E57
/// asks for: the same map gives the same file. Two halves of 64 bits,
/// rustc-hash's hasher over the points under two different seeds.
pub(crate) fn content_guid(ply: &ply::Ply) -> String {
    use std::hash::{Hash, Hasher};
    let half = |seed: u64| {
        let mut h = rustc_hash::FxHasher::default();
        seed.hash(&mut h);
        for (p, c) in ply.positions.iter().zip(&ply.colors) {
            p.map(f32::to_bits).hash(&mut h);
            c.hash(&mut h);
        }
        h.finish()
    };
    let hex = format!("{:016x}{:016x}", half(1), half(2));
    format!(
        "{{{}-{}-{}-{}-{}}}",
        &hex[0..8],
        &hex[8..12],
        &hex[12..16],
        &hex[16..20],
        &hex[20..32]
    )
}

#[cfg(test)]
mod tests {
    use super::ply::tests::ply_bytes;
    use super::*;

    const PTS: [([f32; 3], [u8; 3]); 4] = [
        ([1.0, -2.0, 3.5], [10, 20, 30]),
        ([0.0, 0.5, 1.0], [255, 0, 7]),
        ([0.1, 0.5, 1.0], [1, 2, 3]),
        ([-0.25, 0.125, 2.0], [0, 128, 255]),
    ];
    const FACES: [[i32; 3]; 2] = [[0, 1, 2], [2, 1, 3]];

    /// A directory with a map and a mesh of the same four points.
    fn session() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("map.ply"), ply_bytes(&PTS, None)).unwrap();
        std::fs::write(dir.path().join("mesh.ply"), ply_bytes(&PTS, Some(&FACES))).unwrap();
        dir
    }

    /// PCD 0.7 as its specification reads: the header's lines, then the
    /// binary points.
    fn read_pcd(bytes: &[u8]) -> Vec<([f32; 3], [u8; 3])> {
        let mut at = 0;
        let mut fields = HashMap::new();
        loop {
            let end = at + bytes[at..].iter().position(|&b| b == b'\n').unwrap();
            let line = std::str::from_utf8(&bytes[at..end]).unwrap();
            at = end + 1;
            if line.starts_with('#') {
                continue;
            }
            let (key, value) = line.split_once(' ').unwrap();
            fields.insert(key.to_owned(), value.to_owned());
            if key == "DATA" {
                break;
            }
        }
        assert_eq!(fields["VERSION"], "0.7");
        assert_eq!(fields["FIELDS"], "x y z rgb");
        assert_eq!(fields["SIZE"], "4 4 4 4");
        assert_eq!(fields["TYPE"], "F F F U");
        assert_eq!(fields["DATA"], "binary");
        let n: usize = fields["POINTS"].parse().unwrap();
        assert_eq!(fields["WIDTH"].parse::<usize>().unwrap(), n);
        let body = &bytes[at..];
        assert_eq!(body.len(), 16 * n);
        body.chunks_exact(16)
            .map(|c| {
                let f = |k: usize| f32::from_le_bytes(c[k..k + 4].try_into().unwrap());
                let rgb = u32::from_le_bytes(c[12..16].try_into().unwrap());
                assert_eq!(rgb >> 24, 0);
                (
                    [f(0), f(4), f(8)],
                    [(rgb >> 16) as u8, (rgb >> 8) as u8, rgb as u8],
                )
            })
            .collect()
    }

    /// OBJ's `v x y z r g b` and `f a b c` lines (1-based).
    #[allow(clippy::type_complexity)]
    fn read_obj(text: &str) -> (Vec<([f32; 3], [f32; 3])>, Vec<[u32; 3]>) {
        let (mut v, mut f) = (Vec::new(), Vec::new());
        for line in text.lines() {
            let w: Vec<&str> = line.split_whitespace().collect();
            match w.first() {
                Some(&"v") => {
                    let n: Vec<f32> = w[1..].iter().map(|s| s.parse().unwrap()).collect();
                    assert_eq!(n.len(), 6, "{line}");
                    v.push(([n[0], n[1], n[2]], [n[3], n[4], n[5]]));
                }
                Some(&"f") => {
                    let n: Vec<u32> = w[1..].iter().map(|s| s.parse().unwrap()).collect();
                    assert_eq!(n.len(), 3, "{line}");
                    assert!(n.iter().all(|&i| i >= 1 && i as usize <= v.len()), "{line}");
                    f.push([n[0] - 1, n[1] - 1, n[2] - 1]);
                }
                Some(&("#" | "o")) | None => {}
                Some(other) => panic!("unexpected OBJ line `{other}`"),
            }
        }
        (v, f)
    }

    use std::collections::HashMap;

    #[test]
    fn every_format_reads_back_what_it_was_given() {
        let dir = session();
        // E57, by the e57 crate's reader.
        let done = export(dir.path(), Format::E57, None).unwrap();
        assert_eq!(done.path, dir.path().join("export/map.e57"));
        let mut r = ::e57::E57Reader::from_file(&done.path).unwrap();
        let clouds = r.pointclouds();
        assert_eq!(clouds.len(), 1);
        assert_eq!(clouds[0].records, PTS.len() as u64);
        let read: Vec<_> = r
            .pointcloud_simple(&clouds[0])
            .unwrap()
            .map(Result::unwrap)
            .collect();
        for (p, (xyz, rgb)) in read.iter().zip(PTS) {
            let ::e57::CartesianCoordinate::Valid { x, y, z } = p.cartesian else {
                panic!("{:?}", p.cartesian)
            };
            assert_eq!([x as f32, y as f32, z as f32], xyz);
            let c = p.color.as_ref().unwrap();
            let back = [c.red, c.green, c.blue].map(|v| (v * 255.0).round() as u8);
            assert_eq!(back, rgb);
        }
        // LAS, by the las crate's reader: within its 0.1 mm resolution.
        let out = dir.path().join("elsewhere.las");
        export(dir.path(), Format::Las, Some(&out)).unwrap();
        let mut r = ::las::Reader::from_path(&out).unwrap();
        assert_eq!(r.header().number_of_points(), PTS.len() as u64);
        let points = r.read_all().unwrap();
        for (p, (xyz, rgb)) in points.points().map(Result::unwrap).zip(PTS) {
            for (got, want) in [p.x, p.y, p.z].iter().zip(xyz) {
                assert!((got - f64::from(want)).abs() <= las::SCALE_M / 2.0 + 1e-9);
            }
            let c = p.color.unwrap();
            assert_eq!([c.red, c.green, c.blue], rgb.map(|v| u16::from(v) * 257));
        }
        // PCD and OBJ, by the parsers above.
        let done = export(dir.path(), Format::Pcd, None).unwrap();
        assert_eq!(read_pcd(&std::fs::read(done.path).unwrap()), PTS.to_vec());
        let done = export(dir.path(), Format::Obj, None).unwrap();
        assert_eq!((done.points, done.triangles), (4, 2));
        let (v, f) = read_obj(&std::fs::read_to_string(done.path).unwrap());
        assert_eq!(f, FACES.map(|t| t.map(|i| i as u32)).to_vec());
        for ((xyz, c), (want, rgb)) in v.iter().zip(PTS) {
            assert_eq!(*xyz, want);
            for (got, want) in c.iter().zip(rgb) {
                assert!((got * 255.0 - f32::from(want)).abs() < 0.05);
            }
        }
        // PLY: the mesh as written.
        let done = export(dir.path(), Format::Ply, None).unwrap();
        assert_eq!(
            std::fs::read(done.path).unwrap(),
            std::fs::read(dir.path().join("mesh.ply")).unwrap()
        );
        // The same map gives the same file.
        let a = std::fs::read(dir.path().join("export/map.e57")).unwrap();
        let b = dir.path().join("again.e57");
        export(dir.path(), Format::E57, Some(&b)).unwrap();
        assert_eq!(a, std::fs::read(b).unwrap());
        let a = std::fs::read(&out).unwrap();
        export(dir.path(), Format::Las, Some(&out)).unwrap();
        assert_eq!(a, std::fs::read(&out).unwrap());
    }

    #[test]
    fn what_cannot_be_exported_is_refused_and_nothing_written() {
        let dir = tempfile::tempdir().unwrap();
        let e = export(dir.path(), Format::Las, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no map.ply"), "{e}");
        let e = export(dir.path(), Format::Obj, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no mesh.ply") && e.contains("kinectd mesh"),
            "{e}"
        );
        std::fs::write(dir.path().join("map.ply"), ply_bytes(&[], None)).unwrap();
        let e = export(dir.path(), Format::Pcd, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("map.ply") && e.contains("empty"), "{e}");
        std::fs::write(dir.path().join("mesh.ply"), ply_bytes(&PTS, Some(&[]))).unwrap();
        let e = export(dir.path(), Format::Ply, None).unwrap_err();
        assert!(matches!(e, ExportError::Empty { .. }), "{e}");
        std::fs::write(
            dir.path().join("map.ply"),
            b"ply\nformat ascii 1.0\nend_header\n",
        )
        .unwrap();
        let e = export(dir.path(), Format::E57, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("map.ply") && e.contains("ascii"), "{e}");
        assert!(!dir.path().join("export").exists());
        // An output that cannot be written names it, and leaves no part.
        let dir = session();
        let out = dir.path().join("no/such/dir/map.e57");
        for format in [Format::E57, Format::Las, Format::Pcd] {
            let e = export(dir.path(), format, Some(&out)).unwrap_err();
            assert!(matches!(e, ExportError::Write(_)), "{e}");
            assert!(e.to_string().contains("no/such/dir/map.e57"), "{e}");
        }
        assert!("E57".parse::<Format>().unwrap() == Format::E57);
        let e = "xyz".parse::<Format>().unwrap_err();
        assert!(e.contains("e57, las, pcd, obj, ply"), "{e}");
    }
}
