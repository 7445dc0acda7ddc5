//! `kinectd calibrate` on rendered calibration views: the sensor they were
//! rendered with comes back, views that cannot be used are named, and what
//! was not calibrated keeps the defaults and is said to.

use std::path::Path;

use kinectd::calibrate::render::{write_views, Renderer, Truth};
use kinectd::calibrate::zhang::Board;
use kinectd::calibration::Calibration;

use super::{kinectd, stderr, stdout};

const BOARD: Board = Board {
    cols: 9,
    rows: 6,
    square_m: 0.04,
};

fn calibrate(dir: &Path, out: &Path) -> std::process::Output {
    kinectd(&[
        "calibrate",
        dir.to_str().unwrap(),
        "--board",
        "9x6",
        "--square-mm",
        "40",
        "--out",
        out.to_str().unwrap(),
    ])
}

#[test]
fn calibrate_recovers_the_rendered_sensor_and_names_the_views_it_left_out() {
    let dir = tempfile::tempdir().unwrap();
    let views = dir.path().join("views");
    let truth = Truth::kinect_like();
    write_views(&Renderer::new(truth, BOARD), &views, 14, (0.6, 2.0), 7).unwrap();
    // A view whose colour image is not an image and whose IR image is cut short.
    std::fs::write(views.join("color/zzz.png"), b"not a png").unwrap();
    std::fs::write(views.join("ir/zzz.pgm"), b"P5 640 488 255\n\x10\x20").unwrap();
    let out = dir.path().join("calibration.toml");
    let o = calibrate(&views, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary = stdout(&o);
    assert!(
        summary.contains("IR (depth)") && summary.contains("Δω"),
        "{summary}"
    );
    assert!(
        summary.contains("zzz colour") && summary.contains("zzz.png"),
        "{summary}"
    );
    assert!(
        summary.contains("zzz IR") && summary.contains("truncated"),
        "{summary}"
    );

    let got = Calibration::load(&out).unwrap();
    let expected = truth.calibration();
    for (name, g, t) in [
        ("colour", got.color, expected.color),
        ("depth", got.depth, expected.depth),
    ] {
        assert!(
            (g.fx / t.fx - 1.0).abs() < 0.003,
            "{name} fx {} against {}",
            g.fx,
            t.fx
        );
        assert!(
            (g.fy / t.fy - 1.0).abs() < 0.003,
            "{name} fy {} against {}",
            g.fy,
            t.fy
        );
        assert!(
            (g.cx - t.cx).abs() < 1.5,
            "{name} cx {} against {}",
            g.cx,
            t.cx
        );
        assert!(
            (g.cy - t.cy).abs() < 1.5,
            "{name} cy {} against {}",
            g.cy,
            t.cy
        );
    }
    let d = got.color_from_depth.inverse() * expected.color_from_depth;
    assert!(
        d.translation.vector.norm() < 0.002,
        "colour from depth off by {} m",
        d.translation.vector.norm()
    );
    // The rotation: speckled IR corners leave it to about 0.1° (σ of φ
    // over 14 views); each angle within 4σ of the truth.
    assert!(
        d.rotation.angle() < 0.3f64.to_radians(),
        "{}",
        d.rotation.angle()
    );
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("calibration.json")).unwrap(),
    )
    .unwrap();
    let truth_opk = kinectd::geometry::se3::opk_from_rotation(
        &expected.color_from_depth.rotation.to_rotation_matrix(),
    );
    for (k, name) in ["omega_rad", "phi_rad", "kappa_rad"].iter().enumerate() {
        let a = &json["stereo"][name];
        let (value, sigma) = (a["value"].as_f64().unwrap(), a["sigma"].as_f64().unwrap());
        assert!(
            (value - truth_opk[k]).abs() < 4.0 * sigma,
            "{name} {value} ± {sigma} against {}",
            truth_opk[k]
        );
    }
    // Depth from the fitted c2, c3 within 1 cm at 2 m.
    for (z, tolerance) in [(2.0, 0.01), (1.0, 0.003)] {
        let raw = expected.disparity.disparity_of_depth(z);
        let back = 1.0 / (got.disparity.c2 * raw + got.disparity.c3);
        assert!((back - z).abs() < tolerance, "{z} m comes back as {back} m");
    }

    // c2 and c3 within 4σ: their σ carry the IR calibration's uncertainty.
    for (key, truth_value) in [("c2", expected.disparity.c2), ("c3", expected.disparity.c3)] {
        let p = &json["disparity"][key];
        let (value, sigma) = (p["value"].as_f64().unwrap(), p["sigma"].as_f64().unwrap());
        assert!(
            (value - truth_value).abs() < 4.0 * sigma,
            "{key} {value} ± {sigma} against {truth_value}"
        );
    }
    let fx = &json["ir"]["parameters"]["fx"];
    let (value, sigma) = (fx["value"].as_f64().unwrap(), fx["sigma"].as_f64().unwrap());
    assert!(
        (value - truth.ir.fx).abs() < 4.0 * sigma,
        "IR fx {value} ± {sigma} against {}",
        truth.ir.fx
    );
    let views_json = json["views"].as_array().unwrap();
    assert_eq!(views_json.len(), 15);
    let zzz = views_json.iter().find(|v| v["stem"] == "zzz").unwrap();
    assert_eq!(zzz["color"]["status"], "rejected");
    assert_eq!(zzz["ir"]["status"], "rejected");
    assert_eq!(zzz["depth"]["status"], "absent");
    let used = views_json
        .iter()
        .filter(|v| v["color"]["status"] == "used")
        .count();
    assert_eq!(used, json["color"]["views_used"].as_u64().unwrap() as usize);
    assert!(used >= 13, "{used} colour views used");
    assert!(views_json
        .iter()
        .filter(|v| v["ir"]["status"] == "used")
        .all(|v| v["ir"]["rms"].as_f64().is_some_and(|r| r < 1.0)));
    assert!(json["disparity"]["fitted"].as_bool().unwrap());
    assert!(json["disparity"]["sigma_d"].as_f64().unwrap() > 0.3);

    // Without the IR and depth folders: the colour camera alone, the rest
    // the defaults, and the summary says so.
    std::fs::remove_dir_all(views.join("ir")).unwrap();
    std::fs::remove_dir_all(views.join("depth")).unwrap();
    let o = calibrate(&views, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary = stdout(&o);
    assert!(
        summary.contains("the IR camera is not calibrated: no ir/ folder"),
        "{summary}"
    );
    assert!(summary.contains("disparity: not fitted"), "{summary}");
    let colour_only = Calibration::load(&out).unwrap();
    let defaults = Calibration::kinect_default();
    assert_eq!(colour_only.depth, defaults.depth);
    assert_eq!(colour_only.disparity, defaults.disparity);
    assert!((colour_only.color.fx / truth.color.fx - 1.0).abs() < 0.003);
}

#[test]
fn calibrate_refuses_what_it_cannot_use() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.toml");
    let missing = dir.path().join("missing");
    let o = calibrate(&missing, &out);
    assert_eq!(o.status.code(), Some(66), "{}", stderr(&o));
    assert!(stderr(&o).contains("missing"), "{}", stderr(&o));

    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let o = calibrate(&empty, &out);
    assert_eq!(o.status.code(), Some(65));
    assert!(
        stderr(&o).contains("neither a color/ nor an ir/"),
        "{}",
        stderr(&o)
    );

    // Blank views: no board anywhere, so nothing to calibrate, and no file.
    let blank = dir.path().join("blank");
    std::fs::create_dir_all(blank.join("color")).unwrap();
    for k in 0..3 {
        let grey = kinectd::frame::image::encode_png(
            kinectd::frame::image::PngSamples::Grey8(&[100; 640 * 480]),
            640,
            480,
        );
        std::fs::write(blank.join(format!("color/{k}.png")), grey).unwrap();
    }
    let o = calibrate(&blank, &out);
    assert_eq!(o.status.code(), Some(65));
    assert!(stderr(&o).contains("usable views"), "{}", stderr(&o));
    assert!(!out.exists());

    let o = kinectd(&[
        "calibrate",
        blank.to_str().unwrap(),
        "--board",
        "6x6",
        "--square-mm",
        "40",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("90°"), "{}", stderr(&o));
}
