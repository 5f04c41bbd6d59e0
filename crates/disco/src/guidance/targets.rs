//! Guidance targets from goal examples.

use anyhow::{bail, Context, Result};
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::{Dataset, GoalExamples, GoalSegment};
use disco_nn::burn;
use disco_sim::Task;

use super::score::score;
use crate::dynamics::{TrainedDynamics, ACTION_FEATURE, PROPRIO_FEATURE, SCENE_FEATURE};
use crate::visual::TokenCache;

/// Success segments used per behaviour, as the reference's `*_20.hdf5` example files.
pub const DEFAULT_MAX_EXAMPLES: usize = 20;

/// The guidance targets of one objective: predictions `[N, S]` of positive goals and `[K, S]`
/// of negative ones (possibly none), flattened, in the dynamics model's normalised output
/// space.
#[derive(Clone, Debug, PartialEq)]
pub struct GoalTargets {
    dim: usize,
    positives: Vec<f32>,
    negatives: Vec<f32>,
}

impl GoalTargets {
    /// Targets from explicit predictions (`dim` values per row; at least one positive).
    pub fn new(dim: usize, positives: Vec<f32>, negatives: Vec<f32>) -> Result<Self> {
        if dim == 0 || positives.is_empty() {
            bail!("guidance needs at least one positive target of positive width");
        }
        if !positives.len().is_multiple_of(dim) || !negatives.len().is_multiple_of(dim) {
            bail!(
                "{} positive and {} negative values are not rows of {dim}",
                positives.len(),
                negatives.len()
            );
        }
        Ok(Self {
            dim,
            positives,
            negatives,
        })
    }

    /// The targets of `label` (at most `max_examples` of its segments, in the set's order)
    /// with the examples of `negatives` (at most `max_examples` each) as negative targets.
    /// An unknown label is an error naming the set's labels.
    pub fn from_examples(
        dynamics: &TrainedDynamics,
        dataset: &Dataset,
        examples: &GoalExamples,
        label: &str,
        negatives: &[String],
        max_examples: usize,
    ) -> Result<Self> {
        if max_examples == 0 {
            bail!("at least one goal example per behaviour is needed");
        }
        let segments = |label: &str| -> Result<&[GoalSegment]> {
            let s = examples.get(label).with_context(|| {
                let known: Vec<&str> = examples.labels.iter().map(|l| l.label.as_str()).collect();
                format!(
                    "no goal examples for '{label}' (the set has: {})",
                    known.join(", ")
                )
            })?;
            Ok(&s[..s.len().min(max_examples)])
        };
        let positives = final_state_predictions(dynamics, dataset, segments(label)?)?;
        let mut negative = Vec::new();
        for n in negatives {
            negative.extend(final_state_predictions(dynamics, dataset, segments(n)?)?);
        }
        Self::new(
            dynamics.config().tokens.prediction_dim(),
            positives,
            negative,
        )
    }

    /// Width of one target (the flattened prediction).
    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn num_positives(&self) -> usize {
        self.positives.len() / self.dim
    }

    pub fn num_negatives(&self) -> usize {
        self.negatives.len() / self.dim
    }

    /// Positive targets, `[N, dim]` row-major.
    pub fn positives(&self) -> &[f32] {
        &self.positives
    }

    /// Negative targets, `[K, dim]` row-major (empty: no negative term).
    pub fn negatives(&self) -> &[f32] {
        &self.negatives
    }

    /// The positive targets `[N, dim]` and the negative ones `[K, dim]` (none without
    /// negatives) as tensors on `device`.
    pub fn tensors(&self, device: &Device) -> (Tensor<2>, Option<Tensor<2>>) {
        let rows = |v: &[f32]| {
            Tensor::<2>::from_data(
                TensorData::new(v.to_vec(), [v.len() / self.dim, self.dim]),
                device,
            )
        };
        let negatives = (!self.negatives.is_empty()).then(|| rows(&self.negatives));
        (rows(&self.positives), negatives)
    }

    /// [`score`] of `z_hat` (`[B, dim]`) against these targets, on `z_hat`'s device (so the
    /// result is on the tape when `z_hat` is).
    pub fn score_tensor(&self, z_hat: Tensor<2>, alpha: f32) -> Tensor<1> {
        let (positives, negatives) = self.tensors(&z_hat.device());
        score(z_hat, positives, negatives, alpha)
    }

    /// `G` of host predictions `z_hat` (`[B, dim]` row-major), one value per row.
    ///
    /// # Panics
    /// If `z_hat` is not whole rows.
    pub fn score(&self, z_hat: &[f32], alpha: f32) -> Vec<f32> {
        assert!(
            !z_hat.is_empty() && z_hat.len().is_multiple_of(self.dim),
            "{} values are not rows of {}",
            z_hat.len(),
            self.dim
        );
        // On the host on purpose: host predictions in, host scores out.
        let z = Tensor::<2>::from_data(
            TensorData::new(z_hat.to_vec(), [z_hat.len() / self.dim, self.dim]),
            &Device::flex(),
        );
        self.score_tensor(z, alpha)
            .into_data()
            .try_into_vec_as()
            .expect("f32 scores")
    }
}

/// `h(s_T, a_T × horizon)` for each segment, `s_T` its last frame and `a_T` that frame's
/// action (the reference's `pad_mode="repeat"` at `get_labeled_item(idx − 1)`): `[N, S]`.
/// An image model's `s_T` is the frame's patch tokens from the dataset's [`TokenCache`]
/// (built with the model's encoder if the dataset has none yet).
fn final_state_predictions(
    dynamics: &TrainedDynamics,
    dataset: &Dataset,
    segments: &[GoalSegment],
) -> Result<Vec<f32>> {
    let proprio = dataset.require_f32(PROPRIO_FEATURE)?;
    let action = dataset.require_f32(ACTION_FEATURE)?;
    let horizon = dynamics.config().tokens.horizon;
    let (mut p, mut a, mut last_frames) = (Vec::new(), Vec::new(), Vec::new());
    for seg in segments {
        let last = seg.final_frame();
        if last >= dataset.num_frames() {
            bail!(
                "goal segment {} ends at frame {last}, past the dataset's {} frames",
                seg.segment_index,
                dataset.num_frames()
            );
        }
        p.extend_from_slice(proprio.row(last));
        for _ in 0..horizon {
            a.extend_from_slice(action.row(last));
        }
        last_frames.push(last);
    }
    let context = || format!("predicting the goal states of {}", dataset.root().display());
    match (dynamics.encoder(), dynamics.encoder_record()) {
        (Some(encoder), Some(record)) => {
            let cache = TokenCache::open_or_build(dataset, &record.camera, encoder)?;
            let (mut tokens, mut scratch) = (Vec::new(), Vec::new());
            for &last in &last_frames {
                cache.read_frame(last, &mut tokens, &mut scratch)?;
            }
            dynamics
                .predict_from_tokens(&p, &tokens, &a)
                .with_context(context)
        }
        _ => {
            let scene = dataset.require_f32(SCENE_FEATURE)?;
            let s: Vec<f32> = last_frames
                .iter()
                .flat_map(|&f| scene.row(f).iter().copied())
                .collect();
            dynamics.predict(&p, &s, &a).with_context(context)
        }
    }
}

/// The articulated behaviours other than `task` that have goal examples in `examples`, by
/// name: the negative targets of `--other-negatives`.
pub fn other_behaviours(task: Task, examples: &GoalExamples) -> Vec<String> {
    Task::ARTICULATED
        .iter()
        .filter(|t| **t != task && examples.get(t.name()).is_some())
        .map(|t| t.name().to_string())
        .collect()
}
