//! Recorded rollouts written as a dataset, so rollouts can become training data (DiSCo's
//! teacher trajectories) or be inspected with the same tools as play data.

use std::path::Path;

use anyhow::{Context, Result};
use disco_data::{
    DatasetSpec, DatasetSummary, DatasetWriter, EpisodeBuffer, FeatureSpec, WriteOptions,
};
use disco_sim::play::OTHER;
use rayon::prelude::*;

use super::engine::RolloutConfig;
use super::outcome::{EpisodeOutcome, RecordedEpisode};
use crate::env::{CameraView, EnvTask, Environment};
use crate::recording::{render_views, with_cameras};

/// The int64 column holding, per frame, the index (within its episode) of the policy chunk
/// the frame's action came from.
pub const CHUNK_FEATURE: &str = "rollout.chunk";

/// Writes `episodes` (with their `outcomes`, matched by episode number) of the cell `cfg` as
/// a dataset at `dir` in the environment's layout ([`Environment::dataset_spec`]) plus
/// [`CHUNK_FEATURE`]. Each episode is one segment labelled with the task's name when it
/// succeeded and "other" when it did not, and its task string is the task's name; every
/// episode is a training episode of the split file, so the dataset trains a policy as it is.
/// With `cameras` (an image policy's), every frame also stores each camera's view as play data
/// does, rendered by replaying the episode from its start in `cfg` (checked bit for bit
/// against the recorded states; in parallel over episodes), so an image student trains on it.
/// Fails before writing anything if `dir` exists (unless `overwrite`).
pub fn write_recorded<T: EnvTask>(
    dir: &Path,
    cfg: &RolloutConfig<T>,
    cameras: &[CameraView],
    episodes: &[RecordedEpisode],
    outcomes: &[EpisodeOutcome],
    overwrite: bool,
) -> Result<DatasetSummary> {
    let spec = with_cameras(
        T::Env::dataset_spec().with_feature(FeatureSpec::int64(CHUNK_FEATURE, 1)),
        &T::Env::SPEC,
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
fn episode_buffer<T: EnvTask>(
    spec: &DatasetSpec,
    cfg: &RolloutConfig<T>,
    cameras: &[CameraView],
    ep: &RecordedEpisode,
    success: bool,
) -> Result<EpisodeBuffer> {
    let task = cfg.task.name();
    let mut buf = EpisodeBuffer::with_capacity(spec, task, ep.len());
    buf.begin_segment(if success { task } else { OTHER })?;
    let features = T::Env::SPEC.feature_ranges();
    let mut floats: Vec<&[f32]> = Vec::with_capacity(features.len() + 1);
    let mut push = |buf: &mut EpisodeBuffer, t: usize, views: &[disco_data::ImageView<'_>]| {
        let frame = ep.frame(t);
        floats.clear();
        floats.extend(features.iter().map(|r| &frame[r.clone()]));
        floats.push(ep.action(t));
        buf.push_frame_with_images(&floats, &[&[i64::from(ep.chunk[t])]], views)
    };
    if cameras.is_empty() {
        for t in 0..ep.len() {
            push(&mut buf, t, &[])?;
        }
        return Ok(buf);
    }
    render_views(
        &format!("recorded episode {} of {task}", ep.episode),
        cfg.episode_start(ep.episode),
        &ep.obs,
        &ep.action,
        cameras,
        |t, views| Ok(push(&mut buf, t, views)?),
    )?;
    Ok(buf)
}
