//! The precision a sampling network keeps its convolution kernels in.
//!
//! bf16 halves the bytes batch-1 sampling reads, which is what bounds its time on a CPU
//! (`crate::fused`'s bf16 few-row product); the arithmetic stays f32. It is for inference:
//! a network with bf16 kernels still trains nowhere and saves its rounded kernels.

use std::fmt;
use std::str::FromStr;

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{DType, Tensor};

use crate::fused;

/// How a network's convolution kernels are stored.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WeightPrecision {
    /// As trained (the default).
    #[default]
    F32,
    /// Rounded to bf16 (to nearest, ties to even): few-row products widen them to f32 in
    /// registers, every other product uses an f32 copy of the rounded values.
    Bf16,
}

impl fmt::Display for WeightPrecision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        })
    }
}

impl FromStr for WeightPrecision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            other => Err(format!(
                "unknown weight precision `{other}`: expected `f32` or `bf16`"
            )),
        }
    }
}

/// `module` with its convolution kernels (its float parameters of rank 3 or more) in
/// `precision`, where the fused CPU ops compute (elsewhere they stay f32: only the fused
/// convolution reads bf16 kernels). Converting back to f32 keeps the rounded values.
pub(crate) fn with_kernel_precision<M: Module>(module: M, precision: WeightPrecision) -> M {
    struct Cast(DType);
    impl ModuleMapper for Cast {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let dtype = self.0;
            param.map(|t| {
                if D >= 3 && fused::on_flex(&t) && t.dtype() != dtype {
                    t.cast(dtype)
                } else {
                    t
                }
            })
        }
    }
    let dtype = match precision {
        WeightPrecision::F32 => DType::F32,
        WeightPrecision::Bf16 => DType::BF16,
    };
    module.map(&mut Cast(dtype))
}

#[cfg(test)]
mod tests {
    use burn::module::{Module, ModuleVisitor, Param};
    use burn::tensor::{DType, Device, Distribution, Tensor};

    use super::WeightPrecision;
    use crate::test_util::{assert_close, assert_close_to, values};
    use crate::{ConditionalUnet1D, ConditionalUnet1DConfig};

    /// A U-Net whose products are wide enough for the strips (64 and 128 channels).
    fn net(device: &Device) -> ConditionalUnet1D {
        let net = ConditionalUnet1DConfig::new(7, 20)
            .with_down_dims(vec![64, 128])
            .with_kernel_size(5)
            .with_cond_predict_scale(true)
            .init(device);
        // Mapping materialises the lazily initialised parameters, so clones share them.
        net.with_weight_precision(WeightPrecision::F32)
    }

    fn dtypes(net: &ConditionalUnet1D) -> Vec<(usize, DType)> {
        struct Dtypes(Vec<(usize, DType)>);
        impl ModuleVisitor for Dtypes {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.0.push((D, param.val().dtype()));
            }
        }
        let mut out = Dtypes(Vec::new());
        net.visit(&mut out);
        out.0
    }

    #[test]
    fn bf16_stores_the_kernels_only() {
        let net = net(&Device::flex()).with_weight_precision(WeightPrecision::Bf16);
        let kinds = dtypes(&net);
        assert!(kinds.iter().any(|&(d, _)| d == 3));
        for (rank, dtype) in kinds {
            let want = if rank >= 3 { DType::BF16 } else { DType::F32 };
            assert_eq!(dtype, want, "rank-{rank} parameter");
        }
    }

    /// Batch 1 (16-row products: the bf16 strips) and batch 3 (48 rows: the widened copy)
    /// both compute what f32 computes with the rounded kernels, and stay within bf16's
    /// rounding of the f32 network.
    #[test]
    fn bf16_kernels_compute_the_rounded_network() {
        let device = Device::flex();
        let exact = net(&device);
        let bf16 = exact.clone().with_weight_precision(WeightPrecision::Bf16);
        let rounded = bf16.clone().with_weight_precision(WeightPrecision::F32);
        for batch in [1, 3] {
            let sample =
                Tensor::<3>::random([batch, 16, 7], Distribution::Normal(0.0, 1.0), &device);
            let cond = Tensor::<2>::random([batch, 20], Distribution::Normal(0.0, 1.0), &device);
            let t = Tensor::<1>::from_floats([17.0], &device);
            let run = |net: &ConditionalUnet1D| {
                values(net.forward(sample.clone(), t.clone(), Some(cond.clone())))
            };
            let (ours, same_weights, f32_weights) = (run(&bf16), run(&rounded), run(&exact));
            assert_close(
                &format!("batch {batch}: bf16 vs f32 of its values"),
                ours.clone(),
                same_weights,
            );
            assert_close_to(
                &format!("batch {batch}: bf16 vs f32"),
                ours.clone(),
                f32_weights.clone(),
                1e-2,
            );
            let moved = ours
                .iter()
                .zip(&f32_weights)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(
                moved > 1e-5,
                "batch {batch}: rounding the kernels changed nothing ({moved})"
            );
        }
    }

    #[test]
    fn parses_and_names_both_precisions() {
        for p in [WeightPrecision::F32, WeightPrecision::Bf16] {
            assert_eq!(p.to_string().parse::<WeightPrecision>(), Ok(p));
        }
        let err = "fp16".parse::<WeightPrecision>().unwrap_err();
        assert!(err.contains("`fp16`") && err.contains("bf16"), "{err}");
    }
}
