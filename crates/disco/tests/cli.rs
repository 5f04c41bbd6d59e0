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

/// `disco play` of 2 episodes into `out` (half held out, 1 goal example each), then `extra`.
fn small_play<'a>(out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "play",
        "--out",
        out,
        "--episodes",
        "2",
        "--heldout",
        "0.5",
        "--goal-examples",
        "1",
    ];
    args.extend_from_slice(extra);
    args
}

#[test]
fn play_writes_a_dataset_and_refuses_to_overwrite_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("play");
    let out = out.to_str().unwrap();
    let (ok, stdout, err) = disco(&small_play(out, &[]));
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
    let (ok, _, err) = disco(&small_play(out, &["--overwrite"]));
    assert!(ok, "{err}");
}

#[test]
fn play_mix_is_configurable_and_checked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("direct");
    let out = out.to_str().unwrap();
    // Only completed skills, no free motion: nearly every one of the 2 × 7 attempts ends in a
    // labelled segment (the rest: a failed skill, each episode's trailing retreat).
    let (ok, _, err) = disco(&small_play(
        out,
        &[
            "--free-motion-prob",
            "0",
            "--partial-fraction",
            "0",
            "--abandon-fraction",
            "0",
        ],
    ));
    assert!(ok, "{err}");
    let ds = disco_data::Dataset::open(out).unwrap();
    let labels = ds.segment_labels();
    let done = ds
        .segments()
        .iter()
        .filter(|s| labels[s.label] != "other")
        .count();
    assert!(done >= 10, "{done} of 14 attempts labelled");

    // Every attempt abandoned: nothing is ever finished.
    let idle = dir.path().join("idle");
    let (ok, _, err) = disco(&small_play(
        idle.to_str().unwrap(),
        &["--abandon-fraction", "1", "--partial-fraction", "0"],
    ));
    assert!(ok, "{err}");
    let ds = disco_data::Dataset::open(&idle).unwrap();
    let labels = ds.segment_labels();
    assert!(ds.segments().iter().all(|s| labels[s.label] == "other"));

    let bad = dir.path().join("bad");
    let bad = bad.to_str().unwrap();
    let (ok, _, err) = disco(&["play", "--out", bad, "--free-motion-prob", "1.5"]);
    assert!(!ok && err.contains("free-motion probability 1.5"), "{err}");
    let (ok, _, err) = disco(&[
        "play",
        "--out",
        bad,
        "--partial-fraction",
        "0.6",
        "--abandon-fraction",
        "0.5",
    ]);
    assert!(!ok && err.contains("add up to more"), "{err}");
    let (ok, _, err) = disco(&["play", "--out", bad, "--goal-examples", "0"]);
    assert!(
        !ok && err.contains("--goal-examples must be at least 1"),
        "{err}"
    );
    let (ok, _, err) = disco(&["play", "--out", bad, "--heldout", "1"]);
    assert!(
        !ok && err.contains("--heldout 1 must be in (0, 1)"),
        "{err}"
    );
    assert!(
        !dir.path().join("bad").exists(),
        "nothing written for a bad mix"
    );
}
