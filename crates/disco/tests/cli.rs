//! The `disco` binary: bad input fails in one clear line, before any work.

use std::process::Command;

fn disco(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_disco"))
        .args(args)
        .output()
        .expect("disco runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn unwritable_outputs_fail_before_any_work() {
    // A regular file where a directory should be: no dataset can be created under it.
    let file = tempfile::NamedTempFile::new().unwrap();
    let bad = file.path().join("play");
    let bad = bad.to_str().unwrap();
    let t0 = std::time::Instant::now();
    let (ok, _, err) = disco(&["play", "--out", bad, "--episodes", "400"]);
    assert!(!ok);
    assert!(
        err.starts_with("error: ") && err.trim_end().lines().count() == 1,
        "{err}"
    );
    assert!(err.contains(file.path().to_str().unwrap()), "{err}");
    assert!(
        t0.elapsed().as_secs_f64() < 5.0,
        "failed only after simulating"
    );

    let (ok, _, err) = disco(&["render", "--out", "/nonexistent-disco-dir/frame.png"]);
    assert!(!ok);
    assert!(
        err.contains("/nonexistent-disco-dir") && err.trim_end().lines().count() == 1,
        "{err}"
    );
}

#[test]
fn unknown_task_lists_the_valid_ones() {
    let (ok, _, err) = disco(&["render", "--task", "open_fridge", "--out", "/tmp/never.png"]);
    assert!(!ok);
    assert!(err.contains("unknown task `open_fridge`"), "{err}");
    for name in [
        "button_on",
        "drawer_close",
        "door_left",
        "pink_lift",
        "blue_push_right",
    ] {
        assert!(err.contains(name), "{name} missing from: {err}");
    }
}

#[test]
fn play_writes_a_dataset_and_refuses_to_overwrite_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("play");
    let out = out.to_str().unwrap();
    let (ok, stdout, err) = disco(&[
        "play",
        "--out",
        out,
        "--episodes",
        "2",
        "--heldout",
        "0.5",
        "--goal-examples",
        "1",
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("2 episodes"), "{stdout}");
    let ds = disco_data::Dataset::open(out).unwrap();
    assert_eq!(ds.num_episodes(), 2);
    assert!(ds.segments().len() >= 2);
    let (ok, _, err) = disco(&["play", "--out", out, "--episodes", "2"]);
    assert!(
        !ok && err.contains(out),
        "a second run must not clobber the dataset: {err}"
    );
    let (ok, _, err) = disco(&[
        "play",
        "--out",
        out,
        "--episodes",
        "2",
        "--heldout",
        "0.5",
        "--goal-examples",
        "1",
        "--overwrite",
    ]);
    assert!(ok, "{err}");
}
