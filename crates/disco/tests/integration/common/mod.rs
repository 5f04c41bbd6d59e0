//! What the policy's and the dynamics model's training tests check alike: both pipelines
//! train in the same kind of run directory (`disco::training`), so an interrupted run, its
//! resumption and a NaN stop look the same in both. And the `disco` binary, for the tests
//! that run it as a user would.

use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::process::Command;

use disco::training::checkpoint::{list, CHECKPOINT_DIR};
use disco::training::{TrainError, METRICS_FILE};
use disco_nn::TensorMap;
use serde::de::DeserializeOwned;

/// The metrics log of `run`, one `L` (the pipeline's metrics line) per line.
pub fn metrics<L: DeserializeOwned>(run: &Path) -> Vec<L> {
    std::fs::read_to_string(run.join(METRICS_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Asserts that the runs `resumed` and `straight` logged the same lines, compared by `key`:
/// what is deterministic in a line (all but the throughput).
pub fn assert_same_log<L: DeserializeOwned, K: PartialEq + Debug>(
    resumed: &Path,
    straight: &Path,
    key: impl Fn(&L) -> K,
) {
    let keys = |run: &Path| metrics::<L>(run).iter().map(&key).collect::<Vec<_>>();
    assert_eq!(
        keys(resumed),
        keys(straight),
        "log continued, stale line dropped"
    );
}

/// Makes `to` a run that stopped at one checkpoint of the run `from`: a copy of that
/// checkpoint's `files` (its sidecar and tensor files) and of the first `log_lines` lines of
/// `from`'s metrics log — more lines than the checkpoint covers stand for the work an
/// interruption between checkpoints loses.
pub fn interrupted_copy(from: &Path, to: &Path, files: &[&Path], log_lines: usize) {
    let dir = to.join(CHECKPOINT_DIR);
    std::fs::create_dir_all(&dir).unwrap();
    for f in files {
        std::fs::copy(f, dir.join(f.file_name().unwrap())).unwrap();
    }
    let log = std::fs::read_to_string(from.join(METRICS_FILE)).unwrap();
    let lines: Vec<&str> = log.lines().collect();
    std::fs::write(to.join(METRICS_FILE), lines[..log_lines].join("\n") + "\n").unwrap();
}

/// Asserts that two tensor files hold the same tensors, bit for bit.
pub fn assert_same_tensors(a: &Path, b: &Path, what: &str) {
    assert_eq!(
        TensorMap::read(a).unwrap(),
        TensorMap::read(b).unwrap(),
        "{what}"
    );
}

/// Asserts that `err` is the NaN stop at `step` of the run `run`, which had the checkpoints
/// `good` before it: the error names the newest of them (by its file name, which sorts by
/// step), and none was added.
pub fn assert_nan_stop(err: anyhow::Error, run: &Path, step: u64, good: &[(u64, PathBuf)]) {
    let (last_step, last_good) = good.last().expect("a checkpoint before the NaN");
    let message = err.to_string();
    match err.downcast::<TrainError>().unwrap() {
        TrainError::NonFiniteLoss {
            step: at,
            loss,
            last_checkpoint,
        } => {
            assert_eq!(at, step);
            assert!(loss.is_nan());
            assert_eq!(last_checkpoint.as_ref(), Some(last_good));
        }
    }
    let name = last_good.file_name().unwrap().to_str().unwrap();
    assert_eq!(name, format!("step-{last_step:08}.json"));
    assert!(
        message.contains(&format!("loss is NaN at step {step}")) && message.contains(name),
        "{message}"
    );
    assert_eq!(
        list(run).unwrap(),
        good,
        "no checkpoint written after the NaN"
    );
}

/// The `disco` binary run with `args` in this directory: (exit 0, stdout, stderr).
pub fn disco(args: &[&str]) -> (bool, String, String) {
    disco_in(Path::new("."), args)
}

/// [`disco`] run in the working directory `dir`.
pub fn disco_in<S: AsRef<std::ffi::OsStr>>(dir: &Path, args: &[S]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_disco"))
        .current_dir(dir)
        .args(args)
        .output()
        .expect("disco runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}
