//! `graph.g2o`: the pose graph as g2o, GTSAM and Ceres read it, with
//! kinectd's own lines as comments (each vertex's time, each edge's kind);
//! the reader, and the writer that appends it line by line while a
//! session runs and reads back what it writes.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix6, Quaternion, Translation3, UnitQuaternion};

use super::{from_g2o_information, to_g2o_information, Edge, EdgeKind, PoseGraph, Vertex};
use crate::geometry::Pose;
use crate::io::{write_atomically, WriteError};

/// Errors reading or writing `graph.g2o`.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("cannot read pose graph {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("{}, line {line}: {message}", path.display())]
    Format {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// The file's header: what the numbers mean.
const G2O_HEADER: &str = "\
# kinectd pose graph (DESIGN.md, graph.g2o). Vertex ids are frame indices of the recording;
# VERTEX_SE3:QUAT id x y z qx qy qz qw is world_from_camera (metres), the first frame is the origin.
# EDGE_SE3:QUAT i j x y z qx qy qz qw + 21 numbers: the pose of j in i's frame and the upper
# triangle (row-major) of the information of g2o's EdgeSE3 error (dx dy dz dqx dqy dqz).
# kinectd's own lines (comments to other tools): '# kinectd time ID T' gives a vertex's time
# in seconds; '# kinectd edge KIND' marks the next edge (odometry, recovered, loop, closure).
";

/// Text of `graph` in g2o's format, with kinectd's annotations as comments.
pub fn to_g2o(graph: &PoseGraph) -> String {
    let mut out = String::from(G2O_HEADER);
    let gauge = graph.gauge();
    for v in &graph.vertices {
        out.push_str(&vertex_lines(v, Some(v.id) == gauge));
    }
    for e in &graph.edges {
        out.push_str(&edge_lines(e));
    }
    out
}

/// The seven numbers `x y z qx qy qz qw` of a pose, exactly as stored.
fn tum_numbers(pose: &Pose) -> [f64; 7] {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

/// A pose from `x y z qx qy qz qw`; a quaternion already of unit length (as
/// written by [`to_g2o`]) is taken as it is, so that a graph round-trips exactly.
fn pose_of(v: &[f64]) -> Option<Pose> {
    let q = Quaternion::new(v[6], v[3], v[4], v[5]);
    let norm = q.norm();
    if !norm.is_finite() || norm < 1e-9 {
        return None;
    }
    let rotation = if (norm - 1.0).abs() < 1e-12 {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::from_quaternion(q)
    };
    Some(Pose::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        rotation,
    ))
}

/// Reads a graph written by [`to_g2o`], or any g2o file of `VERTEX_SE3:QUAT`
/// and `EDGE_SE3:QUAT` lines (edges without a kinectd mark are odometry;
/// vertices without a time get their id as time). `FIX` and comments are
/// skipped; any other line is an error naming the line.
pub fn from_g2o(text: &str, path: &Path) -> Result<PoseGraph, GraphError> {
    let mut reader = G2oReader::new(path);
    for line in text.lines() {
        reader.line(line)?;
    }
    reader.finish()
}

/// [`from_g2o`] line by line: `kinectd adjust` feeds it a file's lines,
/// the live [`G2oWriter`] the lines it writes, so that both hand the
/// post-session stage the same graph.
#[derive(Debug)]
pub struct G2oReader {
    path: PathBuf,
    graph: PoseGraph,
    times: Vec<(usize, f64)>,
    next_kind: Option<EdgeKind>,
    lines: usize,
}

impl G2oReader {
    /// A reader for the file `path` (named in its errors).
    pub fn new(path: &Path) -> Self {
        Self {
            path: path.to_owned(),
            graph: PoseGraph::default(),
            times: Vec::new(),
            next_kind: None,
            lines: 0,
        }
    }

    /// Takes the file's next line (without its newline).
    pub fn line(&mut self, raw: &str) -> Result<(), GraphError> {
        self.lines += 1;
        let line = raw.trim();
        let bad = |message: String| GraphError::Format {
            path: self.path.clone(),
            line: self.lines,
            message,
        };
        if line.is_empty() {
            return Ok(());
        }
        if let Some(rest) = line.strip_prefix("# kinectd ") {
            let words: Vec<&str> = rest.split_whitespace().collect();
            match words.as_slice() {
                ["time", id, t] => {
                    let id = id
                        .parse()
                        .map_err(|_| bad(format!("vertex id {id:?} is not an integer")))?;
                    let t: f64 = t
                        .parse()
                        .ok()
                        .filter(|t: &f64| t.is_finite())
                        .ok_or_else(|| bad(format!("time {t:?} is not a number")))?;
                    self.times.push((id, t));
                }
                ["edge", kind] => {
                    self.next_kind = Some(EdgeKind::from_tag(kind).ok_or_else(|| {
                        bad(format!(
                            "edge kind {kind:?} is not odometry, recovered, loop or closure"
                        ))
                    })?);
                }
                _ => {}
            }
            return Ok(());
        }
        if line.starts_with('#') {
            return Ok(());
        }
        let mut words = line.split_whitespace();
        let tag = words.next().unwrap_or_default();
        let words: Vec<&str> = words.collect();
        let numbers = |expected: usize, what: &str| -> Result<Vec<f64>, GraphError> {
            let values: Vec<f64> = words
                .iter()
                .filter_map(|w| w.parse::<f64>().ok().filter(|v| v.is_finite()))
                .collect();
            if words.len() != expected || values.len() != expected {
                return Err(bad(format!(
                    "{tag} needs {expected} numbers ({what}), found {:?}",
                    words.join(" ")
                )));
            }
            Ok(values)
        };
        let id = |v: f64| -> Result<usize, GraphError> {
            if v >= 0.0 && v.fract() == 0.0 && v < 1e15 {
                Ok(v as usize)
            } else {
                Err(bad(format!("{v} is not a vertex id")))
            }
        };
        match tag {
            "VERTEX_SE3:QUAT" => {
                let v = numbers(8, "id x y z qx qy qz qw")?;
                let pose = pose_of(&v[1..8]).ok_or_else(|| bad("zero quaternion".into()))?;
                self.graph.vertices.push(Vertex {
                    id: id(v[0])?,
                    timestamp: v[0],
                    world_from_camera: pose,
                });
            }
            "EDGE_SE3:QUAT" => {
                let v = numbers(30, "i j x y z qx qy qz qw and 21 information entries")?;
                let pose = pose_of(&v[2..9]).ok_or_else(|| bad("zero quaternion".into()))?;
                let mut info = Matrix6::zeros();
                let mut k = 9;
                for r in 0..6 {
                    for c in r..6 {
                        info[(r, c)] = v[k];
                        info[(c, r)] = v[k];
                        k += 1;
                    }
                }
                let (from, to) = (id(v[0])?, id(v[1])?);
                self.graph.edges.push(Edge {
                    from,
                    to,
                    from_from_to: pose,
                    information: from_g2o_information(&info),
                    kind: self.next_kind.take().unwrap_or(EdgeKind::Odometry),
                });
            }
            "FIX" => {
                let Some(v) = words.first() else {
                    return Err(bad("FIX names no vertex".into()));
                };
                let fixed = v
                    .parse::<usize>()
                    .map_err(|_| bad(format!("FIX {v:?}: not a vertex id")))?;
                self.graph.fixed.get_or_insert(fixed);
            }
            other => {
                return Err(bad(format!(
                    "{other:?} is not a line kinectd reads (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, FIX, # comments)"
                )))
            }
        }
        Ok(())
    }

    /// The graph: each vertex given its time, every edge's ends checked.
    pub fn finish(self) -> Result<PoseGraph, GraphError> {
        let Self {
            path,
            mut graph,
            times,
            ..
        } = self;
        let mut position = rustc_hash::FxHashMap::default();
        for (k, v) in graph.vertices.iter().enumerate() {
            if position.insert(v.id, k).is_some() {
                return Err(GraphError::Format {
                    path,
                    line: 0,
                    message: format!("vertex {} is defined twice", v.id),
                });
            }
        }
        for (id, t) in times {
            if let Some(&k) = position.get(&id) {
                graph.vertices[k].timestamp = t;
            }
        }
        for e in &graph.edges {
            for end in [e.from, e.to] {
                if !position.contains_key(&end) {
                    return Err(GraphError::Format {
                        path,
                        line: 0,
                        message: format!(
                            "edge {} → {} names vertex {end}, which is not defined",
                            e.from, e.to
                        ),
                    });
                }
            }
        }
        Ok(graph)
    }
}

/// Appends stations and edges to `graph.g2o` as the odometry produces them,
/// each line flushed, so that a session that ends abruptly keeps its graph
/// up to its last registered frame. (The post-session stage then rewrites
/// the file whole, atomically, with the loop edges and the adjusted stations.)
///
/// It also reads back, with [`G2oReader`], every line it writes: [`Self::finish`]
/// returns the graph exactly as the file holds it (the information matrix
/// from its upper triangle), so that the post-session stage, given it in
/// memory, computes what `kinectd adjust` computes from the file.
pub struct G2oWriter {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    fixed: bool,
    reader: G2oReader,
    /// The first line the reader refused, returned by [`Self::finish`]
    /// (the file is written on, as `kinectd adjust` would then refuse it).
    unreadable: Option<GraphError>,
}

impl G2oWriter {
    pub fn create(path: &Path) -> Result<Self, GraphError> {
        let err = |source| WriteError {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::create(path).map_err(err)?;
        let mut w = Self {
            path: path.to_owned(),
            out: std::io::BufWriter::new(file),
            fixed: false,
            reader: G2oReader::new(path),
            unreadable: None,
        };
        w.write(G2O_HEADER)?;
        Ok(w)
    }

    fn write(&mut self, text: &str) -> Result<(), GraphError> {
        use std::io::Write;
        let path = &self.path;
        self.out
            .write_all(text.as_bytes())
            .and_then(|_| self.out.flush())
            .map_err(|source| {
                GraphError::from(WriteError {
                    path: path.clone(),
                    source,
                })
            })?;
        for line in text.lines() {
            if let Err(e) = self.reader.line(line) {
                self.unreadable.get_or_insert(e);
            }
        }
        Ok(())
    }

    /// A station and the edge that reaches it, in one write: killed at any
    /// instant, the file holds both or neither. The first station is fixed,
    /// unless `continuing` (a session continued in an earlier one's map):
    /// then the station `anchor` says is (the first that relocalised there).
    pub fn push_station(
        &mut self,
        v: &Vertex,
        edge: Option<&Edge>,
        (continuing, anchor): (bool, bool),
    ) -> Result<(), GraphError> {
        let fix = if continuing { anchor } else { !self.fixed };
        let mut text = vertex_lines(v, fix && !self.fixed);
        self.fixed |= fix;
        if let Some(e) = edge {
            text += &edge_lines(e);
        }
        self.write(&text)
    }

    /// Syncs the file; the graph it holds.
    pub fn finish(mut self) -> Result<PoseGraph, GraphError> {
        self.write("")?;
        self.out.get_ref().sync_all().map_err(|source| {
            GraphError::from(WriteError {
                path: self.path.clone(),
                source,
            })
        })?;
        match self.unreadable {
            Some(e) => Err(e),
            None => self.reader.finish(),
        }
    }
}

/// The `VERTEX_SE3:QUAT` line of a station, its time, and `FIX` for the first.
fn vertex_lines(v: &Vertex, fixed: bool) -> String {
    let mut out = String::new();
    let [x, y, z, qx, qy, qz, qw] = tum_numbers(&v.world_from_camera);
    // `{}` writes the shortest text that reads back to the same f64.
    let _ = writeln!(
        out,
        "VERTEX_SE3:QUAT {} {x} {y} {z} {qx} {qy} {qz} {qw}",
        v.id
    );
    let _ = writeln!(out, "# kinectd time {} {}", v.id, v.timestamp);
    if fixed {
        let _ = writeln!(out, "FIX {}", v.id);
    }
    out
}

/// The kinectd mark and the `EDGE_SE3:QUAT` line of one edge.
fn edge_lines(e: &Edge) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "# kinectd edge {}", e.kind.tag());
    let [x, y, z, qx, qy, qz, qw] = tum_numbers(&e.from_from_to);
    let _ = write!(
        out,
        "EDGE_SE3:QUAT {} {} {x} {y} {z} {qx} {qy} {qz} {qw}",
        e.from, e.to
    );
    let info = to_g2o_information(&e.information);
    for r in 0..6 {
        for c in r..6 {
            let _ = write!(out, " {}", info[(r, c)]);
        }
    }
    out.push('\n');
    out
}

/// Writes `graph` to `path` atomically.
pub fn write_g2o(graph: &PoseGraph, path: &Path) -> Result<(), GraphError> {
    Ok(write_atomically(path, to_g2o(graph).as_bytes())?)
}

/// Reads `graph.g2o`.
pub fn read_g2o(path: &Path) -> Result<PoseGraph, GraphError> {
    let text = std::fs::read_to_string(path).map_err(|source| GraphError::Read {
        path: path.to_owned(),
        source,
    })?;
    from_g2o(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se3::pose_from_params;

    fn sample_graph() -> PoseGraph {
        let poses: Vec<Pose> = (0..4)
            .map(|k| {
                let k = f64::from(k);
                pose_from_params(&[0.1 * k, -0.05 * k, 0.3 * k, k, 0.5 * k, -0.2])
            })
            .collect();
        let info = |s: f64| {
            let a = Matrix6::from_fn(|r, c| ((r * 7 + c * 3) % 5) as f64 * 0.1 * s);
            a * a.transpose() + Matrix6::identity() * s
        };
        let kinds = [
            EdgeKind::Odometry,
            EdgeKind::Recovered,
            EdgeKind::Odometry,
            EdgeKind::Loop,
            EdgeKind::Closure,
        ];
        let pairs = [(0, 1), (1, 2), (2, 3), (0, 3), (3, 0)];
        PoseGraph {
            vertices: poses
                .iter()
                .enumerate()
                .map(|(k, p)| Vertex {
                    id: k * 2,
                    timestamp: 1_700_000_000.123456 + k as f64 / 30.0,
                    world_from_camera: *p,
                })
                .collect(),
            edges: pairs
                .iter()
                .zip(kinds)
                .enumerate()
                .map(|(n, (&(a, b), kind))| Edge {
                    from: a * 2,
                    to: b * 2,
                    from_from_to: poses[a].inverse() * poses[b],
                    information: info(1.0 + n as f64 * 1e3),
                    kind,
                })
                .collect(),
            // Held fixed: a station other than the first (a continued session).
            fixed: Some(4),
        }
    }

    #[test]
    fn g2o_round_trips_exactly() {
        let graph = sample_graph();
        let text = to_g2o(&graph);
        let back = from_g2o(&text, Path::new("graph.g2o")).unwrap();
        assert_eq!(back, graph);
        // And again through the file functions.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("graph.g2o");
        write_g2o(&graph, &path).unwrap();
        assert_eq!(read_g2o(&path).unwrap(), graph);
    }

    #[test]
    fn plain_g2o_reads_and_bad_lines_are_named() {
        let text = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n\
                    EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 4 0 0 4 0 4\n";
        let g = from_g2o(text, Path::new("x.g2o")).unwrap();
        assert_eq!(g.vertices.len(), 2);
        assert_eq!(g.edges[0].kind, EdgeKind::Odometry);
        // g2o's rotation information 4 is 1 in rotation-vector units.
        assert!((g.edges[0].information[(3, 3)] - 1.0).abs() < 1e-12);
        let err = from_g2o("VERTEX_SE3:QUAT 0 0 0\n", Path::new("x.g2o"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("x.g2o, line 1") && err.contains("8 numbers"),
            "{err}"
        );
        let err = from_g2o("EDGE_SE2 0 1 0 0 0\n", Path::new("x.g2o"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("EDGE_SE2"), "{err}");
        let err = from_g2o(
            "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1\n",
            Path::new("x.g2o"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("vertex 5"), "{err}");
    }
}
