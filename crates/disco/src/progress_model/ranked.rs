//! Completion-aware chunk choice: at every decision the policy draws K candidate chunks (each
//! from a noise stream of its own) and the one the progress model predicts completes the task
//! soonest is executed. With DynaGuide as the policy this is the research's completion-aware
//! teacher repair: the guidance proposes, the progress model disposes.

use std::ops::Range;

use anyhow::{bail, Context, Result};
use disco_data::{OBS_ENV_STATE, OBS_STATE};
use disco_sim::Task;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::model::ProgressModel;
use crate::env::EnvSpec;
use crate::rollout::{CameraFrames, ImageHistories, ObsBatch, Policy, PolicyIo};

/// How sharply the ranking chose: over every decision, the mean predicted completion of the
/// executed chunk, of all candidates, and of the gap between a decision's best and worst.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RankingStats {
    /// Decisions ranked (a row of a call is one).
    pub decisions: u64,
    pub candidates: usize,
    pub mean_chosen: f64,
    pub mean_candidate: f64,
    pub mean_spread: f64,
}

impl RankingStats {
    fn add(&mut self, scores: &[f32], chosen: f32) {
        let n = self.decisions as f64;
        let mean = |v: f64, x: f64| (v * n + x) / (n + 1.0);
        let (lo, hi) = scores
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &s| {
                (lo.min(s), hi.max(s))
            });
        let avg = scores.iter().map(|&s| f64::from(s)).sum::<f64>() / scores.len() as f64;
        self.mean_chosen = mean(self.mean_chosen, f64::from(chosen));
        self.mean_candidate = mean(self.mean_candidate, avg);
        self.mean_spread = mean(self.mean_spread, f64::from(hi - lo));
        self.decisions += 1;
    }
}

/// A policy whose every chunk is the best of `candidates` drawn from `inner`, ranked by a
/// progress model's prediction for one task.
pub struct RankedPolicy<'a> {
    inner: &'a mut dyn Policy,
    model: &'a ProgressModel,
    task: usize,
    candidates: usize,
    proprio: Range<usize>,
    scene: Range<usize>,
    stats: RankingStats,
    buffers: Buffers,
}

/// The expanded batch of one call (reused across calls).
#[derive(Default)]
struct Buffers {
    frames: Vec<f32>,
    episodes: Vec<u64>,
    rgb: Vec<Vec<u8>>,
    current: Vec<u8>,
    children: Vec<ChaCha8Rng>,
    actions: Vec<f32>,
    proprio: Vec<f32>,
    scene: Vec<f32>,
    /// One row's candidate scores.
    row: Vec<f32>,
}

/// Appends each of `rows` equal blocks of `data` `k` times.
fn repeat_rows<T: Copy>(data: &[T], rows: usize, k: usize, out: &mut Vec<T>) {
    out.clear();
    if rows == 0 {
        return;
    }
    for block in data.chunks_exact(data.len() / rows) {
        for _ in 0..k {
            out.extend_from_slice(block);
        }
    }
}

impl<'a> RankedPolicy<'a> {
    /// Ranks `inner`'s chunks for `task` in `env`'s observation frames. Fails when the model
    /// does not predict `task`, `candidates` is 0, or `env` lacks the proprio or scene the
    /// model reads (or has other widths).
    pub fn new(
        inner: &'a mut dyn Policy,
        model: &'a ProgressModel,
        task: Task,
        candidates: usize,
        env: &EnvSpec,
    ) -> Result<Self> {
        if candidates == 0 {
            bail!("candidates must be at least 1");
        }
        let Some(index) = model.task_index(task) else {
            bail!(
                "{}: the progress model does not predict {task} (it predicts {})",
                model.sidecar().display(),
                model
                    .config()
                    .tasks
                    .iter()
                    .map(Task::name)
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        };
        let range = |name: &str, dim: usize| -> Result<Range<usize>> {
            let r = env.feature_range(name).with_context(|| {
                format!("{} observes no `{name}` for the progress model", env.name)
            })?;
            if r.len() != dim {
                bail!(
                    "the progress model reads a {dim}-D `{name}`; {} observes {}",
                    env.name,
                    r.len()
                );
            }
            Ok(r)
        };
        let dims = model.dims();
        Ok(Self {
            proprio: range(OBS_STATE, dims.proprio)?,
            scene: range(OBS_ENV_STATE, dims.scene)?,
            inner,
            model,
            task: index,
            candidates,
            stats: RankingStats {
                candidates,
                ..Default::default()
            },
            buffers: Buffers::default(),
        })
    }

    /// The ranking's statistics so far.
    pub fn stats(&self) -> RankingStats {
        self.stats
    }
}

impl Policy for RankedPolicy<'_> {
    fn io(&self) -> PolicyIo {
        self.inner.io()
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let (rows, k) = (obs.rows(), self.candidates);
        let b = &mut self.buffers;
        repeat_rows(obs.frames, rows, k, &mut b.frames);
        repeat_rows(obs.episodes, rows, k, &mut b.episodes);
        b.rgb.resize_with(obs.images.rgb.len(), Vec::new);
        for (camera, out) in obs.images.rgb.iter().zip(&mut b.rgb) {
            repeat_rows(camera, rows, k, out);
        }
        if let Some(current) = &obs.current {
            repeat_rows(current.rgb, rows, k, &mut b.current);
        }
        // Candidate j of a row draws from a stream seeded by the row's own stream, so the
        // choice is a function of the episode's noise alone.
        b.children.clear();
        for rng in rngs.iter_mut() {
            for _ in 0..k {
                b.children.push(ChaCha8Rng::from_rng(&mut **rng));
            }
        }
        let expanded = ObsBatch {
            frames: &b.frames,
            horizon: obs.horizon,
            obs_dim: obs.obs_dim,
            episodes: &b.episodes,
            images: ImageHistories {
                cameras: obs.images.cameras,
                rgb: &b.rgb,
                renders: obs.images.renders,
            },
            current: obs.current.map(|c| CameraFrames {
                size: c.size,
                rgb: &b.current,
            }),
        };
        let mut child_refs: Vec<&mut ChaCha8Rng> = b.children.iter_mut().collect();
        b.actions.clear();
        self.inner
            .predict_action_chunk(&expanded, &mut child_refs, &mut b.actions)?;
        let per_row = b.actions.len() / (rows * k).max(1);
        let action_dim = self.model.dims().action;
        b.proprio.clear();
        b.scene.clear();
        for now in expanded.newest() {
            b.proprio.extend_from_slice(&now[self.proprio.clone()]);
            b.scene.extend_from_slice(&now[self.scene.clone()]);
        }
        let tasks = self.model.config().tasks.len();
        let scores = self
            .model
            .predict(&b.proprio, &b.scene, &b.actions, per_row / action_dim)?;
        let row = &mut b.row;
        for r in 0..rows {
            row.clear();
            row.extend((0..k).map(|j| scores[(r * k + j) * tasks + self.task]));
            // The first of equal scores: the candidate drawn first.
            let best = (1..k).fold(0, |best, j| if row[j] > row[best] { j } else { best });
            self.stats.add(row, row[best]);
            let c = r * k + best;
            out.extend_from_slice(&b.actions[c * per_row..(c + 1) * per_row]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use disco_nn::{cpu_device, HostTensor, LinearNormalizer, MlpConfig, TensorMap};
    use disco_sim::{ACTION_DIM, PROPRIO_DIM, SCENE_DIM};
    use rand::Rng;

    use super::*;
    use crate::dynamics::DynamicsNormalizers;
    use crate::env::{Environment, Playtable};
    use crate::progress_model::model::{InputDims, ProgressModelConfig};
    use crate::progress_model::ProgressModel;

    const EXECUTED: usize = 4;

    /// Maps each dimension to itself (limits at ±1).
    fn identity(dim: usize) -> LinearNormalizer {
        let data: Vec<f32> = [vec![-1.0; dim], vec![1.0; dim]].concat();
        LinearNormalizer::fit_limits(&data, dim)
    }

    /// A progress model for drawer_open alone, one linear layer: `sign` × the sum of the
    /// chunk's first action dimension (the model's view: "moving +x completes it").
    fn model(sign: f32) -> ProgressModel {
        let config = ProgressModelConfig {
            tasks: vec![Task::DrawerOpen],
            chunk: EXECUTED,
            hidden: Vec::new(),
            ..Default::default()
        };
        let dims = InputDims {
            proprio: PROPRIO_DIM,
            scene: SCENE_DIM,
            action: ACTION_DIM,
        };
        let width = config.mlp(dims).input;
        let mut weight = vec![0.0; width];
        for step in 0..EXECUTED {
            weight[PROPRIO_DIM + SCENE_DIM + step * ACTION_DIM] = sign;
        }
        let mut tensors = TensorMap::new();
        tensors.insert("net.0.weight", HostTensor::new(vec![1, width], weight));
        tensors.insert("net.0.bias", HostTensor::new(vec![1], vec![0.0]));
        let device = cpu_device();
        let net =
            disco_nn::Mlp::from_tensors(&config.mlp(dims), &tensors, "net.", &device).unwrap();
        assert_eq!(config.mlp(dims), MlpConfig::new(width, Vec::new(), 1));
        let normalizers = DynamicsNormalizers {
            proprio: identity(PROPRIO_DIM),
            scene: Some(identity(SCENE_DIM)),
            action: identity(ACTION_DIM),
        };
        ProgressModel::from_parts(net, config, dims, normalizers, "test".into(), 0, &device)
    }

    /// Of each pair of candidates, the first moves −x and the second +x; each draws from its
    /// stream first (so the streams are used as a real policy uses them).
    struct TwoChunks;

    impl Policy for TwoChunks {
        fn io(&self) -> PolicyIo {
            PolicyIo::state(1, EXECUTED)
        }

        fn predict_action_chunk(
            &mut self,
            obs: &ObsBatch<'_>,
            rngs: &mut [&mut ChaCha8Rng],
            out: &mut Vec<f32>,
        ) -> Result<()> {
            assert_eq!(rngs.len(), obs.rows());
            for (i, rng) in rngs.iter_mut().enumerate() {
                let jitter: f32 = rng.random_range(0.0..0.01);
                let x = if i % 2 == 0 { -0.5 } else { 0.5 };
                for _ in 0..EXECUTED {
                    let mut action = [jitter; ACTION_DIM];
                    action[0] = x;
                    out.extend_from_slice(&action);
                }
            }
            Ok(())
        }
    }

    fn chosen_x(sign: f32) -> (Vec<f32>, RankingStats) {
        let model = model(sign);
        let mut inner = TwoChunks;
        let mut ranked =
            RankedPolicy::new(&mut inner, &model, Task::DrawerOpen, 2, &Playtable::SPEC).unwrap();
        let dim = Playtable::SPEC
            .features
            .iter()
            .map(|f| f.dim)
            .sum::<usize>();
        let frames = vec![0.1; 3 * dim];
        let episodes = [0, 1, 2];
        let mut streams: Vec<ChaCha8Rng> = (0..3).map(ChaCha8Rng::seed_from_u64).collect();
        let mut rngs: Vec<&mut ChaCha8Rng> = streams.iter_mut().collect();
        let mut out = Vec::new();
        ranked
            .predict_action_chunk(
                &ObsBatch::state(&frames, 1, dim, &episodes),
                &mut rngs,
                &mut out,
            )
            .unwrap();
        assert_eq!(out.len(), 3 * EXECUTED * ACTION_DIM, "one chunk per row");
        let x = out.chunks(ACTION_DIM).map(|a| a[0]).collect();
        (x, ranked.stats())
    }

    #[test]
    fn the_ranking_executes_the_chunk_predicted_to_complete_the_task() {
        let (x, stats) = chosen_x(1.0);
        assert!(x.iter().all(|&x| x == 0.5), "{x:?}");
        assert_eq!(stats.decisions, 3);
        assert!(stats.mean_chosen > stats.mean_candidate);
        assert!(stats.mean_spread > 0.5, "{stats:?}");
        // The model's opposite view picks the other chunk.
        let (x, _) = chosen_x(-1.0);
        assert!(x.iter().all(|&x| x == -0.5), "{x:?}");
    }

    #[test]
    fn a_task_the_model_does_not_predict_is_refused() {
        let model = model(1.0);
        let mut inner = TwoChunks;
        let err = RankedPolicy::new(&mut inner, &model, Task::SwitchOn, 2, &Playtable::SPEC)
            .err()
            .unwrap();
        assert!(
            err.to_string().contains("does not predict switch_on"),
            "{err}"
        );
    }
}
