//! Free space on the file system that holds a directory.

use std::path::Path;

/// Free space of the file system holding `dir` that an unprivileged
/// process may use, in bytes.
pub fn free_bytes(dir: &Path) -> std::io::Result<u64> {
    let s = nix::sys::statvfs::statvfs(dir).map_err(std::io::Error::from)?;
    Ok((s.blocks_available() as u64).saturating_mul(s.fragment_size() as u64))
}

/// [`free_bytes`] in MB (10⁶ bytes).
pub fn free_mb(dir: &Path) -> std::io::Result<u64> {
    Ok(free_bytes(dir)? / 1_000_000)
}
