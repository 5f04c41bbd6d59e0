//! Writing outputs safely: checks on output paths made before any work (so a long run never
//! fails at its last step), atomic writes (a crash never leaves a half-written file under the
//! final name), and the provenance recorded beside results.

use std::path::{Component, Path, PathBuf};

use anyhow::{bail, Context, Result};

/// `path` with symlinks, `.`/`..` and the working directory resolved (itself when it does not
/// exist), so that records naming the same file through different paths compare equal: a run
/// directory that reuses another's stages through symlinks finds their results done.
pub fn resolved_path(path: &Path) -> PathBuf {
    std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf())
}

/// Where a path that a record in `record_dir` names is, seen from this working directory.
///
/// Records name their inputs as the recording command was given them, often relative to the
/// directory it ran in. That path is taken as it is when it names a file from here (or is
/// absolute); else, when relative, under the nearest ancestor of `record_dir` where it names
/// one — the directory the command ran in, when its outputs were below it — so a run resumed
/// from another working directory, or a tree copied elsewhere whole, still finds what its
/// records name; else as recorded.
pub fn recorded_path(path: &Path, record_dir: &Path) -> PathBuf {
    if path.is_absolute() || path.exists() {
        return path.to_path_buf();
    }
    record_dir
        .ancestors()
        .map(|a| a.join(path))
        .find(|p| p.exists())
        .unwrap_or_else(|| path.to_path_buf())
}

/// Whether `recorded`, a path that a record in `record_dir` names, names `path`: as files
/// where the recorded one is found ([`recorded_path`]); else (its file gone, as a lost stage
/// run's checkpoint) by where it would lie under one of `record_dir`'s ancestors, the
/// directory the recording command ran in, so that a record made from another working
/// directory still answers the path it was made for.
pub fn names_path(recorded: &Path, record_dir: &Path, path: &Path) -> bool {
    let found = recorded_path(recorded, record_dir);
    if found.exists() {
        return resolved_path(&found) == resolved_path(path);
    }
    // An absolute `recorded` joins to itself under every ancestor.
    let path = lexical_absolute(path);
    lexical_absolute(record_dir)
        .ancestors()
        .any(|a| lexical_absolute(&a.join(recorded)) == path)
}

/// `path` made absolute against the working directory with `.` and `..` folded away, without
/// touching the file system beyond the working directory (the file need not exist).
fn lexical_absolute(path: &Path) -> PathBuf {
    let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let mut folded = PathBuf::new();
    for part in absolute.components() {
        match part {
            Component::CurDir => {}
            Component::ParentDir => {
                folded.pop();
            }
            other => folded.push(other),
        }
    }
    folded
}

/// Fails unless a file can be created at `path`: its directory must exist and be writable.
/// Probes with a temporary file that is removed again.
pub fn check_writable_file(path: &Path) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        bail!(
            "cannot write {}: directory {} does not exist",
            path.display(),
            dir.display()
        );
    }
    if path.is_dir() {
        bail!("cannot write {}: it is a directory", path.display());
    }
    check_writable_dir(dir).with_context(|| format!("cannot write {}", path.display()))
}

/// Fails unless files can be created in the existing directory `dir` (a probe file is
/// written and removed).
pub fn check_writable_dir(dir: &Path) -> Result<()> {
    let probe = dir.join(format!(".disco-write-probe-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .with_context(|| format!("directory {} is not writable", dir.display()))?;
    std::fs::remove_file(&probe).ok();
    Ok(())
}

/// Writes `path` atomically ([`disco_io::AtomicFile`]): `write` fills the temporary file
/// beside it, at the path it is given (it may truncate or replace that file), which is then
/// synced to disk and renamed into place. On error the temporary file is removed.
pub fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let file = disco_io::AtomicFile::create(path)?;
    write(file.temp_path()).with_context(|| format!("writing {}", path.display()))?;
    Ok(file.commit()?)
}

/// [`disco_io::write_atomic`] of a byte string.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(disco_io::write_atomic(path, bytes)?)
}

/// `git describe --always --dirty` of the tree this binary was built from (embedded by
/// `build.rs`; None when it was built outside a git checkout).
pub fn git_revision() -> Option<String> {
    let rev = env!("DISCO_GIT_REVISION");
    (!rev.is_empty()).then(|| rev.to_string())
}

/// The machine a figure was measured on: CPU model, logical CPUs, worker threads.
pub fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .and_then(|l| l.split_once(':'))
        .map_or("unknown CPU", |(_, m)| m.trim());
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!(
        "{model}, {cpus} logical CPUs, {} rayon threads",
        rayon::current_num_threads()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_directory_is_reported_with_the_path() {
        let err =
            check_writable_file(Path::new("/nonexistent-dir-for-disco/frame.png")).unwrap_err();
        assert!(
            err.to_string().contains("/nonexistent-dir-for-disco"),
            "{err}"
        );
        let tmp = tempfile::tempdir().unwrap();
        check_writable_file(&tmp.path().join("ok.png")).unwrap();
        assert!(
            check_writable_file(tmp.path()).is_err(),
            "a directory is not a file"
        );
        assert_eq!(
            std::fs::read_dir(tmp.path()).unwrap().count(),
            0,
            "probe removed"
        );
    }

    #[test]
    fn a_recorded_relative_path_is_found_under_the_records_ancestors() {
        let tmp = tempfile::tempdir().unwrap();
        let tree = tmp.path().join("tree");
        let base = tree.join("runs/base/checkpoints/step-00000002.json");
        let record_dir = tree.join("runs/teacher/drawer_open/seed0");
        std::fs::create_dir_all(base.parent().unwrap()).unwrap();
        std::fs::create_dir_all(&record_dir).unwrap();
        std::fs::write(&base, b"{}").unwrap();
        // Recorded from `tree` as its working directory: found from anywhere else.
        let recorded = Path::new("runs/base/checkpoints/step-00000002.json");
        assert_eq!(recorded_path(recorded, &record_dir), base);
        // What names no file anywhere above the record, and absolute paths, stay as they are.
        let gone = Path::new("runs/gone/checkpoints/step-00000002.json");
        assert_eq!(recorded_path(gone, &record_dir), gone);
        assert_eq!(recorded_path(&base, tmp.path()), base);
    }

    #[test]
    fn a_recorded_path_whose_file_is_gone_names_the_path_it_was_recorded_for() {
        let tmp = tempfile::tempdir().unwrap();
        let tree = tmp.path().join("tree");
        let record_dir = tree.join("out/eval/a+b/unguided");
        std::fs::create_dir_all(&record_dir).unwrap();
        // Recorded from `tree`; the checkpoint is gone. Asked for from elsewhere, by an
        // absolute path or one with `.` and `..` in it, it still names the same place.
        let recorded = Path::new("out/runs/a+b/checkpoints/step-00000002.json");
        let planned = tree.join("out/runs/a+b/checkpoints/step-00000002.json");
        assert!(names_path(recorded, &record_dir, &planned));
        let winding = tree.join("out/eval/../runs/./a+b/checkpoints/step-00000002.json");
        assert!(names_path(recorded, &record_dir, &winding));
        assert!(names_path(&planned, tmp.path(), &winding));
        // Another run's checkpoint, or the same name in another tree, is not it.
        let other = tree.join("out/runs/b+a/checkpoints/step-00000002.json");
        assert!(!names_path(recorded, &record_dir, &other));
        let elsewhere = tmp
            .path()
            .join("copy/out/runs/a+b/checkpoints/step-00000002.json");
        assert!(!names_path(recorded, &record_dir, &elsewhere));
        // Where the recorded file exists, files are compared, not names.
        std::fs::create_dir_all(planned.parent().unwrap()).unwrap();
        std::fs::write(&planned, b"{}").unwrap();
        std::fs::create_dir_all(elsewhere.parent().unwrap()).unwrap();
        std::fs::write(&elsewhere, b"{}").unwrap();
        assert!(names_path(recorded, &record_dir, &winding));
        assert!(!names_path(recorded, &record_dir, &elsewhere));
    }
}
