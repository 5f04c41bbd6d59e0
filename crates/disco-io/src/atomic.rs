//! Atomic file writes: a reader (or a crash) never sees a half-written file under its final
//! name.
//!
//! The content goes to a temporary file with a unique name in the target's own directory
//! (`.<name>.<random>.tmp`, so the final rename never crosses file systems), is synced to
//! disk, and is then renamed onto the target, replacing what was there. A write that fails,
//! or a process that panics part-way, removes its temporary file; only a killed process
//! leaves one behind, under a hidden name. The file is created with the permissions
//! `std::fs::write` would give it (`0o666` less the umask), not the temporary-file default
//! (`0o600`), and errors name the target with the OS's own message.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use tempfile::NamedTempFile;

use crate::IoError;

/// Writes `bytes` to `path` atomically (see the module docs). The directory must exist.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<(), IoError> {
    let path = path.as_ref();
    let mut file = AtomicFile::create(path)?;
    file.write_all(bytes).map_err(|e| IoError::new(path, e))?;
    file.commit()
}

/// A file being written atomically: write it (through [`Write`], or by path at
/// [`AtomicFile::temp_path`]), then [`AtomicFile::commit`] it onto its target. Dropped without
/// a commit, it removes its temporary file and leaves the target as it was.
#[derive(Debug)]
pub struct AtomicFile {
    tmp: NamedTempFile<File>,
    path: PathBuf,
}

impl AtomicFile {
    /// Starts a write of `path`: creates its temporary file beside it.
    pub fn create(path: impl AsRef<Path>) -> Result<Self, IoError> {
        let path = path.as_ref().to_path_buf();
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let name = path.file_name().ok_or_else(|| {
            IoError::new(
                &path,
                std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name"),
            )
        })?;
        let mut prefix = std::ffi::OsString::from(".");
        prefix.push(name);
        prefix.push(".");
        // Opened by hand (`make_in`, not `tempfile_in`): with the mode `std::fs::write` uses,
        // and its errors left as the OS gave them (tempfile's own add its temporary's path).
        let tmp = tempfile::Builder::new()
            .prefix(&prefix)
            .suffix(".tmp")
            .make_in(dir, |p| {
                let mut options = OpenOptions::new();
                options.write(true).create_new(true);
                #[cfg(unix)]
                {
                    use std::os::unix::fs::OpenOptionsExt;
                    options.mode(0o666);
                }
                options.open(p)
            })
            .map_err(|e| IoError::new(&path, e))?;
        Ok(AtomicFile { tmp, path })
    }

    /// The target.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary file, for writers that take a path. They may replace the file there
    /// (truncate it, or rename another onto it): [`AtomicFile::commit`] syncs and renames
    /// whatever is at this path then.
    pub fn temp_path(&self) -> &Path {
        self.tmp.path()
    }

    /// Syncs the temporary file to disk and renames it onto the target.
    pub fn commit(self) -> Result<(), IoError> {
        let AtomicFile { tmp, path } = self;
        // Opened again by path: a writer given `temp_path` may have put another file there.
        File::open(tmp.path())
            .and_then(|f| f.sync_all())
            .map_err(|e| IoError::new(&path, e))?;
        // What `persist` does, with the OS's error as it is; dropped on failure, `tmp` removes
        // the temporary file.
        std::fs::rename(tmp.path(), &path).map_err(|e| IoError::new(&path, e))?;
        // Renamed away: nothing is left to remove.
        let _ = tmp.into_temp_path().keep();
        Ok(())
    }
}

/// Writes go to the temporary file (its errors as the OS gives them).
impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.tmp.as_file_mut().write(buf)
    }

    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        self.tmp.as_file_mut().write_all(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.tmp.as_file_mut().flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn success_leaves_only_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.json");
        write_atomic(&path, b"first").unwrap();
        write_atomic(&path, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second, longer");
        assert_eq!(entries(dir.path()), ["out.json"]);
    }

    #[cfg(unix)]
    #[test]
    fn permissions_are_those_of_a_plain_write() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let (atomic, plain) = (dir.path().join("a"), dir.path().join("b"));
        write_atomic(&atomic, b"x").unwrap();
        std::fs::write(&plain, b"x").unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode();
        assert_eq!(mode(&atomic), mode(&plain));
    }

    #[test]
    fn unwritable_directory_is_an_error_naming_the_path() {
        let dir = tempfile::tempdir().unwrap();
        // A "directory" that is a file cannot be written into, even by root.
        let file = dir.path().join("plain-file");
        std::fs::write(&file, b"").unwrap();
        for path in [file.join("out.png"), dir.path().join("missing/out.png")] {
            let err = write_atomic(&path, b"x").unwrap_err();
            assert_eq!(err.path, path);
            let msg = err.to_string();
            assert!(msg.starts_with(&*path.to_string_lossy()), "{msg}");
            assert!(
                !msg.contains("at path"),
                "the temporary is not named: {msg}"
            );
        }
        assert_eq!(entries(dir.path()), ["plain-file"]);
    }

    #[test]
    fn uncommitted_file_is_removed_and_the_target_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        std::fs::write(&path, b"old").unwrap();
        let mut f = AtomicFile::create(&path).unwrap();
        f.write_all(b"new").unwrap();
        assert_eq!(
            entries(dir.path()).len(),
            2,
            "the temporary file while writing"
        );
        drop(f);
        assert_eq!(entries(dir.path()), ["out.bin"]);
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
    }

    #[test]
    fn a_writer_by_path_may_replace_the_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.safetensors");
        let f = AtomicFile::create(&path).unwrap();
        let other = dir.path().join("other");
        std::fs::write(&other, b"by path").unwrap();
        std::fs::rename(&other, f.temp_path()).unwrap();
        f.commit().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"by path");
        assert_eq!(entries(dir.path()), ["weights.safetensors"]);
    }

    #[test]
    fn an_empty_path_is_an_error() {
        let err = AtomicFile::create("").unwrap_err();
        assert!(err.to_string().contains("not a file name"), "{err}");
    }
}
