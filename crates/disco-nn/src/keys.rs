//! Parameters addressed by their reference PyTorch state-dict keys.
//!
//! Every module here names its parameters once, in [`KeyedModule::map_keys`], with the keys of
//! the reference implementation (`real-stanford/diffusion_policy`, the "original" naming). The
//! same walk serves loading ([`load_keyed`]) and saving ([`keyed_tensors`]), so the two cannot
//! drift apart, and a checkpoint exported from PyTorch loads with no translation table.

use std::collections::HashSet;

use burn::module::Param;
use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::nn::{GroupNorm, Linear};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::{KeyProblem, WeightsError};
use crate::tensor_map::{HostTensor, TensorMap};

/// How a burn parameter is laid out relative to the PyTorch tensor under the same key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// Same shape and element order (convolutions, norms, biases).
    Same,
    /// A 2-D matrix stored transposed: burn's `Linear` keeps `[in, out]`, PyTorch `[out, in]`.
    Transposed,
}

/// Receives every parameter of a module with its key (original naming, relative to the
/// module) and gives it back, possibly replaced.
pub trait KeyMapper {
    /// Maps one parameter.
    fn map<const D: usize>(
        &mut self,
        key: &str,
        layout: Layout,
        param: Param<Tensor<D>>,
    ) -> Param<Tensor<D>>;
}

/// A module whose parameters have reference PyTorch keys.
pub trait KeyedModule: Sized {
    /// Passes every parameter to `mapper` under `prefix` + its key, in a fixed order.
    fn map_keys<M: KeyMapper>(self, prefix: &str, mapper: &mut M) -> Self;
}

/// Joins a key prefix and a name with a dot (no dot after an empty prefix).
pub fn join_key(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// The two state-dict namings of the ConditionalUnet1D in the wild.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KeyNaming {
    /// `real-stanford/diffusion_policy`: `blocks.0`/`blocks.1` in residual blocks and
    /// `.2.conv.` for the down/up sampling convolutions. Our own checkpoints use it.
    #[default]
    Original,
    /// LeRobot's `DiffusionConditionalUnet1d`: `conv1`/`conv2` and bare `.2.` sampling convs
    /// (the `diffusion.unet.` prefix is the caller's `prefix`).
    Lerobot,
}

impl KeyNaming {
    /// The key under which this naming stores the parameter whose original key is `key`.
    pub fn rename(self, key: &str) -> String {
        match self {
            KeyNaming::Original => key.to_string(),
            KeyNaming::Lerobot => key
                .replace(".blocks.0.", ".conv1.")
                .replace(".blocks.1.", ".conv2.")
                .replace(".2.conv.", ".2."),
        }
    }

    /// Guesses the naming of the tensors under `prefix`: LeRobot's if any residual block uses
    /// its `conv1` name, the original otherwise.
    pub fn detect(tensors: &TensorMap, prefix: &str) -> KeyNaming {
        let lerobot = tensors
            .keys()
            .filter(|k| k.starts_with(prefix))
            .any(|k| k.contains(".conv1.block."));
        if lerobot {
            KeyNaming::Lerobot
        } else {
            KeyNaming::Original
        }
    }
}

/// Replaces each parameter with the tensor stored under its key, collecting every problem.
struct Loader<'a> {
    tensors: &'a TensorMap,
    prefix: &'a str,
    naming: KeyNaming,
    used: HashSet<String>,
    problems: Vec<KeyProblem>,
}

impl KeyMapper for Loader<'_> {
    fn map<const D: usize>(
        &mut self,
        key: &str,
        layout: Layout,
        param: Param<Tensor<D>>,
    ) -> Param<Tensor<D>> {
        let full = format!("{}{}", self.prefix, self.naming.rename(key));
        let dims: [usize; D] = param.lazy_shape().dims();
        let expected = torch_shape(&dims, layout);
        self.used.insert(full.clone());
        let Some(host) = self.tensors.get(&full) else {
            self.problems.push(match self.tensors.other_dtype(&full) {
                Some(dtype) => KeyProblem::Dtype {
                    key: full.clone(),
                    dtype: dtype.to_string(),
                },
                None => KeyProblem::Missing { key: full },
            });
            return param;
        };
        if host.shape != expected {
            self.problems.push(KeyProblem::Shape {
                key: full,
                expected,
                found: host.shape.clone(),
            });
            return param;
        }
        let data = match layout {
            Layout::Same => host.data.clone(),
            Layout::Transposed => transpose(&host.data, expected[0], expected[1]),
        };
        let device = param.lazy_device();
        let tensor = Tensor::from_data(TensorData::new(data, dims), &device);
        let id = param.id;
        param.transform_for_load(tensor, id)
    }
}

/// Copies each parameter to the host under its key, in PyTorch layout.
struct Saver {
    prefix: String,
    tensors: TensorMap,
}

impl KeyMapper for Saver {
    fn map<const D: usize>(
        &mut self,
        key: &str,
        layout: Layout,
        param: Param<Tensor<D>>,
    ) -> Param<Tensor<D>> {
        let value = param.val();
        let dims = value.dims();
        let data = value
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("float parameter");
        let data = match layout {
            Layout::Same => data,
            Layout::Transposed => transpose(&data, dims[0], dims[1]),
        };
        let key = format!("{}{}", self.prefix, key);
        self.tensors
            .insert(key, HostTensor::new(torch_shape(&dims, layout), data));
        param
    }
}

fn torch_shape(dims: &[usize], layout: Layout) -> Vec<usize> {
    match layout {
        Layout::Same => dims.to_vec(),
        Layout::Transposed => dims.iter().rev().copied().collect(),
    }
}

/// Row-major `[rows, cols]` → row-major `[cols, rows]`.
fn transpose(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; data.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = data[r * cols + c];
        }
    }
    out
}

/// Loads `module`'s parameters from `tensors`, looking each up as `prefix` + its key in
/// `naming` (`prefix` is used verbatim, e.g. `"model."` for a reference policy checkpoint or
/// `"diffusion.unet."` for LeRobot's).
///
/// Strict: fails, naming every offending key (with both shapes for a shape mismatch), if a key
/// is missing, mis-shaped or not F32, or if `tensors` has a key under `prefix` the module does
/// not use. Parameters keep their device and gradient settings.
pub fn load_keyed<M: KeyedModule>(
    module: M,
    tensors: &TensorMap,
    prefix: &str,
    naming: KeyNaming,
) -> Result<M, WeightsError> {
    let mut loader = Loader {
        tensors,
        prefix,
        naming,
        used: HashSet::new(),
        problems: Vec::new(),
    };
    let module = module.map_keys("", &mut loader);
    let mut problems = loader.problems;
    problems.extend(
        tensors
            .keys()
            .filter(|k| k.starts_with(prefix) && !loader.used.contains(*k))
            .map(|k| KeyProblem::Unexpected { key: k.to_string() }),
    );
    if problems.is_empty() {
        Ok(module)
    } else {
        Err(WeightsError::Mismatch(problems))
    }
}

/// Copies `module`'s parameters to the host in original naming and PyTorch layout, each under
/// `prefix` + its key.
pub fn keyed_tensors<M: KeyedModule + Clone>(module: &M, prefix: &str) -> TensorMap {
    let mut saver = Saver {
        prefix: prefix.to_string(),
        tensors: TensorMap::new(),
    };
    let _ = module.clone().map_keys("", &mut saver);
    saver.tensors
}

fn map_bias<M: KeyMapper>(
    bias: Option<Param<Tensor<1>>>,
    prefix: &str,
    mapper: &mut M,
) -> Option<Param<Tensor<1>>> {
    bias.map(|b| mapper.map(&join_key(prefix, "bias"), Layout::Same, b))
}

impl KeyedModule for Conv1d {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.weight = mapper.map(&join_key(prefix, "weight"), Layout::Same, self.weight);
        self.bias = map_bias(self.bias, prefix, mapper);
        self
    }
}

impl KeyedModule for ConvTranspose1d {
    /// PyTorch and burn both store a transposed convolution's weight as `[in, out, k]`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.weight = mapper.map(&join_key(prefix, "weight"), Layout::Same, self.weight);
        self.bias = map_bias(self.bias, prefix, mapper);
        self
    }
}

impl KeyedModule for Linear {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.weight = mapper.map(&join_key(prefix, "weight"), Layout::Transposed, self.weight);
        self.bias = map_bias(self.bias, prefix, mapper);
        self
    }
}

impl KeyedModule for GroupNorm {
    /// burn's `gamma`/`beta` are PyTorch's `weight`/`bias`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.gamma = self
            .gamma
            .map(|g| mapper.map(&join_key(prefix, "weight"), Layout::Same, g));
        self.beta = map_bias(self.beta, prefix, mapper);
        self
    }
}
