//! Parameters addressed by their reference PyTorch state-dict keys.
//!
//! Every module here names its parameters once, in [`KeyedModule::map_keys`], with the keys of
//! the reference implementation (`real-stanford/diffusion_policy`, the "original" naming). The
//! same walk serves loading ([`load_keyed`]) and saving ([`keyed_tensors`]), so the two cannot
//! drift apart, and a checkpoint exported from PyTorch loads with no translation table.

use std::collections::HashSet;

use burn::module::Param;
use burn::nn::conv::Conv2d;
use burn::nn::{GroupNorm, Linear};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::channels_last::ChannelsLastConv1d;
use crate::error::{KeyProblem, WeightsError};
use crate::tensor_map::{HostTensor, TensorMap};

/// How a burn parameter is laid out relative to the PyTorch tensor under the same key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// Same shape and element order (convolutions, norms, biases).
    Same,
    /// A 2-D matrix stored transposed: burn's `Linear` keeps `[in, out]`, PyTorch `[out, in]`.
    Transposed,
    /// A convolution kernel stored `[K, C_in, C_out]` for PyTorch's `Conv1d` `[C_out, C_in, K]`
    /// (all axes reversed), so it is the GEMM operand `[K·C_in, C_out]` as a view.
    KernelMajor,
    /// A transposed convolution's kernel as its equivalent ordinary convolution's,
    /// `[K, C_in, C_out]` with the taps reversed, for PyTorch's `ConvTranspose1d`
    /// `[C_in, C_out, K]`.
    FlippedKernelMajor,
    /// A 2-D convolution kernel stored `[Kh, Kw, C_in, C_out]` for PyTorch's `Conv2d`
    /// `[C_out, C_in, Kh, Kw]`, so it is the GEMM operand `[Kh·Kw·C_in, C_out]` as a view.
    ChannelsLast2d,
}

impl Layout {
    /// The PyTorch shape of a parameter of burn shape `dims`.
    pub fn torch_shape(self, dims: &[usize]) -> Vec<usize> {
        match self {
            Layout::Same => dims.to_vec(),
            Layout::Transposed | Layout::KernelMajor => dims.iter().rev().copied().collect(),
            Layout::FlippedKernelMajor => vec![dims[1], dims[2], dims[0]],
            Layout::ChannelsLast2d => vec![dims[3], dims[2], dims[0], dims[1]],
        }
    }

    /// For each element of the burn tensor of shape `dims` (row-major), the row-major index
    /// of the same value in the PyTorch tensor.
    fn torch_index(self, dims: &[usize]) -> Vec<usize> {
        match self {
            Layout::Same => (0..dims.iter().product()).collect(),
            Layout::Transposed => {
                let (rows, cols) = (dims[0], dims[1]);
                (0..rows * cols)
                    .map(|i| (i % cols) * rows + i / cols)
                    .collect()
            }
            Layout::KernelMajor | Layout::FlippedKernelMajor => {
                let (k, c_in, c_out) = (dims[0], dims[1], dims[2]);
                let mut index = Vec::with_capacity(k * c_in * c_out);
                for j in 0..k {
                    for i in 0..c_in {
                        for o in 0..c_out {
                            index.push(if self == Layout::KernelMajor {
                                (o * c_in + i) * k + j // torch [o][i][j]
                            } else {
                                (i * c_out + o) * k + (k - 1 - j) // torch [i][o][K-1-j]
                            });
                        }
                    }
                }
                index
            }
            Layout::ChannelsLast2d => {
                let (kh, kw, c_in, c_out) = (dims[0], dims[1], dims[2], dims[3]);
                let mut index = Vec::with_capacity(kh * kw * c_in * c_out);
                for y in 0..kh {
                    for x in 0..kw {
                        for i in 0..c_in {
                            // torch [o][i][y][x]
                            index.extend((0..c_out).map(|o| ((o * c_in + i) * kh + y) * kw + x));
                        }
                    }
                }
                index
            }
        }
    }

    /// PyTorch-ordered values → burn order.
    fn torch_to_ours(self, torch: &[f32], dims: &[usize]) -> Vec<f32> {
        match self {
            Layout::Same => torch.to_vec(),
            _ => self
                .torch_index(dims)
                .into_iter()
                .map(|t| torch[t])
                .collect(),
        }
    }

    /// burn-ordered values → PyTorch order.
    fn to_torch(self, burn: Vec<f32>, dims: &[usize]) -> Vec<f32> {
        if self == Layout::Same {
            return burn;
        }
        let mut torch = vec![0.0; burn.len()];
        for (b, t) in self.torch_index(dims).into_iter().enumerate() {
            torch[t] = burn[b];
        }
        torch
    }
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

    /// Maps one convolution under `key`: by default each of its parameters through
    /// [`map`](Self::map). The mappers of [`crate::lora`] override it to attach, collect,
    /// replace or fold in the low-rank adapters on the layers themselves, in this same walk,
    /// so an adapter's key is always its convolution's.
    fn map_conv(&mut self, key: &str, conv: ChannelsLastConv1d) -> ChannelsLastConv1d
    where
        Self: Sized,
    {
        conv.map_params(key, self)
    }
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
        let expected = layout.torch_shape(&dims);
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
        let data = layout.torch_to_ours(&host.data, &dims);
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
        let data = layout.to_torch(data, &dims);
        let key = format!("{}{}", self.prefix, key);
        self.tensors
            .insert(key, HostTensor::new(layout.torch_shape(&dims), data));
        param
    }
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

impl KeyedModule for Conv2d {
    /// burn keeps PyTorch's `Conv2d` layout `[C_out, C_in / groups, K_h, K_w]`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.weight = mapper.map(&join_key(prefix, "weight"), Layout::Same, self.weight);
        self.bias = map_bias(self.bias, prefix, mapper);
        self
    }
}
