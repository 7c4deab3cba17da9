//! File writing that never leaves a half-written file behind.
//!
//! The temporary file is `tempfile`'s: created exclusively (`O_EXCL`), with an unpredictable
//! name, in the target's directory. A predictable name opened with `File::create` would
//! follow a symlink planted there and write through it into whatever it points at. The
//! file is created with the mode `File::create` gives (0o666 less the umask), not
//! `tempfile`'s private 0o600: a profile stays as readable as it always was.

use std::fs::{File, Metadata};
use std::io::{self, Read, Write};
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

/// What a file is, in words, when it is not a regular file (`None` for a regular file).
fn not_regular(meta: &Metadata) -> Option<&'static str> {
    let t = meta.file_type();
    if t.is_file() {
        return None;
    }
    if t.is_symlink() {
        return Some("a symbolic link");
    }
    if t.is_dir() {
        return Some("a directory");
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_char_device() {
            return Some("a character device");
        }
        if t.is_block_device() {
            return Some("a block device");
        }
        if t.is_fifo() {
            return Some("a FIFO (named pipe)");
        }
        if t.is_socket() {
            return Some("a socket");
        }
    }
    Some("not a regular file")
}

/// Whether two metadata are of one file (device and inode; on other platforms, never).
fn same_file(a: &Metadata, b: &Metadata) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        a.dev() == b.dev() && a.ino() == b.ino()
    }
    #[cfg(not(unix))]
    {
        let _ = (a, b);
        false
    }
}

/// Why an output path may not be written.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OutputError {
    /// The path is something other than a regular file (a device, a FIFO, a link, …).
    #[error(
        "{path}: {what}, not a regular file: refused (an output is a regular file or does not exist)"
    )]
    NotRegular { path: String, what: &'static str },
    /// The output is one of the command's inputs (same device and inode).
    #[error("{path}: the same file as {input}: refused (the output would replace its own input)")]
    SameAsInput { path: String, input: String },
    /// The output exists and replacing it was not asked for.
    #[error("{path} exists: refused (give --force to replace it)")]
    Exists { path: String },
    /// A directory to write into is something else.
    #[error("{path}: {what}, not a directory: refused")]
    NotDirectory { path: String, what: &'static str },
    #[error("{path}: {message}")]
    Io { path: String, message: String },
}

/// Check an output path before anything is written to it: it must be a regular file or not
/// exist (never a device node, a FIFO, a directory or a symbolic link: the write would go
/// through the link, or replace `/dev/null`), must not be the same file as any of `inputs`
/// (each with the name to say, e.g. `--samples x.csv`; compared by device and inode, so
/// hard links and other spellings are caught), and must not exist unless `replace`.
pub fn check_output(
    path: &Path,
    inputs: &[(&str, &Path)],
    replace: bool,
) -> Result<(), OutputError> {
    let shown = path.display().to_string();
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => {
            return Err(OutputError::Io {
                path: shown,
                message: e.to_string(),
            });
        }
    };
    if let Some(what) = not_regular(&meta) {
        return Err(OutputError::NotRegular { path: shown, what });
    }
    for (name, input) in inputs {
        if std::fs::metadata(input).is_ok_and(|m| same_file(&m, &meta)) {
            return Err(OutputError::SameAsInput {
                path: shown,
                input: (*name).to_owned(),
            });
        }
    }
    if !replace {
        return Err(OutputError::Exists { path: shown });
    }
    Ok(())
}

/// Check a directory that files are written into: it is a directory (a link to one is
/// fine: the files go into it, not through a link) or does not exist.
pub fn check_output_dir(path: &Path) -> Result<(), OutputError> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(m) => Err(OutputError::NotDirectory {
            path: path.display().to_string(),
            what: not_regular(&m).unwrap_or("a regular file"),
        }),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(OutputError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        }),
    }
}

/// Read a file that must be a regular file of at most `limit` bytes: a device (`/dev/zero`
/// never ends), a FIFO (blocks until a writer comes) or a huge file is refused, saying what
/// it is. The file is opened without blocking and checked on the open descriptor, so that
/// what is read is what was checked.
pub fn read_regular(path: &Path, limit: u64) -> io::Result<Vec<u8>> {
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NONBLOCK);
    }
    let file = options.open(path)?;
    let meta = file.metadata()?;
    if let Some(what) = not_regular(&meta) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("{what}, not a regular file: not read"),
        ));
    }
    if meta.len() > limit {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "{} bytes, more than the limit of {} MiB: not read",
                meta.len(),
                limit >> 20
            ),
        ));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    // A file that grows while it is read stops at the limit all the same.
    file.take(limit + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("more than the limit of {} MiB: not read", limit >> 20),
        ));
    }
    Ok(bytes)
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

    /// A FIFO at `path` (mkfifo(3)).
    #[cfg(unix)]
    pub(crate) fn mkfifo(path: &Path) {
        use std::os::unix::ffi::OsStrExt;
        let c = std::ffi::CString::new(path.as_os_str().as_bytes()).unwrap();
        // SAFETY: a valid NUL-terminated path; mkfifo touches nothing else.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    }

    #[cfg(unix)]
    #[test]
    fn an_output_must_be_a_regular_file_or_not_exist() {
        let dir = scratch("output");
        let fifo = dir.join("fifo");
        mkfifo(&fifo);
        let target = dir.join("target.yaml");
        std::fs::write(&target, b"old").unwrap();
        let link = dir.join("link.yaml");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let what = |p: &Path| match check_output(p, &[], true) {
            Err(OutputError::NotRegular { what, .. }) => what,
            other => panic!("{}: {other:?}", p.display()),
        };
        assert_eq!(what(Path::new("/dev/null")), "a character device");
        assert_eq!(what(Path::new("/dev/stdout")), "a symbolic link");
        assert_eq!(what(&fifo), "a FIFO (named pipe)");
        assert_eq!(what(&link), "a symbolic link");
        assert_eq!(what(&dir), "a directory");
        // The message says what the path is.
        let e = check_output(Path::new("/dev/null"), &[], true).unwrap_err();
        assert!(
            e.to_string().starts_with("/dev/null: a character device"),
            "{e}"
        );
        // Not there, or a regular file when replacing is asked for: fine.
        check_output(&dir.join("new.yaml"), &[], false).unwrap();
        check_output(&target, &[], true).unwrap();
        // An existing file without replacing.
        assert_eq!(
            check_output(&target, &[], false),
            Err(OutputError::Exists {
                path: target.display().to_string()
            })
        );
        // The same file as an input, by inode: a hard link, or a path spelled otherwise.
        let hard = dir.join("hard.csv");
        std::fs::hard_link(&target, &hard).unwrap();
        let other_spelling = dir.join(".").join("target.yaml");
        for input in [&hard, &other_spelling] {
            let e = check_output(&target, &[("--samples x", input.as_path())], true).unwrap_err();
            assert_eq!(
                e,
                OutputError::SameAsInput {
                    path: target.display().to_string(),
                    input: "--samples x".into()
                }
            );
        }
        // A different file is no objection.
        let other = dir.join("other.csv");
        std::fs::write(&other, b"x").unwrap();
        check_output(&target, &[("--samples", other.as_path())], true).unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"old");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[cfg(unix)]
    #[test]
    fn read_regular_refuses_devices_fifos_and_big_files_without_blocking() {
        let dir = scratch("read");
        let fifo = dir.join("fifo");
        mkfifo(&fifo);
        for p in [Path::new("/dev/zero"), fifo.as_path()] {
            let e = read_regular(p, 1 << 20).unwrap_err();
            assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
            assert!(e.to_string().contains("not a regular file"), "{e}");
        }
        let big = dir.join("big");
        std::fs::write(&big, vec![b'x'; 2048]).unwrap();
        let e = read_regular(&big, 1024).unwrap_err();
        assert!(e.to_string().contains("more than the limit"), "{e}");
        assert_eq!(read_regular(&big, 2048).unwrap().len(), 2048);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
