//! A trained dynamics model ready for inference and guidance, and the map from the policy's
//! normalised action space to the model's.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::{Device, Tensor, TensorData};
use disco_nn::burn;
use disco_nn::{DynamicsModel, DynamicsModelConfig, LinearNormalizer, Modality};

use super::checkpoint::{DynamicsSidecar, MODEL_PREFIX};
use super::data::DynamicsNormalizers;
use crate::training::checkpoint::{read_weights, resolve};
use crate::visual::{EncoderRecord, PatchEncoder};

/// A dynamics checkpoint loaded for inference: the weights on the device it was loaded onto,
/// without autodiff, the normalizers stored with them, and for
/// an image model its frozen DINOv2.
///
/// For guidance, give [`DynamicsModel::predict`] (via [`model`](Self::model)) the noisy chunk
/// on that device with autodiff (`device().clone().autodiff()`) and `require_grad`: the weights
/// act as constants, no dropout is applied, and the chunk's gradient comes back from
/// `backward()`.
#[derive(Debug)]
pub struct TrainedDynamics {
    model: DynamicsModel,
    normalizers: DynamicsNormalizers,
    step: u64,
    checkpoint: PathBuf,
    device: Device,
    /// An image model's encoder and its record.
    encoder: Option<(PatchEncoder, EncoderRecord)>,
}

impl TrainedDynamics {
    /// Loads the newest checkpoint of a run directory, or the checkpoint whose sidecar
    /// (`checkpoints/step-N.json`) `path` names; an image model's DINOv2 from the weights file
    /// its checkpoint records.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        Self::load_with(path, None, device)
    }

    /// [`load`](Self::load), an image model's DINOv2 from `dinov2` when given (it must be the
    /// weights the model was trained with, e.g. at another path). A missing weights file fails
    /// with [`disco_nn::Dinov2LoadError::NotFound`]'s message: where to put it.
    pub fn load_with(
        path: impl AsRef<Path>,
        dinov2: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let sidecar_file = resolve(path.as_ref())?;
        let (sidecar, weights) = read_weights::<DynamicsSidecar>(&sidecar_file)?;
        sidecar
            .model
            .validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", sidecar_file.display()))?;
        let n = &sidecar.normalizer;
        let t = &sidecar.model.tokens;
        let scene = n.scene.as_ref().map_or(0, LinearNormalizer::dim);
        if (n.proprio.dim(), scene, n.action.dim()) != (t.proprio_dim, t.scene_dim(), t.action_dim)
        {
            bail!(
                "{}: the normalizers are {}/{scene}/{}-D, the model's proprio/scene/action {}/{}/{}",
                sidecar_file.display(),
                n.proprio.dim(),
                n.action.dim(),
                t.proprio_dim,
                t.scene_dim(),
                t.action_dim
            );
        }
        let encoder = match (t.modality, &sidecar.encoder) {
            (Modality::State, _) => None,
            (
                Modality::Image {
                    patches,
                    patch_width,
                },
                Some(record),
            ) => {
                let encoder = PatchEncoder::from_record(record, dinov2, &sidecar_file, device)?;
                if (encoder.patches(), encoder.width()) != (patches, patch_width) {
                    bail!(
                        "{}: the encoder gives {} × {} tokens, the model takes {patches} × {patch_width}",
                        sidecar_file.display(),
                        encoder.patches(),
                        encoder.width()
                    );
                }
                Some((encoder, record.clone()))
            }
            (Modality::Image { .. }, None) => bail!(
                "{}: an image-modality model without its encoder record",
                sidecar_file.display()
            ),
        };
        let device = device.clone();
        let model = DynamicsModel::from_tensors(&sidecar.model, &weights, MODEL_PREFIX, &device)
            .with_context(|| format!("loading {}", sidecar_file.display()))?;
        Ok(Self {
            model,
            normalizers: sidecar.normalizer,
            step: sidecar.step,
            checkpoint: sidecar_file,
            device,
            encoder,
        })
    }

    /// A freshly initialised model of `config` (seed 0) with `normalizers` and, for an image
    /// model, `encoder`: for timings, whose cost does not depend on the weights.
    pub fn untrained(
        config: &DynamicsModelConfig,
        normalizers: DynamicsNormalizers,
        encoder: Option<(PatchEncoder, EncoderRecord)>,
        device: &Device,
    ) -> Result<Self> {
        config.validate().map_err(anyhow::Error::msg)?;
        let image = matches!(config.tokens.modality, Modality::Image { .. });
        if image != encoder.is_some() || image == normalizers.scene.is_some() {
            bail!("an image model needs an encoder and no scene normalizer, a state model the reverse");
        }
        let device = device.clone();
        Ok(Self {
            model: config.init(&device, 0),
            normalizers,
            step: 0,
            checkpoint: PathBuf::from("(untrained)"),
            device,
            encoder,
        })
    }

    /// An image model's frozen encoder (None for a state model).
    pub fn encoder(&self) -> Option<&PatchEncoder> {
        self.encoder.as_ref().map(|(e, _)| e)
    }

    /// What an image model's checkpoint records about its encoder: weights, camera, image side.
    pub fn encoder_record(&self) -> Option<&EncoderRecord> {
        self.encoder.as_ref().map(|(_, r)| r)
    }

    pub fn model(&self) -> &DynamicsModel {
        &self.model
    }

    pub fn config(&self) -> &DynamicsModelConfig {
        self.model.config()
    }

    pub fn normalizers(&self) -> &DynamicsNormalizers {
        &self.normalizers
    }

    /// Training updates behind these weights.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The sidecar this was loaded from.
    pub fn checkpoint(&self) -> &Path {
        &self.checkpoint
    }

    /// The SHA-256 of the weights file this was loaded from: the content key of the guided
    /// work done with it ([`tensors_digest`](crate::digest::tensors_digest) of its weights file).
    pub fn weights_digest(&self) -> Result<String> {
        crate::training::checkpoint::weights_digest::<DynamicsSidecar>(&self.checkpoint)
    }

    /// The device the weights live on: the run's compute device, without autodiff.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The normalised proprio `[B, P]` of a batch of rows in dataset units, on `device`.
    pub fn proprio_tensor(&self, proprio: &[f32], device: &Device) -> Result<Tensor<2>> {
        let p = self.normalizers.proprio.dim();
        if proprio.is_empty() || !proprio.len().is_multiple_of(p) {
            bail!(
                "{} proprio values are not a batch of {p}-D rows",
                proprio.len()
            );
        }
        let mut proprio = proprio.to_vec();
        self.normalizers.proprio.normalize_in_place(&mut proprio);
        let b = proprio.len() / p;
        Ok(Tensor::from_data(TensorData::new(proprio, [b, p]), device))
    }

    /// The normalised current states of a batch on `device` (state modality): `proprio` rows
    /// `[B, P]` and `scene` rows `[B, S]` in dataset units → `([B, P], [B, S])` tensors.
    pub fn state_tensors(
        &self,
        proprio: &[f32],
        scene: &[f32],
        device: &Device,
    ) -> Result<(Tensor<2>, Tensor<2>)> {
        let normalizer = self.scene_normalizer()?;
        let (p, s) = (self.normalizers.proprio.dim(), normalizer.dim());
        if !proprio.len().is_multiple_of(p)
            || !scene.len().is_multiple_of(s)
            || proprio.len() / p != scene.len() / s
        {
            bail!(
                "{} proprio values and {} scene values are not one batch of {p}- and {s}-D rows",
                proprio.len(),
                scene.len()
            );
        }
        let b = proprio.len() / p;
        let mut scene = scene.to_vec();
        normalizer.normalize_in_place(&mut scene);
        Ok((
            self.proprio_tensor(proprio, device)?,
            Tensor::from_data(TensorData::new(scene, [b, s]), device),
        ))
    }

    /// The scene normalizer of a state model; an image model is named in the error.
    fn scene_normalizer(&self) -> Result<&LinearNormalizer> {
        self.normalizers
            .scene()
            .with_context(|| format!("{}", self.checkpoint.display()))
    }

    /// A normalised action chunk batch `[B, horizon, A]` from `b` chunks in dataset units.
    fn action_tensor(&self, actions: &[f32], b: usize) -> Result<Tensor<3>> {
        let t = &self.config().tokens;
        let (h, a) = (t.horizon, t.action_dim);
        if actions.len() != b * h * a {
            bail!(
                "{} action values for a batch of {b} chunks of {h} × {a}",
                actions.len()
            );
        }
        let mut actions = actions.to_vec();
        self.normalizers.action.normalize_in_place(&mut actions);
        Ok(Tensor::from_data(
            TensorData::new(actions, [b, h, a]),
            &self.device,
        ))
    }

    /// The predicted normalised end-of-segment scene `[B, S]` (row-major) for a batch in
    /// dataset units (state modality): `proprio [B, P]`, `scene [B, S]`,
    /// `actions [B, horizon, A]`.
    pub fn predict(&self, proprio: &[f32], scene: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let (p, s) = self.state_tensors(proprio, scene, &self.device)?;
        let actions = self.action_tensor(actions, p.dims()[0])?;
        Ok(self
            .model
            .forward(s, p, actions)
            .into_data()
            .try_into_vec_as()
            .expect("f32 prediction"))
    }

    /// The predicted end-of-segment patch tokens `[B, patches · width]` (row-major) of an
    /// image model from the current ones `tokens` (`[B, patches · width]`), `proprio [B, P]`
    /// and `actions [B, horizon, A]` in dataset units.
    pub fn predict_from_tokens(
        &self,
        proprio: &[f32],
        tokens: &[f32],
        actions: &[f32],
    ) -> Result<Vec<f32>> {
        let Modality::Image {
            patches,
            patch_width,
        } = self.config().tokens.modality
        else {
            bail!(
                "{}: a state-modality model predicts from scene states, not patch tokens",
                self.checkpoint.display()
            );
        };
        let p = self.proprio_tensor(proprio, &self.device)?;
        let b = p.dims()[0];
        if tokens.len() != b * patches * patch_width {
            bail!(
                "{} token values for a batch of {b} observations of {patches} × {patch_width}",
                tokens.len()
            );
        }
        let tokens = Tensor::<3>::from_data(
            TensorData::new(tokens.to_vec(), [b, patches, patch_width]),
            &self.device,
        );
        let actions = self.action_tensor(actions, b)?;
        Ok(self
            .model
            .forward_image(tokens, p, actions)
            .into_data()
            .try_into_vec_as()
            .expect("f32 prediction"))
    }

    /// The map from a policy's normalised actions (normalised by `policy_action`, e.g.
    /// `DiffusionPolicy::normalizers().action`) to this model's normalised actions.
    pub fn action_map(&self, policy_action: &LinearNormalizer) -> Result<ActionMap> {
        ActionMap::between(policy_action, &self.normalizers.action)
    }
}

/// `y = x·scale + offset` per action dimension: the policy's normalised action space
/// (`x = a·s_p + o_p` for a dataset action `a`) to the dynamics model's (`y = a·s_d + o_d`),
/// so `scale = s_d/s_p` and `offset = o_d − o_p·scale`.
///
/// Both normalizers are "limits" fits of the same dataset feature; on the same dataset and
/// training split they are identical and the map is exactly the identity (the policy's noisy
/// chunks can go to the dynamics model as they are). [`apply`](Self::apply) is differentiable,
/// so a guidance gradient taken through it is already w.r.t. the policy's chunk.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionMap {
    scale: Vec<f32>,
    offset: Vec<f32>,
}

impl ActionMap {
    /// The map from the space of `from` to the space of `to`.
    pub fn between(from: &LinearNormalizer, to: &LinearNormalizer) -> Result<Self> {
        if from.dim() != to.dim() {
            bail!(
                "action normalizers of {} and {} dimensions",
                from.dim(),
                to.dim()
            );
        }
        let (scale, offset) = from
            .scale
            .iter()
            .zip(&from.offset)
            .zip(to.scale.iter().zip(&to.offset))
            .map(|((sp, op), (sd, od))| {
                let scale = sd / sp;
                (scale, od - op * scale)
            })
            .unzip();
        Ok(Self { scale, offset })
    }

    /// Whether the map changes nothing (scale exactly 1, offset exactly 0).
    pub fn is_identity(&self) -> bool {
        self.scale.iter().all(|&s| s == 1.0) && self.offset.iter().all(|&o| o == 0.0)
    }

    pub fn scale(&self) -> &[f32] {
        &self.scale
    }

    pub fn offset(&self) -> &[f32] {
        &self.offset
    }

    /// Maps a chunk `[B, horizon, A]` (differentiably; returned unchanged by the identity).
    pub fn apply(&self, chunk: Tensor<3>) -> Tensor<3> {
        if self.is_identity() {
            return chunk;
        }
        let device = chunk.device();
        let d = self.scale.len();
        let row =
            |v: &[f32]| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [1, 1, d]), &device);
        chunk * row(&self.scale) + row(&self.offset)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_map_is_the_identity_between_equal_fits_and_composes_otherwise() {
        let data: Vec<f32> = vec![-0.5, 2.0, 0.3, -1.0, 1.5, 4.0];
        let a = LinearNormalizer::fit_limits(&data, 2);
        let b = LinearNormalizer::fit_limits(&[-1.0, 0.0, 1.0, 8.0], 2);
        assert!(ActionMap::between(&a, &a).unwrap().is_identity());
        let map = ActionMap::between(&a, &b).unwrap();
        assert!(!map.is_identity());
        let device = Device::flex();
        let raw = [0.7f32, 3.0];
        let mut via_a = raw.to_vec();
        a.normalize_in_place(&mut via_a);
        let mut via_b = raw.to_vec();
        b.normalize_in_place(&mut via_b);
        let mapped: Vec<f32> = map
            .apply(Tensor::from_data(
                TensorData::new(via_a, [1, 1, 2]),
                &device,
            ))
            .into_data()
            .try_into_vec_as()
            .unwrap();
        for (m, e) in mapped.iter().zip(&via_b) {
            assert!((m - e).abs() < 1e-5, "{mapped:?} vs {via_b:?}");
        }
        assert!(ActionMap::between(&a, &LinearNormalizer::fit_limits(&[1.0], 1)).is_err());
    }
}
