//! Reads `map.ply` and `mesh.ply` as kinectd writes them: binary
//! little-endian, `element vertex` with float x y z and uchar red green
//! blue, and for the mesh `element face` with `list uchar int
//! vertex_indices` (triangles). Any other layout, a short file or a face
//! naming a vertex that is not there is an error naming the file.
//!
//! The report's pictures and every export read the outputs through here.

use std::io::Read;
use std::path::{Path, PathBuf};

/// A PLY file that is not what kinectd writes, or that cannot be read.
#[derive(Debug, thiserror::Error)]
#[error("cannot read {}: {problem}", path.display())]
pub struct PlyError {
    pub path: PathBuf,
    pub problem: String,
}

/// The vertices (and triangles, for a mesh) of a kinectd PLY file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Ply {
    pub positions: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    /// Empty for a map.
    pub triangles: Vec<[u32; 3]>,
    /// The voxel size the header's comment gives.
    pub voxel_m: Option<f64>,
}

/// Bytes per vertex: three floats, three bytes.
const VERTEX_BYTES: usize = 15;
/// Bytes per triangle: its count (3) and three ints.
const FACE_BYTES: usize = 13;

const VERTEX_PROPERTIES: [&str; 6] = [
    "float x",
    "float y",
    "float z",
    "uchar red",
    "uchar green",
    "uchar blue",
];

/// Reads `path`.
pub fn read(path: &Path) -> Result<Ply, PlyError> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|e| PlyError {
            path: path.to_owned(),
            problem: e.to_string(),
        })?;
    parse(&bytes, path)
}

/// Parses the bytes of `path`.
pub fn parse(bytes: &[u8], path: &Path) -> Result<Ply, PlyError> {
    let bad = |problem: String| PlyError {
        path: path.to_owned(),
        problem,
    };
    const END: &[u8] = b"end_header\n";
    let end = bytes
        .windows(END.len())
        .take(4096)
        .position(|w| w == END)
        .ok_or_else(|| bad("no `end_header` line in the first 4 KiB".into()))?;
    let header =
        std::str::from_utf8(&bytes[..end]).map_err(|_| bad("the header is not text".into()))?;
    let mut lines = header.lines();
    if lines.next() != Some("ply") {
        return Err(bad("does not start with `ply`".into()));
    }
    let count = |n: &str, what: &str| {
        n.parse::<usize>()
            .map_err(|_| bad(format!("{what} count `{n}` is not a number")))
    };
    let (mut vertices, mut faces) = (None, None);
    let mut properties = Vec::new();
    let mut voxel_m = None;
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", "binary_little_endian", "1.0"] => {}
            ["format", other, ..] => {
                return Err(bad(format!(
                    "format {other}: expected binary_little_endian as kinectd writes"
                )))
            }
            ["element", "vertex", n] if vertices.is_none() && faces.is_none() => {
                vertices = Some(count(n, "vertex")?);
            }
            ["element", "face", n] if vertices.is_some() && faces.is_none() => {
                faces = Some(count(n, "face")?);
            }
            ["element", other, ..] => {
                return Err(bad(format!("unexpected element `{other}`")));
            }
            ["property", "list", "uchar", "int", "vertex_indices"] if faces.is_some() => {}
            ["property", ty, name] if faces.is_none() => properties.push(format!("{ty} {name}")),
            ["comment", rest @ ..] => {
                if let Some(k) = rest.iter().position(|w| *w == "voxel") {
                    voxel_m = rest.get(k + 1).and_then(|v| v.parse::<f64>().ok());
                }
            }
            _ => return Err(bad(format!("unexpected header line `{line}`"))),
        }
    }
    if properties != VERTEX_PROPERTIES {
        return Err(bad(format!(
            "vertex properties [{}]: expected [{}]",
            properties.join(", "),
            VERTEX_PROPERTIES.join(", ")
        )));
    }
    let vertices = vertices.ok_or_else(|| bad("no `element vertex` line".into()))?;
    let faces = faces.unwrap_or(0);
    let body = &bytes[end + END.len()..];
    let expected = vertices
        .checked_mul(VERTEX_BYTES)
        .zip(faces.checked_mul(FACE_BYTES))
        .and_then(|(v, f)| v.checked_add(f));
    if expected != Some(body.len()) {
        let expected = expected.map_or_else(|| "more".into(), |n| n.to_string());
        return Err(bad(format!(
            "{} bytes after the header, expected {expected} for {vertices} vertices and {faces} triangles",
            body.len(),
        )));
    }
    let (vertex_bytes, face_bytes) = body.split_at(vertices * VERTEX_BYTES);
    let mut ply = Ply {
        positions: Vec::with_capacity(vertices),
        colors: Vec::with_capacity(vertices),
        triangles: Vec::with_capacity(faces),
        voxel_m,
    };
    let f32_at = |b: &[u8], k: usize| f32::from_le_bytes([b[k], b[k + 1], b[k + 2], b[k + 3]]);
    for v in vertex_bytes.chunks_exact(VERTEX_BYTES) {
        ply.positions
            .push([f32_at(v, 0), f32_at(v, 4), f32_at(v, 8)]);
        ply.colors.push([v[12], v[13], v[14]]);
    }
    for (k, f) in face_bytes.chunks_exact(FACE_BYTES).enumerate() {
        if f[0] != 3 {
            return Err(bad(format!(
                "face {k} has {} vertices: kinectd writes triangles",
                f[0]
            )));
        }
        let i = |j: usize| i32::from_le_bytes([f[j], f[j + 1], f[j + 2], f[j + 3]]);
        let mut t = [0u32; 3];
        for (c, slot) in t.iter_mut().enumerate() {
            let v = i(1 + 4 * c);
            *slot = u32::try_from(v)
                .ok()
                .filter(|&v| (v as usize) < vertices)
                .ok_or_else(|| bad(format!("face {k} names vertex {v}, of {vertices} vertices")))?;
        }
        ply.triangles.push(t);
    }
    Ok(ply)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A PLY as kinectd writes it: the map's layout, or the mesh's with faces.
    pub(crate) fn ply_bytes(points: &[([f32; 3], [u8; 3])], faces: Option<&[[i32; 3]]>) -> Vec<u8> {
        let mut b = format!(
            "ply\nformat binary_little_endian 1.0\ncomment kinectd map, voxel 0.01 m, world = first depth camera frame\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n",
            points.len()
        );
        if let Some(f) = faces {
            b += &format!(
                "element face {}\nproperty list uchar int vertex_indices\n",
                f.len()
            );
        }
        b += "end_header\n";
        let mut b = b.into_bytes();
        for (p, c) in points {
            for v in p {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.extend_from_slice(c);
        }
        for t in faces.unwrap_or(&[]) {
            b.push(3);
            for v in t {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b
    }

    const PTS: [([f32; 3], [u8; 3]); 3] = [
        ([1.0, -2.0, 3.5], [10, 20, 30]),
        ([0.0, 0.5, 1.0], [255, 0, 7]),
        ([0.1, 0.5, 1.0], [1, 2, 3]),
    ];

    #[test]
    fn a_map_and_a_mesh_read_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ply");
        std::fs::write(&path, ply_bytes(&PTS, None)).unwrap();
        let m = read(&path).unwrap();
        assert_eq!(m.positions, PTS.map(|p| p.0).to_vec());
        assert_eq!(m.colors, PTS.map(|p| p.1).to_vec());
        assert!(m.triangles.is_empty());
        assert_eq!(m.voxel_m, Some(0.01));
        std::fs::write(&path, ply_bytes(&PTS, Some(&[[0, 1, 2], [2, 1, 0]]))).unwrap();
        let m = read(&path).unwrap();
        assert_eq!(m.triangles, vec![[0, 1, 2], [2, 1, 0]]);
    }

    #[test]
    fn a_truncated_foreign_or_inconsistent_file_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mesh.ply");
        let refused = |bytes: &[u8], words: &[&str]| {
            std::fs::write(&path, bytes).unwrap();
            let e = read(&path).unwrap_err().to_string();
            assert!(e.contains("mesh.ply"), "{e}");
            assert!(words.iter().all(|w| e.contains(w)), "{e}");
        };
        let mut short = ply_bytes(&PTS, Some(&[[0, 1, 2]]));
        short.pop();
        refused(&short, &["57 bytes", "expected 58"]);
        refused(&ply_bytes(&PTS, Some(&[[0, 1, 3]])), &["vertex 3", "of 3"]);
        refused(&ply_bytes(&PTS, Some(&[[0, -1, 2]])), &["vertex -1"]);
        refused(b"ply\nformat ascii 1.0\nend_header\n", &["ascii"]);
        refused(b"not a ply at all", &["end_header"]);
        assert!(read(&dir.path().join("absent.ply"))
            .unwrap_err()
            .to_string()
            .contains("absent.ply"));
    }
}
