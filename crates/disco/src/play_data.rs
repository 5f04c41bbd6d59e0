//! `disco play`: scripted play data written as a LeRobot v3 dataset, plus goal examples.
//!
//! Episodes come from [`disco_sim::play::play_episode`]; each one is an independent RNG stream,
//! so they are generated in parallel (rayon) in chunks and written in order, and the dataset is
//! the same whatever the thread count. A seeded split holds out a fraction of the episodes:
//! goal examples (the final frames of success segments, DynaGuide's guidance targets) are drawn
//! only from it, and later stages train only on the rest. The split is saved beside the data.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_data::{
    DatasetSpec, DatasetSummary, DatasetWriter, EpisodeSplit, FeatureSpec, GoalExamples,
    WriteOptions, ACTION, OBS_ENV_STATE, OBS_STATE,
};
use disco_sim::play::{play_episode, PlayConfig, PlayEpisode, OTHER};
use disco_sim::task::Task;
use rayon::prelude::*;

/// The task string of every play episode (play is undirected).
pub const PLAY_TASK: &str = "play";
/// File (under the dataset root) holding the episode split.
pub const SPLIT_FILE: &str = "meta/disco_split.json";

/// Settings of `disco play`.
#[derive(Clone, Debug)]
pub struct PlayArgs {
    pub out: PathBuf,
    pub episodes: usize,
    pub seed: u64,
    /// Fraction of episodes held out (goal examples come from them).
    pub heldout: f64,
    /// Goal examples per behaviour.
    pub goal_examples: usize,
    pub overwrite: bool,
    pub config: PlayConfig,
}

/// Names of the proprio dimensions (CALVIN `robot_obs` without the arm joints).
pub const PROPRIO_NAMES: [&str; 8] = [
    "tcp_x",
    "tcp_y",
    "tcp_z",
    "tcp_roll",
    "tcp_pitch",
    "tcp_yaw",
    "gripper_width",
    "gripper_action",
];
/// Names of the scene-state dimensions (CALVIN `scene_obs`).
pub const SCENE_NAMES: [&str; 24] = [
    "door", "drawer", "button", "switch", "bulb", "led", "red_x", "red_y", "red_z", "red_rx",
    "red_ry", "red_rz", "blue_x", "blue_y", "blue_z", "blue_rx", "blue_ry", "blue_rz", "pink_x",
    "pink_y", "pink_z", "pink_rx", "pink_ry", "pink_rz",
];
/// Names of the action dimensions.
pub const ACTION_NAMES: [&str; 7] = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"];

/// Every behaviour label a play segment can carry: each task's name, then "other".
pub fn segment_labels() -> Vec<String> {
    Task::ALL
        .iter()
        .map(|t| t.name().to_string())
        .chain([OTHER.to_string()])
        .collect()
}

/// The dataset spec of state-modality playtable data.
pub fn state_spec() -> DatasetSpec {
    DatasetSpec::new(30)
        .with_robot_type("disco_playtable_gripper")
        .with_feature(FeatureSpec::float32(OBS_STATE, 8).with_names(PROPRIO_NAMES))
        .with_feature(FeatureSpec::float32(OBS_ENV_STATE, 24).with_names(SCENE_NAMES))
        .with_feature(FeatureSpec::float32(ACTION, 7).with_names(ACTION_NAMES))
        .with_segment_labels(segment_labels())
}

/// What `disco play` wrote.
#[derive(Debug)]
pub struct PlaySummary {
    pub dataset: DatasetSummary,
    pub heldout_episodes: usize,
    /// Goal-example labels written, and labels skipped for lack of held-out segments.
    pub goal_labels: Vec<String>,
    pub goal_labels_skipped: Vec<(String, usize)>,
    /// Segments per label over the whole dataset.
    pub label_counts: Vec<(String, usize)>,
}

fn push_episode(writer: &mut DatasetWriter, ep: &PlayEpisode) -> Result<()> {
    let mut buf = writer.new_episode(PLAY_TASK);
    for seg in &ep.segments {
        buf.begin_segment(&seg.label)?;
        for t in seg.start..seg.end {
            buf.push_frame(&[&ep.proprio[t].0, &ep.scene[t].0, &ep.action[t]])?;
        }
    }
    writer.add_episode(&buf)?;
    Ok(())
}

/// Generates and writes the play dataset, then the split and the goal examples.
pub fn write_play_dataset(args: &PlayArgs) -> Result<PlaySummary> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.goal_examples == 0 {
        bail!("--goal-examples must be at least 1");
    }
    if !(args.heldout > 0.0 && args.heldout < 1.0) {
        bail!(
            "--heldout {} must be in (0, 1): the goal examples come from the held-out episodes",
            args.heldout
        );
    }
    args.config.validate().map_err(anyhow::Error::msg)?;
    let options = WriteOptions {
        overwrite: args.overwrite,
    };
    // Fails here, before any simulation, when the output is unwritable or already a dataset.
    let mut writer = DatasetWriter::create_with(&args.out, state_spec(), options)
        .with_context(|| format!("cannot write a dataset at {}", args.out.display()))?;
    let pb = crate::progress::bar(args.episodes as u64, "episodes");
    let labels = segment_labels();
    let mut counts = vec![0usize; labels.len()];
    let chunk = rayon::current_num_threads().max(1) * 4;
    for start in (0..args.episodes).step_by(chunk) {
        let end = (start + chunk).min(args.episodes);
        let episodes: Vec<PlayEpisode> = (start..end)
            .into_par_iter()
            .map(|i| play_episode(&args.config, args.seed, i as u64))
            .collect::<Result<_, _>>()?;
        for ep in &episodes {
            for seg in &ep.segments {
                counts[labels
                    .iter()
                    .position(|l| *l == seg.label)
                    .expect("label in vocabulary")] += 1;
            }
            push_episode(&mut writer, ep)?;
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let dataset = writer.finish()?;

    let split = EpisodeSplit::new(args.episodes, args.heldout, args.seed)?;
    write_split(&args.out, &split.train, &split.val)?;
    let data = disco_data::Dataset::open(&args.out)?;
    let mut goal_labels = Vec::new();
    let mut skipped = Vec::new();
    for label in labels.iter().filter(|l| l.as_str() != OTHER) {
        let available = data
            .segments()
            .iter()
            .filter(|s| {
                split.val.binary_search(&s.episode).is_ok()
                    && data.segment_labels()[s.label] == *label
            })
            .count();
        if available >= args.goal_examples {
            goal_labels.push(label.clone());
        } else {
            skipped.push((label.clone(), available));
        }
    }
    if !goal_labels.is_empty() {
        let refs: Vec<&str> = goal_labels.iter().map(String::as_str).collect();
        GoalExamples::select(&data, &split.val, &refs, args.goal_examples, args.seed)?
            .save_in(&args.out)?;
    }
    Ok(PlaySummary {
        dataset,
        heldout_episodes: split.val.len(),
        goal_labels,
        goal_labels_skipped: skipped,
        label_counts: labels.into_iter().zip(counts).collect(),
    })
}

/// Writes the episode split of the dataset at `root` as JSON (temp file + rename).
pub(crate) fn write_split(root: &Path, train: &[usize], heldout: &[usize]) -> Result<()> {
    let path = root.join(SPLIT_FILE);
    let json = serde_json::json!({ "train": train, "heldout": heldout });
    crate::output::write_file_atomic(&path, &serde_json::to_vec_pretty(&json)?)
}
