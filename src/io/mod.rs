//! How every output reaches the disk. A file written whole (trajectory.tum,
//! graph.g2o, map.ply, report.json, report.html, session.toml,
//! calibration.toml, the recorder's images) goes through [`write_atomically_with`]:
//! into `NAME.part`, synced, then renamed over `NAME`, so that a kill or a
//! power cut leaves the old file or the new one, never a part of either.
//! Files that grow line by line while a session runs (INDEX.txt,
//! odometry.tum, graph.g2o, report.frames.jsonl) are appended in whole
//! lines by their writers instead.
//!
//! - [`disk`]: free space, for the recorder's reserve and the service's status.
//! - [`json`]: JSON written atomically, refusing numbers JSON cannot hold.

pub mod disk;
pub mod json;

use std::io::Write;
use std::path::{Path, PathBuf};

/// A file that could not be written; `source` keeps the error's kind.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {}: {source}", path.display())]
pub struct WriteError {
    pub path: PathBuf,
    pub source: std::io::Error,
}

/// Whether the data is synced to disk before the rename.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sync {
    /// Synced: after a power cut the file is whole or absent.
    Data,
    /// Not synced (a recorder whose policy syncs later): after a kill the
    /// file is whole or absent; after a power cut it can be partial.
    Later,
}

/// The temporary file `path` is written through: `NAME.part`. Every
/// `.part` file in a session is unfinished, and `kinectd adjust` removes it.
pub fn part_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".part");
    PathBuf::from(name)
}

/// Writes `path` whole through [`part_path`], synced, renamed into place.
/// On an error the `.part` file is removed (a full disk gets its space
/// back) and `path` is as it was.
pub fn write_atomically_with(
    path: &Path,
    fill: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<(), WriteError> {
    write_through_part(path, Sync::Data, fill)
}

/// [`write_atomically_with`] for bytes in memory.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    write_atomically_with(path, |w| w.write_all(bytes))
}

/// [`write_atomically_with`], synced before the rename only with [`Sync::Data`].
pub fn write_through_part(
    path: &Path,
    sync: Sync,
    fill: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<(), WriteError> {
    through_part(path, sync, |file| {
        let mut w = std::io::BufWriter::with_capacity(1 << 16, file);
        fill(&mut w)?;
        w.flush()
    })
}

/// [`write_atomically_with`] for writers that seek back and read what they
/// wrote (the E57 and LAS writers fill in their headers last): `fill` gets
/// the `.part` file itself, open for reading and writing.
pub fn write_file_atomically(
    path: &Path,
    fill: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> Result<(), WriteError> {
    through_part(path, Sync::Data, fill)
}

fn through_part(
    path: &Path,
    sync: Sync,
    fill: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> Result<(), WriteError> {
    let tmp = part_path(path);
    let write = || -> std::io::Result<()> {
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)?;
        fill(&mut file)?;
        if sync == Sync::Data {
            file.sync_data()?;
        }
        drop(file);
        std::fs::rename(&tmp, path)
    };
    write().map_err(|source| {
        let _ = std::fs::remove_file(&tmp);
        WriteError {
            path: path.to_owned(),
            source,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_part() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ply");
        write_atomically(&path, b"old").unwrap();
        let e = write_atomically_with(&path, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::new(
                std::io::ErrorKind::StorageFull,
                "disk full",
            ))
        })
        .unwrap_err();
        assert_eq!(e.source.kind(), std::io::ErrorKind::StorageFull);
        assert_eq!(e.to_string().matches("map.ply").count(), 1, "{e}");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert!(!part_path(&path).exists());
        assert_eq!(part_path(&path), dir.path().join("map.ply.part"));
    }

    #[test]
    fn a_whole_write_replaces_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("report.json");
        write_atomically(&path, b"one").unwrap();
        write_through_part(&path, Sync::Later, |w| w.write_all(b"two")).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
