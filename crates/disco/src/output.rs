//! Checks on output paths, made before any work so a long run never fails at its last step.

use std::path::Path;

use anyhow::{bail, Context, Result};

/// Fails unless a file can be created at `path`: its directory must exist and be writable.
/// Probes with a temporary file that is removed again.
pub fn check_writable_file(path: &Path) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        bail!("cannot write {}: directory {} does not exist", path.display(), dir.display());
    }
    if path.is_dir() {
        bail!("cannot write {}: it is a directory", path.display());
    }
    let probe = dir.join(format!(".disco-write-probe-{}", std::process::id()));
    std::fs::write(&probe, b"").with_context(|| format!("cannot write {}: directory {} is not writable", path.display(), dir.display()))?;
    std::fs::remove_file(&probe).ok();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_directory_is_reported_with_the_path() {
        let err = check_writable_file(Path::new("/nonexistent-dir-for-disco/frame.png")).unwrap_err();
        assert!(err.to_string().contains("/nonexistent-dir-for-disco"), "{err}");
        let tmp = tempfile::tempdir().unwrap();
        check_writable_file(&tmp.path().join("ok.png")).unwrap();
        assert!(check_writable_file(tmp.path()).is_err(), "a directory is not a file");
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0, "probe removed");
    }
}
