//! The fused map and the mesh from above and from the side, as kinectd
//! renders them ([`super::super::map_view`]).

use super::*;

/// The track drawn over the pictures (the adjusted one, else the
/// odometry) and its positions.
fn sensor_path(data: &SessionData) -> (Option<&Track>, Vec<Vector3<f64>>) {
    let main = data.trajectory.as_ref().or(data.odometry.as_ref());
    let path = main
        .map(|t| t.poses.iter().map(|s| s.pose.translation.vector).collect())
        .unwrap_or_default();
    (main, path)
}

fn map_view(data: &SessionData, frame: &ViewFrame, view: View) -> Option<Figure> {
    let map = data.map.as_ref()?;
    let (main, path) = sensor_path(data);
    let picture = map_view::render(map, frame, &path, view)?;
    let (id, title) = match view {
        View::Top => ("fig-map-top", "Map from above"),
        View::Side => ("fig-map-side", "Map from the side"),
    };
    let caption = format!(
        "The fused map (map.ply, {} points at {} voxels) rendered by kinectd, each pixel the colour of the visible voxel: {} px, {} pixels drawn; {} ({} points). Axes as the trajectory's, metres.",
        map.positions.len(),
        map.voxel_m.map_or("unknown".to_owned(), |v| format!("{:.0} mm", v * 1e3)),
        format_args!("{}×{}", picture.width, picture.height),
        picture.drawn,
        picture.cutaway,
        picture.cut
    );
    Some(picture_figure(
        &picture, frame, main, view, id, title, caption,
    ))
}

/// A rendered picture as a figure: on the trajectory's axes, the sensor's
/// path drawn over it.
fn picture_figure(
    picture: &map_view::Picture,
    frame: &ViewFrame,
    main: Option<&Track>,
    view: View,
    id: &'static str,
    title: &str,
    caption: String,
) -> Figure {
    let (x_label, y_label) = view_labels(view);
    let scale = 760.0 / f64::from(picture.width.max(picture.height));
    let scale = scale.min(2.0);
    let mut chart = Chart::new(ChartSpec {
        id: id.to_owned(),
        title: title.to_owned(),
        x_label: x_label.to_owned(),
        y_label: y_label.to_owned(),
        x_range: picture.x_range,
        y_range: picture.y_range,
        width: f64::from(picture.width) * scale,
        height: f64::from(picture.height) * scale,
        equal_aspect: true,
        y_categories: Vec::new(),
    });
    let href = format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&picture.png)
    );
    chart.image(&href, picture.x_range, picture.y_range);
    if let Some(track) = main {
        let pts: Vec<(f64, f64)> = projected(track, frame)
            .iter()
            .map(|p| pick(view, p))
            .collect();
        chart.line(&pts, "#000", "map-path", false);
        chart.legend("sensor path", "#000", Mark::Line);
    }
    let (svg, width) = drawn(chart);
    Figure {
        id,
        svg,
        width,
        caption,
    }
}

fn mesh_view(data: &SessionData, frame: &ViewFrame, view: View) -> Option<Figure> {
    let mesh = data.mesh.as_ref()?;
    let (main, path) = sensor_path(data);
    let picture = map_view::render_mesh(mesh, frame, &path, view)?;
    let (id, title) = match view {
        View::Top => ("fig-mesh-top", "Mesh from above"),
        View::Side => ("fig-mesh-side", "Mesh from the side"),
    };
    let caption = format!(
        "The mesh (mesh.ply, {} vertices, {} triangles at {} voxels) rendered by kinectd, each triangle lit by a light from the viewer's side (flat, two-sided, {:.0} % ambient) times its vertices' colour: {}×{} px, {} pixels drawn; {} ({} triangles). Axes as the trajectory's, metres.",
        mesh.positions.len(),
        mesh.triangles.len(),
        mesh.voxel_m.map_or("unknown".to_owned(), |v| format!("{:.0} mm", v * 1e3)),
        map_view::AMBIENT * 100.0,
        picture.width,
        picture.height,
        picture.drawn,
        picture.cutaway,
        picture.cut
    );
    Some(picture_figure(
        &picture, frame, main, view, id, title, caption,
    ))
}

/// The map seen from above (paper, Fig. 10).
pub fn map_top(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    map_view(data, frame, View::Top)
}

/// The map seen from the side.
pub fn map_side(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    map_view(data, frame, View::Side)
}

/// The mesh seen from above.
pub fn mesh_top(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    mesh_view(data, frame, View::Top)
}

/// The mesh seen from the side.
pub fn mesh_side(data: &SessionData, frame: &ViewFrame) -> Option<Figure> {
    mesh_view(data, frame, View::Side)
}
