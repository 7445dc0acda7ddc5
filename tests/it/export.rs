//! `kinectd export` (#30): a session's map and mesh in the formats other
//! tools open, each read back by an independent reader, and the refusals.

use super::{kinectd, refused, replay_into as replay, stderr, stdout};

fn ply_counts(path: &std::path::Path) -> (usize, usize) {
    let ply = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new()
        .read_ply(&mut std::fs::File::open(path).unwrap())
        .unwrap();
    let faces = ply.payload.get("face").map_or(0, Vec::len);
    (ply.payload["vertex"].len(), faces)
}

#[test]
fn a_session_exports_to_every_format_and_each_reads_back() {
    let rec = super::synthetic_recording(30, 5);
    let outs = tempfile::tempdir().unwrap();
    let out = outs.path().join("walk");
    replay(rec.path(), &out, &[]);
    let (map_points, _) = ply_counts(&out.join("map.ply"));
    let (mesh_vertices, mesh_faces) = ply_counts(&out.join("mesh.ply"));
    assert!(map_points > 10_000 && mesh_faces > 10_000);
    let dir = out.to_str().unwrap();
    let export = |format: &str, extra: &[&str]| {
        let mut args = vec!["export", dir, "--format", format];
        args.extend_from_slice(extra);
        let o = kinectd(&args);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        stdout(&o)
    };
    // E57 and LAS by their crates' readers.
    assert!(export("e57", &[]).contains(&format!("{map_points} points")));
    let r = e57::E57Reader::from_file(out.join("export/map.e57")).unwrap();
    let clouds = r.pointclouds();
    assert_eq!(clouds.len(), 1);
    assert_eq!(clouds[0].records, map_points as u64);
    assert!(clouds[0].has_color());
    let las_path = outs.path().join("walk.las");
    export("las", &["--out", las_path.to_str().unwrap()]);
    let mut r = las::Reader::from_path(&las_path).unwrap();
    assert_eq!(r.header().number_of_points(), map_points as u64);
    let first = r.read_all().unwrap().points().next().unwrap().unwrap();
    assert!(first.color.is_some());
    // PCD: its header's count; OBJ: its vertex and face lines.
    export("pcd", &[]);
    let pcd = std::fs::read(out.join("export/map.pcd")).unwrap();
    let head = String::from_utf8_lossy(&pcd[..400]);
    assert!(head.contains(&format!("\nPOINTS {map_points}\n")), "{head}");
    assert!(head.contains("\nDATA binary\n"), "{head}");
    let said = export("obj", &[]);
    assert!(said.contains(&format!("{mesh_faces} triangles")), "{said}");
    let obj = std::fs::read_to_string(out.join("export/mesh.obj")).unwrap();
    let count = |tag: &str| obj.lines().filter(|l| l.starts_with(tag)).count();
    assert_eq!((count("v "), count("f ")), (mesh_vertices, mesh_faces));
    // PLY: the mesh, read by ply-rs-bw.
    export("ply", &[]);
    assert_eq!(
        ply_counts(&out.join("export/mesh.ply")),
        (mesh_vertices, mesh_faces)
    );
}

#[test]
fn export_refuses_what_it_cannot_write() {
    let outs = tempfile::tempdir().unwrap();
    let empty = outs.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let dir = empty.to_str().unwrap();
    refused(
        &["export", dir, "--format", "las"],
        66,
        &["empty", "map.ply"],
    );
    refused(&["export", dir, "--format", "obj"], 66, &["mesh.ply"]);
    refused(
        &["export", dir, "--format", "xyz"],
        64,
        &["xyz", "e57, las"],
    );
    // An empty map.
    std::fs::write(
        empty.join("map.ply"),
        "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
    )
    .unwrap();
    refused(
        &["export", dir, "--format", "e57"],
        66,
        &["map.ply", "empty"],
    );
    assert!(!empty.join("export").exists());
    // An output that cannot be written, named.
    std::fs::write(
        empty.join("map.ply"),
        [
            &b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"[..],
            &[0u8; 15],
        ]
        .concat(),
    )
    .unwrap();
    let blocked = outs.path().join("not-a-dir");
    std::fs::write(&blocked, "a file").unwrap();
    let target = blocked.join("map.pcd");
    refused(
        &[
            "export",
            dir,
            "--format",
            "pcd",
            "--out",
            target.to_str().unwrap(),
        ],
        74,
        &["not-a-dir/map.pcd"],
    );
}
