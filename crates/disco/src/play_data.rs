//! `disco play`: scripted play data written as a LeRobot v3 dataset, plus goal examples.
//!
//! Episodes come from [`disco_sim::play::play_episode`]; each one is an independent RNG stream,
//! so they are generated in parallel (rayon) in chunks and written in order, and the dataset is
//! the same whatever the thread count. A seeded split holds out a fraction of the episodes:
//! goal examples (the final frames of success segments, DynaGuide's guidance targets) are drawn
//! only from it, and later stages train only on the rest. The split is saved beside the data.
//!
//! With cameras (`disco play --camera static,gripper`), each episode is rendered on the worker
//! that generated it: its recorded actions are replayed from the same reset in a fresh
//! playtable (simulation costs ~0.1 ms a frame, rendering 1–6 ms, so replaying is cheap next to
//! it), every replayed state is checked to equal the recorded one bit for bit, and each camera
//! renders the frame before its action is applied, as the state columns are observed. The
//! PNG encoding runs on the worker too. The state, action and segment columns are those of the
//! same run without cameras: rendering reads the simulation and never feeds back into it.

use std::path::PathBuf;

use anyhow::{bail, Result};
use disco_data::{
    DatasetSpec, DatasetSummary, DatasetWriter, EpisodeBuffer, EpisodeSplit, GoalExamples,
    WriteOptions,
};
use disco_sim::play::{play_episode, PlayConfig, PlayEpisode, OTHER};
use disco_sim::{rng_for, sample_reset};
use rayon::prelude::*;

use crate::recording::{play_spec, render_replayed, segment_labels, PlayCamera};

/// The task string of every play episode (play is undirected).
pub const PLAY_TASK: &str = "play";
/// File (under the dataset root) holding the episode split ([`EpisodeSplit`]).
pub use disco_data::SPLIT_FILE;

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

impl PlayArgs {
    /// `disco play`'s defaults: 400 episodes of the default skills, seed 0, a fifth held out,
    /// 20 goal examples per behaviour.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            episodes: 400,
            seed: 0,
            heldout: 0.2,
            goal_examples: 20,
            overwrite: false,
            config: PlayConfig::default(),
        }
    }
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

/// Episode `index` of `ep` as a dataset buffer, with its camera frames rendered by replaying
/// its actions (see the module docs).
fn episode_buffer(
    spec: &DatasetSpec,
    ep: &PlayEpisode,
    cameras: &[PlayCamera],
    seed: u64,
    index: usize,
) -> Result<EpisodeBuffer> {
    let mut buf = EpisodeBuffer::with_capacity(spec, PLAY_TASK, ep.len());
    if cameras.is_empty() {
        for seg in &ep.segments {
            buf.begin_segment(&seg.label)?;
            for t in seg.start..seg.end {
                buf.push_frame(&[&ep.proprio[t].0, &ep.scene[t].0, &ep.action[t]])?;
            }
        }
        return Ok(buf);
    }
    // The frames are rendered in order, so the segments must tile the episode.
    let mut covered = 0;
    for seg in &ep.segments {
        if seg.start != covered {
            bail!(
                "play episode {index}: segment at frame {} does not follow frame {covered}",
                seg.start
            );
        }
        covered = seg.end;
    }
    if covered != ep.len() {
        bail!(
            "play episode {index}: its segments cover {covered} of {} frames",
            ep.len()
        );
    }
    // The reset `play_episode` starts from (the first draw of the episode's RNG stream).
    let reset = sample_reset(None, &mut rng_for(seed, index as u64));
    let mut segments = ep.segments.iter().peekable();
    render_replayed(
        &format!("play episode {index}"),
        &reset,
        &ep.proprio,
        &ep.scene,
        &ep.action,
        cameras,
        |t, views| {
            while let Some(seg) = segments.next_if(|s| s.start == t) {
                buf.begin_segment(&seg.label)?;
            }
            buf.push_frame_with_images(
                &[&ep.proprio[t].0, &ep.scene[t].0, &ep.action[t]],
                &[],
                views,
            )?;
            Ok(())
        },
    )?;
    Ok(buf)
}

/// Generates and writes the play dataset, then the split and the goal examples.
pub fn write_play_dataset(args: &PlayArgs) -> Result<PlaySummary> {
    write_play_dataset_with_cameras(args, &[])
}

/// [`write_play_dataset`], with every frame also rendered by `cameras` and stored as their
/// image features (see [`play_spec`]); no cameras is exactly [`write_play_dataset`].
pub fn write_play_dataset_with_cameras(
    args: &PlayArgs,
    cameras: &[PlayCamera],
) -> Result<PlaySummary> {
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
    let spec = play_spec(cameras);
    // Fails here, before any simulation, when the output is unwritable or already a dataset
    // (or, with --overwrite, is something else than a dataset or an empty directory: that is
    // never replaced, and its error names the directory already).
    let mut writer =
        DatasetWriter::create_with(&args.out, spec.clone(), options).map_err(|e| match e {
            e @ disco_data::DataError::NotADataset { .. } => anyhow::Error::new(e),
            e => anyhow::Error::new(e)
                .context(format!("cannot write a dataset at {}", args.out.display())),
        })?;
    let pb = crate::progress::Progress::new(args.episodes as u64, "episodes");
    let labels = segment_labels();
    let mut counts = vec![0usize; labels.len()];
    // Episodes are generated (and rendered) a chunk at a time and written in order; with
    // cameras a chunk holds its PNG frames in memory, so it is smaller.
    let per_thread = if cameras.is_empty() { 4 } else { 2 };
    let chunk = rayon::current_num_threads().max(1) * per_thread;
    for start in (0..args.episodes).step_by(chunk) {
        let end = (start + chunk).min(args.episodes);
        let episodes: Vec<(Vec<String>, EpisodeBuffer)> = (start..end)
            .into_par_iter()
            .map(|i| -> Result<_> {
                let ep = play_episode(&args.config, args.seed, i as u64)?;
                let buf = episode_buffer(&spec, &ep, cameras, args.seed, i)?;
                pb.inc(1);
                Ok((ep.segments.into_iter().map(|s| s.label).collect(), buf))
            })
            .collect::<Result<_>>()?;
        for (segment_labels, buf) in &episodes {
            for label in segment_labels {
                counts[labels
                    .iter()
                    .position(|l| l == label)
                    .expect("label in vocabulary")] += 1;
            }
            writer.add_episode(buf)?;
        }
    }
    drop(pb);
    let dataset = writer.finish()?;

    let split = EpisodeSplit::new(args.episodes, args.heldout, args.seed)?;
    split.write(&args.out)?;
    let data = disco_data::Dataset::open(&args.out)?;
    let mut goal_labels = Vec::new();
    let mut skipped = Vec::new();
    for label in labels.iter().filter(|l| l.as_str() != OTHER) {
        let available = data
            .segments()
            .iter()
            .filter(|s| {
                split.heldout.binary_search(&s.episode).is_ok()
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
        GoalExamples::select(&data, &split.heldout, &refs, args.goal_examples, args.seed)?
            .save_in(&args.out)?;
    }
    Ok(PlaySummary {
        dataset,
        heldout_episodes: split.heldout.len(),
        goal_labels,
        goal_labels_skipped: skipped,
        label_counts: labels.into_iter().zip(counts).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overwrite_replaces_only_a_dataset_and_stale_temporaries_go() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path().join("play");
        let args = |overwrite| PlayArgs {
            out: out.clone(),
            episodes: 2,
            seed: 0,
            heldout: 0.5,
            goal_examples: 1,
            overwrite,
            config: PlayConfig::default(),
        };
        // What a `disco play` killed mid-write leaves beside its output (pid_max is at most
        // 2^22 on Linux, so that process is gone).
        let stale = root.path().join(".play.tmp-999999999-0");
        std::fs::create_dir_all(stale.join("data/chunk-000")).unwrap();
        write_play_dataset(&args(false)).unwrap();
        assert!(
            !stale.exists(),
            "the killed run's temporary directory is left"
        );
        write_play_dataset(&args(true)).unwrap();
        let names: Vec<_> = std::fs::read_dir(root.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["play"]);
        // A directory that is not a dataset is refused, in one line naming it, and kept.
        std::fs::remove_file(out.join(disco_data::INFO_PATH)).unwrap();
        let err = format!("{:#}", write_play_dataset(&args(true)).unwrap_err());
        assert!(
            err.starts_with(&format!(
                "{} is not a dataset: refusing to overwrite it",
                out.display()
            )) && !err.contains('\n'),
            "{err}"
        );
        assert!(out.join(SPLIT_FILE).is_file());
    }
}
