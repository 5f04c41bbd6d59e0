//! ResNet18's convolutional trunk with GroupNorm, the backbone of the reference's robomimic image
//! encoder (`ResNet18Conv`: torchvision's `resnet18(weights=None)` without its average pool and
//! classifier, `children()[:-2]`), with every `BatchNorm2d` replaced by
//! `GroupNorm(C // 16, C)` as diffusion_policy's `replace_bn_with_gn` does (BatchNorm and the
//! policy's EMA do not mix).
//!
//! ```text
//! conv1 7×7/2 (no bias) → bn1 GroupNorm → ReLU → max pool 3×3/2
//! layer1: 2 × BasicBlock(64)         stride 1
//! layer2: 2 × BasicBlock(128)        first block stride 2, 1×1/2 downsample
//! layer3: 2 × BasicBlock(256)        ditto
//! layer4: 2 × BasicBlock(512)        ditto            → [B, 512, ⌈H/32⌉, ⌈W/32⌉]
//! ```
//!
//! Keys are torchvision's `resnet18` state-dict names (`conv1.weight`, `bn1.{weight,bias}`,
//! `layer2.0.conv1.weight`, `layer2.0.downsample.{0,1}.…`); a GroupNorm has no running
//! statistics, so a GroupNorm ResNet's state dict is exactly these keys. Initialisation is
//! torchvision's: convolutions `kaiming_normal_(mode="fan_out", nonlinearity="relu")`, norms
//! γ = 1, β = 0, drawn from the device's RNG when first used (see `Device::seed`).
//!
//! **Layout.** The trunk takes and returns PyTorch's `[B, C, H, W]` but computes channels-last
//! `[B, H, W, C]` inside: every convolution is one GEMM over the batch
//! ([`ChannelsLastConv2d`]), each GroupNorm fused with the ReLU after it, the pool fused too
//! (`crate::fused`, f32 on the Flex backend). [`ResNet18::forward_reference`] runs the same
//! trunk on burn's own ops, which any backend runs and the tests compare against.

use burn::config::Config;
use burn::module::Module;
use burn::nn::pool::MaxPool2dConfig;
use burn::nn::{GroupNorm, GroupNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use crate::channels_last::group_norm;
use crate::channels_last_conv2d::ChannelsLastConv2d;
use crate::fused::{self, Activation, NormSettings, PoolSettings};
use crate::keys::{join_key, KeyMapper, KeyedModule};

/// Channels of the four stages.
pub const RESNET18_STAGE_CHANNELS: [usize; 4] = [64, 128, 256, 512];

/// torchvision's `kaiming_normal_(mode="fan_out", nonlinearity="relu")`: N(0, 2 / fan_out).
fn kaiming_fan_out() -> Initializer {
    Initializer::KaimingNormal {
        gain: std::f64::consts::SQRT_2,
        fan_out_only: true,
    }
}

/// A bias-free `k × k` convolution with torchvision's padding `k / 2` and initialisation.
fn conv(
    channels_in: usize,
    channels_out: usize,
    k: usize,
    stride: usize,
    dev: &Device,
) -> ChannelsLastConv2d {
    ChannelsLastConv2d::new(
        [channels_in, channels_out],
        k,
        stride,
        k / 2,
        &kaiming_fan_out(),
        dev,
    )
}

/// The trunk's max pool: 3×3, stride 2, padding 1.
const POOL: PoolSettings = PoolSettings {
    kernel: 3,
    stride: 2,
    padding: 1,
};

/// Which implementation every layer runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernels {
    /// The fused ops where the tensor allows them (f32 on Flex), burn's ops elsewhere.
    Fused,
    /// burn's ops everywhere.
    Reference,
}

impl Kernels {
    fn conv(self, layer: &ChannelsLastConv2d, x: Tensor<4>) -> Tensor<4> {
        match self {
            Kernels::Fused => layer.forward(x),
            Kernels::Reference => layer.forward_reference(x),
        }
    }

    /// `activation(norm(x))` over `[B, H, W, C]`.
    fn norm(self, norm: &GroupNorm, x: Tensor<4>, activation: Activation) -> Tensor<4> {
        if let (Kernels::Fused, Some(gamma), Some(beta), true) =
            (self, &norm.gamma, &norm.beta, fused::supports(&x))
        {
            let settings = NormSettings {
                groups: norm.num_groups,
                epsilon: norm.epsilon,
                activation,
            };
            return fused::group_norm_activation(x, gamma.val(), beta.val(), settings);
        }
        let [b, h, w, c] = x.dims();
        let y = group_norm(x.reshape([b, h * w, c]), norm).reshape([b, h, w, c]);
        match activation {
            Activation::Relu => relu(y),
            Activation::Identity => y,
            Activation::Mish => unreachable!("the trunk has no Mish"),
        }
    }

    fn pool(self, x: Tensor<4>) -> Tensor<4> {
        if self == Kernels::Fused && fused::supports(&x) {
            return fused::max_pool2d(x, POOL);
        }
        let (k, s, p) = (POOL.kernel, POOL.stride, POOL.padding);
        let pool = MaxPool2dConfig::new([k, k])
            .with_strides([s, s])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .init();
        pool.forward(x.permute([0, 3, 1, 2])).permute([0, 2, 3, 1])
    }
}

/// `GroupNorm(channels / features_per_group, channels)`, ε 1e-5, γ = 1, β = 0.
///
/// # Panics
/// If `features_per_group` does not divide `channels`.
fn norm_layer(channels: usize, features_per_group: usize, device: &Device) -> GroupNorm {
    assert!(
        features_per_group > 0 && channels.is_multiple_of(features_per_group),
        "GroupNorm: {channels} channels are not divisible into groups of {features_per_group}"
    );
    GroupNormConfig::new(channels / features_per_group, channels).init(device)
}

/// One spatial side after a stride-2 layer with kernel `k` and padding `k / 2` (odd `k`), or
/// a 1×1 stride-2 convolution: `⌊(n − 1) / 2⌋ + 1 = ⌈n / 2⌉`.
fn halved(n: usize) -> usize {
    n.div_ceil(2)
}

/// Configuration of a [`BasicBlock`].
#[derive(Config, Debug, PartialEq)]
pub struct BasicBlockConfig {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Stride of the first convolution (and of the downsample path).
    #[config(default = 1)]
    pub stride: usize,
    /// Channels per GroupNorm group (16: `replace_bn_with_gn`'s `features_per_group`).
    #[config(default = 16)]
    pub features_per_group: usize,
}

impl BasicBlockConfig {
    /// A block with torchvision's initialisation; it has a downsample path (1×1 convolution and
    /// norm) when the stride or the channel count changes, as torchvision's `_make_layer`.
    ///
    /// # Panics
    /// If `features_per_group` does not divide `channels_out`.
    pub fn init(&self, device: &Device) -> BasicBlock {
        let (cin, cout, s, g) = (
            self.channels_in,
            self.channels_out,
            self.stride,
            self.features_per_group,
        );
        BasicBlock {
            conv1: conv(cin, cout, 3, s, device),
            bn1: norm_layer(cout, g, device),
            conv2: conv(cout, cout, 3, 1, device),
            bn2: norm_layer(cout, g, device),
            downsample: (s != 1 || cin != cout).then(|| Downsample {
                conv: conv(cin, cout, 1, s, device),
                norm: norm_layer(cout, g, device),
            }),
        }
    }
}

/// The shortcut's projection: `downsample = Sequential(conv1x1(stride), norm)`.
#[derive(Module, Debug)]
struct Downsample {
    conv: ChannelsLastConv2d,
    norm: GroupNorm,
}

/// torchvision's `BasicBlock`: `relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))`, where the
/// shortcut is the identity or the [downsample](BasicBlockConfig::init) path.
///
/// Keys: `conv1.weight`, `bn1.{weight,bias}`, `conv2.weight`, `bn2.{weight,bias}`, and
/// `downsample.0.weight`, `downsample.1.{weight,bias}` when there is a downsample path.
#[derive(Module, Debug)]
pub struct BasicBlock {
    conv1: ChannelsLastConv2d,
    bn1: GroupNorm,
    conv2: ChannelsLastConv2d,
    bn2: GroupNorm,
    downsample: Option<Downsample>,
}

impl BasicBlock {
    /// Channels-last `[B, H, W, C_in]` → `[B, ⌈H / stride⌉, ⌈W / stride⌉, C_out]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.run(x, Kernels::Fused)
    }

    fn run(&self, x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
        let shortcut = match &self.downsample {
            Some(d) => kernels.norm(
                &d.norm,
                kernels.conv(&d.conv, x.clone()),
                Activation::Identity,
            ),
            None => x.clone(),
        };
        let y = kernels.norm(&self.bn1, kernels.conv(&self.conv1, x), Activation::Relu);
        let y = kernels.norm(
            &self.bn2,
            kernels.conv(&self.conv2, y),
            Activation::Identity,
        );
        relu(y + shortcut)
    }

    /// The block's GroupNorms with their keys (relative to the block), in key order.
    fn norms(&self) -> Vec<(&'static str, &GroupNorm)> {
        let mut norms = vec![("bn1", &self.bn1), ("bn2", &self.bn2)];
        if let Some(d) = &self.downsample {
            norms.push(("downsample.1", &d.norm));
        }
        norms
    }
}

impl KeyedModule for BasicBlock {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.conv1 = self.conv1.map_keys(&join_key(prefix, "conv1"), mapper);
        self.bn1 = self.bn1.map_keys(&join_key(prefix, "bn1"), mapper);
        self.conv2 = self.conv2.map_keys(&join_key(prefix, "conv2"), mapper);
        self.bn2 = self.bn2.map_keys(&join_key(prefix, "bn2"), mapper);
        self.downsample = self.downsample.map(|mut d| {
            d.conv = d.conv.map_keys(&join_key(prefix, "downsample.0"), mapper);
            d.norm = d.norm.map_keys(&join_key(prefix, "downsample.1"), mapper);
            d
        });
        self
    }
}

/// Configuration of a [`ResNet18`] trunk.
#[derive(Config, Debug, PartialEq)]
pub struct ResNet18Config {
    /// Input channels (3 for RGB; robomimic swaps `conv1` for another count).
    #[config(default = 3)]
    pub channels_in: usize,
    /// Channels per GroupNorm group: every norm over `C` channels has `C / features_per_group`
    /// groups (16, as the reference: 4, 8, 16 and 32 groups in the four stages).
    #[config(default = 16)]
    pub features_per_group: usize,
}

impl ResNet18Config {
    /// A trunk with torchvision's initialisation.
    ///
    /// # Panics
    /// If `features_per_group` does not divide 64.
    pub fn init(&self, device: &Device) -> ResNet18 {
        let g = self.features_per_group;
        let mut channels = RESNET18_STAGE_CHANNELS[0];
        let layers = RESNET18_STAGE_CHANNELS
            .iter()
            .enumerate()
            .map(|(i, &cout)| {
                let stride = if i == 0 { 1 } else { 2 };
                let first = BasicBlockConfig::new(channels, cout)
                    .with_stride(stride)
                    .with_features_per_group(g)
                    .init(device);
                let second = BasicBlockConfig::new(cout, cout)
                    .with_features_per_group(g)
                    .init(device);
                channels = cout;
                vec![first, second]
            })
            .collect();
        ResNet18 {
            conv1: conv(self.channels_in, RESNET18_STAGE_CHANNELS[0], 7, 2, device),
            bn1: norm_layer(RESNET18_STAGE_CHANNELS[0], g, device),
            layers,
        }
    }

    /// The side of the trunk's output map for an input side of `n` pixels: five halvings
    /// (conv1, max pool, layers 2–4), each `⌈n / 2⌉`, so `⌈n / 32⌉` (3 at 84 px, 7 at 200).
    pub fn output_side(n: usize) -> usize {
        (0..5).fold(n, |n, _| halved(n))
    }
}

/// ResNet18 without its average pool and classifier, GroupNorm for BatchNorm: images
/// `[B, C, H, W]` → features `[B, 512, ⌈H/32⌉, ⌈W/32⌉]`. See the module docs (in its source).
#[derive(Module, Debug)]
pub struct ResNet18 {
    pub(crate) conv1: ChannelsLastConv2d,
    pub(crate) bn1: GroupNorm,
    /// `layer1` … `layer4`, two blocks each.
    layers: Vec<Vec<BasicBlock>>,
}

impl ResNet18 {
    /// The trunk's feature map `[B, 512, ⌈H/32⌉, ⌈W/32⌉]` of images `[B, C, H, W]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.run(x, Kernels::Fused)
    }

    /// [`Self::forward`] on burn's own ops only: the reference of the fused path.
    pub fn forward_reference(&self, x: Tensor<4>) -> Tensor<4> {
        self.run(x, Kernels::Reference)
    }

    fn run(&self, x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
        let x = kernels.conv(&self.conv1, x.permute([0, 2, 3, 1]));
        let x = kernels.pool(kernels.norm(&self.bn1, x, Activation::Relu));
        let y = self
            .layers
            .iter()
            .flatten()
            .fold(x, |x, block| block.run(x, kernels));
        y.permute([0, 3, 1, 2])
    }

    /// Every GroupNorm as (torchvision key, channels, groups), in key order; the reference has
    /// `groups = channels / 16` everywhere.
    pub fn group_norms(&self) -> Vec<(String, usize, usize)> {
        let mut norms = vec![("bn1".to_string(), &self.bn1)];
        for (i, layer) in self.layers.iter().enumerate() {
            for (j, block) in layer.iter().enumerate() {
                for (name, norm) in block.norms() {
                    norms.push((format!("layer{}.{j}.{name}", i + 1), norm));
                }
            }
        }
        norms
            .into_iter()
            .map(|(key, n)| (key, n.num_channels, n.num_groups))
            .collect()
    }
}

impl KeyedModule for ResNet18 {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.conv1 = self.conv1.map_keys(&join_key(prefix, "conv1"), mapper);
        self.bn1 = self.bn1.map_keys(&join_key(prefix, "bn1"), mapper);
        self.layers = self
            .layers
            .into_iter()
            .enumerate()
            .map(|(i, layer)| {
                layer
                    .into_iter()
                    .enumerate()
                    .map(|(j, block)| {
                        block.map_keys(&join_key(prefix, &format!("layer{}.{j}", i + 1)), mapper)
                    })
                    .collect()
            })
            .collect();
        self
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Tensor;

    use burn::tensor::Distribution;

    use super::*;
    use crate::keys::keyed_tensors;
    use crate::test_util::{
        assert_close_to, assert_same_output_and_input_gradient, keyed_gradients, values,
    };

    #[test]
    fn resnet18_group_norms_have_channels_over_16_groups() {
        let trunk = ResNet18Config::new().init(&Device::flex());
        let norms = trunk.group_norms();
        // bn1, 2 per block × 8 blocks, and the downsample norms of layers 2–4.
        assert_eq!(norms.len(), 1 + 16 + 3);
        for (key, channels, groups) in &norms {
            assert_eq!(*groups, channels / 16, "{key}: {channels} channels");
        }
        let find = |k: &str| norms.iter().find(|(key, ..)| key == k).unwrap().clone();
        assert_eq!(find("bn1"), ("bn1".into(), 64, 4));
        assert_eq!(
            find("layer2.0.downsample.1"),
            ("layer2.0.downsample.1".into(), 128, 8)
        );
        assert_eq!(find("layer3.1.bn2"), ("layer3.1.bn2".into(), 256, 16));
        assert_eq!(find("layer4.1.bn2"), ("layer4.1.bn2".into(), 512, 32));
    }

    /// torchvision's resnet18 has 62 parameter tensors; all but `fc.{weight,bias}` are here
    /// under its names and shapes, 11,176,512 values (11,689,512 less the 513,000 of `fc`).
    #[test]
    fn resnet18_keys_and_shapes_are_torchvisions() {
        let trunk = ResNet18Config::new().init(&Device::flex());
        let tensors = keyed_tensors(&trunk, "");
        assert_eq!(tensors.len(), 62 - 2);
        let shape = |k: &str| {
            tensors
                .get(k)
                .unwrap_or_else(|| panic!("{k}"))
                .shape
                .clone()
        };
        assert_eq!(shape("conv1.weight"), [64, 3, 7, 7]);
        assert_eq!(shape("bn1.weight"), [64]);
        assert_eq!(shape("layer1.0.conv1.weight"), [64, 64, 3, 3]);
        assert_eq!(shape("layer2.0.conv1.weight"), [128, 64, 3, 3]);
        assert_eq!(shape("layer2.0.downsample.0.weight"), [128, 64, 1, 1]);
        assert_eq!(shape("layer2.0.downsample.1.bias"), [128]);
        assert_eq!(shape("layer4.1.conv2.weight"), [512, 512, 3, 3]);
        assert!(tensors.get("layer1.0.downsample.0.weight").is_none());
        assert!(tensors
            .keys()
            .all(|k| !k.contains("conv") || k.ends_with("weight")));
        let values: usize = tensors.iter().map(|(_, t)| t.data.len()).sum();
        assert_eq!(values, 11_176_512);
    }

    /// `kaiming_normal_(mode="fan_out")`: conv1's weights have variance 2 / (64 · 7 · 7).
    #[test]
    fn resnet18_convolutions_have_torchvisions_initialisation() {
        let device = Device::flex();
        device.seed(7);
        let trunk = ResNet18Config::new().init(&device);
        let w = &keyed_tensors(&trunk, "")
            .get("layer3.0.conv2.weight")
            .unwrap()
            .data
            .clone();
        let var = w.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / w.len() as f64;
        let expected = 2.0 / (256.0 * 9.0);
        assert!(
            (var / expected - 1.0).abs() < 0.02,
            "variance {var} vs {expected}"
        );
    }

    /// The fused trunk (channels-last GEMM convolutions, fused norms and pool) gives the
    /// features of the same trunk on burn's ops.
    ///
    /// Gradients are compared block by block (next test), not through the whole trunk: the
    /// two paths sum in different orders, and a pre-activation within ~1e-6 of ReLU's kink
    /// (one among the 60 k of this input, at layer4.1.bn1) then takes slope 1 on one side and
    /// 0 on the other, which moves every gradient upstream of it by a few per cent.
    #[test]
    fn fused_trunk_gives_the_reference_features() {
        let device = Device::flex();
        device.seed(11);
        let trunk = ResNet18Config::new().init(&device);
        let x = Tensor::<4>::random([2, 3, 40, 36], Distribution::Normal(0.5, 0.3), &device);
        let (fused, reference) = (trunk.forward(x.clone()), trunk.forward_reference(x));
        assert_eq!(fused.dims(), [2, 512, 2, 2]);
        assert_close_to("features", values(fused), values(reference), 1e-4);
    }

    /// A block (with and without its downsample path, at layer 4's 2 × 2 maps and layer 1's
    /// width) on both paths: output, input gradient and every parameter's gradient.
    #[test]
    fn fused_block_equals_the_reference_forward_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(5);
        for (c_in, c_out, stride, side) in [(512, 512, 1, 2), (256, 512, 2, 4), (64, 64, 1, 10)] {
            let block = BasicBlockConfig::new(c_in, c_out)
                .with_stride(stride)
                .init(&device);
            let x = Tensor::<4>::random(
                [2, side, side, c_in],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let x = relu(x).require_grad();
            let (fused, reference) = (
                block.run(x.clone(), Kernels::Fused),
                block.run(x.clone(), Kernels::Reference),
            );
            let (g_fused, g_ref) = assert_same_output_and_input_gradient(&x, fused, reference);
            let (ours, theirs) = (
                keyed_gradients(&block, &g_fused),
                keyed_gradients(&block, &g_ref),
            );
            assert_eq!(ours.len(), if stride == 1 { 6 } else { 9 });
            for ((key, a), (_, b)) in ours.into_iter().zip(theirs) {
                assert_close_to(&format!("{key} gradient"), a, b, 5e-5);
            }
        }
    }

    #[test]
    fn resnet18_output_is_512_channels_at_a_32nd_of_the_side() {
        assert_eq!(ResNet18Config::output_side(84), 3);
        assert_eq!(ResNet18Config::output_side(200), 7);
        assert_eq!(ResNet18Config::output_side(76), 3);
        assert_eq!(ResNet18Config::output_side(32), 1);
        let device = Device::flex();
        let trunk = ResNet18Config::new().init(&device);
        let y = trunk.forward(Tensor::ones([2, 3, 64, 40], &device));
        assert_eq!(y.dims(), [2, 512, 2, 2]);
    }
}
