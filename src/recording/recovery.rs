//! An unfinished session (`session.toml` says `complete = false`: the
//! process was killed, or the power cut) made readable to its last whole
//! frame, so that `kinectd adjust` can finish it.
//!
//! After `kill -9` nothing needs repair: every line of INDEX.txt,
//! odometry.tum and graph.g2o was written whole, in one `write`, after the
//! files it names (see [`super::recorder`]). After a power cut, what the
//! disk kept of a file written since its last sync can end mid-line, and
//! with `storage.fsync = "interval"` or `"none"` the last listed images can
//! be missing. [`repair`] cuts each file back to its last whole line and
//! INDEX.txt back to the last line before the first one whose image is
//! missing; the INDEX.txt it replaces is kept as `INDEX.txt.interrupted`,
//! so nothing on disk is thrown away. Images still in their `.part` files
//! were never listed and are never whole: they are removed.

use std::path::{Path, PathBuf};

use super::layout::OutputDir;

#[derive(Debug, thiserror::Error)]
#[error("cannot repair {}: {source}", path.display())]
pub struct RepairError {
    pub path: PathBuf,
    pub source: std::io::Error,
}

/// The INDEX.txt an unfinished session had before [`repair`] cut it.
pub const INTERRUPTED_INDEX: &str = "INDEX.txt.interrupted";

/// Repairs the unfinished session in `out`; what was changed, one note per
/// change (none when the session was whole, as after `kill -9`).
pub fn repair(out: &OutputDir) -> Result<Vec<String>, RepairError> {
    let mut notes = remove_parts(out)?;
    let index = out.index();
    if let Some(text) = read_if_present(&index)? {
        let keep = listed_whole(&text, &out.root);
        if keep < text.len() {
            let backup = out.root.join(INTERRUPTED_INDEX);
            if !backup.exists() {
                std::fs::copy(&index, &backup).map_err(err(&backup))?;
            }
            let dropped = text[keep..].lines().count();
            replace(&index, &text[..keep])?;
            notes.push(format!(
                "INDEX.txt: cut {dropped} line(s) after its last whole frame (the original is {INTERRUPTED_INDEX})"
            ));
        }
    }
    for path in [out.odometry(), out.graph()] {
        let Some(text) = read_if_present(&path)? else {
            continue;
        };
        let keep = whole_lines(&text);
        if keep < text.len() {
            replace(&path, &text[..keep])?;
            notes.push(format!("{}: cut a torn last line", file_name(&path)));
        }
    }
    Ok(notes)
}

/// Removes the `.part` files a killed process left in `out`: an image
/// never listed, or an output (trajectory, report, map) that was being
/// replaced and whose old version is still in place. None is ever whole.
pub fn remove_parts(out: &OutputDir) -> Result<Vec<String>, RepairError> {
    let mut notes = Vec::new();
    for entry in std::fs::read_dir(&out.root).map_err(err(&out.root))? {
        let path = entry.map_err(err(&out.root))?.path();
        if path.extension().is_some_and(|e| e == "part") {
            std::fs::remove_file(&path).map_err(err(&path))?;
            let name = file_name(&path);
            notes.push(if name.starts_with("d-") || name.starts_with("r-") {
                format!("removed {name}, an image never listed")
            } else {
                format!("removed {name}, an output never finished")
            });
        }
    }
    Ok(notes)
}

/// The error of an I/O operation on `path`.
fn err(path: &Path) -> impl FnOnce(std::io::Error) -> RepairError {
    let path = path.to_owned();
    move |source| RepairError { path, source }
}

fn file_name(path: &Path) -> String {
    path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

fn read_if_present(path: &Path) -> Result<Option<String>, RepairError> {
    match std::fs::read(path) {
        // A torn write can end inside a multi-byte character; INDEX.txt and
        // the trajectories are ASCII, so lossy reading changes nothing whole.
        Ok(bytes) => Ok(Some(String::from_utf8_lossy(&bytes).into_owned())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(err(path)(source)),
    }
}

fn replace(path: &Path, text: &str) -> Result<(), RepairError> {
    crate::io::write_atomically(path, text.as_bytes()).map_err(|e| RepairError {
        path: e.path,
        source: e.source,
    })
}

/// The length of `text` up to and including its last newline.
fn whole_lines(text: &str) -> usize {
    text.rfind('\n').map_or(0, |i| i + 1)
}

/// The length of INDEX.txt's text that lists only whole frames: up to the
/// first line that is torn, is not an entry, or names an image that is not
/// there.
fn listed_whole(text: &str, dir: &Path) -> usize {
    let mut keep = 0;
    for line in text[..whole_lines(text)].split_inclusive('\n') {
        let name = line.trim();
        let whole = name.is_empty()
            || (crate::source::fakenect::is_entry(name)
                && (name.starts_with("a-") || dir.join(name).is_file()));
        if !whole {
            break;
        }
        keep += line.len();
    }
    keep
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::layout::INDEX_FILE;

    fn session(index: &str, files: &[&str]) -> (tempfile::TempDir, OutputDir) {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(INDEX_FILE), index).unwrap();
        for f in files {
            std::fs::write(dir.path().join(f), b"P5 1 1 65535\n\0\0").unwrap();
        }
        let out = OutputDir::new(dir.path());
        (dir, out)
    }

    const D0: &str = "d-1.000000-60.pgm";
    const R0: &str = "r-1.001000-61.ppm";
    const D1: &str = "d-1.033000-62.pgm";
    const R1: &str = "r-1.034000-63.ppm";

    #[test]
    fn a_whole_session_is_left_as_it_is() {
        let text = format!("{D0}\n{R0}\n{D1}\n{R1}\n");
        let (_d, out) = session(&text, &[D0, R0, D1, R1]);
        std::fs::write(out.odometry(), "# c\n1 0 0 0 0 0 0 1\n").unwrap();
        assert!(repair(&out).unwrap().is_empty());
        assert_eq!(std::fs::read_to_string(out.index()).unwrap(), text);
        assert!(!out.root.join(INTERRUPTED_INDEX).exists());
    }

    #[test]
    fn torn_lines_and_missing_images_are_cut_and_the_original_kept() {
        // Power cut: the second frame's RGB image never reached the disk,
        // and INDEX.txt ends mid-name.
        let text = format!("{D0}\n{R0}\n{D1}\n{R1}\nd-1.06");
        let (_d, out) = session(&text, &[D0, R0, D1]);
        std::fs::write(out.root.join("r-1.067000-65.part"), b"P6").unwrap();
        std::fs::write(out.odometry(), "# c\n1 0 0 0 0 0 0 1\n1.033 0 0 0.0").unwrap();
        let notes = repair(&out).unwrap();
        assert_eq!(notes.len(), 3, "{notes:?}");
        assert_eq!(
            std::fs::read_to_string(out.index()).unwrap(),
            format!("{D0}\n{R0}\n{D1}\n")
        );
        assert_eq!(
            std::fs::read_to_string(out.root.join(INTERRUPTED_INDEX)).unwrap(),
            text
        );
        assert_eq!(
            std::fs::read_to_string(out.odometry()).unwrap(),
            "# c\n1 0 0 0 0 0 0 1\n"
        );
        assert!(!out.root.join("r-1.067000-65.part").exists());
        // A second repair finds nothing left to do.
        assert!(repair(&out).unwrap().is_empty());
    }
}
