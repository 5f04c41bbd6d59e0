//! Embeds the source revision the binary is built from (`git describe --always --dirty`), so
//! result files name the code that produced them, not whatever the checkout holds when the
//! binary runs.

use std::path::Path;
use std::process::Command;

fn main() {
    let manifest = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
    let git = |args: &[&str]| -> Option<String> {
        let out = Command::new("git")
            .arg("-C")
            .arg(&manifest)
            .args(args)
            .output()
            .ok()?;
        let text = String::from_utf8(out.stdout).ok()?.trim().to_string();
        (out.status.success() && !text.is_empty()).then_some(text)
    };
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        // A commit moves HEAD or a branch ref; an edit under src/ is watched below (the
        // index is not: `git status` rewrites it, and every rewrite would rebuild the crate).
        for watched in ["HEAD", "refs/heads"] {
            let path = Path::new(&dir).join(watched);
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
    println!("cargo:rerun-if-changed=src");
    let revision = git(&["describe", "--always", "--dirty", "--abbrev=40"]).unwrap_or_default();
    println!("cargo:rustc-env=DISCO_GIT_REVISION={revision}");
}
