//! File writing that never leaves a half-written file behind.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// Write `bytes` to `path` atomically: into a temporary file in the same directory, flushed
/// to disk, then renamed over the target. A crash leaves either the old file or the new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    place(path, bytes, |tmp, path| fs::rename(tmp, path))
}

/// Write `bytes` to `path` atomically, failing with `AlreadyExists` if `path` exists: the
/// temporary file is hard-linked into place (a link never replaces an existing file).
pub fn write_new(path: &Path, bytes: &[u8]) -> io::Result<()> {
    place(path, bytes, |tmp, path| fs::hard_link(tmp, path))
}

/// Write a flushed temporary file beside `path`, move it into place with `commit`, persist
/// the directory entry, and never leave the temporary file behind.
fn place(
    path: &Path,
    bytes: &[u8],
    commit: impl FnOnce(&Path, &Path) -> io::Result<()>,
) -> io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "not a file path"))?;
    let tmp: PathBuf = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        commit(&tmp, path)?;
        // Persist the new directory entry; not every platform can open a directory.
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    // After a rename the temporary name is gone already; after a link it must go.
    let _ = fs::remove_file(&tmp);
    result
}
