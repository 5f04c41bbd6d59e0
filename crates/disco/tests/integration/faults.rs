//! The fault suite: bad input and interruptions as a new user meets them, through the `disco`
//! binary. Each bad input fails in one line that names the file, flag or `[section] key`,
//! before any work, and leaves nothing half written; interrupted work resumes; finished work
//! is recognised by its content, not by where it was written. The first tests hold the faults
//! a bad-input campaign found (issue 27), the rest the cases that already behaved, so they
//! stay that way.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use crate::common::{disco, disco_in};

/// A play dataset, a policy and a dynamics model trained on it, made once for the whole suite
/// ([`scratch`]). Tests only read them; what a test changes, it copies first.
struct Fixture {
    play: PathBuf,
    policy: PathBuf,
    dynamics: PathBuf,
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let root = scratch("fixture");
        let f = Fixture {
            play: root.join("play"),
            policy: root.join("policy"),
            dynamics: root.join("dynamics"),
        };
        run_ok(&[
            "play",
            "--out",
            s(&f.play),
            "--episodes",
            "6",
            "--heldout",
            "0.5",
            "--goal-examples",
            "1",
            "--seed",
            "0",
        ]);
        train_policy(&f.play, &f.policy, "0");
        run_ok(&[
            "train",
            "dynamics",
            "--data",
            s(&f.play),
            "--out",
            s(&f.dynamics),
            "--steps",
            "2",
            "--batch-size",
            "8",
        ]);
        f
    })
}

/// A fresh directory of this test process's scratch space, emptied: under cargo's per-target
/// scratch directory (`CARGO_TARGET_TMPDIR`), one folder per process so that two test runs at
/// once never share a fixture. Folders of processes that are gone are removed.
fn scratch(name: &str) -> PathBuf {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    let root = ROOT.get_or_init(|| {
        let tmp = Path::new(env!("CARGO_TARGET_TMPDIR"));
        for entry in std::fs::read_dir(tmp).into_iter().flatten().flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let pid = name
                .strip_prefix("faults-")
                .and_then(|p| p.parse::<u32>().ok());
            if pid.is_some_and(|pid| !Path::new(&format!("/proc/{pid}")).exists()) {
                std::fs::remove_dir_all(entry.path()).ok();
            }
        }
        tmp.join(format!("faults-{}", std::process::id()))
    });
    let dir = root.join(name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).unwrap();
    }
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> &str {
    p.to_str().expect("scratch paths are UTF-8")
}

fn run_ok(args: &[&str]) -> String {
    let (ok, out, err) = disco(args);
    assert!(ok, "{args:?} failed: {err}");
    out
}

/// Runs `args`, which must fail with one `error: ` line containing every one of `needles`
/// (followed at most by clap's pointer to `--help`).
fn fails_with(args: &[&str], needles: &[&str]) {
    let (ok, _, err) = disco(args);
    assert!(!ok, "{args:?} succeeded");
    let mut lines = err.lines().filter(|l| !l.trim().is_empty());
    let first = lines.next().unwrap_or_default();
    let rest: Vec<&str> = lines.collect();
    assert!(
        first.starts_with("error: ") && rest.iter().all(|l| l.starts_with("For more information")),
        "{args:?}: not one error line:\n{err}"
    );
    for n in needles {
        assert!(first.contains(n), "{args:?}: {n:?} not in {err}");
    }
}

/// `disco train policy` of two updates on `play` into `out`.
fn train_args<'a>(play: &'a Path, out: &'a Path) -> [&'a str; 8] {
    let (play, out) = (s(play), s(out));
    [
        "train", "policy", "--data", play, "--out", out, "--steps", "2",
    ]
}

fn train_policy(play: &Path, out: &Path, seed: &str) {
    run_ok(&[
        "train",
        "policy",
        "--data",
        s(play),
        "--out",
        s(out),
        "--steps",
        "2",
        "--batch-size",
        "8",
        "--seed",
        seed,
    ]);
}

/// `disco eval` of `policy` on drawer_open (and more `tasks`), 2 episodes of 16 steps.
fn eval_args<'a>(policy: &'a Path, out: &'a Path, tasks: &'a str, envs: &'a str) -> Vec<&'a str> {
    vec![
        "eval",
        "--policy",
        s(policy),
        "--task",
        tasks,
        "--early-stop",
        "none",
        "--episodes",
        "2",
        "--horizon",
        "16",
        "--parallel-envs",
        envs,
        "--out",
        s(out),
    ]
}

fn cell_files(dir: &Path) -> Vec<PathBuf> {
    let mut cells: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    cells.sort();
    cells
}

/// A cell's episodes, the part of it that a rerun must reproduce exactly.
fn outcomes(cell: &Path) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cell).unwrap()).unwrap();
    v["outcomes"].clone()
}

fn copy_dir(from: &Path, to: &Path) {
    let ok = Command::new("cp")
        .args(["-a", s(from), s(to)])
        .status()
        .unwrap()
        .success();
    assert!(ok, "cp -a {} {}", from.display(), to.display());
}

#[test]
fn zero_and_negative_learning_rates_are_refused_before_any_update() {
    let f = fixture();
    let dir = scratch("lr");
    let out = dir.join("run");
    for lr in ["--lr=0", "--lr=-1", "--lr=nan"] {
        let base = ["train", "policy", "--data", s(&f.play), "--out", s(&out)];
        fails_with(&[&base[..], &["--steps", "2", lr]].concat(), &["lr"]);
        let distill = ["distill", "--data", s(&f.play), "--out", s(&out)];
        fails_with(&[&distill[..], &["--steps", "2", lr]].concat(), &["lr"]);
        assert!(
            !out.join("checkpoints").exists(),
            "{lr}: a checkpoint was saved"
        );
    }
}

#[test]
fn a_cell_and_a_teacher_belong_to_the_weights_not_to_the_path() {
    let f = fixture();
    let dir = scratch("content_key");
    let policy = dir.join("policy");
    copy_dir(&f.policy, &policy);
    let cells = dir.join("eval");
    let eval = eval_args(&policy, &cells, "drawer_open", "2");
    run_ok(&eval);
    assert!(run_ok(&eval).contains("done already"));
    let teacher = dir.join("teacher");
    let collect = [
        "collect",
        "--policy",
        s(&policy),
        "--task",
        "drawer_open",
        "--episodes",
        "2",
        "--horizon",
        "16",
        "--parallel-envs",
        "2",
        "--select",
        "progress",
        "--top-k",
        "1",
        "--out",
        s(&teacher),
    ];
    run_ok(&collect);
    assert!(run_ok(&collect).contains("collected already"));

    // Another model, trained at the same path to the same step: the old results are not its.
    std::fs::remove_dir_all(&policy).unwrap();
    train_policy(&f.play, &policy, "1");
    fails_with(
        &eval,
        &["holds a cell with other settings", "policy weights"],
    );
    fails_with(&collect, &["collected under other settings"]);
}

#[test]
fn a_closed_stdout_costs_the_printout_not_the_cells() {
    let f = fixture();
    let dir = scratch("closed_stdout");
    let cells = dir.join("eval");
    let eval = eval_args(&f.policy, &cells, "drawer_open,button_on,door_left", "2");
    let mut child = Command::new(env!("CARGO_BIN_EXE_disco"))
        .args(&eval)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Read nothing and close the pipe at once: every report line meets a closed stdout.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}: {err}", out.status);
    assert_eq!(cell_files(&cells).len(), 3, "{err}");
}

#[test]
fn a_run_directory_and_a_dataset_refuse_to_become_each_other() {
    let f = fixture();
    let dir = scratch("run_vs_dataset");
    let play = dir.join("play");
    copy_dir(&f.play, &play);
    fails_with(&train_args(&f.play, &play), &[s(&play), "is a dataset"]);
    assert!(!play.join("checkpoints").exists());

    let run = dir.join("run");
    copy_dir(&f.policy, &run);
    fails_with(
        &["play", "--out", s(&run), "--episodes", "2", "--overwrite"],
        &[s(&run), "without meta/info.json"],
    );
    assert!(run.join("checkpoints").is_dir(), "the run was deleted");
}

#[test]
fn a_bad_pipeline_config_fails_up_front_naming_section_and_key() {
    let dir = scratch("pipeline_config");
    let cases = [
        ("[eval]\nparallel_envs = 0\n", "`[eval] parallel_envs`"),
        ("[base]\nbatch_size = 0\n", "`[base] batch_size`"),
        ("[student]\nlr = -1.0\n", "`[student] lr`"),
        (
            "[eval]\nepisodes = \"many\"\n",
            "line 2 (`episodes = \"many\"`): invalid type",
        ),
        ("[eval]\nepisdes = 3\n", "unknown field `episdes`"),
    ];
    for (k, (text, needle)) in cases.iter().enumerate() {
        let path = dir.join(format!("bad{k}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = dir.join(format!("out{k}"));
        fails_with(
            &[
                "pipeline",
                "--config",
                s(&path),
                "--out",
                s(&out),
                "--print-config",
            ],
            &[needle],
        );
        fails_with(
            &["pipeline", "--config", s(&path), "--out", s(&out)],
            &[needle],
        );
        assert!(!out.exists(), "{text}: the pipeline started");
    }
}

#[test]
fn a_tree_copied_elsewhere_keeps_its_cells_and_teachers_and_resumes() {
    let f = fixture();
    let dir = scratch("copied");
    let a = dir.join("a");
    std::fs::create_dir_all(&a).unwrap();
    for (from, name) in [
        (&f.play, "play"),
        (&f.policy, "policy"),
        (&f.dynamics, "dyn"),
    ] {
        copy_dir(from, &a.join(name));
    }
    // Recorded with absolute paths into `a`, which is gone when the copy reruns them.
    let work = |tree: &Path| -> [Vec<String>; 3] {
        let p = |name: &str| s(&tree.join(name)).to_string();
        let guide = [
            "--guide",
            &p("dyn"),
            "--examples",
            &p("play"),
            "--scale",
            "1.0",
        ];
        let rollouts = ["--episodes", "2", "--horizon", "16", "--parallel-envs", "2"];
        let owned = |v: &[&str]| v.iter().map(|a| a.to_string()).collect::<Vec<_>>();
        let unguided = owned(&eval_args(
            &tree.join("policy"),
            &tree.join("eval"),
            "drawer_open",
            "2",
        ));
        let mut guided = owned(&["eval", "--policy", &p("policy"), "--task", "drawer_open"]);
        guided.extend(owned(&guide));
        guided.extend(owned(&rollouts));
        guided.extend(owned(&["--early-stop", "none", "--out", &p("guided")]));
        let mut collect = owned(&["collect", "--policy", &p("policy"), "--task", "drawer_open"]);
        collect.extend(owned(&guide));
        collect.extend(owned(&rollouts));
        collect.extend(owned(&[
            "--select",
            "progress",
            "--top-k",
            "1",
            "--out",
            &p("teacher"),
        ]));
        [unguided, guided, collect]
    };
    for args in work(&a) {
        let (ok, _, err) = disco_in(Path::new("."), &args);
        assert!(ok, "{args:?}: {err}");
    }
    let b = dir.join("b");
    copy_dir(&a, &b);
    std::fs::remove_dir_all(&a).unwrap();
    for (args, done) in work(&b)
        .iter()
        .zip(["done already", "done already", "collected already"])
    {
        let (ok, out, err) = disco_in(Path::new("."), args);
        assert!(ok && out.contains(done), "{args:?}: {out}{err}");
    }
    let policy = b.join("policy");
    run_ok(&[
        "train",
        "policy",
        "--data",
        s(&b.join("play")),
        "--out",
        s(&policy),
        "--resume",
        "--steps",
        "4",
    ]);
    assert!(policy.join("checkpoints/step-00000004.json").is_file());
}

#[test]
fn damaged_checkpoints_and_datasets_are_named() {
    let f = fixture();
    let dir = scratch("damaged");
    let cells = dir.join("eval");
    let weights = |run: &Path| run.join("checkpoints/step-00000002.safetensors");

    let truncated = dir.join("truncated");
    copy_dir(&f.policy, &truncated);
    let bytes = std::fs::read(weights(&truncated)).unwrap();
    std::fs::write(weights(&truncated), &bytes[..bytes.len() / 2]).unwrap();
    fails_with(
        &eval_args(&truncated, &cells, "drawer_open", "2"),
        &[s(&weights(&truncated))],
    );

    let garbage = dir.join("garbage");
    copy_dir(&f.policy, &garbage);
    std::fs::write(weights(&garbage), b"not a safetensors file").unwrap();
    fails_with(
        &eval_args(&garbage, &cells, "drawer_open", "2"),
        &[s(&weights(&garbage))],
    );

    // Random bytes inside the tensor data (the header intact): NaNs the loader must catch.
    let noisy = dir.join("noisy");
    copy_dir(&f.policy, &noisy);
    let mut bytes = std::fs::read(weights(&noisy)).unwrap();
    let n = bytes.len();
    bytes[n - 4096..].fill(0xff);
    std::fs::write(weights(&noisy), &bytes).unwrap();
    fails_with(
        &eval_args(&noisy, &cells, "drawer_open", "2"),
        &[s(&weights(&noisy)), "not finite"],
    );
    assert!(!cells.exists() || cell_files(&cells).is_empty());

    let play = dir.join("play");
    copy_dir(&f.play, &play);
    let info = play.join("meta/info.json");
    std::fs::write(&info, b"{\"codebase_version\": 3").unwrap();
    let run = dir.join("run");
    fails_with(&train_args(&play, &run), &[s(&info)]);
    copy_dir(&f.play, &dir.join("play2"));
    let play = dir.join("play2");
    let parquet = std::fs::read_dir(play.join("data/chunk-000"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "parquet"))
        .unwrap();
    let bytes = std::fs::read(&parquet).unwrap();
    std::fs::write(&parquet, &bytes[..bytes.len() / 2]).unwrap();
    fails_with(&train_args(&play, &run), &[s(&parquet)]);
}

#[test]
fn bad_values_on_the_command_line_fail_before_any_work() {
    let f = fixture();
    let dir = scratch("bad_values");
    let cells = dir.join("eval");
    let mut eval = eval_args(&f.policy, &cells, "open_fridge", "2");
    fails_with(&eval, &["unknown task `open_fridge`"]);
    eval[4] = "drawer_open";
    eval[8] = "0";
    fails_with(&eval, &["--episodes"]);
    fails_with(
        &[
            "continual",
            "--pipeline",
            s(&dir),
            "--out",
            s(&dir.join("c")),
            "--shard",
            "5/4",
        ],
        &["5/4"],
    );
    let mut guided = eval_args(&f.policy, &cells, "drawer_open", "2");
    let guide = [
        "--guide",
        s(&f.dynamics),
        "--examples",
        s(&f.play),
        "--scale=-1",
    ];
    guided.extend(guide);
    fails_with(&guided, &["--scale -1: must be finite and not negative"]);
    // An `--out` that cannot be written is found before the rollouts, not after them.
    let file = dir.join("a-file");
    std::fs::write(&file, b"").unwrap();
    fails_with(
        &eval_args(&f.policy, &file.join("eval"), "drawer_open", "2"),
        &[s(&file)],
    );
    let teacher = file.join("teacher");
    let collect = [
        "collect",
        "--policy",
        s(&f.policy),
        "--task",
        "drawer_open",
        "--episodes",
        "2",
        "--out",
        s(&teacher),
    ];
    fails_with(&collect, &[s(&file)]);
}

#[test]
fn an_interrupted_sweep_keeps_its_finished_cells_and_completes_the_same() {
    let f = fixture();
    let dir = scratch("interrupted");
    let tasks = "drawer_open,button_on,door_left";
    let whole = dir.join("whole");
    run_ok(&eval_args(&f.policy, &whole, tasks, "2"));

    let cut = dir.join("cut");
    let mut child = Command::new(env!("CARGO_BIN_EXE_disco"))
        .args(eval_args(&f.policy, &cut, tasks, "2"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    while !cut.exists() || cell_files(&cut).is_empty() {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let sigint = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sigint.success());
    child.wait().unwrap();
    let kept = cell_files(&cut).len();
    assert!((1..=3).contains(&kept));
    let out = run_ok(&eval_args(&f.policy, &cut, tasks, "2"));
    assert!(out.contains("done already"), "{out}");
    let (whole, cut) = (cell_files(&whole), cell_files(&cut));
    assert_eq!(cut.len(), 3);
    for (a, b) in whole.iter().zip(&cut) {
        assert_eq!(outcomes(a), outcomes(b), "{}", b.display());
    }
}

#[test]
fn cells_do_not_depend_on_how_many_environments_run_together() {
    let f = fixture();
    let dir = scratch("parallel_envs");
    let (one, three) = (dir.join("one"), dir.join("three"));
    for (out, envs) in [(&one, "1"), (&three, "3")] {
        let mut args = eval_args(&f.policy, out, "drawer_open", envs);
        args[8] = "3";
        run_ok(&args);
    }
    let (a, b) = (cell_files(&one), cell_files(&three));
    assert_eq!(outcomes(&a[0]), outcomes(&b[0]));
}

#[test]
fn a_training_run_killed_mid_write_resumes_to_the_same_weights() {
    let f = fixture();
    let dir = scratch("killed");
    let train = |out: &Path, steps: &str| {
        vec![
            "train".to_string(),
            "policy".into(),
            "--data".into(),
            s(&f.play).into(),
            "--out".into(),
            s(out).into(),
            "--steps".into(),
            steps.into(),
            "--batch-size".into(),
            "8".into(),
            "--checkpoint-every".into(),
            "1".into(),
        ]
    };
    let whole = dir.join("whole");
    let (ok, _, err) = disco_in(Path::new("."), &train(&whole, "12"));
    assert!(ok, "{err}");

    let cut = dir.join("cut");
    let mut child = Command::new(env!("CARGO_BIN_EXE_disco"))
        .args(train(&cut, "12"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Killed as soon as the first checkpoint is complete, while the next one is being
    // trained or written (SIGKILL: no handler runs).
    while !cut.join("checkpoints/step-00000001.json").is_file() {
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    run_ok(&[
        "train",
        "policy",
        "--data",
        s(&f.play),
        "--out",
        s(&cut),
        "--resume",
        "--steps",
        "12",
    ]);
    // Bitwise the same tensors (the files' headers order their metadata freely).
    for file in [
        "step-00000012.safetensors",
        "step-00000012.train.safetensors",
    ] {
        let (a, b) = (
            whole.join("checkpoints").join(file),
            cut.join("checkpoints").join(file),
        );
        crate::common::assert_same_tensors(&a, &b, file);
    }
}
