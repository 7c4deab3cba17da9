//! File writing that never leaves a half-written file behind.
//!
//! The temporary file is `tempfile`'s: created exclusively (`O_EXCL`), with an unpredictable
//! name, in the target's directory. A predictable name opened with `File::create` would
//! follow a symlink planted there and write through it into whatever it points at. The
//! file is created with the mode `File::create` gives (0o666 less the umask), not
//! `tempfile`'s private 0o600: a profile stays as readable as it always was.

use std::fs::File;
use std::io::{self, Write};
use std::path::Path;

use tempfile::NamedTempFile;

/// Write `bytes` to `path` atomically: into a temporary file in the same directory, flushed
/// to disk, then renamed over the target. A crash leaves either the old file or the new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    place(path, bytes, |tmp, path| tmp.persist(path).map(drop))
}

/// Write `bytes` to `path` atomically, failing with `AlreadyExists` if `path` exists: the
/// temporary file is moved into place only where nothing is (never replacing a file).
pub fn write_new(path: &Path, bytes: &[u8]) -> io::Result<()> {
    place(path, bytes, |tmp, path| {
        tmp.persist_noclobber(path).map(drop)
    })
}

/// Write a flushed temporary file beside `path`, move it into place with `commit`, persist
/// the directory entry. The temporary file is removed on every failure (when it drops).
fn place(
    path: &Path,
    bytes: &[u8],
    commit: impl FnOnce(NamedTempFile, &Path) -> Result<(), tempfile::PersistError>,
) -> io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "not a file path"))?;
    let mut prefix = std::ffi::OsString::from(".");
    prefix.push(name);
    prefix.push(".");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let mut tmp = builder.tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    commit(tmp, path).map_err(|e| e.error)?;
    // Persist the new directory entry; not every platform can open a directory.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir =
            std::env::temp_dir().join(format!("wirecal-fsutil-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn entries(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn write_atomic_replaces_and_write_new_refuses_an_existing_file() {
        let dir = scratch("replace");
        let path = dir.join("profile.yaml");
        write_atomic(&path, b"one").unwrap();
        write_atomic(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let err = write_new(&path, b"three").unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::AlreadyExists);
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        write_new(&dir.join("new.yaml"), b"four").unwrap();
        // No temporary file is left behind, after a success or a refusal.
        assert_eq!(entries(&dir), ["new.yaml", "profile.yaml"]);
        // As readable as a file made by `File::create` (the umask decides), not 0o600.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
            let plain = dir.join("plain");
            File::create(&plain).unwrap();
            assert_eq!(mode(&path), mode(&plain));
            assert_eq!(mode(&dir.join("new.yaml")), mode(&plain));
            std::fs::remove_file(&plain).unwrap();
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The old temporary name was `DIR/.NAME.tmp-<pid>`, opened with `File::create`: a
    /// symlink planted there made the write go into the file it points at.
    #[cfg(unix)]
    #[test]
    fn a_symlink_at_the_old_temporary_name_is_not_followed() {
        let dir = scratch("symlink");
        let victim = dir.join("victim");
        std::fs::write(&victim, b"precious").unwrap();
        let path = dir.join("profile.yaml");
        let planted = dir.join(format!(".profile.yaml.tmp-{}", std::process::id()));
        std::os::unix::fs::symlink(&victim, &planted).unwrap();

        write_atomic(&path, b"new profile").unwrap();

        assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
        assert_eq!(std::fs::read(&path).unwrap(), b"new profile");
        assert!(
            std::fs::symlink_metadata(&planted)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
