//! `disco bench roofline`: the machine's two limits — memory read bandwidth and matrix-product
//! rate — measured in the same run as the method's networks, each network's time set against
//! the shorter of its two floors (its FLOPs at the GEMM rate, its weight bytes at the read
//! bandwidth), and a JSON file that `scripts/bench_table.py` joins with
//! `scripts/bench_torch.py`'s PyTorch timings of the same ids.
//!
//! FLOPs are those of the fused ops' GEMMs ([`disco_nn::counted_flops`] across one call): the
//! U-Net's convolutions and the ResNet trunk's. Networks whose products run on burn's own
//! matmul (DINOv2, the dynamics transformer) have none counted here; the table takes
//! PyTorch's `FlopCounterMode` count for them.

use std::path::PathBuf;

use anyhow::{Context, Result};
use disco_nn::burn::module::{Module, ModuleVisitor, Param};
use disco_nn::burn::tensor::{Device, Distribution, Tensor};
use disco_nn::{
    counted_flops, row_major_matmul, ComputeDevice, Dinov2Config, Dinov2Naming, DropoutMasks,
    DynamicsModelConfig, DynamicsObservation, ImageEncoderConfig, Modality, TokenLayout,
    WeightPrecision,
};
use rayon::prelude::*;
use serde::Serialize;

use super::{chunk_call, ms, random_images, random_policy, sync, time_median, TrainingUpdate};
use crate::policy::Preset;

/// What `disco bench roofline` measures.
#[derive(Clone, Debug, PartialEq)]
pub struct RooflineBenchSpec {
    /// Timed repetitions per network (after one untimed warm-up); the median is reported.
    pub repeats: usize,
    /// Only the networks whose id contains one of these (all when empty).
    pub only: Vec<String>,
    /// Where to write the JSON for `scripts/bench_table.py`.
    pub out: Option<PathBuf>,
    /// Where the networks compute (the limits are the CPU's).
    pub device: ComputeDevice,
}

/// The machine's limits.
#[derive(Clone, Copy, Debug, Serialize)]
struct Limits {
    read_gbps: f64,
    gemm_gflops: f64,
}

/// One network's measurement, as `scripts/bench_torch.py` writes its own.
#[derive(Debug, Serialize)]
struct Measured {
    id: String,
    ms: f64,
    batch: usize,
    flops: Option<f64>,
    bytes: Option<f64>,
    repeats: usize,
}

#[derive(Serialize)]
struct Report<'a> {
    source: &'static str,
    version: String,
    threads: usize,
    machine: String,
    limits: Limits,
    results: &'a [Measured],
}

/// Values read per bandwidth pass: 256 MiB of f32, far past any cache.
const READ_VALUES: usize = 64 << 20;

/// The side of the square products the GEMM rate is measured on.
const GEMM_SIDE: usize = 2048;

/// The best of `repeats` reads of a 256 MiB buffer by all threads, in GB/s. Each thread sums
/// its chunks in 16 lanes, so the loop runs at memory speed rather than at one add per value.
fn read_bandwidth(repeats: usize) -> f64 {
    let data = vec![1.0f32; READ_VALUES];
    let pass = || {
        let total: f32 = data
            .par_chunks(1 << 16)
            .map(|chunk| {
                let lanes = chunk.chunks_exact(16).fold([0.0f32; 16], |mut acc, v| {
                    acc.iter_mut().zip(v).for_each(|(a, x)| *a += x);
                    acc
                });
                lanes.iter().sum::<f32>()
            })
            .sum();
        std::hint::black_box(total);
    };
    let (_, best) = time_median(repeats, pass);
    (READ_VALUES * size_of::<f32>()) as f64 / best.as_secs_f64() / 1e9
}

/// The best of `repeats` `2048 × 2048 × 2048` products by the fused ops' GEMM, in GFLOP/s.
fn gemm_rate(repeats: usize) -> f64 {
    let n = GEMM_SIDE;
    let a: Vec<f32> = (0..n * n).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let (_, best) = time_median(repeats, || {
        std::hint::black_box(row_major_matmul(n, n, n, &a, &b));
    });
    2.0 * (n * n * n) as f64 / best.as_secs_f64() / 1e9
}

/// A network call to time: its id, batch, bytes that must be read per call (the weights,
/// once per pass), and the call.
struct Case<'a> {
    id: String,
    batch: usize,
    bytes: f64,
    call: Box<dyn FnMut() + 'a>,
}

/// f32 bytes of `params` values read `passes` times.
fn weight_bytes(params: usize, passes: usize) -> f64 {
    (params * passes * size_of::<f32>()) as f64
}

/// Bytes of `module`'s parameters as stored (a bf16 kernel's values two bytes each).
fn stored_bytes<M: Module>(module: &M) -> usize {
    struct Bytes(usize);
    impl ModuleVisitor for Bytes {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let value = param.val();
            self.0 += value.shape().num_elements() * value.dtype().size();
        }
    }
    let mut bytes = Bytes(0);
    module.visit(&mut bytes);
    bytes.0
}

/// The networks, each built only when `wanted` says so.
fn run_cases(
    args: &RooflineBenchSpec,
    device: &Device,
    mut record: impl FnMut(Case<'_>) -> Result<()>,
) -> Result<()> {
    let wanted = |id: &str| args.only.is_empty() || args.only.iter().any(|s| id.contains(s));
    for preset in [Preset::Cpu, Preset::Paper] {
        let name = format!("{preset:?}").to_lowercase();
        let config = preset.policy(32, 7);
        let passes = config.num_inference_steps;
        for batch in [1, 64] {
            let id = format!("unet-{name}-chunk-b{batch}");
            if wanted(&id) {
                let policy = random_policy(&config, device)?;
                let bytes = weight_bytes(policy.unet().num_params(), passes);
                record(Case {
                    id,
                    batch,
                    bytes,
                    call: Box::new(move || chunk_call(&policy, batch)),
                })?;
            }
        }
        // bf16 kernels where they pay: batch 1, whose time is the time to read the weights.
        let id = format!("unet-{name}-chunk-b1-bf16");
        if wanted(&id) {
            let mut policy = random_policy(&config, device)?;
            policy.set_weight_precision(WeightPrecision::Bf16)?;
            let bytes = (stored_bytes(policy.unet()) * passes) as f64;
            record(Case {
                id,
                batch: 1,
                bytes,
                call: Box::new(move || chunk_call(&policy, 1)),
            })?;
        }
        let id = format!("unet-{name}-train-b256");
        if wanted(&id) {
            let mut update = TrainingUpdate::new(&config, preset, 256, device);
            let bytes = weight_bytes(update.model.num_params(), 1);
            record(Case {
                id,
                batch: 256,
                bytes,
                call: Box::new(move || update.run()),
            })?;
        }
    }
    for side in [84, 200] {
        let config = ImageEncoderConfig::new(side, side);
        let id = format!("resnet18gn-{side}-fwd-b50");
        if wanted(&id) {
            let encoder = config.init(device);
            let images = random_images(50, side, device);
            let bytes = weight_bytes(encoder.num_params(), 1);
            record(Case {
                id,
                batch: 50,
                bytes,
                call: Box::new(move || {
                    let _ = encoder.forward(images.clone()).into_data();
                }),
            })?;
        }
        let id = format!("resnet18gn-{side}-fwdbwd-b16");
        if wanted(&id) {
            let train = device.clone().autodiff();
            let encoder = config.init(&train);
            let images = random_images(16, side, &train);
            let bytes = weight_bytes(encoder.num_params(), 1);
            record(Case {
                id,
                batch: 16,
                bytes,
                call: Box::new(move || {
                    let _ = encoder.forward(images.clone()).sum().backward();
                    sync(&train);
                }),
            })?;
        }
    }
    for batch in [1, 8] {
        let id = format!("dinov2s14-224-fwd-b{batch}");
        if wanted(&id) {
            let model = Dinov2Config::vit_small().init(device, 0);
            let images = Tensor::<4>::random([batch, 3, 224, 224], Distribution::Default, device);
            let params = model.to_tensors(Dinov2Naming::TorchHub);
            let bytes = weight_bytes(params.iter().map(|(_, t)| t.data.len()).sum(), 1);
            record(Case {
                id,
                batch,
                bytes,
                call: Box::new(move || {
                    let _ = model.forward_patch_tokens(images.clone()).into_data();
                }),
            })?;
        }
    }
    let dino = Dinov2Config::vit_small();
    for image in [false, true] {
        for preset in [Preset::Cpu, Preset::Paper] {
            for batch in [1, 8] {
                let modality = if image { "image" } else { "state" };
                let name = format!("{preset:?}").to_lowercase();
                let id = format!("dynamics-{modality}-{name}-fwdbwd-b{batch}");
                if !wanted(&id) {
                    continue;
                }
                let mut config = match preset {
                    Preset::Cpu => DynamicsModelConfig::cpu(),
                    Preset::Paper => DynamicsModelConfig::paper(),
                };
                if image {
                    config = config
                        .with_tokens(TokenLayout::playtable_image(dino.num_patches(), dino.width));
                }
                let call = dynamics_call(&config, batch, device);
                record(Case {
                    id,
                    batch,
                    bytes: call.0,
                    call: call.1,
                })?;
            }
        }
    }
    Ok(())
}

/// The dynamics model as DynaGuide calls it inside a guided chunk: the observation tokens
/// made once (the guide caches them), then forward from the action chunk and the gradient of
/// the prediction's sum with respect to the chunk only, the weights frozen. Returns the
/// weight bytes and the call.
fn dynamics_call<'a>(
    config: &DynamicsModelConfig,
    batch: usize,
    device: &Device,
) -> (f64, Box<dyn FnMut() + 'a>) {
    let train = device.clone().autodiff();
    let model = config.init(&train, 0).no_grad();
    let layout = &config.tokens;
    let observation = match layout.modality {
        Modality::State => DynamicsObservation::Scene(Tensor::random(
            [batch, layout.scene_dim()],
            Distribution::Default,
            &train,
        )),
        Modality::Image {
            patches,
            patch_width,
        } => DynamicsObservation::Patches(Tensor::random(
            [batch, patches, patch_width],
            Distribution::Normal(0.0, 1.0),
            &train,
        )),
    };
    let tokens = model.observation_tokens(observation).detach();
    let proprio = Tensor::<2>::random(
        [batch, layout.proprio_dim],
        Distribution::Uniform(-1.0, 1.0),
        &train,
    );
    let chunk = Tensor::<3>::random(
        [batch, layout.horizon, layout.action_dim],
        Distribution::Normal(0.0, 1.0),
        &train,
    );
    let bytes = weight_bytes(model.num_params(), 1);
    let call = move || {
        let actions = chunk.clone().require_grad();
        let encoded = model.encode(
            tokens.clone(),
            proprio.clone(),
            actions.clone(),
            &mut DropoutMasks::none(),
        );
        let grads = model.decode(encoded).sum().backward();
        let _ = actions.grad(&grads).expect("chunk gradient").into_data();
    };
    (bytes, Box::new(call))
}

/// Runs `disco bench roofline`: the limits, then one row per network.
pub fn run_roofline_bench(args: &RooflineBenchSpec) -> Result<()> {
    anyhow::ensure!(args.repeats > 0, "--repeats must be at least 1");
    let device = args.device.device()?;
    super::print_machine(args.device, &device);
    crate::say!("build: {}", super::build_profile());
    let limits = Limits {
        read_gbps: read_bandwidth(5),
        gemm_gflops: gemm_rate(3),
    };
    crate::say!(
        "limits: memory read {:.1} GB/s, f32 GEMM {:.0} GFLOP/s ({GEMM_SIDE}³, {} threads)",
        limits.read_gbps,
        limits.gemm_gflops,
        rayon::current_num_threads()
    );
    crate::say!("");
    crate::say!("| network | batch | median | min | GFLOP | weights MB | floor | of the floor |");
    crate::say!("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let mut results = Vec::new();
    run_cases(args, &device, |mut case| {
        let before = counted_flops();
        (case.call)();
        sync(&device);
        let flops = (counted_flops() - before) as f64;
        let (median, min) = time_median(args.repeats, &mut case.call);
        let flops = (flops > 0.0).then_some(flops);
        let floor = floor_seconds(limits, flops, case.bytes);
        let fmt_flops = flops.map_or("—".into(), |f| format!("{:.2}", f / 1e9));
        crate::say!(
            "| {} | {} | {:.1} ms | {:.1} ms | {fmt_flops} | {:.1} | {:.1} ms | {:.2} |",
            case.id,
            case.batch,
            ms(median),
            ms(min),
            case.bytes / 1e6,
            floor * 1e3,
            floor / median.as_secs_f64()
        );
        results.push(Measured {
            id: case.id,
            ms: ms(median),
            batch: case.batch,
            flops,
            bytes: Some(case.bytes),
            repeats: args.repeats,
        });
        Ok(())
    })?;
    if let Some(out) = &args.out {
        let report = Report {
            source: "disco",
            version: crate::output::git_revision().unwrap_or_else(|| "unknown".into()),
            threads: rayon::current_num_threads(),
            machine: crate::output::machine(),
            limits,
            results: &results,
        };
        let json = serde_json::to_string_pretty(&report)?;
        disco_io::write_atomic(out, json.as_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
        crate::say!("wrote {}", out.display());
    }
    Ok(())
}

/// The shorter time a call can take: its FLOPs at the GEMM rate or its bytes at the read
/// bandwidth, whichever is longer (a network without counted FLOPs: its bytes only).
fn floor_seconds(limits: Limits, flops: Option<f64>, bytes: f64) -> f64 {
    let compute = flops.map_or(0.0, |f| f / (limits.gemm_gflops * 1e9));
    compute.max(bytes / (limits.read_gbps * 1e9))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_floor_is_the_slower_of_compute_and_memory() {
        let limits = Limits {
            read_gbps: 50.0,
            gemm_gflops: 100.0,
        };
        // 1 GFLOP at 100 GFLOP/s: 10 ms; 100 MB at 50 GB/s: 2 ms.
        assert!((floor_seconds(limits, Some(1e9), 1e8) - 0.010).abs() < 1e-12);
        // 1 GB of weights: 20 ms, longer than its 10 ms of compute.
        assert!((floor_seconds(limits, Some(1e9), 1e9) - 0.020).abs() < 1e-12);
        assert!((floor_seconds(limits, None, 1e8) - 0.002).abs() < 1e-12);
    }

    #[test]
    fn counted_flops_cover_a_fused_network() {
        let device = Device::flex();
        let encoder = ImageEncoderConfig::new(33, 33).init(&device);
        let images = random_images(1, 33, &device);
        let before = counted_flops();
        let _ = encoder.forward(images).into_data();
        // ResNet18's convolutions at 33 px: conv1 alone is 2·17²·147·64 ≈ 5.4 MFLOP.
        assert!(counted_flops() - before > 5_000_000);
    }
}
