//! Training data for the policy: observation rows built from the dataset's features, the two
//! normalizers fitted on the training episodes, and batches of windows from disco-data's
//! `SequenceSampler` (the reference's edge padding), visited in a seeded epoch order
//! ([`crate::training`]).

use std::path::Path;

use anyhow::{bail, Context, Result};
use disco_data::{Dataset, EpisodeSplit, SequenceSampler};
use disco_nn::LinearNormalizer;
use serde::{Deserialize, Serialize};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::config::{PolicyConfig, TaskCondition};
use super::obs_encoder::{push_unit_chw, read_camera_frames};

/// The policy's two normalizers ("limits" mode), stored in every checkpoint and never refitted
/// at load: `obs` for the concatenated observation row, `action` for the action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizers {
    pub obs: LinearNormalizer,
    pub action: LinearNormalizer,
}

/// The training episodes listed in the dataset's split file (written by `disco play`); the
/// policy reads nothing else of it, so a split without held-out episodes will do.
pub fn read_train_episodes(root: &Path) -> Result<Vec<usize>> {
    Ok(EpisodeSplit::read(root)?.train)
}

/// One row per frame of the features named in `names`, concatenated in that order.
pub(super) fn feature_rows<S: AsRef<str>>(
    dataset: &Dataset,
    names: &[S],
) -> Result<(Vec<f32>, usize)> {
    let views = names
        .iter()
        .map(|n| dataset.require_f32(n.as_ref()))
        .collect::<disco_data::Result<Vec<_>>>()?;
    let dim: usize = views.iter().map(|v| v.dim()).sum();
    let mut rows = Vec::with_capacity(dataset.num_frames() * dim);
    for frame in 0..dataset.num_frames() {
        for view in &views {
            rows.extend_from_slice(view.row(frame));
        }
    }
    Ok((rows, dim))
}

/// The observation width of `features` in `dataset` (what a policy config must match).
pub fn feature_dim<S: AsRef<str>>(dataset: &Dataset, features: &[S]) -> Result<usize> {
    features
        .iter()
        .map(|n| Ok(dataset.require_f32(n.as_ref())?.dim()))
        .sum()
}

/// The dataset's frames, normalised, and the windows over the training episodes.
pub struct TrainingData {
    obs: Vec<f32>,
    actions: Vec<f32>,
    obs_dim: usize,
    action_dim: usize,
    n_obs_steps: usize,
    sampler: SequenceSampler,
    /// For a task-conditioned policy: its vectors and, per frame, which one a window ending
    /// its history there is paired with.
    condition: Option<(Vec<Vec<f32>>, Vec<usize>)>,
    /// For an image policy, per camera: its `(height, width)` and every frame's RGB bytes
    /// (decoded once, so a batch only copies; 21 KB a frame at 84 px).
    cameras: Vec<((usize, usize), Vec<u8>)>,
}

impl TrainingData {
    /// Loads `episodes` of `dataset` for `config`; fits the normalizers on those episodes'
    /// frames unless `normalizers` are given (a resumed run keeps its checkpoint's).
    pub fn new(
        dataset: &Dataset,
        episodes: &[usize],
        config: &PolicyConfig,
        normalizers: Option<Normalizers>,
    ) -> Result<(Self, Normalizers)> {
        let (mut obs, obs_dim) = feature_rows(dataset, &config.obs_features)?;
        let (mut actions, action_dim) =
            feature_rows(dataset, std::slice::from_ref(&config.action_feature))?;
        if (obs_dim, action_dim) != (config.lowdim_dim(), config.action_dim()) {
            bail!(
                "{}: observation {:?} is {obs_dim}-D and action `{}` {action_dim}-D, \
                 but the policy expects {} and {}",
                dataset.root().display(),
                config.obs_features,
                config.action_feature,
                config.lowdim_dim(),
                config.action_dim()
            );
        }
        let sampler = SequenceSampler::for_policy(
            dataset,
            episodes,
            config.horizon,
            config.n_obs_steps,
            config.n_action_steps,
        )?;
        if sampler.is_empty() {
            bail!(
                "{}: the {} training episodes give no window of {} steps",
                dataset.root().display(),
                episodes.len(),
                config.horizon
            );
        }
        let normalizers = match normalizers {
            Some(n) => n,
            None => {
                let fit = |rows: &[f32], dim: usize| {
                    let mut train = Vec::new();
                    for &e in episodes {
                        let ep = &dataset.episodes()[e];
                        train.extend_from_slice(&rows[ep.start * dim..ep.end * dim]);
                    }
                    LinearNormalizer::fit_limits(&train, dim)
                };
                Normalizers {
                    obs: fit(&obs, obs_dim),
                    action: fit(&actions, action_dim),
                }
            }
        };
        if (normalizers.obs.dim(), normalizers.action.dim()) != (obs_dim, action_dim) {
            bail!(
                "the stored normalizers are {}-D / {}-D, the data {obs_dim}-D / {action_dim}-D",
                normalizers.obs.dim(),
                normalizers.action.dim()
            );
        }
        normalizers.obs.normalize_in_place(&mut obs);
        normalizers.action.normalize_in_place(&mut actions);
        let condition = match &config.task_condition {
            None => None,
            Some(c) => Some((c.vectors.clone(), frame_conditions(dataset, episodes, c)?)),
        };
        let cameras = config
            .modality
            .cameras()
            .iter()
            .map(|c| (c.encoder.height, c.encoder.width))
            .zip(read_camera_frames(dataset, config)?)
            .collect();
        let data = Self {
            cameras,
            obs,
            actions,
            obs_dim,
            action_dim,
            n_obs_steps: config.n_obs_steps,
            sampler,
            condition,
        };
        Ok((data, normalizers))
    }

    /// For an image policy, each camera's observation frames of the windows whose `frames`
    /// [`batch`](Self::batch) wrote, as [`push_unit_chw`] values `[B·To, 3, H, W]` into
    /// `images[c]` (resized to the cameras, buffers reused), with each camera's `(H, W)`.
    pub fn images(&self, frames: &[usize], images: &mut Vec<Vec<f32>>) -> Vec<(usize, usize)> {
        images.resize_with(self.cameras.len(), Vec::new);
        for (((h, w), rgb), out) in self.cameras.iter().zip(images.iter_mut()) {
            let size = h * w * 3;
            out.clear();
            for window in frames.chunks_exact(self.sampler.horizon()) {
                for &f in &window[..self.n_obs_steps] {
                    push_unit_chw(&rgb[f * size..(f + 1) * size], out);
                }
            }
        }
        self.cameras.iter().map(|(size, _)| *size).collect()
    }

    /// Number of training windows (one epoch).
    pub fn num_windows(&self) -> usize {
        self.sampler.len()
    }

    /// Writes the normalised batch of `window_ids`: the condition `[B, To·obs_dim]`
    /// (time-major) into `cond` and the actions `[B, horizon, action_dim]` into `actions`;
    /// the windows' frames go to `frames`. For an image policy `cond` holds the low-dim rows
    /// alone (`[B·To, L]`, the same values) and [`images`](Self::images) the rest.
    pub fn batch(
        &self,
        window_ids: &[usize],
        frames: &mut Vec<usize>,
        cond: &mut Vec<f32>,
        actions: &mut Vec<f32>,
    ) {
        frames.clear();
        cond.clear();
        actions.clear();
        self.sampler
            .gather(window_ids, frames)
            .expect("window ids come from this sampler");
        let (od, ad) = (self.obs_dim, self.action_dim);
        for window in frames.chunks_exact(self.sampler.horizon()) {
            for &f in &window[..self.n_obs_steps] {
                cond.extend_from_slice(&self.obs[f * od..(f + 1) * od]);
            }
            if let Some((vectors, per_frame)) = &self.condition {
                cond.extend_from_slice(&vectors[per_frame[window[self.n_obs_steps - 1]]]);
            }
            for &f in window {
                actions.extend_from_slice(&self.actions[f * ad..(f + 1) * ad]);
            }
        }
    }
}

/// Per frame of `dataset`, the index of the condition vector its episode trains with: its
/// task's, or for the shuffled control one drawn for the episode from a generator seeded by
/// the episode's index (fixed across runs, independent of the task). Frames outside
/// `episodes` get 0 and are never in a window.
fn frame_conditions(
    dataset: &Dataset,
    episodes: &[usize],
    condition: &TaskCondition,
) -> Result<Vec<usize>> {
    let mut per_frame = vec![0; dataset.num_frames()];
    for &e in episodes {
        let ep = &dataset.episodes()[e];
        let task = &dataset.tasks()[dataset.task_index()[ep.start] as usize];
        let own = condition.index(task).with_context(|| {
            format!(
                "{}: episode {e}'s task {task:?} is not among the condition's tasks {:?}",
                dataset.root().display(),
                condition.tasks
            )
        })?;
        let index = if condition.shuffled {
            ChaCha8Rng::seed_from_u64(e as u64).random_range(0..condition.tasks.len())
        } else {
            own
        };
        per_frame[ep.start..ep.end].fill(index);
    }
    Ok(per_frame)
}

/// What a random stream of a policy run is for; each purpose has its own key.
#[derive(Clone, Copy, Debug)]
#[repr(u64)]
pub(super) enum Purpose {
    /// The window permutation of one epoch.
    Shuffle = 1,
    /// The diffusion timesteps and noise of one update.
    Noise = 2,
}

impl crate::training::Purpose for Purpose {
    /// None: the policy's streams were keyed on the seed and the purpose alone before the
    /// dynamics model had streams of its own, and its checkpoints resume on those keys.
    const DOMAIN: [u8; 8] = [0; 8];
    const SHUFFLE: Self = Purpose::Shuffle;

    fn id(self) -> u64 {
        self as u64
    }
}

#[cfg(test)]
mod tests {
    use disco_data::{DatasetSpec, DatasetWriter, FeatureSpec};

    use super::*;

    /// Episodes of 3 frames, episode `e` with task `tasks[e]`.
    fn dataset(dir: &Path, tasks: &[&str]) -> Dataset {
        let spec = DatasetSpec::new(10).with_feature(FeatureSpec::float32("x", 1));
        let mut writer = DatasetWriter::create(dir, spec).unwrap();
        for &task in tasks {
            let mut buf = writer.new_episode(task);
            for t in 0..3 {
                buf.push_frame(&[&[t as f32]]).unwrap();
            }
            writer.add_episode(&buf).unwrap();
        }
        writer.finish().unwrap();
        Dataset::open(dir).unwrap()
    }

    #[test]
    fn episodes_train_with_their_tasks_vector_or_a_random_one_when_shuffled() {
        let tmp = tempfile::tempdir().unwrap();
        let names = ["b", "a", "b", "a", "a", "b", "a", "b"];
        let data = dataset(tmp.path(), &names);
        let episodes: Vec<usize> = (0..names.len()).collect();
        let mut c = TaskCondition::task_id(vec!["a".into(), "b".into()], false);
        let own = frame_conditions(&data, &episodes, &c).unwrap();
        let truth: Vec<usize> = names
            .iter()
            .flat_map(|n| [usize::from(*n == "b"); 3])
            .collect();
        assert_eq!(own, truth);
        c.shuffled = true;
        let shuffled = frame_conditions(&data, &episodes, &c).unwrap();
        assert_eq!(shuffled, frame_conditions(&data, &episodes, &c).unwrap());
        assert!(shuffled.chunks(3).all(|e| e.iter().all(|&i| i == e[0])));
        assert_ne!(
            shuffled, truth,
            "8 episodes: some draw another task's vector"
        );
        let unknown = TaskCondition::task_id(vec!["a".into()], false);
        let err = frame_conditions(&data, &episodes, &unknown).unwrap_err();
        assert!(err.to_string().contains("task \"b\""), "{err}");
    }
}
