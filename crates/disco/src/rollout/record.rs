//! Recorded rollouts written as a dataset, so rollouts can become training data (DiSCo's
//! teacher trajectories) or be inspected with the same tools as play data.

use std::path::Path;

use anyhow::{Context, Result};
use disco_data::{
    DatasetSpec, DatasetSummary, DatasetWriter, EpisodeBuffer, FeatureSpec, WriteOptions,
};
use disco_sim::play::OTHER;
use rayon::prelude::*;

use super::engine::{episode_reset, RolloutConfig};
use super::outcome::{EpisodeOutcome, RecordedEpisode};
use crate::recording::{render_replayed, state_spec, with_cameras, PlayCamera};

/// The int64 column holding, per frame, the index (within its episode) of the policy chunk
/// the frame's action came from.
pub const CHUNK_FEATURE: &str = "rollout.chunk";

/// Writes `episodes` (with their `outcomes`, matched by episode number) of the cell `cfg` as
/// a dataset at `dir` in the play data's layout plus [`CHUNK_FEATURE`]. Each episode is one
/// segment labelled with the task's name when it succeeded and "other" when it did not, and
/// its task string is the task's name; every episode is a training episode of the split file,
/// so the dataset trains a policy as it is. With `cameras` (an image policy's), every frame
/// also stores each camera's view as play data does, rendered by replaying the episode from
/// its reset in `cfg` with the replay play data renders with (checked bit for bit against
/// the recorded states; in parallel over episodes), so an image student trains on it. Fails
/// before writing anything if `dir` exists (unless `overwrite`).
pub fn write_recorded(
    dir: &Path,
    cfg: &RolloutConfig,
    cameras: &[PlayCamera],
    episodes: &[RecordedEpisode],
    outcomes: &[EpisodeOutcome],
    overwrite: bool,
) -> Result<DatasetSummary> {
    let spec = with_cameras(
        state_spec().with_feature(FeatureSpec::int64(CHUNK_FEATURE, 1)),
        cameras,
    );
    let mut writer = DatasetWriter::create_with(dir, spec.clone(), WriteOptions { overwrite })
        .with_context(|| format!("cannot write rollouts at {}", dir.display()))?;
    let success = episodes
        .iter()
        .map(|ep| {
            outcomes
                .iter()
                .find(|o| o.episode == ep.episode)
                .map(|o| o.success)
                .with_context(|| format!("no outcome for recorded episode {}", ep.episode))
        })
        .collect::<Result<Vec<bool>>>()?;
    // A chunk of episodes is rendered (and PNG-encoded) at a time, then written in order.
    let chunk = rayon::current_num_threads().max(1) * 2;
    for (eps, success) in episodes.chunks(chunk).zip(success.chunks(chunk)) {
        let buffers = eps
            .par_iter()
            .zip(success)
            .map(|(ep, &success)| episode_buffer(&spec, cfg, cameras, ep, success))
            .collect::<Result<Vec<_>>>()?;
        for buf in &buffers {
            writer.add_episode(buf)?;
        }
    }
    let summary = writer.finish()?;
    disco_data::EpisodeSplit::all_train(episodes.len()).write(dir)?;
    Ok(summary)
}

/// One recorded episode as a dataset buffer (see [`write_recorded`]).
fn episode_buffer(
    spec: &DatasetSpec,
    cfg: &RolloutConfig,
    cameras: &[PlayCamera],
    ep: &RecordedEpisode,
    success: bool,
) -> Result<EpisodeBuffer> {
    let task = cfg.task.name();
    let mut buf = EpisodeBuffer::with_capacity(spec, task, ep.action.len());
    buf.begin_segment(if success { task } else { OTHER })?;
    let floats = |t: usize| -> [&[f32]; 3] { [&ep.proprio[t].0, &ep.scene[t].0, &ep.action[t]] };
    let chunk = |t: usize| [i64::from(ep.chunk[t])];
    if cameras.is_empty() {
        for t in 0..ep.action.len() {
            buf.push_frame_with(&floats(t), &[&chunk(t)])?;
        }
        return Ok(buf);
    }
    render_replayed(
        &format!("recorded episode {} of {task}", ep.episode),
        &episode_reset(cfg.task, cfg.seed, ep.episode),
        &ep.proprio,
        &ep.scene,
        &ep.action,
        cameras,
        |t, views| {
            buf.push_frame_with_images(&floats(t), &[&chunk(t)], views)?;
            Ok(())
        },
    )?;
    Ok(buf)
}
