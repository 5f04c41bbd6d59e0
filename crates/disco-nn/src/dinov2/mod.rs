//! DINOv2 ViT-S/14 as a frozen feature encoder: DynaGuide's image observation encoder
//! (`torch.hub.load('facebookresearch/dinov2', 'dinov2_vits14')`, whose
//! `forward_features(x)["x_norm_patchtokens"]` are the 256 × 384 patch tokens of a 224 × 224
//! image), written out in burn rather than taken from candle-transformers, whose port differs
//! from the reference in ways that change the features (reference `stack.md` §1.6: nearest
//! instead of bicubic position-embedding interpolation, tanh GELU, LayerNorm ε 1e-5, no
//! batch > 1, a required ImageNet head).
//!
//! ```text
//! x      = patches(image) · W_patch + b            Conv2d(3 → W, kernel = stride = 14)
//! x      = [cls; x] + pos                          pos: pretrained 37×37 grid, bicubic to 16×16
//! block  : x = x + ls1 ⊙ Attn(LN1(x))              pre-norm, fused qkv, 6 heads of 64
//!          x = x + ls2 ⊙ fc2(GELU_erf(fc1(LN2(x))))
//! out    = LN(x)[:, 1:]                            x_norm_patchtokens, [B, 256, W]
//! ```
//! Every LayerNorm has ε = 1e-6 (`partial(nn.LayerNorm, eps=1e-6)` in DINOv2).
//!
//! Weights load strictly from a local safetensors file in torch-hub or Hugging Face naming
//! ([`Dinov2Naming`]); nothing is downloaded. The computation is torch hub's in both cases:
//! the naming only decides the keys.
//!
//! **Frozen.** The encoder is never trained here, so the position embedding interpolated to the
//! configured image size is computed once, on the host, when the model is built (the reference
//! recomputes it on every forward), and the parameters do not require gradients. The forward
//! pass is still differentiable in the *input* on an autodiff device.

mod host;
mod naming;
mod resample;
#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::{gelu, softmax};
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::WeightsError;
use crate::fused;
use crate::keys::{join_key, keyed_tensors, load_keyed, KeyMapper, KeyNaming, KeyedModule, Layout};
use crate::seeded_init::{Init, SeededInit};
use crate::tensor_map::TensorMap;

pub use naming::Dinov2Naming;
pub use resample::{interpolate_pos_embed, resize_bilinear, INTERPOLATE_OFFSET};

/// DINOv2's LayerNorm ε everywhere (`partial(nn.LayerNorm, eps=1e-6)`), not PyTorch's default
/// 1e-5: with ε = 1e-5 the features drift from the pretrained ones.
pub const LAYER_NORM_EPS: f64 = 1e-6;

/// The ImageNet mean of the reference's `Normalize`, per RGB channel on the 0–255 scale.
pub const IMAGENET_MEAN_255: [f32; 3] = [123.675, 116.28, 103.53];
/// The ImageNet standard deviation of the reference's `Normalize`, on the 0–255 scale.
pub const IMAGENET_STD_255: [f32; 3] = [58.395, 57.12, 57.375];

/// Shape of a [`Dinov2`] encoder (a burn `Config`: `with_*` builders and serde). The defaults
/// are ViT-S/14 at DynaGuide's 224 × 224 input (= [`Self::vit_small`]).
#[derive(Config, Debug, PartialEq)]
pub struct Dinov2Config {
    /// Transformer blocks.
    #[config(default = 12)]
    pub depth: usize,
    /// Token width (embedding dimension).
    #[config(default = 384)]
    pub width: usize,
    /// Attention heads; must divide the width.
    #[config(default = 6)]
    pub heads: usize,
    /// Hidden width of the MLP (4 × width).
    #[config(default = 1536)]
    pub mlp: usize,
    /// Patch side in pixels (kernel and stride of the patch embedding).
    #[config(default = 14)]
    pub patch: usize,
    /// Side of the patch grid the position embedding was trained for (37 = 518 px / 14).
    #[config(default = 37)]
    pub pretrained_grid: usize,
    /// Side of the (square) input images in pixels; a multiple of `patch`.
    #[config(default = 224)]
    pub image_size: usize,
}

impl Dinov2Config {
    /// ViT-S/14 (`dinov2_vits14`) at 224 × 224: 12 blocks, width 384, 6 heads, MLP 1536,
    /// pretrained grid 37.
    pub fn vit_small() -> Self {
        Self::new()
    }

    /// Side of the input's patch grid (16 at 224 px).
    pub fn grid(&self) -> usize {
        self.image_size / self.patch
    }

    /// Patch tokens per image (256 at 224 px).
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Checks the sizes against each other.
    pub fn validate(&self) -> Result<(), String> {
        let sizes = [
            self.depth,
            self.width,
            self.heads,
            self.mlp,
            self.patch,
            self.pretrained_grid,
            self.image_size,
        ];
        if sizes.contains(&0) {
            return Err(format!("every size must be positive: {self:?}"));
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(format!(
                "{} heads do not divide width {}",
                self.heads, self.width
            ));
        }
        if !self.image_size.is_multiple_of(self.patch) {
            return Err(format!(
                "image size {} is not a multiple of the patch size {}",
                self.image_size, self.patch
            ));
        }
        Ok(())
    }

    /// An encoder with random weights (for tests and timing), every weight drawn from `seed`:
    /// `nn.Linear`/`nn.Conv2d`'s default uniform bounds, `N(0, 1)` class token and position
    /// embedding, unit LayerScale (torch hub's `init_values = 1.0`), unit/zero norms.
    ///
    /// # Panics
    /// If the configuration does not [`validate`](Self::validate).
    pub fn init(&self, device: &Device, seed: u64) -> Dinov2 {
        Dinov2::build(self, self.init_weights(device, seed), device)
    }

    fn init_weights(&self, device: &Device, seed: u64) -> Weights {
        if let Err(e) = self.validate() {
            panic!("Dinov2Config: {e}");
        }
        let mut init = SeededInit::new(seed, device);
        let (w, p) = (self.width, self.patch);
        let patch_bound = 1.0 / ((3 * p * p) as f32).sqrt();
        let patch_weight = init.param([w, 3, p, p], Init::Uniform(patch_bound));
        let patch_bias = init.param([w], Init::Uniform(patch_bound));
        let cls_token = init.param([1, 1, w], Init::Normal);
        let m = self.pretrained_grid;
        let pos_embed = init.param([1, 1 + m * m, w], Init::Normal);
        let blocks = (0..self.depth)
            .map(|_| Block {
                norm1: layer_norm(w, device),
                qkv: init.linear(w, 3 * w),
                proj: init.linear(w, w),
                ls1: layer_scale(w, device),
                norm2: layer_norm(w, device),
                fc1: init.linear(w, self.mlp),
                fc2: init.linear(self.mlp, w),
                ls2: layer_scale(w, device),
                heads: self.heads,
            })
            .collect();
        Weights {
            patch_weight,
            patch_bias,
            cls_token,
            pos_embed,
            blocks,
            norm: layer_norm(w, device),
        }
    }
}

/// A LayerNorm with DINOv2's ε ([`LAYER_NORM_EPS`]).
fn layer_norm(width: usize, device: &Device) -> LayerNorm {
    LayerNormConfig::new(width)
        .with_epsilon(LAYER_NORM_EPS)
        .init(device)
}

/// A LayerScale vector at torch hub's `init_values = 1.0`.
fn layer_scale(width: usize, device: &Device) -> Param<Tensor<1>> {
    Param::from_tensor(Tensor::ones([width], device))
}

/// The MLP's activation: the exact GELU `x · Φ(x) = x/2 · (1 + erf(x/√2))` (`nn.GELU()`'s
/// default, which DINOv2 uses), not the tanh approximation; burn's `gelu` is the erf form
/// (burn-flex evaluates erf with libm). The tanh form differs by up to ~5e-4 per unit.
pub(crate) fn mlp_activation<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    gelu(x)
}

/// The parameters, keyed in torch-hub naming.
#[derive(Module, Debug)]
struct Weights {
    /// `patch_embed.proj.weight`, `[W, 3, p, p]` as PyTorch's Conv2d.
    patch_weight: Param<Tensor<4>>,
    patch_bias: Param<Tensor<1>>,
    /// `[1, 1, W]`.
    cls_token: Param<Tensor<3>>,
    /// The pretrained table `[1, 1 + M², W]` (kept to save the weights back).
    pos_embed: Param<Tensor<3>>,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

impl KeyedModule for Weights {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.cls_token = mapper.map(&join_key(prefix, "cls_token"), Layout::Same, self.cls_token);
        self.pos_embed = mapper.map(&join_key(prefix, "pos_embed"), Layout::Same, self.pos_embed);
        let patch = join_key(prefix, "patch_embed.proj");
        self.patch_weight =
            mapper.map(&join_key(&patch, "weight"), Layout::Same, self.patch_weight);
        self.patch_bias = mapper.map(&join_key(&patch, "bias"), Layout::Same, self.patch_bias);
        self.blocks = self
            .blocks
            .into_iter()
            .enumerate()
            .map(|(i, b)| b.map_keys(&join_key(prefix, &format!("blocks.{i}")), mapper))
            .collect();
        self.norm = self.norm.map_keys(&join_key(prefix, "norm"), mapper);
        self
    }
}

/// One pre-norm block (`NestedTensorBlock` with LayerScale, no drop path at inference).
#[derive(Module, Debug)]
struct Block {
    norm1: LayerNorm,
    /// `attn.qkv`: W → 3W, output columns q, k, v, each head-major.
    qkv: Linear,
    /// `attn.proj`.
    proj: Linear,
    /// `ls1.gamma`.
    ls1: Param<Tensor<1>>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    /// `ls2.gamma`.
    ls2: Param<Tensor<1>>,
    heads: usize,
}

impl Block {
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [_, _, w] = x.dims();
        let attended = self.attention(self.norm1.forward(x.clone()));
        let x = x + attended * self.ls1.val().reshape([1, 1, w]);
        let hidden = mlp_activation(self.fc1.forward(self.norm2.forward(x.clone())));
        x + self.fc2.forward(hidden) * self.ls2.val().reshape([1, 1, w])
    }

    /// DINOv2's `Attention`: `softmax((q · d_h^-½) kᵀ) v` per head, heads concatenated, `proj`.
    fn attention(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, t, w] = x.dims();
        let h = self.heads;
        let dh = w / h;
        let qkv = self.qkv.forward(x);
        let head = |i: usize| {
            qkv.clone()
                .slice([0..b, 0..t, i * w..(i + 1) * w])
                .reshape([b, t, h, dh])
                .swap_dims(1, 2)
        };
        let q = head(0).mul_scalar((dh as f64).powf(-0.5));
        let (k, v) = (head(1), head(2));
        let weights = softmax(q.matmul(k.swap_dims(2, 3)), 3);
        let context = weights.matmul(v).swap_dims(1, 2).reshape([b, t, w]);
        self.proj.forward(context)
    }
}

impl KeyedModule for Block {
    /// torch hub's keys: `norm1`, `attn.qkv`, `attn.proj`, `ls1.gamma`, `norm2`, `mlp.fc1`,
    /// `mlp.fc2`, `ls2.gamma`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.norm1 = self.norm1.map_keys(&join_key(prefix, "norm1"), mapper);
        self.qkv = self.qkv.map_keys(&join_key(prefix, "attn.qkv"), mapper);
        self.proj = self.proj.map_keys(&join_key(prefix, "attn.proj"), mapper);
        self.ls1 = mapper.map(&join_key(prefix, "ls1.gamma"), Layout::Same, self.ls1);
        self.norm2 = self.norm2.map_keys(&join_key(prefix, "norm2"), mapper);
        self.fc1 = self.fc1.map_keys(&join_key(prefix, "mlp.fc1"), mapper);
        self.fc2 = self.fc2.map_keys(&join_key(prefix, "mlp.fc2"), mapper);
        self.ls2 = mapper.map(&join_key(prefix, "ls2.gamma"), Layout::Same, self.ls2);
        self
    }
}

/// Why [`Dinov2::load`] failed.
#[derive(Debug, thiserror::Error)]
pub enum Dinov2LoadError {
    /// No file at the path.
    #[error(
        "DINOv2 weights not found at {}: download dinov2_vits14 (torch hub) or facebook/dinov2-small (Hugging Face) as safetensors and put it there (no network is used at run time)",
        path.display()
    )]
    NotFound {
        /// Where the file was looked for.
        path: PathBuf,
    },
    /// The file could not be read or parsed (the error names the file).
    #[error("DINOv2 weights: {0}")]
    Read(WeightsError),
    /// The file's tensors do not fit the model.
    #[error("DINOv2 weights at {} ({naming:?} naming): {source}", path.display())]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The naming the file was read in.
        naming: Dinov2Naming,
        /// Every offending key, in the file's naming.
        source: WeightsError,
    },
}

/// DINOv2 ViT encoder (frozen): images → the final-normed patch tokens
/// (`x_norm_patchtokens`). See the module docs (in its source).
#[derive(Clone, Debug)]
pub struct Dinov2 {
    weights: Weights,
    config: Dinov2Config,
    /// The position embedding at the configured image size, `[1, 1 + grid², W]`, CLS row first.
    pos: Tensor<3>,
    device: Device,
    /// The weights laid out for the tape-free host forward, copied on its first call and
    /// shared by clones (the encoder is frozen, so they never go stale).
    host: Arc<OnceLock<host::HostDinov2>>,
}

impl Dinov2 {
    fn build(config: &Dinov2Config, weights: Weights, device: &Device) -> Self {
        let weights = weights.no_grad();
        let table = weights
            .pos_embed
            .val()
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("float position embedding");
        let (w, g) = (config.width, config.grid());
        let pos = interpolate_pos_embed(&table, w, g, g);
        let pos = Tensor::from_data(TensorData::new(pos, [1, 1 + g * g, w]), device);
        Self {
            weights,
            config: config.clone(),
            pos,
            device: device.clone(),
            host: Arc::default(),
        }
    }

    /// An encoder of shape `config` with the weights in `tensors`, which use `naming`
    /// (`None`: [detected](Dinov2Naming::detect)). Strict: every tensor present with the right
    /// shape and F32, no tensor left over except the ones the naming ignores (`head.*`,
    /// `mask_token`); all problems are reported at once under the file's key names.
    pub fn from_tensors(
        config: &Dinov2Config,
        tensors: &TensorMap,
        naming: Option<Dinov2Naming>,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        let naming = naming.unwrap_or_else(|| Dinov2Naming::detect(tensors));
        // Parameters are lazy, so this random initialisation is never drawn.
        let weights = config.init_weights(device, 0);
        let hub = naming::to_hub_naming(tensors, naming, &naming::expected_tensors(&weights))?;
        let weights = load_keyed(weights, &hub, "", KeyNaming::Original)?;
        Ok(Self::build(config, weights, device))
    }

    /// ViT-S/14 at 224 px ([`Dinov2Config::vit_small`]) from a local safetensors file in either
    /// naming (detected). A missing file gives an error that says where to put it.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self, Dinov2LoadError> {
        Self::load_with(path, &Dinov2Config::vit_small(), None, device)
    }

    /// [`load`](Self::load) with an explicit shape and (optionally) naming.
    pub fn load_with(
        path: impl AsRef<Path>,
        config: &Dinov2Config,
        naming: Option<Dinov2Naming>,
        device: &Device,
    ) -> Result<Self, Dinov2LoadError> {
        let path = path.as_ref();
        if !path.is_file() {
            return Err(Dinov2LoadError::NotFound {
                path: path.to_path_buf(),
            });
        }
        let tensors = TensorMap::read(path).map_err(Dinov2LoadError::Read)?;
        let naming = naming.unwrap_or_else(|| Dinov2Naming::detect(&tensors));
        Self::from_tensors(config, &tensors, Some(naming), device).map_err(|source| {
            Dinov2LoadError::Mismatch {
                path: path.to_path_buf(),
                naming,
                source,
            }
        })
    }

    /// The weights on the host in `naming` (PyTorch layout), ready for
    /// [`TensorMap::write`]; [`from_tensors`](Self::from_tensors) reads them back.
    pub fn to_tensors(&self, naming: Dinov2Naming) -> TensorMap {
        naming::from_hub_naming(keyed_tensors(&self.weights, ""), naming)
    }

    pub fn config(&self) -> &Dinov2Config {
        &self.config
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The position embedding the forward pass adds, `[1, 1 + grid², W]` (CLS row first), i.e.
    /// the pretrained table interpolated to the configured image size.
    pub fn position_embedding(&self) -> Tensor<3> {
        self.pos.clone()
    }

    /// The patch tokens `x_norm_patchtokens`, `[B, grid², W]` (`[B, 256, 384]` for ViT-S at
    /// 224 px), row-major over the patch grid, of normalised images `[B, 3, S, S]` (see
    /// [`preprocess`](Self::preprocess)). Each image is processed independently of the others.
    ///
    /// # Panics
    /// If the images are not `3 × image_size × image_size`.
    pub fn forward_patch_tokens(&self, images: Tensor<4>) -> Tensor<3> {
        let tokens = self.forward_tokens(images);
        let [b, t, w] = tokens.dims();
        tokens.slice([0..b, 1..t, 0..w])
    }

    /// Every final-normed token, `[B, 1 + grid², W]`: the CLS token (`x_norm_clstoken`) first,
    /// then the patch tokens. On burn's Flex CPU backend without autodiff this runs the fused
    /// host forward (`results/performance.md`); elsewhere, and on autodiff devices (where it is
    /// differentiable in the images), [`forward_tokens_reference`](Self::forward_tokens_reference).
    pub fn forward_tokens(&self, images: Tensor<4>) -> Tensor<3> {
        self.check_images(&images);
        if !fused::supports(&images) || images.is_autodiff() {
            return self.forward_tokens_reference(images);
        }
        let c = &self.config;
        let host = self.host.get_or_init(|| {
            let pos = self
                .pos
                .to_data()
                .try_into_vec_as::<f32>()
                .expect("float position embedding");
            host::HostDinov2::new(c, &self.weights, &pos)
        });
        let batch = images.dims()[0];
        let pixels = images
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("float images");
        let tokens = host.forward_tokens(&pixels, c.image_size);
        let shape = [batch, c.num_patches() + 1, c.width];
        Tensor::from_data(TensorData::new(tokens, shape), &self.device)
    }

    /// [`forward_tokens`](Self::forward_tokens) composed of burn tensor ops, on any device.
    pub fn forward_tokens_reference(&self, images: Tensor<4>) -> Tensor<3> {
        self.check_images(&images);
        let c = &self.config;
        let b = images.dims()[0];
        let patches = self.embed_patches(images);
        let cls = self.weights.cls_token.val().expand([b, 1, c.width]);
        let x = Tensor::cat(vec![cls, patches], 1) + self.pos.clone();
        let x = self
            .weights
            .blocks
            .iter()
            .fold(x, |x, block| block.forward(x));
        self.weights.norm.forward(x)
    }

    fn check_images(&self, images: &Tensor<4>) {
        let c = &self.config;
        let [_, channels, h, w] = images.dims();
        assert_eq!(
            [channels, h, w],
            [3, c.image_size, c.image_size],
            "Dinov2: images must be [B, 3, {0}, {0}]",
            c.image_size
        );
    }

    /// The patch embedding `[B, grid², W]`: a Conv2d with kernel = stride = patch has no
    /// overlap, so it is one matrix product of the non-overlapping patches, flattened
    /// `(channel, row, column)` like the kernel, with the kernel `[W, 3·p·p]`.
    fn embed_patches(&self, images: Tensor<4>) -> Tensor<3> {
        let [b, c, h, w] = images.dims();
        let (p, width) = (self.config.patch, self.config.width);
        let (gh, gw) = (h / p, w / p);
        let patches = images
            .reshape([b, c, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b * gh * gw, c * p * p]);
        let kernel = self
            .weights
            .patch_weight
            .val()
            .reshape([width, c * p * p])
            .transpose();
        let bias = self.weights.patch_bias.val().reshape([1, width]);
        (patches.matmul(kernel) + bias).reshape([b, gh * gw, width])
    }

    /// RGB `u8` images `H × W × 3` (row-major, channels last, 0–255), each `height × width`, as
    /// the reference's transform: bilinear resize to `image_size²` (PyTorch
    /// `align_corners=False`; none when already that size), then ImageNet normalisation on the
    /// 0–255 scale ([`IMAGENET_MEAN_255`], [`IMAGENET_STD_255`]); returns `[B, 3, S, S]` on the
    /// model's device.
    ///
    /// # Panics
    /// If an image does not have `height · width · 3` bytes.
    pub fn preprocess(&self, images: &[&[u8]], height: usize, width: usize) -> Tensor<4> {
        preprocess(images, height, width, self.config.image_size, &self.device)
    }

    /// [`preprocess`](Self::preprocess) then [`forward_patch_tokens`](Self::forward_patch_tokens).
    pub fn encode_images(&self, images: &[&[u8]], height: usize, width: usize) -> Tensor<3> {
        self.forward_patch_tokens(self.preprocess(images, height, width))
    }
}

/// RGB `u8` images `height × width × 3` → `[B, 3, size, size]` normalised, as
/// [`Dinov2::preprocess`].
pub fn preprocess(
    images: &[&[u8]],
    height: usize,
    width: usize,
    size: usize,
    device: &Device,
) -> Tensor<4> {
    let plane = size * size;
    let mut data = Vec::with_capacity(images.len() * 3 * plane);
    for image in images {
        assert_eq!(
            image.len(),
            height * width * 3,
            "preprocess: {} bytes for a {height}×{width} RGB image",
            image.len()
        );
        let resized = if (height, width) == (size, size) {
            image.iter().map(|&v| f32::from(v)).collect()
        } else {
            resize_bilinear(image, (height, width), (size, size), 3)
        };
        for c in 0..3 {
            let (mean, std) = (IMAGENET_MEAN_255[c], IMAGENET_STD_255[c]);
            data.extend((0..plane).map(|i| (resized[i * 3 + c] - mean) / std));
        }
    }
    Tensor::from_data(TensorData::new(data, [images.len(), 3, size, size]), device)
}
