//! The two state-dict namings of DINOv2 ViT-S/14 and the strict translation between them.
//!
//! The model's parameters are keyed once, in torch-hub naming (`KeyedModule` on the weights);
//! a Hugging Face file is translated to that naming before loading and from it when saving.
//! The translation is not a pure renaming: Hugging Face splits the fused `attn.qkv` projection
//! into `attention.attention.{query,key,value}`, so those three are checked one by one (each a
//! third of `qkv`'s rows) and concatenated in q, k, v order. Every problem is reported under
//! the file's own key names.

use std::collections::HashSet;

use burn::module::Param;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{KeyProblem, WeightsError};
use crate::keys::{KeyMapper, KeyedModule, Layout};
use crate::tensor_map::{HostTensor, TensorMap};

/// Which naming a DINOv2 safetensors file uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dinov2Naming {
    /// facebookresearch torch hub (`dinov2_vits14`'s state dict): `cls_token`, `pos_embed`,
    /// `patch_embed.proj.*`, `blocks.{i}.{norm1,attn.qkv,attn.proj,ls1,norm2,mlp.fc1,mlp.fc2,ls2}`,
    /// `norm.*`. DynaGuide's encoder; the model's own key walk uses it.
    #[default]
    TorchHub,
    /// Hugging Face `facebook/dinov2-small` (`Dinov2Model`): `embeddings.*`,
    /// `encoder.layer.{i}.*` with separate query/key/value, `layernorm.*`.
    HuggingFace,
}

impl Dinov2Naming {
    /// The naming of `tensors`: Hugging Face's if any key is under `embeddings.` or
    /// `encoder.layer.`, torch hub's otherwise.
    pub fn detect(tensors: &TensorMap) -> Self {
        let hf = tensors
            .keys()
            .any(|k| k.starts_with("embeddings.") || k.starts_with("encoder.layer."));
        if hf {
            Dinov2Naming::HuggingFace
        } else {
            Dinov2Naming::TorchHub
        }
    }

    /// The file keys holding the tensor whose torch-hub key is `hub`, in concatenation order
    /// along the first axis (three for Hugging Face's query/key/value, one otherwise).
    ///
    /// # Panics
    /// On a key the model does not have (an internal error).
    pub fn file_keys(self, hub: &str) -> Vec<String> {
        if self == Dinov2Naming::TorchHub {
            return vec![hub.to_string()];
        }
        let one = |k: String| vec![k];
        match hub {
            "cls_token" => return one("embeddings.cls_token".into()),
            "pos_embed" => return one("embeddings.position_embeddings".into()),
            _ => {}
        }
        if let Some(leaf) = hub.strip_prefix("patch_embed.proj.") {
            return one(format!("embeddings.patch_embeddings.projection.{leaf}"));
        }
        if let Some(leaf) = hub.strip_prefix("norm.") {
            return one(format!("layernorm.{leaf}"));
        }
        let rest = hub
            .strip_prefix("blocks.")
            .unwrap_or_else(|| panic!("Dinov2Naming: no Hugging Face name for `{hub}`"));
        let (index, part) = rest
            .split_once('.')
            .unwrap_or_else(|| panic!("Dinov2Naming: no Hugging Face name for `{hub}`"));
        let layer = format!("encoder.layer.{index}");
        if let Some(leaf) = part.strip_prefix("attn.qkv.") {
            return ["query", "key", "value"]
                .iter()
                .map(|p| format!("{layer}.attention.attention.{p}.{leaf}"))
                .collect();
        }
        let renamed = match part {
            "ls1.gamma" => "layer_scale1.lambda1".to_string(),
            "ls2.gamma" => "layer_scale2.lambda1".to_string(),
            _ => {
                if let Some(leaf) = part.strip_prefix("attn.proj.") {
                    format!("attention.output.dense.{leaf}")
                } else if ["norm1.", "norm2.", "mlp.fc1.", "mlp.fc2."]
                    .iter()
                    .any(|p| part.starts_with(p))
                {
                    part.to_string()
                } else {
                    panic!("Dinov2Naming: no Hugging Face name for `{hub}`")
                }
            }
        };
        one(format!("{layer}.{renamed}"))
    }

    /// Whether a file key in this naming is a known tensor the encoder has no use for and skips:
    /// the ImageNet `head.*` and the masked-modelling `mask_token` (torch hub), or
    /// `embeddings.mask_token` (Hugging Face). Neither is required.
    pub fn is_ignored(self, key: &str) -> bool {
        match self {
            Dinov2Naming::TorchHub => key == "mask_token" || key.starts_with("head."),
            Dinov2Naming::HuggingFace => key == "embeddings.mask_token",
        }
    }
}

/// Records every parameter's torch-hub key and PyTorch shape, without touching its values
/// (so a lazily initialised model never draws them).
struct ShapeRecorder(Vec<(String, Vec<usize>)>);

impl KeyMapper for ShapeRecorder {
    fn map<const D: usize>(
        &mut self,
        key: &str,
        layout: Layout,
        param: Param<Tensor<D>>,
    ) -> Param<Tensor<D>> {
        let dims: [usize; D] = param.lazy_shape().dims();
        self.0.push((key.to_string(), layout.torch_shape(&dims)));
        param
    }
}

/// Every torch-hub key of `module` with its PyTorch shape, in walk order.
pub(crate) fn expected_tensors<M: KeyedModule + Clone>(module: &M) -> Vec<(String, Vec<usize>)> {
    let mut recorder = ShapeRecorder(Vec::new());
    let _ = module.clone().map_keys("", &mut recorder);
    recorder.0
}

/// The tensors of a file in `naming`, checked strictly against `expected` (torch-hub keys and
/// shapes) and returned in torch-hub naming: every expected tensor present, F32 and shaped
/// right, and no key left over except the ones the naming [ignores](Dinov2Naming::is_ignored).
/// Problems name the file's keys and come all at once.
pub(crate) fn to_hub_naming(
    tensors: &TensorMap,
    naming: Dinov2Naming,
    expected: &[(String, Vec<usize>)],
) -> Result<TensorMap, WeightsError> {
    let mut problems = Vec::new();
    let mut used = HashSet::new();
    let mut hub = TensorMap::new();
    for (key, shape) in expected {
        let sources = naming.file_keys(key);
        // Each source is an equal slab of the first axis.
        let mut part = shape.clone();
        part[0] /= sources.len();
        let mut data = Vec::with_capacity(shape.iter().product());
        let mut complete = true;
        for source in &sources {
            used.insert(source.clone());
            match tensors.get(source) {
                Some(t) if t.shape == part => data.extend_from_slice(&t.data),
                Some(t) => {
                    complete = false;
                    problems.push(KeyProblem::Shape {
                        key: source.clone(),
                        expected: part.clone(),
                        found: t.shape.clone(),
                    });
                }
                None => {
                    complete = false;
                    problems.push(match tensors.other_dtype(source) {
                        Some(dtype) => KeyProblem::Dtype {
                            key: source.clone(),
                            dtype: dtype.to_string(),
                        },
                        None => KeyProblem::Missing {
                            key: source.clone(),
                        },
                    });
                }
            }
        }
        if complete {
            hub.insert(key.clone(), HostTensor::new(shape.clone(), data));
        }
    }
    problems.extend(
        tensors
            .keys()
            .filter(|k| !used.contains(*k) && !naming.is_ignored(k))
            .map(|k| KeyProblem::Unexpected { key: k.to_string() }),
    );
    if problems.is_empty() {
        Ok(hub)
    } else {
        Err(WeightsError::Mismatch(problems))
    }
}

/// Torch-hub-named tensors in `naming`: renamed, and `qkv` split into query, key and value.
pub(crate) fn from_hub_naming(hub: TensorMap, naming: Dinov2Naming) -> TensorMap {
    if naming == Dinov2Naming::TorchHub {
        return hub;
    }
    let mut out = TensorMap::new();
    for (key, tensor) in hub.iter() {
        let targets = naming.file_keys(key);
        let mut part = tensor.shape.clone();
        part[0] /= targets.len();
        let n: usize = part.iter().product();
        for (target, chunk) in targets.into_iter().zip(tensor.data.chunks_exact(n)) {
            out.insert(target, HostTensor::new(part.clone(), chunk.to_vec()));
        }
    }
    out
}
