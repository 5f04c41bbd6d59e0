//! Held-out prediction error of a dynamics model against the copy-the-current-state baseline.
//!
//! Errors are mean squared errors in the space the model is trained in (the normalised scene,
//! "limits": each dimension's training range maps to [−1, 1]; or the raw patch tokens), over
//! every frame of the held-out episodes, with the clean (un-noised) action chunk. The baseline
//! predicts that the observation at the end of the segment is the current one. Because most
//! entities do not move in most segments, each entity of a state model is also scored on the
//! frames where it does change by the segment's end (by more than [`CHANGE_THRESHOLD`] in some
//! dimension), where the baseline is uninformative and the model has to predict the outcome.

use anyhow::Result;
use burn::tensor::{Device, Tensor, TensorData};
use disco_nn::burn;
use disco_nn::{DropoutMasks, DynamicsModel};
use serde::{Deserialize, Serialize};

use super::data::{DynamicsData, HostBatch};

/// A normalised change above which an entity counts as moved by the segment's end (1 % of
/// its training range).
pub const CHANGE_THRESHOLD: f32 = 0.02;

/// Tokens per forward pass in an evaluation (256 samples of a state model's 11 tokens; an
/// image model's 258-token samples go 10 at a time).
const EVAL_TOKENS: usize = 256 * 11;

/// Model and copy-baseline MSE over some set of values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorPair {
    pub model_mse: f64,
    pub copy_mse: f64,
}

/// The errors on one entity.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EntityError {
    pub name: String,
    /// Over all frames.
    pub all: ErrorPair,
    /// Frames where this entity changes by the segment's end.
    pub changed_frames: usize,
    /// Over those frames (absent when there are none).
    pub changed: Option<ErrorPair>,
}

/// A held-out evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeldoutReport {
    /// The held-out episodes and their frame count.
    pub episodes: Vec<usize>,
    pub frames: usize,
    /// Over every predicted value (scene dimension or patch-token value) of every frame.
    pub overall: ErrorPair,
    /// Per scene entity (none for an image model).
    pub entities: Vec<EntityError>,
}

impl HeldoutReport {
    /// A markdown table: one row per entity, then the overall row.
    pub fn table(&self) -> String {
        let mut out = String::from(
            "| entity | model MSE | copy MSE | frames changed | model MSE (changed) | copy MSE (changed) |\n\
             | --- | --- | --- | --- | --- | --- |\n",
        );
        for e in &self.entities {
            let (m, c) = match e.changed {
                Some(p) => (format!("{:.5}", p.model_mse), format!("{:.5}", p.copy_mse)),
                None => ("–".into(), "–".into()),
            };
            out.push_str(&format!(
                "| {} | {:.5} | {:.5} | {} | {m} | {c} |\n",
                e.name, e.all.model_mse, e.all.copy_mse, e.changed_frames
            ));
        }
        out.push_str(&format!(
            "| **all** ({} frames) | {:.5} | {:.5} | | | |\n",
            self.frames, self.overall.model_mse, self.overall.copy_mse
        ));
        out
    }
}

/// Sums of squared errors, by entity and overall.
#[derive(Clone, Default)]
struct Sums {
    model: f64,
    copy: f64,
    count: usize,
}

impl Sums {
    fn add(&mut self, model: f64, copy: f64, count: usize) {
        self.model += model;
        self.copy += copy;
        self.count += count;
    }

    fn pair(&self) -> Option<ErrorPair> {
        (self.count > 0).then(|| ErrorPair {
            model_mse: self.model / self.count as f64,
            copy_mse: self.copy / self.count as f64,
        })
    }
}

/// Evaluates `model` on every sample of `data` (the held-out episodes `episodes`), without
/// dropout, in batches on `device` (the model's). Fails only if a token cache cannot be read.
pub fn evaluate(
    model: &DynamicsModel,
    data: &DynamicsData,
    episodes: &[usize],
    device: &Device,
) -> Result<HeldoutReport> {
    let layout = data.layout().clone();
    let ranges = layout.entity_ranges();
    let (p, s, a, h) = (
        layout.proprio_dim,
        layout.prediction_dim(),
        layout.action_dim,
        layout.horizon,
    );
    let mut overall = Sums::default();
    let mut all = vec![Sums::default(); ranges.len()];
    let mut changed = vec![Sums::default(); ranges.len()];
    let mut batch = HostBatch::default();
    let ids: Vec<usize> = (0..data.len()).collect();
    let squared = |x: &[f32], y: &[f32]| -> f64 {
        x.iter().zip(y).map(|(a, b)| f64::from(a - b).powi(2)).sum()
    };
    for chunk in ids.chunks((EVAL_TOKENS / layout.num_tokens()).max(1)) {
        data.fill(chunk, &mut batch)?;
        let b = chunk.len();
        let proprio =
            Tensor::<2>::from_data(TensorData::new(batch.proprio.clone(), [b, p]), device);
        let actions =
            Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), [b, h, a]), device);
        let predicted: Vec<f32> = model
            .predict(
                batch.observation_input(&layout, device),
                proprio,
                actions,
                &mut DropoutMasks::none(),
            )
            .into_data()
            .try_into_vec_as()
            .expect("f32 prediction");
        for i in 0..b {
            let row = i * s..(i + 1) * s;
            let (pred, target, now) = (
                &predicted[row.clone()],
                &batch.target[row.clone()],
                &batch.observation[row],
            );
            overall.add(squared(pred, target), squared(now, target), s);
            for (e, range) in ranges.iter().enumerate() {
                let r = range.clone();
                let sq = (
                    squared(&pred[r.clone()], &target[r.clone()]),
                    squared(&now[r.clone()], &target[r.clone()]),
                );
                all[e].add(sq.0, sq.1, range.len());
                if r.clone()
                    .any(|j| (now[j] - target[j]).abs() > CHANGE_THRESHOLD)
                {
                    changed[e].add(sq.0, sq.1, range.len());
                }
            }
        }
    }
    let entities = layout
        .entities
        .iter()
        .zip(all.iter().zip(&changed))
        .zip(&ranges)
        .map(|((entity, (all, changed)), range)| EntityError {
            name: entity.name.clone(),
            all: all.pair().expect("at least one sample"),
            changed_frames: changed.count / range.len(),
            changed: changed.pair(),
        })
        .collect();
    Ok(HeldoutReport {
        episodes: episodes.to_vec(),
        frames: data.len(),
        overall: overall.pair().expect("at least one sample"),
        entities,
    })
}
