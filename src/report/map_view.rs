//! Pictures of the fused map (paper, Fig. 10), drawn by kinectd itself from
//! `map.ply` with the `image` crate: orthographic views from above and from
//! the side, each pixel the colour of the visible voxel.
//!
//! The views share one frame with the trajectory figures ([`ViewFrame`]):
//! *up* is the normal of the map's level surfaces (floor, tables), found
//! near the sensor's mean up over the session (the map's world is the first
//! depth camera's frame, whose y axis points down); *along* is the map's
//! long horizontal axis, squared to its walls when it has them; *across*
//! completes a right-handed frame. A view from outside a walked room would show its ceiling or its
//! near wall, so each view is a cutaway: from above, points higher than the
//! sensor ever was (plus [`CEILING_MARGIN_M`]) are left out; from the side,
//! points nearer the viewer than the middle of the sensor's path are.

use nalgebra::{Matrix3, Vector3};

use super::data::MapCloud;
use crate::frame::image::{encode_png, PngSamples};
use crate::trajectory::Stamped;

/// Points this far above the sensor's highest position still show from above.
pub const CEILING_MARGIN_M: f64 = 0.1;

/// The largest side of a map picture, pixels.
const MAX_SIDE_PX: f64 = 900.0;

/// The horizontal frame of the figures.
#[derive(Debug, Clone, Copy)]
pub struct ViewFrame {
    pub along: Vector3<f64>,
    pub across: Vector3<f64>,
    pub up: Vector3<f64>,
    /// The angle between `up` and the sensor's mean up when `up` came from
    /// the map's horizontal surfaces; `None` when it is the sensor's.
    pub levelled_deg: Option<f64>,
}

impl ViewFrame {
    /// `(along, across, up)` coordinates of a world point.
    pub fn project(&self, p: &Vector3<f64>) -> [f64; 3] {
        [p.dot(&self.along), p.dot(&self.across), p.dot(&self.up)]
    }

    /// The frame of a session: up from the sensor's orientations, the long
    /// axis from the map's points (or the path's when there is no map).
    pub fn of(poses: &[Stamped], map: Option<&MapCloud>) -> Self {
        // Each camera's up is −y of its own frame.
        let mut up: Vector3<f64> = poses
            .iter()
            .map(|s| -(s.pose.rotation * Vector3::y()))
            .sum();
        if up.norm() < 1e-9 {
            up = -Vector3::y();
        }
        let mut up = up.normalize();
        let mut levelled_deg = None;
        let mut wall = None;
        if let Some((n, w)) = map.and_then(|m| horizontal_normal(m, &up)) {
            levelled_deg = Some(n.angle(&up).to_degrees());
            up = n;
            wall = w;
        }
        let horizontal = |p: Vector3<f64>| p - up * p.dot(&up);
        let samples: Vec<Vector3<f64>> = match map.filter(|m| !m.points.is_empty()) {
            Some(m) => {
                let step = (m.points.len() / 20_000).max(1);
                m.points
                    .iter()
                    .step_by(step)
                    .map(|p| horizontal(Vector3::new(p[0].into(), p[1].into(), p[2].into())))
                    .collect()
            }
            None => poses
                .iter()
                .map(|s| horizontal(s.pose.translation.vector))
                .collect(),
        };
        let n = samples.len().max(1) as f64;
        let mean: Vector3<f64> = samples.iter().sum::<Vector3<f64>>() / n;
        let scatter: Matrix3<f64> = samples
            .iter()
            .map(|p| (p - mean) * (p - mean).transpose())
            .sum::<Matrix3<f64>>()
            / n;
        // The long axis: the scatter's largest eigenvector (it lies in the
        // horizontal plane, as every sample does); the world x axis when the
        // samples give none.
        let eig = scatter.symmetric_eigen();
        let k = eig.eigenvalues.imax();
        let mut along = horizontal(eig.eigenvectors.column(k).into_owned());
        if eig.eigenvalues[k] < 1e-12 || along.norm() < 1e-9 {
            along = horizontal(Vector3::x());
            if along.norm() < 1e-9 {
                along = horizontal(Vector3::z());
            }
        }
        let mut along = along.normalize();
        // Square to the walls when the map has them: of a wall's normal and
        // the level direction along that wall, the one nearer the long axis.
        if let Some(w) = wall {
            let other = up.cross(&w);
            along = if w.dot(&along).abs() >= other.dot(&along).abs() {
                w
            } else {
                other
            };
        }
        // A stable sign: along points the way of the world's x (then z).
        if along.x < -1e-9 || (along.x.abs() <= 1e-9 && along.z < 0.0) {
            along = -along;
        }
        let across = up.cross(&along).normalize();
        Self {
            along,
            across,
            up,
            levelled_deg,
        }
    }
}

/// Side of the cells whose points are tested for a plane, metres.
const PLANE_CELL_M: f64 = 0.2;

/// Share of the planar cells' points a dominant plane direction needs.
const MIN_SUPPORT: f64 = 0.05;

/// The normal of the map's level surfaces (floor, tables, ceiling), found
/// near `up`: a hand-held sensor often looks down at what it maps, so its
/// mean up is tilted (40° on TUM fr1/rpy, where this finds the motion
/// capture's vertical within 2°), while those surfaces are level.
///
/// The points are binned in 20-cm cells; a cell whose points spread in two
/// directions and ten times less in the third is a plane with that normal.
/// `None` when no dominant plane direction is within 60° of `up`. With
/// the level normal comes the strongest wall direction (a dominant plane
/// direction more than 60° from it), projected level, when there is one.
fn horizontal_normal(
    map: &MapCloud,
    up: &Vector3<f64>,
) -> Option<(Vector3<f64>, Option<Vector3<f64>>)> {
    type Sums = (f64, Vector3<f64>, Matrix3<f64>);
    let mut cells: rustc_hash::FxHashMap<[i32; 3], Sums> = Default::default();
    let step = (map.points.len() / 400_000).max(1);
    for p in map.points.iter().step_by(step) {
        let v = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let key = [0, 1, 2].map(|k| (v[k] / PLANE_CELL_M).floor() as i32);
        let e = cells
            .entry(key)
            .or_insert((0.0, Vector3::zeros(), Matrix3::zeros()));
        e.0 += 1.0;
        e.1 += v;
        e.2 += v * v.transpose();
    }
    let mut normals: Vec<(Vector3<f64>, f64)> = Vec::new();
    for (n, sum, outer) in cells.values() {
        if *n < 15.0 {
            continue;
        }
        let mean = sum / *n;
        let cov = outer / *n - mean * mean.transpose();
        let eig = cov.symmetric_eigen();
        let mut order = [0, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let (thin, mid) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
        // Spread over a fifth of the cell in both directions of the plane,
        // and (in variance) ten times less across it: a real map's surfaces
        // are a centimetre or two thick.
        if mid < (0.2 * PLANE_CELL_M).powi(2) || thin > 0.1 * mid {
            continue;
        }
        let mut normal = eig.eigenvectors.column(order[0]).into_owned();
        if normal.dot(up) < 0.0 {
            normal = -normal;
        }
        normals.push((normal, *n));
    }
    // The level surfaces' normal is one of the map's dominant plane
    // directions (floors and tables; walls give the others): the densest
    // directions, each with at least MIN_SUPPORT of the planar points
    // within 10°, taken greedily; of them, the nearest to the sensor's
    // mean up, if within 60° of it.
    let support = |d: &Vector3<f64>, limit: f64| -> (f64, Vector3<f64>) {
        let cos = limit.to_radians().cos();
        let mut w = 0.0;
        let mut sum = Vector3::zeros();
        for (n, k) in &normals {
            let c = n.dot(d);
            if c.abs() >= cos {
                w += k;
                sum += n * (k * c.signum());
            }
        }
        (w, sum)
    };
    let total: f64 = normals.iter().map(|n| n.1).sum();
    let mut modes: Vec<Vector3<f64>> = Vec::new();
    let mut ranked: Vec<(f64, Vector3<f64>)> = normals
        .iter()
        .map(|(n, _)| (support(n, 10.0).0, *n))
        .collect();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (w, n) in ranked {
        if w < MIN_SUPPORT * total {
            break;
        }
        if modes
            .iter()
            .all(|m| m.dot(&n).abs() < 30f64.to_radians().cos())
        {
            let (_, sum) = support(&n, 10.0);
            modes.push(sum.normalize());
        }
    }
    let best = modes
        .iter()
        .map(|m| if m.dot(up) < 0.0 { -m } else { *m })
        .filter(|m| m.dot(up) >= 60f64.to_radians().cos())
        .max_by(|a, b| a.dot(up).total_cmp(&b.dot(up)))?;
    let (_, sum) = support(&best, 10.0);
    let mut level = sum.normalize();
    if level.dot(up) < 0.0 {
        level = -level;
    }
    // Modes are in order of support: the first far from level is the wall.
    let wall = modes
        .iter()
        .find(|m| m.dot(&level).abs() < 60f64.to_radians().cos())
        .map(|m| (m - level * m.dot(&level)).normalize());
    Some((level, wall))
}

/// Which picture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    /// Looking down: horizontal along, vertical across.
    Top,
    /// Looking across: horizontal along, vertical up.
    Side,
}

/// A rendered picture and where it lies in the view frame.
#[derive(Debug, Clone)]
pub struct Picture {
    pub png: Vec<u8>,
    pub width: u32,
    pub height: u32,
    /// Data ranges of the picture's horizontal and vertical axes, metres.
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    /// Points drawn (after the cutaway), and left out by it.
    pub drawn: usize,
    pub cut: usize,
    /// The cutaway in words, for the caption.
    pub cutaway: String,
}

/// What a view leaves out, in view-frame coordinates `(along, across, up)`.
enum Cut {
    Nothing,
    /// Points higher than this (from above: the ceiling).
    Above(f64),
    /// Points with a smaller across than this (from the side: the near wall).
    Nearer(f64),
}

impl Cut {
    fn keeps(&self, p: &[f64; 3]) -> bool {
        match *self {
            Cut::Nothing => true,
            Cut::Above(limit) => p[2] <= limit,
            Cut::Nearer(middle) => p[1] >= middle,
        }
    }

    fn describe(&self) -> String {
        match self {
            Cut::Nothing => "every point".into(),
            Cut::Above(_) => format!(
                "points more than {CEILING_MARGIN_M:.1} m above the sensor's highest position are left out (the ceiling)"
            ),
            Cut::Nearer(_) => "points nearer the viewer than the middle of the sensor's path are left out (the near wall)".into(),
        }
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let k = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[k.min(sorted.len() - 1)]
}

/// Renders `map` from above or from the side; `None` when no point is left
/// to draw.
pub fn render(
    map: &MapCloud,
    frame: &ViewFrame,
    path: &[Vector3<f64>],
    view: View,
) -> Option<Picture> {
    // Points are projected as they are drawn, never all kept: a large
    // map costs the picture's memory, not a copy of itself.
    let project =
        |p: &[f32; 3]| frame.project(&Vector3::new(p[0].into(), p[1].into(), p[2].into()));
    let path_view: Vec<[f64; 3]> = path.iter().map(|p| frame.project(p)).collect();
    let cut = match view {
        View::Top => path_view
            .iter()
            .map(|p| p[2])
            .reduce(f64::max)
            .map_or(Cut::Nothing, |top| Cut::Above(top + CEILING_MARGIN_M)),
        View::Side if path_view.is_empty() => Cut::Nothing,
        View::Side => {
            Cut::Nearer(path_view.iter().map(|p| p[1]).sum::<f64>() / path_view.len() as f64)
        }
    };
    let coords = |p: &[f64; 3]| -> (f64, f64, f64) {
        match view {
            // Seen from above: the highest point is nearest.
            View::Top => (p[0], p[1], p[2]),
            // Seen from −across: the smallest across is nearest.
            View::Side => (p[0], p[2], -p[1]),
        }
    };
    // The extent: 0.1–99.9 % of the points kept (of at most 200 000 of
    // them, evenly taken), so a few stray voxels do not shrink the room to
    // a corner.
    let step = (map.points.len() / 200_000).max(1);
    let (mut hs, mut vs): (Vec<f64>, Vec<f64>) = map
        .points
        .iter()
        .step_by(step)
        .map(project)
        .filter(|p| cut.keeps(p))
        .map(|p| {
            let (h, v, _) = coords(&p);
            (h, v)
        })
        .unzip();
    if hs.is_empty() {
        return None;
    }
    hs.sort_by(f64::total_cmp);
    vs.sort_by(f64::total_cmp);
    let (mut h0, mut h1) = (percentile(&hs, 0.001), percentile(&hs, 0.999));
    let (mut v0, mut v1) = (percentile(&vs, 0.001), percentile(&vs, 0.999));
    // The sensor's path is drawn over the picture: it stays inside.
    for p in &path_view {
        let (h, v, _) = coords(p);
        (h0, h1, v0, v1) = (h0.min(h), h1.max(h), v0.min(v), v1.max(v));
    }
    let voxel = map.voxel_m.unwrap_or(0.01).max(1e-4);
    // A pixel a little larger than a voxel, so a surface seen at an angle
    // to the voxel grid shows no holes; smaller pictures for large maps.
    let px = (1.2 * voxel).max((h1 - h0).max(v1 - v0) / MAX_SIDE_PX);
    let margin = 2.0 * px;
    let (h0, h1, v0, v1) = (h0 - margin, h1 + margin, v0 - margin, v1 + margin);
    let width = ((h1 - h0) / px).ceil().max(1.0) as u32;
    let height = ((v1 - v0) / px).ceil().max(1.0) as u32;
    let mut nearest = vec![f64::NEG_INFINITY; width as usize * height as usize];
    let mut img = vec![255u8; 3 * width as usize * height as usize];
    let (mut drawn, mut cut_away) = (0, 0);
    for (p, colour) in map.points.iter().zip(&map.colours) {
        let p = project(p);
        if !cut.keeps(&p) {
            cut_away += 1;
            continue;
        }
        let (h, v, near) = coords(&p);
        let col = ((h - h0) / px).floor();
        let row = ((v1 - v) / px).floor();
        if col < 0.0 || row < 0.0 || col >= f64::from(width) || row >= f64::from(height) {
            continue;
        }
        let (col, row) = (col as u32, row as u32);
        let slot = row as usize * width as usize + col as usize;
        if near > nearest[slot] {
            if nearest[slot] == f64::NEG_INFINITY {
                drawn += 1;
            }
            nearest[slot] = near;
            img[3 * slot..3 * slot + 3].copy_from_slice(colour);
        }
    }
    let png = encode_png(PngSamples::Rgb8(&img), width as usize, height as usize);
    if png.is_empty() {
        return None;
    }
    Some(Picture {
        png,
        width,
        height,
        x_range: (h0, h0 + f64::from(width) * px),
        y_range: (v1 - f64::from(height) * px, v1),
        drawn,
        cut: cut_away,
        cutaway: cut.describe(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::image::decode_png_rgb;
    use crate::geometry::Pose;

    fn level_poses() -> Vec<Stamped> {
        (0..5)
            .map(|i| Stamped {
                timestamp: f64::from(i),
                pose: Pose::translation(0.5 * f64::from(i), 0.0, 0.0),
            })
            .collect()
    }

    #[test]
    fn a_level_sensor_looks_up_along_minus_y_and_the_long_axis_is_found() {
        // A floor 4 m along x and 1 m along z, 1 m below the sensor (y down).
        let mut map = MapCloud {
            voxel_m: Some(0.05),
            ..Default::default()
        };
        for i in 0..80 {
            for j in 0..20 {
                map.points.push([i as f32 * 0.05, 1.0, j as f32 * 0.05]);
                map.colours.push([200, 10, 10]);
            }
        }
        let f = ViewFrame::of(&level_poses(), Some(&map));
        assert!((f.up - (-Vector3::y())).norm() < 1e-9, "{:?}", f.up);
        assert!((f.along - Vector3::x()).norm() < 1e-6, "{:?}", f.along);
        // Right-handed: along × across = up.
        assert!((f.along.cross(&f.across) - f.up).norm() < 1e-9);
        let path: Vec<Vector3<f64>> = level_poses()
            .iter()
            .map(|s| s.pose.translation.vector)
            .collect();
        let top = render(&map, &f, &path, View::Top).unwrap();
        // 4 m by 1 m at 6 cm pixels (1.2 voxels), plus the margins.
        assert!(top.width > 3 * top.height, "{}×{}", top.width, top.height);
        assert_eq!(top.cut, 0);
        assert!(top.drawn > 1000, "{}", top.drawn);
        let decoded = decode_png_rgb(&top.png).unwrap().data;
        let red = decoded.chunks(3).filter(|p| *p == [200, 10, 10]).count();
        assert_eq!(red, top.drawn);
    }

    #[test]
    fn a_sensor_pitched_down_still_finds_the_floor_level() {
        // The sensor looks 30° down all session (its up tilted forward);
        // the floor (y = 1 m in the first frame's axes, which are level)
        // is the horizontal surface.
        let pitch =
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -30f64.to_radians());
        let poses: Vec<Stamped> = level_poses()
            .into_iter()
            .map(|s| Stamped {
                timestamp: s.timestamp,
                pose: Pose::from_parts(s.pose.translation, pitch),
            })
            .collect();
        let mut map = MapCloud {
            voxel_m: Some(0.02),
            ..Default::default()
        };
        for i in 0..150 {
            for j in 0..100 {
                map.points.push([i as f32 * 0.02, 1.0, j as f32 * 0.02]);
                map.colours.push([90, 90, 90]);
            }
        }
        let tilted = -(pitch * Vector3::y());
        assert!(tilted.angle(&-Vector3::y()).to_degrees() > 29.0);
        let f = ViewFrame::of(&poses, Some(&map));
        assert!(
            f.up.angle(&-Vector3::y()).to_degrees() < 0.5,
            "up {:?} is {:.1}° from the floor's normal",
            f.up,
            f.up.angle(&-Vector3::y()).to_degrees()
        );
    }

    #[test]
    fn from_above_the_ceiling_is_cut_away_and_the_floor_shows() {
        let mut map = MapCloud {
            voxel_m: Some(0.05),
            ..Default::default()
        };
        for i in 0..40 {
            for j in 0..40 {
                let (x, z) = (i as f32 * 0.05, j as f32 * 0.05);
                map.points.push([x, 1.0, z]); // floor, 1 m below
                map.colours.push([0, 200, 0]);
                map.points.push([x, -1.5, z]); // ceiling, 1.5 m above
                map.colours.push([0, 0, 200]);
            }
        }
        let f = ViewFrame::of(&level_poses(), Some(&map));
        let path: Vec<Vector3<f64>> = level_poses()
            .iter()
            .map(|s| s.pose.translation.vector)
            .collect();
        let top = render(&map, &f, &path, View::Top).unwrap();
        assert_eq!(top.cut, 1600);
        let decoded = decode_png_rgb(&top.png).unwrap().data;
        assert!(decoded.chunks(3).all(|p| p != [0, 0, 200]));
        assert!(decoded.chunks(3).filter(|p| *p == [0, 200, 0]).count() > 1000);
    }
}
