//! Sharded sweeps against unsharded ones on the tiny sharded configuration
//! (`configs/shards.toml`: two tasks, two seeds): `disco pipeline`, `disco multitask` and
//! `disco eval` split into three shards give the cells an unsharded run gives (outcomes,
//! summaries, weights digests, guidance settings and statistics), and the same report tables.

use disco_nn::ComputeDevice;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use disco::continual::{run_multitask, MultitaskSpec};
use disco::eval::{run_eval, run_eval_shard, EvalSpec};
use disco::pipeline::{run_pipeline, PipelineConfig, PipelineSpec, Stage};
use disco::rollout::RolloutSpec;
use disco::shard::Shard;
use disco_sim::{EarlyStop, Task};
use serde_json::Value;

use crate::pipeline::{fixed_scale, mtimes};

fn shard(s: &str) -> Option<Shard> {
    Some(s.parse().unwrap())
}

/// Every cell under `dir` by its path there, without what two runs of the same work may
/// differ in: where and when it ran (machine, wall time, policy timing, command, revision),
/// the absolute paths of its policy and guide, and the goal examples' digest (their file
/// names the play dataset by its absolute path).
fn cells(dir: &Path) -> BTreeMap<PathBuf, Value> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|e| e == "json") {
                let mut cell: Value =
                    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
                let fields = cell.as_object_mut().unwrap();
                for volatile in [
                    "policy",
                    "wall_s",
                    "machine",
                    "command",
                    "git_revision",
                    "policy_timing",
                ] {
                    fields.remove(volatile).expect(volatile);
                }
                if let Some(Value::Object(g)) = fields.get_mut("guidance") {
                    g.remove("dynamics");
                    g.remove("examples");
                    g.remove("examples_digest");
                }
                out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), cell);
            }
        }
    }
    out
}

/// Asserts that `a` and `b` hold the same `expected` number of cells, alike but for what
/// [`cells`] leaves out.
fn assert_same_cells(a: &Path, b: &Path, expected: usize) {
    let (a, b) = (cells(a), cells(b));
    assert_eq!(a.len(), expected, "{:?}", a.keys());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (path, cell) in &a {
        assert_eq!(cell, &b[path], "{}", path.display());
    }
}

/// A report's markdown without its title (a multitask report's names its pipeline
/// directory), deployment cost (timings) and provenance (commands, machines): its tables.
fn tables(markdown: &Path) -> String {
    let md = std::fs::read_to_string(markdown).unwrap();
    let mut keep = true;
    let mut out = String::new();
    for line in md.lines() {
        if line.starts_with("## ") {
            keep = !["## Deployment cost", "## Provenance"].contains(&line);
        }
        if keep && !line.starts_with("# ") {
            out += line;
            out += "\n";
        }
    }
    assert!(out.contains("| drawer_open |"), "{out}");
    out
}

#[test]
fn three_shards_give_the_unsharded_cells_and_report() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("shards.toml");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/shards.toml"),
    )
    .unwrap();
    std::fs::write(&config, fixed_scale(&text, "")).unwrap();
    let whole = PipelineSpec::new(
        PipelineConfig::load(&config).unwrap(),
        tmp.path().join("whole"),
    );
    let report = run_pipeline(&whole).unwrap().expect("a report");

    let sharded = tmp.path().join("sharded");
    let part = |shard, stage| {
        run_pipeline(&PipelineSpec {
            out: sharded.clone(),
            shard,
            stage,
            ..whole.clone()
        })
    };
    // A shard other than 0 never builds the shared stages; shard 0 does.
    let err = part(shard("1/3"), None).unwrap_err().to_string();
    assert!(err.contains("--stage shared"), "{err}");
    assert!(
        part(shard("0/3"), None).unwrap().is_none(),
        "no shard reports"
    );
    assert!(sharded.join("base").exists() && !sharded.join("report").exists());
    // The report waits for every shard.
    let err = part(None, Some(Stage::Report)).unwrap_err().to_string();
    assert!(err.contains("not every cell is there yet"), "{err}");
    part(shard("1/3"), None).unwrap();
    part(shard("2/3"), None).unwrap();
    // A finished shard rerun does nothing.
    let before = mtimes(&sharded);
    part(shard("1/3"), None).unwrap();
    assert_eq!(mtimes(&sharded), before);
    let merged = part(None, Some(Stage::Report)).unwrap().expect("a report");
    // Base and base + DynaGuide: 2 tasks × 2 rules × 2 seeds; the students: 4 × 2 rules.
    assert_same_cells(&whole.out.join("eval"), &sharded.join("eval"), 24);
    assert_eq!(tables(&report.markdown), tables(&merged.markdown));
    let err = part(shard("0/5"), None).unwrap_err().to_string();
    assert!(err.contains("at most 4 shards"), "{err}");

    // Multitask on seed 0: the two pipeline students and the merged one, a shard each.
    let multitask = |pipeline: &Path, shard| {
        run_multitask(&MultitaskSpec {
            device: ComputeDevice::Cpu,
            pipeline: pipeline.to_path_buf(),
            seed: vec![0],
            tasks: Vec::new(),
            episodes: 2,
            task_condition: Vec::new(),
            no_shuffled_controls: false,
            whole_set_only: false,
            shard,
            out: None,
        })
    };
    let md = multitask(&whole.out, None).unwrap().expect("a report");
    for s in ["0/3", "1/3", "2/3"] {
        assert!(multitask(&sharded, shard(s)).unwrap().is_none());
    }
    let err = multitask(&sharded, shard("0/4")).unwrap_err().to_string();
    assert!(err.contains("at most 3 shards"), "{err}");
    let merged = multitask(&sharded, None).unwrap().expect("a report");
    assert_same_cells(
        &whole.out.join("multitask/seed0/eval"),
        &sharded.join("multitask/seed0/eval"),
        6,
    );
    assert_eq!(tables(&md), tables(&merged));

    // `disco eval`: 2 tasks × 2 rules × 1 seed, three shards into one directory.
    let sweep = EvalSpec {
        early_stops: vec![EarlyStop::None, EarlyStop::FirstMotion],
        seeds: vec![7],
        rollouts: RolloutSpec::new(2, 20, 3).unwrap(),
        ..EvalSpec::new(
            whole.out.join("base"),
            vec![Task::DrawerOpen, Task::ButtonOn],
            tmp.path().join("eval-whole"),
        )
    };
    run_eval(&sweep).unwrap();
    let parts = EvalSpec {
        out: tmp.path().join("eval-sharded"),
        ..sweep.clone()
    };
    for s in ["0/3", "1/3", "2/3"] {
        run_eval_shard(&parts, shard(s)).unwrap();
    }
    assert_same_cells(&sweep.out, &parts.out, 4);
    let err = run_eval_shard(&parts, shard("0/5"))
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        "--shard 0/5: at most 4 shards for 4 cells (a shard is one cell)"
    );
}
