//! Durable replacement: an output that a rename has put in place survives a power cut.
//!
//! A rename is atomic against a kill, but the kernel may write it to disk before the data it
//! names: after a power cut the name can point at a zero-length or torn file. So every output
//! goes in place as: the temporary file (or every file and directory of a temporary tree)
//! synced, renamed over the output, then the directory that holds it synced, which makes the
//! rename itself durable. Appended logs call [`sync_file`] at the points a resume relies on.
//!
//! `PDT_NO_FSYNC=1` skips the syncs, for scratch runs on slow disks: a kill is still
//! survived, a power cut may not be.

use std::fs::File;
use std::path::Path;
use std::sync::LazyLock;

use crate::error::{DataError, Result};

/// Whether syncs are made (`PDT_NO_FSYNC` unset or not `1`), read once per process.
pub fn fsync_enabled() -> bool {
    static ON: LazyLock<bool> =
        LazyLock::new(|| std::env::var_os("PDT_NO_FSYNC").is_none_or(|v| v != "1"));
    *ON
}

/// Puts the file's bytes and size on disk.
pub fn sync_file(path: &Path) -> Result<()> {
    if !fsync_enabled() {
        return Ok(());
    }
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| DataError::io(path, e))
}

/// Puts a directory's entries (the names renamed into or out of it) on disk.
pub fn sync_dir(dir: &Path) -> Result<()> {
    // Opening a directory for reading gives a descriptor fsync takes (Linux, macOS).
    sync_file(dir)
}

/// Syncs a file, or a directory with everything in it (children before their directory).
pub fn sync_tree(path: &Path) -> Result<()> {
    if !fsync_enabled() {
        return Ok(());
    }
    if path.is_dir() {
        let entries = std::fs::read_dir(path).map_err(|e| DataError::io(path, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| DataError::io(path, e))?;
            sync_tree(&entry.path())?;
        }
    }
    sync_file(path)
}

/// The directory holding `path` (`.` for a bare name).
pub fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// The one durable replace: syncs `tmp` (a file or a whole tree), renames it over `target`
/// (replacing a file; a directory target must not exist), then syncs `target`'s directory.
pub fn place(tmp: &Path, target: &Path) -> Result<()> {
    sync_tree(tmp)?;
    std::fs::rename(tmp, target).map_err(|e| DataError::io(target, e))?;
    sync_dir(parent_of(target))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn place_moves_a_file_and_a_tree_over_their_targets() {
        let d = tempfile::tempdir().unwrap();
        let (tmp, out) = (d.path().join(".out.tmp"), d.path().join("out"));
        std::fs::write(&tmp, b"new").unwrap();
        std::fs::write(&out, b"old").unwrap();
        place(&tmp, &out).unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"new");
        assert!(!tmp.exists());
        let (tree, dest) = (d.path().join(".tree.tmp"), d.path().join("tree"));
        std::fs::create_dir_all(tree.join("data")).unwrap();
        std::fs::write(tree.join("data/shard-0.mcap"), b"x").unwrap();
        place(&tree, &dest).unwrap();
        assert_eq!(std::fs::read(dest.join("data/shard-0.mcap")).unwrap(), b"x");
        // A missing source is an error naming the target, not a panic.
        let err = place(&d.path().join("gone"), &out).unwrap_err();
        assert!(err.to_string().contains("gone"), "{err}");
    }
}
