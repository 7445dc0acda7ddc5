//! Every parser of an input kinectd reads, given broken versions of a valid
//! input (truncated anywhere, bytes overwritten, bytes inserted) and bytes
//! at random: it never panics, and its error names the file and where in
//! it (the byte offset or the line; for TOML, the key or the line).
//! `fuzz/` runs the same parsers under libFuzzer for longer
//! (`fuzz/run.sh`).

use std::path::{Path, PathBuf};

use proptest::prelude::*;

use kinectd::calibration::Calibration;
use kinectd::config::Config;
use kinectd::daemon::protocol::{parse_request, session_name, Request};
use kinectd::frame::pnm;
use kinectd::recording::manifest::Manifest;
use kinectd::source::{fakenect, tum};
use kinectd::trajectory::parse_tum;

/// Broken versions of `valid`, and arbitrary bytes.
fn broken(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = valid.len();
    let (a, b, c) = (valid.clone(), valid.clone(), valid);
    prop_oneof![
        (0..=n).prop_map(move |k| a[..k].to_vec()),
        prop::collection::vec((0..n, any::<u8>()), 1..8).prop_map(move |edits| {
            let mut v = b.clone();
            for (i, x) in edits {
                v[i] = x;
            }
            v
        }),
        (0..=n, prop::collection::vec(any::<u8>(), 1..24)).prop_map(move |(at, bytes)| {
            let mut v = c.clone();
            v.splice(at..at, bytes);
            v
        }),
        prop::collection::vec(any::<u8>(), 0..512),
    ]
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn names(message: &str, path: &Path) -> bool {
    message.contains(&path.display().to_string())
}

/// A directory holding the images the INDEX.txt below names.
fn recording_dir() -> &'static Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        for f in INDEX.lines() {
            std::fs::write(d.path().join(f), b"").unwrap();
        }
        d
    })
    .path()
}

const INDEX: &str = "d-1700000000.000000-100.pgm\nr-1700000000.001000-160.ppm\n\
                     d-1700000000.033333-2100.pgm\nr-1700000000.034000-2140.ppm\n";
const TUM_LIST: &str = "# color images\n# timestamp filename\n\
                        1305031102.175304 rgb/1305031102.175304.png\n\
                        1305031102.211214 rgb/1305031102.211214.png\n";
const TRAJECTORY: &str = "# kinectd odometry\n# timestamp tx ty tz qx qy qz qw\n\
                          1700000000.000000 0 0 0 0 0 0 1\n\
                          1700000000.033333 0.01 -0.002 0.003 0.001 0.002 -0.001 0.9999\n";

fn tiny_ppm() -> Vec<u8> {
    let mut v = b"P6 4 3 255\n".to_vec();
    v.extend((0..36).map(|i| (i * 7) as u8));
    v
}

fn tiny_pgm() -> Vec<u8> {
    let mut v = b"P5 4 3 65535\n".to_vec();
    for d in [
        600u16, 700, 2047, 800, 650, 900, 1000, 2047, 500, 550, 610, 720,
    ] {
        v.extend_from_slice(&d.to_le_bytes());
    }
    v
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn ppm_and_pgm(bytes in prop_oneof![broken(tiny_ppm()), broken(tiny_pgm())]) {
        let path = PathBuf::from("/recording/r-1.ppm");
        for e in [
            pnm::decode_ppm(&bytes, &path).err(),
            pnm::decode_disparity_pgm(&bytes, &path).err(),
            pnm::decode_grey_pgm(&bytes, &path).err(),
        ]
        .into_iter()
        .flatten()
        {
            let m = e.to_string();
            prop_assert!(names(&m, &path) && m.contains(" at byte "), "{m}");
        }
        if let Ok(img) = pnm::decode_ppm(&bytes, &path) {
            prop_assert_eq!(img.data.len(), img.width * img.height * 3);
        }
        if let Ok((img, _)) = pnm::decode_disparity_pgm(&bytes, &path) {
            prop_assert_eq!(img.data.len(), img.width * img.height);
        }
    }

    #[test]
    fn index_txt(bytes in broken(INDEX.as_bytes().to_vec())) {
        let dir = recording_dir();
        if let Err(e) = fakenect::parse_index_bytes(&bytes, dir) {
            let m = e.to_string();
            prop_assert!(names(&m, &dir.join("INDEX.txt")) && m.contains(", line "), "{m}");
        }
    }

    #[test]
    fn tum_file_list(bytes in broken(TUM_LIST.as_bytes().to_vec())) {
        let path = PathBuf::from("/tum/rgb.txt");
        if let Err(e) = tum::parse_list_bytes(&bytes, &path) {
            let m = e.to_string();
            prop_assert!(names(&m, &path) && m.contains(", line "), "{m}");
        }
    }

    #[test]
    fn tum_trajectory(bytes in broken(TRAJECTORY.as_bytes().to_vec())) {
        let path = PathBuf::from("/out/odometry.tum");
        match parse_tum(&bytes, &path) {
            Ok(poses) => prop_assert!(poses.iter().all(|p| p.timestamp.is_finite()
                && p.pose.translation.vector.iter().all(|v| v.is_finite()))),
            Err(e) => {
                let m = e.to_string();
                prop_assert!(
                    names(&m, &path) && (m.contains(", line ") || m.contains("has no poses")),
                    "{m}"
                );
            }
        }
    }

    #[test]
    fn map_and_mesh_ply(bytes in broken(tiny_mesh_ply())) {
        let path = PathBuf::from("/out/mesh.ply");
        match kinectd::export::ply::parse(&bytes, &path) {
            Ok(ply) => prop_assert!(ply.triangles.iter().flatten().all(|&i| (i as usize) < ply.positions.len())),
            Err(e) => prop_assert!(names(&e.to_string(), &path), "{e}"),
        }
    }

    #[test]
    fn calibration_toml(bytes in broken(Calibration::kinect_default().to_toml().into_bytes())) {
        let path = PathBuf::from("/etc/kinectd/calibration.toml");
        if let Err(e) = Calibration::from_toml_str(&text(&bytes), &path) {
            prop_assert!(names(&e.to_string(), &path), "{e}");
        }
    }

    #[test]
    fn session_toml(bytes in broken(manifest_text().into_bytes())) {
        let path = PathBuf::from("/sessions/s/session.toml");
        if let Err(e) = Manifest::parse(&text(&bytes), &path) {
            prop_assert!(names(&e.to_string(), &path), "{e}");
        }
    }

    #[test]
    fn config_toml(bytes in broken(shipped_config().into_bytes())) {
        let path = PathBuf::from("/etc/kinectd/kinectd.toml");
        if let Err(e) = Config::parse(&text(&bytes), &path) {
            prop_assert!(names(&e.to_string(), &path), "{e}");
        }
    }

    #[test]
    fn control_requests(bytes in broken(br#"{"cmd":"start","label":"kitchen-2","video":"rgb"}"#.to_vec())) {
        if let Ok(Request::Start { label, .. }) = parse_request(&bytes) {
            stays_in_storage(label.as_deref());
        }
    }

    #[test]
    fn labels_never_leave_the_storage_folder(label in "\\PC{0,80}") {
        stays_in_storage(Some(&label));
    }
}

/// A mesh.ply of one triangle, as kinectd writes it.
fn tiny_mesh_ply() -> Vec<u8> {
    let mut b = b"ply\nformat binary_little_endian 1.0\ncomment kinectd mesh, voxel 0.01 m\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
    for k in 0..3u8 {
        for v in [f32::from(k), 0.5, 1.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&[k, 2 * k, 3 * k]);
    }
    b.push(3);
    for i in [0i32, 1, 2] {
        b.extend_from_slice(&i.to_le_bytes());
    }
    b
}

fn manifest_text() -> String {
    let m = Manifest::started(
        "device",
        "A00362A08960104A",
        "rgb",
        640,
        480,
        "calibration.toml",
    );
    toml::to_string(&m).unwrap()
}

fn shipped_config() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/kinectd.toml"))
        .unwrap()
}

/// A session named with `label` is a direct child of the storage folder.
fn stays_in_storage(label: Option<&str>) {
    let storage = Path::new("/var/lib/kinectd/sessions");
    if let Ok(name) = session_name("20261217T120000Z", label) {
        let path = storage.join(&name);
        assert_eq!(path.parent(), Some(storage), "{name:?}");
        assert!(
            !name.contains('/') && !name.contains('\0') && !name.starts_with('.'),
            "{name:?}"
        );
        assert_eq!(
            path.components().count(),
            storage.components().count() + 1,
            "{name:?}"
        );
    }
}

#[test]
fn path_escaping_labels_are_refused() {
    for label in [
        "../escape",
        "..",
        "a/b",
        "/etc",
        ".hidden",
        "x\0y",
        "tab\there",
        "é",
        &"x".repeat(65),
    ] {
        assert!(
            session_name("20261217T120000Z", Some(label)).is_err(),
            "{label:?} is refused"
        );
    }
    assert_eq!(
        session_name("20261217T120000Z", Some("kitchen-2.b_c")).unwrap(),
        "20261217T120000Z-kitchen-2.b_c"
    );
}

#[test]
fn the_valid_inputs_parse() {
    // The properties above start from these: they must be valid.
    let dir = recording_dir();
    assert_eq!(
        fakenect::parse_index_bytes(INDEX.as_bytes(), dir)
            .unwrap()
            .len(),
        4
    );
    assert_eq!(
        tum::parse_list_bytes(TUM_LIST.as_bytes(), Path::new("rgb.txt"))
            .unwrap()
            .len(),
        2
    );
    assert_eq!(
        parse_tum(TRAJECTORY.as_bytes(), Path::new("t.tum"))
            .unwrap()
            .len(),
        2
    );
    pnm::decode_ppm(&tiny_ppm(), Path::new("r.ppm")).unwrap();
    pnm::decode_disparity_pgm(&tiny_pgm(), Path::new("d.pgm")).unwrap();
    Calibration::from_toml_str(
        &Calibration::kinect_default().to_toml(),
        Path::new("c.toml"),
    )
    .unwrap();
    Manifest::parse(&manifest_text(), Path::new("session.toml")).unwrap();
    Config::parse(&shipped_config(), Path::new("kinectd.toml")).unwrap();
    assert!(matches!(
        parse_request(br#"{"cmd":"start","label":"kitchen-2","video":"rgb"}"#),
        Ok(Request::Start { .. })
    ));
    // A line that is not UTF-8 says where.
    let e = parse_request(b"{\"cmd\":\"st\xffart\"}").unwrap_err();
    assert!(e.contains("at byte 10"), "{e}");
    let e = parse_tum(
        b"# c\n1 0 0 0 0 0 0 1\n2 0 0 \xff 0 0 0 1\n",
        Path::new("t.tum"),
    )
    .unwrap_err();
    assert!(e.to_string().contains("t.tum, line 3"), "{e}");
}
