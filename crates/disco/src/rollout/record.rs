//! Recorded rollouts written as a dataset, so rollouts can become training data (DiSCo's
//! teacher trajectories) or be inspected with the same tools as play data.

use std::path::Path;

use anyhow::{Context, Result};
use disco_data::{DatasetSummary, DatasetWriter, FeatureSpec, WriteOptions};
use disco_sim::play::OTHER;
use disco_sim::Task;

use super::outcome::{EpisodeOutcome, RecordedEpisode};
use crate::play_data::{state_spec, write_split};

/// The int64 column holding, per frame, the index (within its episode) of the policy chunk
/// the frame's action came from.
pub const CHUNK_FEATURE: &str = "rollout.chunk";

/// Writes `episodes` (with their `outcomes`, matched by episode number) as a dataset at `dir`
/// in the play data's layout plus [`CHUNK_FEATURE`]. Each episode is one segment labelled
/// with the task's name when it succeeded and "other" when it did not, and its task string is
/// the task's name; every episode is a training episode of the split file, so the dataset
/// trains a policy as it is. Fails before writing anything if `dir` exists (unless
/// `overwrite`).
pub fn write_recorded(
    dir: &Path,
    task: Task,
    episodes: &[RecordedEpisode],
    outcomes: &[EpisodeOutcome],
    overwrite: bool,
) -> Result<DatasetSummary> {
    let spec = state_spec().with_feature(FeatureSpec::int64(CHUNK_FEATURE, 1));
    let mut writer = DatasetWriter::create_with(dir, spec, WriteOptions { overwrite })
        .with_context(|| format!("cannot write rollouts at {}", dir.display()))?;
    for ep in episodes {
        let outcome = outcomes
            .iter()
            .find(|o| o.episode == ep.episode)
            .with_context(|| format!("no outcome for recorded episode {}", ep.episode))?;
        let mut buf = writer.new_episode(task.name());
        buf.begin_segment(if outcome.success { task.name() } else { OTHER })?;
        for t in 0..ep.action.len() {
            let chunk = [i64::from(ep.chunk[t])];
            buf.push_frame_with(
                &[&ep.proprio[t].0, &ep.scene[t].0, &ep.action[t]],
                &[&chunk],
            )?;
        }
        writer.add_episode(&buf)?;
    }
    let summary = writer.finish()?;
    let all: Vec<usize> = (0..episodes.len()).collect();
    write_split(dir, &all, &[])?;
    Ok(summary)
}
