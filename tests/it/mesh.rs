//! mesh.ply (#30): built after every session, rebuilt by `kinectd mesh`.

use super::{kinectd, refused, replay_into as replay, report_json as report, stderr, stdout};

/// The post-session stage writes mesh.ply; `kinectd mesh DIR` rebuilds it
/// byte for byte from trajectory.tum and the recording, or at another
/// voxel size, and says so in report.json.
#[test]
fn kinectd_mesh_rebuilds_the_post_session_mesh_byte_for_byte() {
    let rec = super::synthetic_recording(60, 3);
    let outs = tempfile::tempdir().unwrap();
    let out = outs.path().join("walk");
    replay(rec.path(), &out, &[]);
    let r = report(&out);
    let mesh = &r["post_session"]["mesh"];
    assert!(mesh["triangles"].as_u64().unwrap() > 10_000, "{mesh}");
    assert!(r["totals"]["phases_s"]["mesh"].as_f64().unwrap() > 0.0);
    let before = std::fs::read(out.join("mesh.ply")).unwrap();
    let o = kinectd(&["mesh", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("mesh.ply"), "{}", stdout(&o));
    assert!(
        std::fs::read(out.join("mesh.ply")).unwrap() == before,
        "not byte for byte"
    );
    // Coarser voxels: fewer triangles, and report.json says which mesh it is.
    let o = kinectd(&["mesh", out.to_str().unwrap(), "--voxel-mm", "20"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let coarse = report(&out)["post_session"]["mesh"].clone();
    assert_eq!(coarse["voxel_m"], 0.02);
    assert!(coarse["triangles"].as_u64() < mesh["triangles"].as_u64());
    // The page still reads the report.
    let o = kinectd(&["report", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

/// What `kinectd mesh` cannot do is refused with the reason, and `[mesh]
/// enabled = false` builds none.
#[test]
fn mesh_refuses_what_it_cannot_build_and_can_be_turned_off() {
    let outs = tempfile::tempdir().unwrap();
    // No trajectory.
    let empty = outs.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    refused(
        &["mesh", empty.to_str().unwrap()],
        66,
        &["empty", "trajectory.tum"],
    );
    // Turned off; then a voxel size out of range.
    let rec = super::synthetic_recording(20, 3);
    let config = outs.path().join("no-mesh.toml");
    std::fs::write(&config, "[mesh]\nenabled = false\n").unwrap();
    let out = outs.path().join("off");
    replay(rec.path(), &out, &["--config", config.to_str().unwrap()]);
    assert!(!out.join("mesh.ply").exists());
    assert!(report(&out)["post_session"]["mesh"].is_null());
    refused(
        &["mesh", out.to_str().unwrap(), "--voxel-mm", "1"],
        64,
        &["--voxel-mm 1", "mesh.voxel_m"],
    );
    // Nothing to mesh: every frame covered.
    let covered = outs.path().join("covered");
    std::fs::create_dir(&covered).unwrap();
    for f in std::fs::read_dir(rec.path()).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, covered.join(f.file_name().unwrap())).unwrap();
    }
    super::cover(&covered, 0..=19);
    let o = kinectd(&[
        "replay",
        covered.to_str().unwrap(),
        "--out",
        covered.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    refused(&["mesh", covered.to_str().unwrap()], 66, &["no surface"]);
    // An output that cannot be written: mesh.ply is a directory with a file in it.
    let blocked = out.join("mesh.ply");
    std::fs::create_dir(&blocked).unwrap();
    std::fs::write(blocked.join("keep"), "x").unwrap();
    refused(&["mesh", out.to_str().unwrap()], 74, &["mesh.ply"]);
    assert!(blocked.join("keep").is_file(), "nothing lost");
}
