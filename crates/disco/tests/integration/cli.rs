//! The `disco` binary: bad input fails in one clear line, before any work.

use std::process::Command;

use crate::common::{disco, disco_in};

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
fn bad_shards_fail_in_one_line_naming_the_value() {
    let sweeps: [&[&str]; 4] = [
        &["pipeline"],
        &["continual", "--pipeline", "p"],
        &["multitask", "--pipeline", "p"],
        &[
            "eval",
            "--policy",
            "p",
            "--task",
            "drawer_open",
            "--out",
            "o",
        ],
    ];
    for (command, bad) in sweeps.iter().zip(["0/0", "5/4", "1/0", "a/2"]) {
        let args = [command, &["--shard", bad][..]].concat();
        let (ok, _, err) = disco(&args);
        assert!(!ok, "{args:?}");
        let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
        assert_eq!(errors.len(), 1, "{err}");
        assert!(
            errors[0].contains(&format!("'{bad}'")) && errors[0].contains("expected i/n"),
            "{err}"
        );
    }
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
fn device_flag_takes_cpu_and_names_a_bad_value() {
    // Global: before or after the subcommand; `cpu` is the default and always there.
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("frame.png");
    let frame = frame.to_str().unwrap();
    for args in [
        &["--device", "cpu", "render", "--size", "8", "--out", frame][..],
        &["render", "--size", "8", "--out", frame, "--device", "CPU"][..],
    ] {
        let (ok, _, err) = disco(args);
        assert!(ok, "{args:?}: {err}");
    }
    let (ok, _, err) = disco(&["--device", "gpu:0", "bench", "policy"]);
    assert!(!ok);
    assert!(err.contains("unknown device `gpu:0`"), "{err}");
}

/// A build without the `cuda` feature refuses a GPU in one line saying how to get one, whether
/// asked by flag or by `DISCO_DEVICE`, before any work.
#[cfg(not(feature = "cuda"))]
#[test]
fn cuda_device_without_the_feature_says_how_to_rebuild() {
    let rebuild =
        "built without the `cuda` feature: rebuild with `cargo build --release --features cuda`";
    let (ok, _, err) = disco(&["bench", "policy", "--device", "cuda:1"]);
    assert!(!ok);
    assert!(
        err.starts_with("error: device `cuda:1`: this disco was "),
        "{err}"
    );
    assert!(
        err.contains(rebuild) && err.trim_end().lines().count() == 1,
        "{err}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_disco"))
        .args(["bench", "policy"])
        .env("DISCO_DEVICE", "cuda")
        .output()
        .expect("disco runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && out.stdout.is_empty(), "{err}");
    assert!(
        err.contains("device `cuda:0`") && err.contains(rebuild),
        "{err}"
    );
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
fn play_cameras_render_every_frame_without_changing_the_episodes() {
    use disco_data::{Dataset, ImageSize, ACTION, OBS_ENV_STATE, OBS_STATE};
    const STATIC: &str = "observation.images.static";
    let dir = tempfile::tempdir().unwrap();
    let (cam, plain) = (dir.path().join("cam"), dir.path().join("plain"));
    let (cam, plain) = (cam.to_str().unwrap(), plain.to_str().unwrap());
    let (ok, stdout, err) = disco(&small_play(
        cam,
        &["--seed", "3", "--camera", "static", "--image-size", "32"],
    ));
    assert!(ok, "{err}");
    assert!(
        stdout.contains("camera images: observation.images.static 32×32"),
        "{stdout}"
    );
    let (ok, _, err) = disco(&small_play(plain, &["--seed", "3"]));
    assert!(ok, "{err}");
    let (c, p) = (Dataset::open(cam).unwrap(), Dataset::open(plain).unwrap());

    // The camera does not change the episodes: every other column is the same.
    assert!(p.spec().feature(STATIC).is_none());
    assert_eq!(c.episodes(), p.episodes());
    assert_eq!(c.segments(), p.segments());
    for name in [OBS_STATE, OBS_ENV_STATE, ACTION] {
        let (x, y) = (c.require_f32(name).unwrap(), p.require_f32(name).unwrap());
        assert!(x.values == y.values, "{name} differs with the camera on");
    }
    let f = c.spec().feature(STATIC).unwrap();
    assert_eq!(
        f.image_size(),
        Some(ImageSize {
            height: 32,
            width: 32
        })
    );

    // Every frame decodes; the robot moves, so a later frame differs from the first.
    for ep in c.episodes() {
        let frames = c.images(STATIC, ep.frames()).unwrap();
        assert_eq!(frames.len(), ep.len());
        let first = &frames[0];
        assert_eq!((first.width, first.height), (32, 32));
        let mut colours: Vec<[u8; 3]> = (0..32 * 32).map(|i| first.pixel(i % 32, i / 32)).collect();
        colours.sort();
        colours.dedup();
        assert!(colours.len() > 20, "a rendered scene, not a blank frame");
        let changed = frames.iter().filter(|f| *f != first).count();
        assert!(
            changed > ep.len() / 2,
            "episode {}: {changed} of {} frames differ from the first",
            ep.index,
            ep.len()
        );
        let tcp = c.require_f32(OBS_STATE).unwrap();
        assert_ne!(tcp.row(ep.start)[..3], tcp.row(ep.end - 1)[..3]);
    }
    let st = c.stats().get(STATIC).unwrap();
    assert_eq!(
        (st.shape.as_slice(), st.count),
        (&[3, 1, 1][..], c.num_frames() as u64)
    );

    // The layout check CI runs, when python3 with pyarrow and pandas is here.
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../scripts/check_lerobot_dataset.py"
    );
    let has_python = Command::new("python3")
        .args(["-c", "import pyarrow, pandas"])
        .output()
        .is_ok_and(|o| o.status.success());
    if has_python {
        let out = Command::new("python3")
            .args([script, cam, "--lerobot", "skip"])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            text.contains("ok    images: observation.images.static 32x32"),
            "{text}"
        );
    } else {
        eprintln!("skipped the python dataset check: no python3 with pyarrow and pandas");
    }

    // Bad camera arguments fail before anything is written.
    let bad = dir.path().join("bad");
    let bad = bad.to_str().unwrap();
    for (args, msg) in [
        (&["--camera", "static,static"][..], "lists 'static' twice"),
        (&["--image-size", "64"][..], "--image-size needs --camera"),
        (&["--camera", "wrist"][..], "unknown camera 'wrist'"),
        (&["--camera", "gripper:0"][..], "from 1 to 1024"),
    ] {
        let mut a = vec!["play", "--out", bad];
        a.extend_from_slice(args);
        let (ok, _, err) = disco(&a);
        assert!(!ok && err.contains(msg), "{args:?}: {err}");
    }
    assert!(!dir.path().join("bad").exists());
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

#[test]
fn cells_and_teachers_made_with_relative_paths_are_found_done_from_another_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let tree = tmp.path().join("tree");
    std::fs::create_dir_all(&tree).unwrap();
    let steps = [
        vec![
            "play",
            "--out",
            "runs/play",
            "--episodes",
            "6",
            "--heldout",
            "0.5",
        ],
        vec![
            "train",
            "policy",
            "--data",
            "runs/play",
            "--out",
            "runs/policy",
        ],
        vec![
            "train",
            "dynamics",
            "--data",
            "runs/play",
            "--out",
            "runs/dyn",
        ],
    ];
    for (k, step) in steps.iter().enumerate() {
        let mut args = step.clone();
        args.extend(match k {
            0 => vec!["--goal-examples", "1", "--seed", "0"],
            _ => vec!["--steps", "2", "--batch-size", "8"],
        });
        let (ok, _, err) = disco_in(&tree, &args);
        assert!(ok, "{args:?}: {err}");
    }
    // A guided cell and a teacher, recorded from `tree` with paths relative to it.
    let eval = |p: &str| {
        format!(
            "eval --policy {p}runs/policy --guide {p}runs/dyn --examples {p}runs/play --scale 1.0 \
             --task drawer_open --early-stop none --episodes 2 --horizon 16 --parallel-envs 2 \
             --out {p}runs/eval"
        )
    };
    let collect = |p: &str| {
        format!(
            "collect --policy {p}runs/policy --guide {p}runs/dyn --examples {p}runs/play \
             --scale 1.0 --task drawer_open --episodes 2 --horizon 16 --parallel-envs 2 \
             --select progress --top-k 1 --out {p}runs/teacher"
        )
    };
    let words = |s: &str| s.split_whitespace().map(String::from).collect::<Vec<_>>();
    for args in [words(&eval("")), words(&collect(""))] {
        let (ok, _, err) = disco_in(&tree, &args);
        assert!(ok, "{args:?}: {err}");
    }
    // From the directory above, through other paths to the same files: done already.
    let (ok, out, err) = disco_in(tmp.path(), &words(&eval("tree/")));
    assert!(ok && out.contains("done already"), "{out}{err}");
    let (ok, out, err) = disco_in(tmp.path(), &words(&collect("tree/")));
    assert!(ok && out.contains("collected already"), "{out}{err}");
}
