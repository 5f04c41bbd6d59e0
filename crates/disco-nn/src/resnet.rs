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

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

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
fn conv(channels_in: usize, channels_out: usize, k: usize, stride: usize, dev: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([channels_in, channels_out], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .with_initializer(kaiming_fan_out())
        .init(dev)
}

/// `GroupNorm(channels / features_per_group, channels)`, ε 1e-5, γ = 1, β = 0.
///
/// # Panics
/// If `features_per_group` does not divide `channels`.
fn group_norm(channels: usize, features_per_group: usize, device: &Device) -> GroupNorm {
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
            bn1: group_norm(cout, g, device),
            conv2: conv(cout, cout, 3, 1, device),
            bn2: group_norm(cout, g, device),
            downsample: (s != 1 || cin != cout).then(|| Downsample {
                conv: conv(cin, cout, 1, s, device),
                norm: group_norm(cout, g, device),
            }),
        }
    }
}

/// The shortcut's projection: `downsample = Sequential(conv1x1(stride), norm)`.
#[derive(Module, Debug)]
struct Downsample {
    conv: Conv2d,
    norm: GroupNorm,
}

/// torchvision's `BasicBlock`: `relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))`, where the
/// shortcut is the identity or the [downsample](BasicBlockConfig::init) path.
///
/// Keys: `conv1.weight`, `bn1.{weight,bias}`, `conv2.weight`, `bn2.{weight,bias}`, and
/// `downsample.0.weight`, `downsample.1.{weight,bias}` when there is a downsample path.
#[derive(Module, Debug)]
pub struct BasicBlock {
    conv1: Conv2d,
    bn1: GroupNorm,
    conv2: Conv2d,
    bn2: GroupNorm,
    downsample: Option<Downsample>,
}

impl BasicBlock {
    /// `[B, C_in, H, W]` → `[B, C_out, ⌈H / stride⌉, ⌈W / stride⌉]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let shortcut = match &self.downsample {
            Some(d) => d.norm.forward(d.conv.forward(x.clone())),
            None => x.clone(),
        };
        let y = relu(self.bn1.forward(self.conv1.forward(x)));
        let y = self.bn2.forward(self.conv2.forward(y));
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
            bn1: group_norm(RESNET18_STAGE_CHANNELS[0], g, device),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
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
    pub(crate) conv1: Conv2d,
    pub(crate) bn1: GroupNorm,
    maxpool: MaxPool2d,
    /// `layer1` … `layer4`, two blocks each.
    layers: Vec<Vec<BasicBlock>>,
}

impl ResNet18 {
    /// The trunk's feature map `[B, 512, ⌈H/32⌉, ⌈W/32⌉]` of images `[B, C, H, W]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = relu(self.bn1.forward(self.conv1.forward(x)));
        let x = self.maxpool.forward(x);
        self.layers
            .iter()
            .flatten()
            .fold(x, |x, block| block.forward(x))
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

    use super::*;
    use crate::keys::keyed_tensors;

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
