//! The isosurface of the volume: Naive Surface Nets (Gibson 1998, as
//! `fast-surface-nets` runs it), written here because the crates take a
//! dense signed-distance array with no notion of a voxel never observed.
//! Given one, a voxel the sensor never saw would have to be "outside" or
//! "inside", and either invents a surface where the truncation band ends
//! (Open3D's marching cubes skips every cell with an unobserved corner;
//! so does this).
//!
//! - A **cell** (the cube between eight voxel centres) whose corners are all
//!   observed and not all of one sign gets one vertex: the mean of the
//!   points where the zero level crosses its edges (linear between the two
//!   corners), coloured by the mean colour there.
//! - Each **voxel edge** the surface crosses, whose four surrounding cells
//!   all have a vertex, gives a quad of them, two triangles, turned so that
//!   their normal points from inside (negative) to outside.
//! - **Small fragments** — connected pieces of fewer than
//!   `mesh.min_fragment_triangles` triangles — are removed: speckles of
//!   noise and flying pixels at depth edges, not surfaces.
//!
//! The cells are visited block by block in key order, so the mesh is the
//! same for any number of threads.

use nalgebra::Vector3;
use rustc_hash::FxHashMap;

use super::volume::{local_index, Key, Volume, Voxel, BLOCK, BLOCK_VOXELS};

/// No vertex in this cell.
const NONE: u32 = u32::MAX;

/// A triangle mesh: vertex positions (metres, world frame), colours, and
/// triangles as vertex indices.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// The 12 edges of a cell as pairs of its corners (corner `c` is at
/// offset `(c & 1, c >> 1 & 1, c >> 2 & 1)`).
const EDGES: [(usize, usize); 12] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (1, 3),
    (4, 6),
    (5, 7),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

/// A voxel as the surface reads it: its mean signed distance and colour.
#[derive(Debug, Clone, Copy, Default)]
struct Corner {
    tsdf: f32,
    color: [f32; 3],
}

/// The voxels a block's cells reach: the block and its neighbours on the
/// positive side, as one padded (BLOCK + 1)³ array (`None`: not observed).
fn padded(volume: &Volume, key: &Key, min_observations: u16) -> Vec<Option<Corner>> {
    let n = BLOCK + 1;
    // The block and its seven neighbours towards +x, +y, +z.
    let near: Vec<Option<&super::volume::Block>> = (0..8)
        .map(|c| {
            volume.block(&[
                key[0] + (c & 1),
                key[1] + (c >> 1 & 1),
                key[2] + (c >> 2 & 1),
            ])
        })
        .collect();
    let mut out = vec![None; (n * n * n) as usize];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let c = (x / BLOCK) | (y / BLOCK) << 1 | (z / BLOCK) << 2;
                let i = local_index(x % BLOCK, y % BLOCK, z % BLOCK);
                out[(x + n * (y + n * z)) as usize] = near[c as usize]
                    .map(|b| b[i])
                    .filter(|v| v.observations >= min_observations)
                    .map(|v: Voxel| Corner {
                        tsdf: v.tsdf(),
                        color: v.color(),
                    });
            }
        }
    }
    out
}

/// Extracts the mesh of `volume` over the voxels at least
/// `min_observations` frames updated, fragments under
/// `min_fragment_triangles` removed, on `threads` threads. The blocks go in
/// key order, in chunks whose results are joined in that order, so the mesh
/// is the same on any number of threads.
pub fn extract(
    volume: &Volume,
    min_fragment_triangles: usize,
    min_observations: u16,
    threads: usize,
) -> Mesh {
    let min_observations = min_observations.max(1);
    let keys = volume.keys();
    let n = BLOCK + 1;
    let at = |x: i32, y: i32, z: i32| (x + n * (y + n * z)) as usize;
    let chunks: Vec<&[Key]> = keys.chunks(256).collect();
    // 1. A vertex per cell the surface crosses.
    let (found, _) = crate::parallel::map_indexed(
        chunks.len(),
        threads,
        || (),
        |(), k| {
            let mut out: Vec<([i32; 3], [f32; 3], [u8; 3])> = Vec::new();
            for key in chunks[k] {
                cell_vertices(volume, key, min_observations, &mut out);
            }
            out
        },
    );
    let mut mesh = Mesh::default();
    // Each block's cells' vertex indices (`NONE`: no vertex), so that a quad
    // finds its four cells in the few blocks around its own, not by one
    // lookup per cell in a map of every vertex (half the extraction's time).
    let mut cell_vertex: FxHashMap<Key, Box<[u32; BLOCK_VOXELS]>> = FxHashMap::default();
    for (g, position, color) in found.into_iter().flatten() {
        let key = g.map(|c| c.div_euclid(BLOCK));
        let [x, y, z] = g.map(|c| c.rem_euclid(BLOCK));
        cell_vertex
            .entry(key)
            .or_insert_with(|| Box::new([NONE; BLOCK_VOXELS]))[local_index(x, y, z)] =
            mesh.positions.len() as u32;
        mesh.positions.push(position);
        mesh.colors.push(color);
    }
    // 2. A quad per crossed edge whose four cells have vertices (the
    // padded voxels made again: kept for every block they would take
    // (BLOCK + 1)³ voxels each).
    let (quads, _) = crate::parallel::map_indexed(
        chunks.len(),
        threads,
        || (),
        |(), k| {
            let mut triangles: Vec<[u32; 3]> = Vec::new();
            for key in chunks[k] {
                let grid = padded(volume, key, min_observations);
                // The cells of this block and of its neighbours towards -x,
                // -y, -z (a quad's cells lie up to one cell below its edge).
                let below: [Option<&[u32; BLOCK_VOXELS]>; 8] = std::array::from_fn(|c| {
                    let c = c as i32;
                    cell_vertex
                        .get(&[
                            key[0] - (c & 1),
                            key[1] - (c >> 1 & 1),
                            key[2] - (c >> 2 & 1),
                        ])
                        .map(|b| &**b)
                });
                for z in 0..BLOCK {
                    for y in 0..BLOCK {
                        for x in 0..BLOCK {
                            let Some(v0) = grid[at(x, y, z)] else {
                                continue;
                            };
                            for axis in 0..3 {
                                let mut step = [x, y, z];
                                step[axis] += 1;
                                let Some(v1) = grid[at(step[0], step[1], step[2])] else {
                                    continue;
                                };
                                if (v0.tsdf < 0.0) == (v1.tsdf < 0.0) {
                                    continue;
                                }
                                let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
                                let cell = |db: i32, dc: i32| {
                                    let mut p = [x, y, z];
                                    p[b] -= db;
                                    p[c] -= dc;
                                    let side = usize::from(p[0] < 0)
                                        | usize::from(p[1] < 0) << 1
                                        | usize::from(p[2] < 0) << 2;
                                    let [px, py, pz] = p.map(|q| q.rem_euclid(BLOCK));
                                    below[side]
                                        .map(|cells| cells[local_index(px, py, pz)])
                                        .filter(|&v| v != NONE)
                                };
                                let (Some(q0), Some(q1), Some(q2), Some(q3)) =
                                    (cell(0, 0), cell(1, 0), cell(1, 1), cell(0, 1))
                                else {
                                    continue;
                                };
                                // Outward: towards the positive (free-space) end.
                                let outward = if v1.tsdf > v0.tsdf { 1.0 } else { -1.0 };
                                let mut quad = [[q0, q1, q2], [q0, q2, q3]];
                                let p = |i: u32| {
                                    Vector3::from(mesh.positions[i as usize]).cast::<f64>()
                                };
                                let normal = (p(q1) - p(q0)).cross(&(p(q2) - p(q0)));
                                if normal[axis] * outward < 0.0 {
                                    quad = [[q0, q2, q1], [q0, q3, q2]];
                                }
                                triangles.extend(quad);
                            }
                        }
                    }
                }
            }
            triangles
        },
    );
    mesh.triangles = quads.into_iter().flatten().collect();
    remove_fragments(&mut mesh, min_fragment_triangles);
    mesh
}

/// The vertices of the cells of block `key` the surface crosses: each
/// cell's grid index, its vertex (the mean of its edges' crossings) and
/// colour, appended to `out` in cell order.
fn cell_vertices(
    volume: &Volume,
    key: &Key,
    min_observations: u16,
    out: &mut Vec<([i32; 3], [f32; 3], [u8; 3])>,
) {
    let n = BLOCK + 1;
    let at = |x: i32, y: i32, z: i32| (x + n * (y + n * z)) as usize;
    let grid = padded(volume, key, min_observations);
    for z in 0..BLOCK {
        for y in 0..BLOCK {
            for x in 0..BLOCK {
                let mut corners = [Corner::default(); 8];
                let observed = (0..8).all(|c| {
                    let v = grid[at(x + (c & 1), y + (c >> 1 & 1), z + (c >> 2 & 1))];
                    v.map(|v| corners[c as usize] = v).is_some()
                });
                if !observed {
                    continue;
                }
                let inside = corners.iter().filter(|v| v.tsdf < 0.0).count();
                if inside == 0 || inside == 8 {
                    continue;
                }
                let (mut sum, mut color, mut crossings) =
                    (Vector3::<f64>::zeros(), [0.0f64; 3], 0.0);
                for &(a, b) in &EDGES {
                    let (va, vb) = (corners[a], corners[b]);
                    if (va.tsdf < 0.0) == (vb.tsdf < 0.0) {
                        continue;
                    }
                    let t = f64::from(va.tsdf / (va.tsdf - vb.tsdf));
                    let offset = |c: usize| {
                        Vector3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64)
                    };
                    sum += offset(a) * (1.0 - t) + offset(b) * t;
                    for (k, c) in color.iter_mut().enumerate() {
                        *c += f64::from(va.color[k]) * (1.0 - t) + f64::from(vb.color[k]) * t;
                    }
                    crossings += 1.0;
                }
                let g = [key[0] * BLOCK + x, key[1] * BLOCK + y, key[2] * BLOCK + z];
                let local = sum / crossings;
                let position =
                    [0, 1, 2].map(|k| ((f64::from(g[k]) + 0.5 + local[k]) * volume.voxel_m) as f32);
                out.push((
                    g,
                    position,
                    color.map(|c| (c / crossings).round().clamp(0.0, 255.0) as u8),
                ));
            }
        }
    }
}

/// Removes the connected pieces of fewer than `min_triangles` triangles,
/// and the vertices no triangle uses.
fn remove_fragments(mesh: &mut Mesh, min_triangles: usize) {
    let n = mesh.positions.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            parent[x as usize] = parent[parent[x as usize] as usize];
            x = parent[x as usize];
        }
        x
    }
    for t in &mesh.triangles {
        for k in 1..3 {
            let (a, b) = (find(&mut parent, t[0]), find(&mut parent, t[k]));
            if a != b {
                parent[a as usize] = b;
            }
        }
    }
    let mut size: FxHashMap<u32, usize> = FxHashMap::default();
    for t in &mesh.triangles {
        *size.entry(find(&mut parent, t[0])).or_default() += 1;
    }
    let kept: Vec<[u32; 3]> = mesh
        .triangles
        .iter()
        .filter(|t| size[&find(&mut parent, t[0])] >= min_triangles)
        .copied()
        .collect();
    let mut new_index = vec![u32::MAX; n];
    let mut compact = Mesh::default();
    for t in &kept {
        let mut out = [0; 3];
        for (o, &v) in out.iter_mut().zip(t) {
            if new_index[v as usize] == u32::MAX {
                new_index[v as usize] = compact.positions.len() as u32;
                compact.positions.push(mesh.positions[v as usize]);
                compact.colors.push(mesh.colors[v as usize]);
            }
            *o = new_index[v as usize];
        }
        compact.triangles.push(out);
    }
    *mesh = compact;
}
