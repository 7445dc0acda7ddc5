//! Bad input through the command line: a clear message naming the file and
//! a distinct exit code.

use super::{kinectd, stderr};

fn small_session(dir: &std::path::Path) {
    let o = kinectd(&["demo", "--frames", "3", "--out", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn bad_calibration_names_the_file_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    small_session(&rec);
    let calib = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(rec.join("calibration.toml"))
        .unwrap()
        .replace("c2 = ", "c2_typo = ");
    std::fs::write(&calib, text).unwrap();
    let o = kinectd(&[
        "replay",
        rec.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
        "--calibration",
        calib.to_str().unwrap(),
    ]);
    // A calibration file is input data: a wrong key is EX_DATAERR.
    assert_eq!(o.status.code(), Some(65));
    let e = stderr(&o);
    assert!(e.contains("bad.toml") && e.contains("c2_typo"), "{e}");
}

#[test]
fn truncated_index_and_corrupt_frame_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    small_session(&rec);
    // A corrupt depth image: that frame is skipped and counted, the rest go on.
    let index = std::fs::read_to_string(rec.join("INDEX.txt")).unwrap();
    let depth = index
        .lines()
        .find(|l| l.starts_with("d-"))
        .unwrap()
        .to_owned();
    std::fs::write(rec.join(&depth), b"P5 640 480 65535\n\x00\x01").unwrap();
    let out = dir.path().join("o");
    let o = kinectd(&[
        "replay",
        rec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&depth),
        "the log names the corrupt file: {}",
        stderr(&o)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["totals"]["drops"]["bad_frames"], 1);
    assert!(report["bad_frames"][0]["error"]
        .as_str()
        .unwrap()
        .contains("truncated"));
    // A truncated INDEX.txt: refused before any work, naming the line.
    std::fs::write(rec.join("INDEX.txt"), format!("{index}d-170000")).unwrap();
    let o = kinectd(&[
        "replay",
        rec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(65));
    let e = stderr(&o);
    assert!(
        e.contains("INDEX.txt, line 7") && e.contains("truncated"),
        "{e}"
    );
}

#[test]
fn missing_input_and_an_absent_service_say_so() {
    let dir = tempfile::tempdir().unwrap();
    let o = kinectd(&[
        "replay",
        dir.path().join("nope").to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(66));
    assert!(stderr(&o).contains("does not exist"), "{}", stderr(&o));
    let o = kinectd(&[
        "replay",
        dir.path().to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert!(
        stderr(&o).contains("INDEX.txt") && stderr(&o).contains("rgb.txt"),
        "{}",
        stderr(&o)
    );
    // No service on the socket: the client says where it looked.
    let socket = dir.path().join("none.sock");
    let o = kinectd(&["status", "--socket", socket.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(69));
    assert!(
        stderr(&o).contains("cannot reach the service") && stderr(&o).contains("none.sock"),
        "{}",
        stderr(&o)
    );
    // A storage folder that cannot be made stops the service before it serves.
    let blocker = dir.path().join("a-file");
    std::fs::write(&blocker, "").unwrap();
    let config = dir.path().join("service.toml");
    std::fs::write(
        &config,
        format!(
            "[service]\nsocket = {:?}\n[storage]\ndir = {:?}\n",
            socket.display().to_string(),
            blocker.join("sessions").display().to_string()
        ),
    )
    .unwrap();
    let o = kinectd(&["run", "--config", config.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(74), "{}", stderr(&o));
    assert!(stderr(&o).contains("a-file/sessions"), "{}", stderr(&o));
    assert!(!socket.exists());
    let rec = dir.path().join("rec");
    small_session(&rec);
    let o = kinectd(&[
        "replay",
        rec.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
        "--weights",
        "w",
    ]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("xyz"), "{}", stderr(&o));
    let o = kinectd(&["replay"]);
    assert_eq!(o.status.code(), Some(64));
}

#[test]
fn settings_a_command_cannot_apply_are_refused_with_their_key() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    // A live sensor cannot wait for the registration: `block` is refused by
    // the commands that open one, before any device is opened.
    let block = write("block.toml", "[pipeline]\noverflow = \"block\"\n");
    let session = dir.path().join("unused-session");
    for args in [
        vec!["capture", "--out", session.to_str().unwrap(), "--config"],
        vec!["run", "--config"],
    ] {
        let mut args = args;
        args.push(block.to_str().unwrap());
        let o = kinectd(&args);
        // EX_CONFIG: a setting, not the command line, is wrong.
        assert_eq!(o.status.code(), Some(78), "{args:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(
            e.contains("block.toml") && e.contains("pipeline.overflow"),
            "{e}"
        );
    }
    assert!(!session.exists(), "nothing was created");
    // A replay honours it; zero spare buffers is refused by every command.
    let pool = write("pool.toml", "[acquisition]\nbuffer_pool = 0\n");
    let o = kinectd(&[
        "replay",
        "/nonexistent",
        "--out",
        dir.path().join("o").to_str().unwrap(),
        "--config",
        pool.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(78), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("acquisition.buffer_pool = 0"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn the_service_refuses_a_socket_directory_anyone_may_write() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let open = dir.path().join("open");
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
    let config = dir.path().join("k.toml");
    std::fs::write(
        &config,
        format!(
            "[service]\nsocket = \"{}/control.sock\"\n[storage]\ndir = \"{}/sessions\"\n",
            open.display(),
            dir.path().display()
        ),
    )
    .unwrap();
    let o = kinectd(&["run", "--config", config.to_str().unwrap()]);
    // EX_NOPERM: the place it would serve from is not safe.
    assert_eq!(o.status.code(), Some(77), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains(&open.display().to_string()) && e.contains("may be written by anyone"),
        "{e}"
    );
    assert!(!open.join("control.sock").exists(), "nothing was served");
}
