//! Held-out prediction error of a dynamics model against the copy-the-current-state baseline.
//!
//! Errors are mean squared errors in the normalised scene space the model is trained in
//! ("limits": each dimension's training range maps to [−1, 1]), over every frame of the
//! held-out episodes, with the clean (un-noised) action chunk. The baseline predicts that the
//! scene at the end of the segment is the current one. Because most entities do not move in
//! most segments, each entity is also scored on the frames where it does change by the
//! segment's end (by more than [`CHANGE_THRESHOLD`] in some dimension), where the baseline
//! is uninformative and the model has to predict the outcome.

use burn::tensor::{Device, Tensor, TensorData};
use disco_nn::burn;
use disco_nn::DynamicsModel;
use serde::{Deserialize, Serialize};

use super::data::{DynamicsData, HostBatch};

/// A normalised change above which an entity counts as moved by the segment's end (1 % of
/// its training range).
pub const CHANGE_THRESHOLD: f32 = 0.02;

/// Samples per forward pass in an evaluation.
const EVAL_BATCH: usize = 256;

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
    /// Over every scene dimension of every frame.
    pub overall: ErrorPair,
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
/// dropout, in batches on `device` (the model's).
pub fn evaluate(
    model: &DynamicsModel,
    data: &DynamicsData,
    episodes: &[usize],
    device: &Device,
) -> HeldoutReport {
    let layout = data.layout().clone();
    let ranges = layout.entity_ranges();
    let (p, s, a, h) = (
        layout.proprio_dim,
        layout.scene_dim(),
        layout.action_dim,
        layout.horizon,
    );
    let mut overall = Sums::default();
    let mut all = vec![Sums::default(); ranges.len()];
    let mut changed = vec![Sums::default(); ranges.len()];
    let mut batch = HostBatch::default();
    let ids: Vec<usize> = (0..data.len()).collect();
    for chunk in ids.chunks(EVAL_BATCH) {
        data.fill(chunk, &mut batch);
        let b = chunk.len();
        let tensor2 = |v: &[f32], d: usize| {
            Tensor::<2>::from_data(TensorData::new(v.to_vec(), [b, d]), device)
        };
        let actions =
            Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), [b, h, a]), device);
        let predicted: Vec<f32> = model
            .forward(
                tensor2(&batch.scene, s),
                tensor2(&batch.proprio, p),
                actions,
            )
            .into_data()
            .try_into_vec_as()
            .expect("f32 prediction");
        for i in 0..b {
            let row = i * s..(i + 1) * s;
            let (pred, target, now) = (
                &predicted[row.clone()],
                &batch.target[row.clone()],
                &batch.scene[row],
            );
            for (e, range) in ranges.iter().enumerate() {
                let mut sq = (0.0f64, 0.0f64);
                let mut moved = false;
                for j in range.clone() {
                    sq.0 += f64::from(pred[j] - target[j]).powi(2);
                    sq.1 += f64::from(now[j] - target[j]).powi(2);
                    moved |= (now[j] - target[j]).abs() > CHANGE_THRESHOLD;
                }
                all[e].add(sq.0, sq.1, range.len());
                overall.add(sq.0, sq.1, range.len());
                if moved {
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
    HeldoutReport {
        episodes: episodes.to_vec(),
        frames: data.len(),
        overall: overall.pair().expect("at least one sample"),
        entities,
    }
}
