//! The reference cloud divided into cells and reduced to their centroids
//! (§2.2.2.1, eq. 29).
//!
//! The paper speaks both of cells of the IR image and of 10 × 10 cm cells of
//! the cloud. We divide the cloud: cubic cells of `cell_size_m` (10 cm) in the
//! depth camera's frame. Metric cells sample every surface at the same
//! density whatever its distance (image cells would put most centroids on the
//! nearest surfaces and span metres of depth at the far ones), and a 10 cm
//! centroid averages the Kinect's per-pixel noise (σ_Z ≈ 6 mm at 2 m) over
//! tens of points while staying on the surface wherever it is locally flat.
//! Cells with fewer than `min_points` points (grazing views, edges of holes)
//! are left out: their centroids are mostly noise; so are cells that are not
//! flat (see [`cells`]), which are replaced by their flat half-size cells.

use nalgebra::Vector3;
use rustc_hash::FxHashMap;

#[derive(Default, Clone, Copy)]
struct Moments {
    n: u32,
    sum: [f64; 3],
    /// xx, xy, xz, yy, yz, zz
    sq: [f64; 6],
}

/// One occupied cell of the reference cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    /// Eq. 29: the mean of the cell's points.
    pub centroid: Vector3<f64>,
    /// Unit normal of the plane fitted to the cell's points (the direction of
    /// least spread), facing the sensor.
    pub normal: Vector3<f64>,
    pub points: u32,
}

/// Which cells count as flat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Flatness {
    /// Largest ratio of the smallest to the middle principal spread; 1 keeps every cell.
    pub max_ratio: f64,
    /// A cell is also flat when its smallest spread is within this many
    /// standard deviations of the sensor's depth noise at its distance.
    pub noise_allowance: f64,
    /// σ_Z at 1 m: σ_Z(Z) = this × Z² (eq. 20: |c2|·σ_d').
    pub noise_at_1m: f64,
}

impl Flatness {
    /// Keeps every cell.
    pub const ANY: Flatness = Flatness {
        max_ratio: 1.0,
        noise_allowance: 0.0,
        noise_at_1m: 0.0,
    };
}

/// The occupied cells (eq. 29), in a deterministic order. A cell is kept
/// only if its points lie close to a plane (see [`Flatness`]): the centroid of
/// a cell that straddles an edge, a corner or a tight curve lies off the
/// surface, and its fitted normal means nothing. Thickness that the sensor's
/// noise explains does not count against a cell: Kinect noise alone makes a
/// distant 10 cm patch look a few centimetres thick. With `subdivide`, a cell
/// that is not flat is replaced by those of its eight half-size cells that
/// are, so that the surfaces meeting at an edge still take part.
pub fn cells(
    points: &[[f32; 3]],
    cell_size_m: f64,
    min_points: usize,
    flatness: Flatness,
    subdivide: bool,
) -> Vec<Cell> {
    // Bin at half the cell size; a cell's moments are the sum of its eight halves'.
    let inv = 2.0 / cell_size_m;
    // The half-cells' moments in a Vec, found through the map; points come
    // in image order, so most fall in the half-cell of the point before and
    // need no lookup. Each half-cell still adds its points in input order,
    // and the map is iterated as before: the same sums to the bit.
    let mut index: FxHashMap<(i32, i32, i32), u32> = FxHashMap::default();
    index.reserve(points.len() / 8);
    let mut moments: Vec<Moments> = Vec::with_capacity(points.len() / 8);
    let mut last: Option<((i32, i32, i32), usize)> = None;
    for (p, key) in points.iter().zip(half_cell_keys(points, inv)) {
        let slot = match last {
            Some((k, slot)) if k == key => slot,
            _ => {
                let next = moments.len() as u32;
                let slot = *index.entry(key).or_insert(next) as usize;
                if slot == moments.len() {
                    moments.push(Moments::default());
                }
                last = Some((key, slot));
                slot
            }
        };
        moments[slot].add(p);
    }
    let halves = |k: &(i32, i32, i32)| index.get(k).map(|&i| &moments[i as usize]);
    let mut parents: FxHashMap<(i32, i32, i32), Moments> = FxHashMap::default();
    parents.reserve(index.len() / 4);
    for (k, &i) in &index {
        parents
            .entry((k.0.div_euclid(2), k.1.div_euclid(2), k.2.div_euclid(2)))
            .or_default()
            .merge(&moments[i as usize]);
    }
    let min_points = min_points.max(3);
    // Sorted by (level, key) for a deterministic order.
    type Key = (u8, (i32, i32, i32));
    let mut out: Vec<(Key, Cell)> = Vec::with_capacity(parents.len());
    for (k, m) in &parents {
        if (m.n as usize) < min_points {
            continue;
        }
        if let Some(cell) = m.cell(&flatness) {
            out.push(((0, *k), cell));
        } else if subdivide {
            for (dx, dy, dz) in (0..8).map(|i| (i & 1, (i >> 1) & 1, (i >> 2) & 1)) {
                let child = (2 * k.0 + dx, 2 * k.1 + dy, 2 * k.2 + dz);
                if let Some(cell) = halves(&child)
                    .filter(|c| c.n as usize >= min_points)
                    .and_then(|c| c.cell(&flatness))
                {
                    out.push(((1, child), cell));
                }
            }
        }
    }
    out.sort_unstable_by_key(|(k, _)| *k);
    out.into_iter().map(|(_, c)| c).collect()
}

/// The half-cell of every point: ⌊p·inv⌋ per axis (a loop that vectorises,
/// with SSE4.1's rounding where the CPU has it, instead of a libm call per
/// coordinate).
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+sse4.1"))]
fn half_cell_keys(points: &[[f32; 3]], inv: f64) -> Vec<(i32, i32, i32)> {
    points
        .iter()
        .map(|p| {
            (
                (f64::from(p[0]) * inv).floor() as i32,
                (f64::from(p[1]) * inv).floor() as i32,
                (f64::from(p[2]) * inv).floor() as i32,
            )
        })
        .collect()
}

impl Moments {
    #[inline]
    fn add(&mut self, p: &[f32; 3]) {
        let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        self.n += 1;
        self.sum[0] += x;
        self.sum[1] += y;
        self.sum[2] += z;
        self.sq[0] += x * x;
        self.sq[1] += x * y;
        self.sq[2] += x * z;
        self.sq[3] += y * y;
        self.sq[4] += y * z;
        self.sq[5] += z * z;
    }

    fn merge(&mut self, o: &Moments) {
        self.n += o.n;
        for k in 0..3 {
            self.sum[k] += o.sum[k];
        }
        for k in 0..6 {
            self.sq[k] += o.sq[k];
        }
    }

    /// The cell these moments describe, if it passes the flatness test.
    fn cell(&self, flatness: &Flatness) -> Option<Cell> {
        let n = f64::from(self.n);
        let c = Vector3::new(self.sum[0], self.sum[1], self.sum[2]) / n;
        let q = &self.sq;
        #[rustfmt::skip]
        let cov = nalgebra::Matrix3::new(
            q[0] / n - c.x * c.x, q[1] / n - c.x * c.y, q[2] / n - c.x * c.z,
            q[1] / n - c.x * c.y, q[3] / n - c.y * c.y, q[4] / n - c.y * c.z,
            q[2] / n - c.x * c.z, q[4] / n - c.y * c.z, q[5] / n - c.z * c.z,
        );
        let eig = nalgebra::SymmetricEigen::new(cov);
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let (smallest, middle) = (
            eig.eigenvalues[order[0]].max(0.0),
            eig.eigenvalues[order[1]].max(0.0),
        );
        if flatness.max_ratio < 1.0 && smallest > flatness.max_ratio * flatness.max_ratio * middle {
            let noise = flatness.noise_allowance * flatness.noise_at_1m * c.z * c.z;
            if smallest > noise * noise {
                return None;
            }
        }
        let mut normal: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
        // Face the sensor at the origin.
        if normal.dot(&c) > 0.0 {
            normal = -normal;
        }
        Some(Cell {
            centroid: c,
            normal,
            points: self.n,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centroids_of_a_plane_lie_on_it_one_per_cell() {
        // A 1 m × 1 m patch of the plane z = 2.05 sampled every 1 cm.
        let pts: Vec<[f32; 3]> = (0..100)
            .flat_map(|i| {
                (0..100).map(move |j| [i as f32 * 0.01 + 0.005, j as f32 * 0.01 + 0.005, 2.05])
            })
            .collect();
        let c = cells(&pts, 0.1, 5, Flatness::ANY, false);
        assert_eq!(c.len(), 100);
        for cell in &c {
            let q = cell.centroid;
            assert!((q.z - 2.05).abs() < 1e-6);
            assert!(
                (cell.normal - -Vector3::z()).norm() < 1e-6,
                "normal {}",
                cell.normal
            );
            // Each centroid is the middle of its 10 cm cell.
            assert!(((q.x * 10.0).fract() - 0.5).abs() < 1e-4, "{q}");
        }
    }

    #[test]
    fn sparse_cells_are_dropped() {
        let pts = [
            [0.01f32, 0.01, 1.0],
            [0.02, 0.02, 1.0],
            [0.03, 0.01, 1.0],
            [0.55, 0.55, 1.0],
        ];
        let c = cells(&pts, 0.1, 3, Flatness::ANY, false);
        assert_eq!(c.len(), 1);
        assert!((c[0].centroid.x - 0.02).abs() < 1e-6);
    }

    #[test]
    fn cells_across_an_edge_are_not_flat() {
        // Two faces of a box corner inside one cell: rejected at flatness 0.3.
        let mut pts = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                pts.push([0.005 + i as f32 * 0.005, 0.005 + j as f32 * 0.01, 1.05]);
                pts.push([0.05, 0.005 + j as f32 * 0.01, 1.0 + i as f32 * 0.005]);
            }
        }
        assert_eq!(cells(&pts, 0.1, 5, Flatness::ANY, false).len(), 1);
        let strict = Flatness {
            max_ratio: 0.3,
            noise_allowance: 2.0,
            noise_at_1m: 0.0015,
        };
        assert!(cells(&pts, 0.1, 5, strict, false).is_empty());
        // Subdivided, the halves that hold one face each come back.
        assert!(!cells(&pts, 0.1, 5, strict, true).is_empty());
        // The same corner seen at 5 m, where 2σ_Z is 7.5 cm, is within the noise.
        let far: Vec<[f32; 3]> = pts.iter().map(|p| [p[0], p[1], p[2] + 4.0]).collect();
        assert_eq!(cells(&far, 0.1, 5, strict, false).len(), 1);
    }
}
