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
use crate::export::ply::Ply;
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
        let samples: Vec<Vector3<f64>> = match map.filter(|m| !m.positions.is_empty()) {
            Some(m) => {
                let step = (m.positions.len() / 20_000).max(1);
                m.positions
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
    let step = (map.positions.len() / 400_000).max(1);
    for p in map.positions.iter().step_by(step) {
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

/// A picture being drawn: the view's cutaway and extent, a depth buffer.
struct Canvas {
    view: View,
    cut: Cut,
    h0: f64,
    v1: f64,
    px: f64,
    width: u32,
    height: u32,
    nearest: Vec<f64>,
    img: Vec<u8>,
    drawn: usize,
}

impl Canvas {
    /// The canvas of `points` (view-frame coordinates, at most 200 000 of
    /// them evenly taken) and the sensor's path; `None` when the cutaway
    /// leaves nothing.
    fn new(
        points: impl Iterator<Item = [f64; 3]>,
        path_view: &[[f64; 3]],
        view: View,
        voxel_m: Option<f64>,
    ) -> Option<Self> {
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
        // The extent: 0.1–99.9 % of the points kept, so a few stray voxels
        // do not shrink the room to a corner.
        let (mut hs, mut vs): (Vec<f64>, Vec<f64>) = points
            .filter(|p| cut.keeps(p))
            .map(|p| {
                let (h, v, _) = coords(view, &p);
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
        for p in path_view {
            let (h, v, _) = coords(view, p);
            (h0, h1, v0, v1) = (h0.min(h), h1.max(h), v0.min(v), v1.max(v));
        }
        let voxel = voxel_m.unwrap_or(0.01).max(1e-4);
        // A pixel a little larger than a voxel, so a surface seen at an angle
        // to the voxel grid shows no holes; smaller pictures for large maps.
        let px = (1.2 * voxel).max((h1 - h0).max(v1 - v0) / MAX_SIDE_PX);
        let margin = 2.0 * px;
        let (h0, h1, v0, v1) = (h0 - margin, h1 + margin, v0 - margin, v1 + margin);
        let width = ((h1 - h0) / px).ceil().max(1.0) as u32;
        let height = ((v1 - v0) / px).ceil().max(1.0) as u32;
        let pixels = width as usize * height as usize;
        Some(Canvas {
            view,
            cut,
            h0,
            v1,
            px,
            width,
            height,
            nearest: vec![f64::NEG_INFINITY; pixels],
            img: vec![255u8; 3 * pixels],
            drawn: 0,
        })
    }

    /// A view-frame point in pixel coordinates (column, row, nearness).
    fn pixel(&self, p: &[f64; 3]) -> (f64, f64, f64) {
        let (h, v, near) = coords(self.view, p);
        ((h - self.h0) / self.px, (self.v1 - v) / self.px, near)
    }

    /// Paints pixel (col, row) when `near` is nearer than what it holds.
    fn paint(&mut self, col: f64, row: f64, near: f64, colour: &[u8; 3]) {
        let (col, row) = (col.floor(), row.floor());
        if col < 0.0 || row < 0.0 || col >= f64::from(self.width) || row >= f64::from(self.height) {
            return;
        }
        let slot = row as usize * self.width as usize + col as usize;
        if near > self.nearest[slot] {
            if self.nearest[slot] == f64::NEG_INFINITY {
                self.drawn += 1;
            }
            self.nearest[slot] = near;
            self.img[3 * slot..3 * slot + 3].copy_from_slice(colour);
        }
    }

    fn finish(self, cut_away: usize) -> Option<Picture> {
        let png = encode_png(
            PngSamples::Rgb8(&self.img),
            self.width as usize,
            self.height as usize,
        );
        if png.is_empty() {
            return None;
        }
        Some(Picture {
            png,
            width: self.width,
            height: self.height,
            x_range: (self.h0, self.h0 + f64::from(self.width) * self.px),
            y_range: (self.v1 - f64::from(self.height) * self.px, self.v1),
            drawn: self.drawn,
            cut: cut_away,
            cutaway: self.cut.describe(),
        })
    }
}

/// `(horizontal, vertical, nearness)` of a view-frame point in `view`.
fn coords(view: View, p: &[f64; 3]) -> (f64, f64, f64) {
    match view {
        // Seen from above: the highest point is nearest.
        View::Top => (p[0], p[1], p[2]),
        // Seen from −across: the smallest across is nearest.
        View::Side => (p[0], p[2], -p[1]),
    }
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
    let step = (map.positions.len() / 200_000).max(1);
    let sample = map.positions.iter().step_by(step).map(project);
    let mut canvas = Canvas::new(sample, &path_view, view, map.voxel_m)?;
    let mut cut_away = 0;
    for (p, colour) in map.positions.iter().zip(&map.colors) {
        let p = project(p);
        if !canvas.cut.keeps(&p) {
            cut_away += 1;
            continue;
        }
        let (col, row, near) = canvas.pixel(&p);
        canvas.paint(col, row, near, colour);
    }
    canvas.finish(cut_away)
}

/// The light of the mesh's pictures, in view-frame coordinates `(along,
/// across, up)`: from the viewer's side, raised and turned 30° or so, so
/// that faces at different angles show different shades.
fn light(view: View) -> Vector3<f64> {
    match view {
        View::Top => Vector3::new(0.35, -0.45, 0.82),
        View::Side => Vector3::new(0.35, -0.82, 0.45),
    }
    .normalize()
}

/// The share of a face's colour that is ambient, the rest Lambertian
/// (two-sided: a surface seen from behind is lit as from the front).
pub const AMBIENT: f64 = 0.35;

/// Renders the mesh shaded from above or from the side, with the map's
/// cutaways: each triangle flat-shaded by its normal against [`light`],
/// times its vertices' mean colour, filled where pixel centres fall inside
/// it (a triangle smaller than a pixel paints the pixel of its centroid).
/// A triangle with a vertex the cutaway leaves out is left out.
pub fn render_mesh(
    mesh: &Ply,
    frame: &ViewFrame,
    path: &[Vector3<f64>],
    view: View,
) -> Option<Picture> {
    let projected: Vec<[f64; 3]> = mesh
        .positions
        .iter()
        .map(|p| frame.project(&Vector3::new(p[0].into(), p[1].into(), p[2].into())))
        .collect();
    let path_view: Vec<[f64; 3]> = path.iter().map(|p| frame.project(p)).collect();
    let step = (projected.len() / 200_000).max(1);
    let sample = projected.iter().step_by(step).copied();
    let mut canvas = Canvas::new(sample, &path_view, view, mesh.voxel_m)?;
    let light = light(view);
    let mut cut_away = 0;
    for t in &mesh.triangles {
        let v = t.map(|i| projected[i as usize]);
        if !v.iter().all(|p| canvas.cut.keeps(p)) {
            cut_away += 1;
            continue;
        }
        let [a, b, c] = v.map(Vector3::from);
        let Some(normal) = (b - a).cross(&(c - a)).try_normalize(1e-12) else {
            continue;
        };
        let shade = AMBIENT + (1.0 - AMBIENT) * normal.dot(&light).abs();
        let colour = [0, 1, 2].map(|k| {
            let sum: u32 = t
                .iter()
                .map(|&i| u32::from(mesh.colors[i as usize][k]))
                .sum();
            (f64::from(sum) / 3.0 * shade).round().clamp(0.0, 255.0) as u8
        });
        let p = v.map(|p| canvas.pixel(&p));
        fill_triangle(&mut canvas, p, &colour);
    }
    canvas.finish(cut_away)
}

/// Fills the pixels whose centres fall inside triangle `p` (pixel
/// coordinates and nearness), the nearness interpolated; the centroid's
/// pixel when no centre does.
fn fill_triangle(canvas: &mut Canvas, p: [(f64, f64, f64); 3], colour: &[u8; 3]) {
    let [(x0, y0, n0), (x1, y1, n1), (x2, y2, n2)] = p;
    let area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0);
    let mut any = false;
    if area.abs() > 1e-12 {
        let lo_x = x0.min(x1).min(x2).floor().max(0.0) as i64;
        let hi_x = x0.max(x1).max(x2).ceil().min(f64::from(canvas.width)) as i64;
        let lo_y = y0.min(y1).min(y2).floor().max(0.0) as i64;
        let hi_y = y0.max(y1).max(y2).ceil().min(f64::from(canvas.height)) as i64;
        for row in lo_y..hi_y {
            for col in lo_x..hi_x {
                let (x, y) = (col as f64 + 0.5, row as f64 + 0.5);
                let w1 = ((x - x0) * (y2 - y0) - (x2 - x0) * (y - y0)) / area;
                let w2 = ((x1 - x0) * (y - y0) - (x - x0) * (y1 - y0)) / area;
                let w0 = 1.0 - w1 - w2;
                if w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0 {
                    any = true;
                    canvas.paint(x, y, w0 * n0 + w1 * n1 + w2 * n2, colour);
                }
            }
        }
    }
    if !any {
        let third = 1.0 / 3.0;
        canvas.paint(
            (x0 + x1 + x2) * third,
            (y0 + y1 + y2) * third,
            (n0 + n1 + n2) * third,
            colour,
        );
    }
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
                map.positions.push([i as f32 * 0.05, 1.0, j as f32 * 0.05]);
                map.colors.push([200, 10, 10]);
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
                map.positions.push([i as f32 * 0.02, 1.0, j as f32 * 0.02]);
                map.colors.push([90, 90, 90]);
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
                map.positions.push([x, 1.0, z]); // floor, 1 m below
                map.colors.push([0, 200, 0]);
                map.positions.push([x, -1.5, z]); // ceiling, 1.5 m above
                map.colors.push([0, 0, 200]);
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
