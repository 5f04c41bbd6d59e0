//! The stages, called from Python with their typed specs.
//!
//! Each stage's spec starts from the library's constructor (the command line's defaults:
//! [`default_spec`]), the Python side sets the fields it was given, and [`run_stage`] reads the
//! result back into the spec type, so a misspelt or mistyped field fails naming it before
//! anything runs. The stage runs with the GIL released.

use std::path::PathBuf;

use disco::eval::EvalSpec;
use disco::pipeline::{PipelineConfig, PipelineSpec};
use disco::play_data::PlayArgs;
use disco::policy::stage::{DistillSpec, TrainPolicySpec};
use disco::teacher::CollectSpec;
use disco_sim::Task;
use pyo3::prelude::*;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::errors::{bad_value, failed};

/// The stages `run_stage` knows, by their Python names.
const STAGES: [&str; 7] = [
    "play",
    "train_policy",
    "train_dynamics",
    "collect",
    "distill",
    "evaluate",
    "pipeline",
];

fn json<T: Serialize>(spec: &T) -> String {
    serde_json::to_string(spec).expect("a spec serializes")
}

/// The default spec of `stage` as JSON, its paths empty: what the Python side fills in.
#[pyfunction]
pub fn default_spec(stage: &str) -> PyResult<String> {
    Ok(match stage {
        "play" => {
            let d = PlayArgs::new("");
            serde_json::json!({
                "out": "",
                "episodes": d.episodes,
                "seed": d.seed,
                "heldout": d.heldout,
                "goal_examples": d.goal_examples,
                "overwrite": d.overwrite,
                "skills_per_episode": d.config.skills_per_episode,
            })
            .to_string()
        }
        "train_policy" => json(&TrainPolicySpec::new("", "")),
        "train_dynamics" => json(&disco::dynamics::TrainDynamicsSpec::new("", "")),
        "collect" => json(&CollectSpec::new("", Task::ALL[0], "")),
        "distill" => json(&DistillSpec::new(Vec::new(), PathBuf::new())),
        "evaluate" => json(&EvalSpec::new("", Vec::new(), "")),
        "pipeline" => serde_json::json!({
            "config": serde_json::to_value(PipelineConfig::default()).expect("a config serializes"),
            "out": "",
            "shard": null,
        })
        .to_string(),
        other => return Err(unknown_stage(other)),
    })
}

fn unknown_stage(stage: &str) -> PyErr {
    bad_value(format!(
        "unknown stage {stage:?}; the stages are {}",
        STAGES.join(", ")
    ))
}

/// `spec` read as the spec of `stage`, a bad field named.
fn parse<T: DeserializeOwned>(stage: &str, spec: &str) -> PyResult<T> {
    serde_json::from_str(spec).map_err(|e| bad_value(format!("{stage}: {e}")))
}

/// Runs `stage` with the spec `spec` (JSON, as [`default_spec`] gives it with the caller's
/// fields set). Returns what the stage reports as JSON (null for stages that only write
/// files).
#[pyfunction]
pub fn run_stage(py: Python<'_>, stage: &str, spec: &str) -> PyResult<String> {
    use disco::{dynamics, eval, pipeline, policy, teacher};
    match stage {
        "play" => {
            let p: PlaySpec = parse(stage, spec)?;
            let args = p.args();
            let summary = py
                .detach(|| disco::play_data::write_play_dataset(&args))
                .map_err(failed)?;
            Ok(serde_json::json!({
                "path": summary.dataset.path,
                "episodes": summary.dataset.total_episodes,
                "frames": summary.dataset.total_frames,
                "heldout_episodes": summary.heldout_episodes,
                "goal_labels": summary.goal_labels,
            })
            .to_string())
        }
        "train_policy" => {
            let s: TrainPolicySpec = parse(stage, spec)?;
            py.detach(|| policy::stage::run_train_policy(s))
                .map_err(failed)?;
            Ok("null".into())
        }
        "train_dynamics" => {
            let s: dynamics::TrainDynamicsSpec = parse(stage, spec)?;
            py.detach(|| dynamics::run_train_dynamics(s))
                .map_err(failed)?;
            Ok("null".into())
        }
        "collect" => {
            let s: CollectSpec = parse(stage, spec)?;
            s.check().map_err(|e| bad_value(e.to_string()))?;
            py.detach(|| teacher::run_collect(&s)).map_err(failed)?;
            Ok("null".into())
        }
        "distill" => {
            let s: DistillSpec = parse(stage, spec)?;
            py.detach(|| policy::stage::run_distill(s))
                .map_err(failed)?;
            Ok("null".into())
        }
        "evaluate" => {
            let s: EvalSpec = parse(stage, spec)?;
            s.check().map_err(|e| bad_value(e.to_string()))?;
            let cells = py.detach(|| eval::run_eval(&s)).map_err(failed)?;
            Ok(serde_json::to_string(&cells).expect("cells serialize"))
        }
        "pipeline" => {
            let p: PipelineRun = parse(stage, spec)?;
            let config = match &p.config {
                ConfigSource::File(path) => PipelineConfig::load(path),
                ConfigSource::Table(table) => toml::to_string(table)
                    .map_err(anyhow::Error::from)
                    .and_then(|text| PipelineConfig::from_toml(&text))
                    .map_err(|e| e.context("the pipeline configuration")),
            }
            .map_err(|e| bad_value(format!("{e:#}")))?;
            let shard = p
                .shard
                .map(|s| s.parse::<disco::shard::Shard>())
                .transpose()
                .map_err(|e| bad_value(format!("pipeline shard: {e}")))?;
            let spec = PipelineSpec {
                shard,
                ..PipelineSpec::new(config, p.out)
            };
            let report = py
                .detach(|| pipeline::run_pipeline(&spec))
                .map_err(failed)?;
            Ok(serde_json::json!({
                "report": report.map(|r| r.markdown),
            })
            .to_string())
        }
        other => Err(unknown_stage(other)),
    }
}

/// `disco play`'s settings as Python gives them.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct PlaySpec {
    out: PathBuf,
    episodes: usize,
    seed: u64,
    heldout: f64,
    goal_examples: usize,
    overwrite: bool,
    skills_per_episode: usize,
}

impl PlaySpec {
    fn args(&self) -> PlayArgs {
        let mut args = PlayArgs::new(&self.out);
        args.episodes = self.episodes;
        args.seed = self.seed;
        args.heldout = self.heldout;
        args.goal_examples = self.goal_examples;
        args.overwrite = self.overwrite;
        args.config.skills_per_episode = self.skills_per_episode;
        args
    }
}

/// A pipeline run as Python gives it: the configuration (a TOML file, or a table of its
/// keys), the output directory, and optionally one shard.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct PipelineRun {
    config: ConfigSource,
    out: PathBuf,
    /// `i/n`: one shard of the per-task work (see `disco pipeline --shard`).
    shard: Option<String>,
}

/// Where a pipeline's configuration comes from: a TOML file (read as `disco pipeline
/// --config` reads it) or a table of the same keys.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum ConfigSource {
    File(PathBuf),
    Table(toml::Table),
}
