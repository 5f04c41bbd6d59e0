use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::resample::bicubic_resize;
use super::*;
use crate::tensor_map::HostTensor;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec_as::<f32>().unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Depth 2, width 32, 2 heads, MLP 64, patch 14, 42 px (grid 3) from a pretrained grid of 4, so
/// the position embedding is interpolated.
fn tiny() -> Dinov2Config {
    Dinov2Config::new()
        .with_depth(2)
        .with_width(32)
        .with_heads(2)
        .with_mlp(64)
        .with_pretrained_grid(4)
        .with_image_size(42)
}

/// Every parameter with distinct values in ±`bound` (norms, biases and LayerScale included), so
/// that no term hides behind a one or a zero.
fn scramble(model: Dinov2, seed: u64, bound: f32) -> Dinov2 {
    struct Scramble(ChaCha8Rng, f32);
    impl ModuleMapper for Scramble {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (rng, bound) = (&mut self.0, self.1);
            param.map(|t| {
                let dims = t.dims();
                let n: usize = dims.iter().product();
                let v: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
                Tensor::from_data(TensorData::new(v, dims), &t.device())
            })
        }
    }
    let device = model.device().clone();
    let weights = model
        .weights
        .map(&mut Scramble(ChaCha8Rng::seed_from_u64(seed), bound));
    Dinov2::build(&model.config, weights, &device)
}

fn random_images(batch: usize, size: usize, seed: u64, device: &Device) -> Tensor<4> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = batch * 3 * size * size;
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect();
    Tensor::from_data(TensorData::new(v, [batch, 3, size, size]), device)
}

// ---------------------------------------------------------------------------------------------
// Weights: namings, strictness, files.

#[test]
fn dinov2_hub_and_hf_namings_load_to_the_same_tokens() {
    let device = Device::flex();
    let config = tiny();
    let model = scramble(config.init(&device, 1), 2, 0.5);
    let x = random_images(2, 42, 3, &device);
    let expected = values(model.forward_patch_tokens(x.clone()));

    let hub = model.to_tensors(Dinov2Naming::TorchHub);
    let hf = model.to_tensors(Dinov2Naming::HuggingFace);
    // 4 embedding tensors, 14 (hub) or 18 (HF: q, k, v apart) per block, the final norm's 2.
    assert_eq!(hub.len(), 4 + 14 * 2 + 2);
    assert_eq!(hf.len(), 4 + 18 * 2 + 2);
    assert_eq!(Dinov2Naming::detect(&hub), Dinov2Naming::TorchHub);
    assert_eq!(Dinov2Naming::detect(&hf), Dinov2Naming::HuggingFace);

    // Hugging Face's keys and shapes, written out independently of the renaming code.
    let w = 32;
    let layer = "encoder.layer.1";
    let hf_expected: Vec<(String, Vec<usize>)> = [
        ("embeddings.cls_token".to_string(), vec![1, 1, w]),
        ("embeddings.position_embeddings".into(), vec![1, 17, w]),
        (
            "embeddings.patch_embeddings.projection.weight".into(),
            vec![w, 3, 14, 14],
        ),
        (
            "embeddings.patch_embeddings.projection.bias".into(),
            vec![w],
        ),
        (format!("{layer}.norm1.weight"), vec![w]),
        (format!("{layer}.norm1.bias"), vec![w]),
        (
            format!("{layer}.attention.attention.query.weight"),
            vec![w, w],
        ),
        (format!("{layer}.attention.attention.query.bias"), vec![w]),
        (
            format!("{layer}.attention.attention.key.weight"),
            vec![w, w],
        ),
        (format!("{layer}.attention.attention.key.bias"), vec![w]),
        (
            format!("{layer}.attention.attention.value.weight"),
            vec![w, w],
        ),
        (format!("{layer}.attention.attention.value.bias"), vec![w]),
        (format!("{layer}.attention.output.dense.weight"), vec![w, w]),
        (format!("{layer}.attention.output.dense.bias"), vec![w]),
        (format!("{layer}.layer_scale1.lambda1"), vec![w]),
        (format!("{layer}.norm2.weight"), vec![w]),
        (format!("{layer}.norm2.bias"), vec![w]),
        (format!("{layer}.mlp.fc1.weight"), vec![64, w]),
        (format!("{layer}.mlp.fc1.bias"), vec![64]),
        (format!("{layer}.mlp.fc2.weight"), vec![w, 64]),
        (format!("{layer}.mlp.fc2.bias"), vec![w]),
        (format!("{layer}.layer_scale2.lambda1"), vec![w]),
        ("layernorm.weight".into(), vec![w]),
        ("layernorm.bias".into(), vec![w]),
    ]
    .into_iter()
    .collect();
    for (key, shape) in &hf_expected {
        let t = hf
            .get(key)
            .unwrap_or_else(|| panic!("no `{key}` in the HF map"));
        assert_eq!(&t.shape, shape, "{key}");
    }
    // q, k, v are the row thirds of qkv, and Linear weights are [out, in] in both namings.
    let qkv = hub.get("blocks.1.attn.qkv.weight").unwrap();
    assert_eq!(qkv.shape, vec![3 * w, w]);
    let key = hf
        .get("encoder.layer.1.attention.attention.key.weight")
        .unwrap();
    assert_eq!(key.data, qkv.data[w * w..2 * w * w]);

    let from_hub = Dinov2::from_tensors(&config, &hub, None, &device).unwrap();
    let from_hf = Dinov2::from_tensors(&config, &hf, None, &device).unwrap();
    assert_eq!(values(from_hub.forward_patch_tokens(x.clone())), expected);
    assert_eq!(values(from_hf.forward_patch_tokens(x.clone())), expected);
    // Everything round-trips exactly.
    assert_eq!(from_hf.to_tensors(Dinov2Naming::TorchHub), hub);
    assert_eq!(from_hub.to_tensors(Dinov2Naming::HuggingFace), hf);

    // The ImageNet head and the mask token are skipped, not required.
    let mut hub_extra = hub.clone();
    hub_extra.insert("head.weight", HostTensor::new(vec![5, 64], vec![0.0; 320]));
    hub_extra.insert("head.bias", HostTensor::new(vec![5], vec![0.0; 5]));
    hub_extra.insert("mask_token", HostTensor::new(vec![1, w], vec![0.0; w]));
    let m = Dinov2::from_tensors(&config, &hub_extra, None, &device).unwrap();
    assert_eq!(values(m.forward_patch_tokens(x.clone())), expected);
    let mut hf_extra = hf.clone();
    hf_extra.insert(
        "embeddings.mask_token",
        HostTensor::new(vec![1, w], vec![0.0; w]),
    );
    let m = Dinov2::from_tensors(&config, &hf_extra, None, &device).unwrap();
    assert_eq!(values(m.forward_patch_tokens(x.clone())), expected);

    // Through files, naming detected.
    let dir = tempfile::tempdir().unwrap();
    for (name, map) in [("hub.safetensors", &hub), ("hf.safetensors", &hf)] {
        let path = dir.path().join(name);
        map.write(&path, None).unwrap();
        let m = Dinov2::load_with(&path, &config, None, &device).unwrap();
        assert_eq!(
            values(m.forward_patch_tokens(x.clone())),
            expected,
            "{name}"
        );
    }
}

#[test]
fn dinov2_strict_loading_names_the_offending_key_and_file() {
    let device = Device::flex();
    let config = tiny();
    let model = config.init(&device, 4);
    let hub = model.to_tensors(Dinov2Naming::TorchHub);
    let hf = model.to_tensors(Dinov2Naming::HuggingFace);
    let err = |map: &TensorMap, naming: Option<Dinov2Naming>| match Dinov2::from_tensors(
        &config, map, naming, &device,
    ) {
        Ok(_) => panic!("loaded"),
        Err(e) => e.to_string(),
    };

    // A missing value projection (one of the three parts of qkv) is named in HF naming.
    let mut missing = TensorMap::new();
    for (k, t) in hf.iter() {
        if k != "encoder.layer.1.attention.attention.value.weight" {
            missing.insert(k, t.clone());
        }
    }
    let e = err(&missing, None);
    assert!(
        e.contains("missing tensor `encoder.layer.1.attention.attention.value.weight`"),
        "{e}"
    );
    assert!(e.contains("1 problem(s)"), "{e}");

    // A misshaped LayerScale, with both shapes.
    let mut misshaped = hub.clone();
    misshaped.insert(
        "blocks.1.ls2.gamma",
        HostTensor::new(vec![31], vec![1.0; 31]),
    );
    let e = err(&misshaped, None);
    assert!(
        e.contains("`blocks.1.ls2.gamma` has shape [31] in the file but the model expects [32]"),
        "{e}"
    );
    // A pretrained grid other than the configured one is a shape error too.
    let mut grid = hub.clone();
    grid.insert(
        "pos_embed",
        HostTensor::new(vec![1, 10, 32], vec![0.0; 320]),
    );
    assert!(err(&grid, None).contains("`pos_embed` has shape [1, 10, 32]"));

    // A tensor the model has no use for.
    let mut extra = hub.clone();
    extra.insert(
        "blocks.2.norm1.weight",
        HostTensor::new(vec![32], vec![1.0; 32]),
    );
    let e = err(&extra, None);
    assert!(
        e.contains("unexpected tensor `blocks.2.norm1.weight`"),
        "{e}"
    );

    // The wrong naming forced: everything missing and everything unexpected.
    let e = err(&hf, Some(Dinov2Naming::TorchHub));
    assert!(
        e.contains("missing tensor `cls_token`")
            && e.contains("unexpected tensor `layernorm.bias`")
    );

    // Through a file: the error names the file and the naming.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    misshaped.write(&path, None).unwrap();
    let e = Dinov2::load_with(&path, &config, None, &device)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains(&path.display().to_string())
            && e.contains("TorchHub")
            && e.contains("blocks.1.ls2.gamma"),
        "{e}"
    );
}

#[test]
fn dinov2_missing_file_error_says_where_to_put_it() {
    let path = std::path::Path::new("/nonexistent/dir/dinov2_vits14.safetensors");
    let e = Dinov2::load(path, &Device::flex())
        .err()
        .unwrap()
        .to_string();
    assert_eq!(
        e,
        "DINOv2 weights not found at /nonexistent/dir/dinov2_vits14.safetensors: download \
         dinov2_vits14 (torch hub) or facebook/dinov2-small (Hugging Face) as safetensors and \
         put it there (no network is used at run time)"
    );
    assert!(!e.contains('\n'));
}

// ---------------------------------------------------------------------------------------------
// The forward pass against a hand-written f64 reference.

/// erf by its Maclaurin series, for |x| ≤ 4 (terms stay below ~2e5, so f64 keeps ~1e-11).
fn erf(x: f64) -> f64 {
    assert!(x.abs() <= 4.0, "erf({x}) out of the series' range");
    let mut term = x; // (-1)^n x^(2n+1) / n!
    let mut sum = x;
    for n in 1..200 {
        term *= -x * x / n as f64;
        let add = term / (2 * n + 1) as f64;
        sum += add;
        if add.abs() < 1e-18 {
            break;
        }
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

fn gelu_erf(x: f64) -> f64 {
    0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2))
}

fn gelu_tanh(x: f64) -> f64 {
    let c = (2.0 / std::f64::consts::PI).sqrt();
    0.5 * x * (1.0 + (c * (x + 0.044715 * x * x * x)).tanh())
}

fn layer_norm_f64(x: &[f64], g: &[f64], b: &[f64], eps: f64) -> Vec<f64> {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    x.iter()
        .enumerate()
        .map(|(i, v)| (v - mean) / (var + eps).sqrt() * g[i] + b[i])
        .collect()
}

/// torch hub's `forward_features(x)["x_norm_patchtokens"]` for one image `[3, S, S]`, in f64
/// from the torch-hub tensors: Conv2d patch embedding, CLS, position embedding (interpolated by
/// [`interpolate_pos_embed`], tested on its own), pre-norm blocks with LayerScale and erf GELU,
/// final norm, CLS dropped; every LayerNorm with ε = 1e-6.
fn reference_patch_tokens(t: &TensorMap, c: &Dinov2Config, image: &[f32]) -> Vec<Vec<f64>> {
    let get = |k: &str| -> Vec<f64> {
        t.get(k)
            .unwrap_or_else(|| panic!("{k}"))
            .data
            .iter()
            .map(|&v| f64::from(v))
            .collect()
    };
    let affine = |m: &[f64], b: &[f64], x: &[f64]| -> Vec<f64> {
        let d_in = x.len();
        (0..b.len())
            .map(|o| b[o] + (0..d_in).map(|i| m[o * d_in + i] * x[i]).sum::<f64>())
            .collect()
    };
    let (w, p, s, g) = (c.width, c.patch, c.image_size, c.grid());
    let (pw, pb) = (get("patch_embed.proj.weight"), get("patch_embed.proj.bias"));
    let mut x: Vec<Vec<f64>> = vec![get("cls_token")];
    for gy in 0..g {
        for gx in 0..g {
            x.push(
                (0..w)
                    .map(|o| {
                        let mut v = pb[o];
                        for ch in 0..3 {
                            for ky in 0..p {
                                for kx in 0..p {
                                    let px = image[(ch * s + gy * p + ky) * s + gx * p + kx];
                                    v += pw[((o * 3 + ch) * p + ky) * p + kx] * f64::from(px);
                                }
                            }
                        }
                        v
                    })
                    .collect(),
            );
        }
    }
    let pos = interpolate_pos_embed(&t.get("pos_embed").unwrap().data, w, g, g);
    for (i, row) in x.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v += f64::from(pos[i * w + j]);
        }
    }
    let (h, dh) = (c.heads, w / c.heads);
    for blk in 0..c.depth {
        let k = |name: &str| get(&format!("blocks.{blk}.{name}"));
        let normed: Vec<Vec<f64>> = x
            .iter()
            .map(|r| layer_norm_f64(r, &k("norm1.weight"), &k("norm1.bias"), 1e-6))
            .collect();
        let qkv: Vec<Vec<f64>> = normed
            .iter()
            .map(|r| affine(&k("attn.qkv.weight"), &k("attn.qkv.bias"), r))
            .collect();
        let n = x.len();
        let mut context = vec![vec![0.0; w]; n];
        for head in 0..h {
            for i in 0..n {
                let q = &qkv[i][head * dh..(head + 1) * dh];
                let scores: Vec<f64> = (0..n)
                    .map(|j| {
                        let kk = &qkv[j][w + head * dh..w + (head + 1) * dh];
                        q.iter().zip(kk).map(|(a, b)| a * b).sum::<f64>() / (dh as f64).sqrt()
                    })
                    .collect();
                let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
                let z: f64 = e.iter().sum();
                for (j, ej) in e.iter().enumerate() {
                    for d in 0..dh {
                        context[i][head * dh + d] += ej / z * qkv[j][2 * w + head * dh + d];
                    }
                }
            }
        }
        let (ls1, ls2) = (k("ls1.gamma"), k("ls2.gamma"));
        for i in 0..n {
            let a = affine(&k("attn.proj.weight"), &k("attn.proj.bias"), &context[i]);
            for d in 0..w {
                x[i][d] += ls1[d] * a[d];
            }
            let y = layer_norm_f64(&x[i], &k("norm2.weight"), &k("norm2.bias"), 1e-6);
            let hidden: Vec<f64> = affine(&k("mlp.fc1.weight"), &k("mlp.fc1.bias"), &y)
                .into_iter()
                .map(gelu_erf)
                .collect();
            let m = affine(&k("mlp.fc2.weight"), &k("mlp.fc2.bias"), &hidden);
            for d in 0..w {
                x[i][d] += ls2[d] * m[d];
            }
        }
    }
    x[1..]
        .iter()
        .map(|r| layer_norm_f64(r, &get("norm.weight"), &get("norm.bias"), 1e-6))
        .collect()
}

#[test]
fn dinov2_forward_matches_a_hand_computed_reference() {
    let device = Device::flex();
    // 28 px → a 2×2 grid from a pretrained 3×3 one; width 8 keeps the f64 reference quick.
    let config = Dinov2Config::new()
        .with_depth(2)
        .with_width(8)
        .with_heads(2)
        .with_mlp(16)
        .with_pretrained_grid(3)
        .with_image_size(28);
    let model = scramble(config.init(&device, 5), 6, 0.6);
    let tensors = model.to_tensors(Dinov2Naming::TorchHub);
    let x = random_images(1, 28, 7, &device);
    let image = values(x.clone());
    let got = values(model.forward_patch_tokens(x));
    let expected: Vec<f64> = reference_patch_tokens(&tensors, &config, &image)
        .into_iter()
        .flatten()
        .collect();
    assert_eq!(got.len(), 4 * 8);
    let worst = got
        .iter()
        .zip(&expected)
        .map(|(g, e)| (f64::from(*g) - e).abs())
        .fold(0.0, f64::max);
    // f32 rounding gives ~2e-7 here; the tanh GELU alone would give ~3e-6.
    assert!(worst < 1e-6, "max |ours − reference| = {worst}");
    // The CLS token comes first in forward_tokens and is dropped from the patch tokens.
    let all = values(model.forward_tokens(random_images(1, 28, 7, &device)));
    assert_eq!(&all[8..], &got[..]);
}

#[test]
fn dinov2_gelu_is_the_erf_form_not_tanh() {
    let device = Device::flex();
    let xs: Vec<f32> = (0..=120).map(|i| -4.0 + i as f32 / 15.0).collect();
    let ours = values(mlp_activation(Tensor::<1>::from_data(
        TensorData::new(xs.clone(), [xs.len()]),
        &device,
    )));
    let erf_diff = xs
        .iter()
        .zip(&ours)
        .map(|(&x, &y)| (f64::from(y) - gelu_erf(f64::from(x))).abs())
        .fold(0.0, f64::max);
    let tanh_diff = xs
        .iter()
        .map(|&x| (gelu_erf(f64::from(x)) - gelu_tanh(f64::from(x))).abs())
        .fold(0.0, f64::max);
    assert!(erf_diff < 2e-6, "burn's gelu vs the erf GELU: {erf_diff}");
    // The tanh approximation would be off by two orders of magnitude more.
    assert!(tanh_diff > 1e-4, "tanh vs erf GELU: {tanh_diff}");
    let ours_vs_tanh = xs
        .iter()
        .zip(&ours)
        .map(|(&x, &y)| (f64::from(y) - gelu_tanh(f64::from(x))).abs())
        .fold(0.0, f64::max);
    assert!(
        ours_vs_tanh > 1e-4,
        "the activation is the tanh form: {ours_vs_tanh}"
    );
}

#[test]
fn dinov2_layer_norms_use_eps_1e6() {
    let device = Device::flex();
    let model = tiny().init(&device, 8);
    // A row of variance 1e-6, where ε = 1e-6 and 1e-5 give outputs √(11/2) ≈ 2.3× apart.
    let w = 32;
    let row: Vec<f64> = (0..w)
        .map(|i| if i % 2 == 0 { 1e-3 } else { -1e-3 })
        .collect();
    let x = Tensor::<3>::from_data(
        TensorData::new(row.iter().map(|&v| v as f32).collect::<Vec<_>>(), [1, 1, w]),
        &device,
    );
    let (ones, zeros) = (vec![1.0; w], vec![0.0; w]);
    let want = layer_norm_f64(&row, &ones, &zeros, 1e-6);
    let wrong = layer_norm_f64(&row, &ones, &zeros, 1e-5);
    let norms = [
        &model.weights.blocks[0].norm1,
        &model.weights.blocks[1].norm2,
        &model.weights.norm,
    ];
    for norm in norms {
        let got = values(norm.forward(x.clone()));
        for ((g, a), b) in got.iter().zip(&want).zip(&wrong) {
            assert!(
                (f64::from(*g) - a).abs() < 1e-3 * a.abs(),
                "{g} vs ε=1e-6 {a}"
            );
            assert!((f64::from(*g) - b).abs() > 0.5 * b.abs());
        }
    }
}

#[test]
fn dinov2_batch_of_two_gives_each_image_its_batch_of_one_tokens() {
    let device = Device::flex();
    let model = scramble(tiny().init(&device, 9), 10, 0.5);
    let x = random_images(2, 42, 11, &device);
    let both = values(model.forward_patch_tokens(x.clone()));
    let n = 9 * 32;
    for i in 0..2 {
        let one = values(model.forward_patch_tokens(x.clone().narrow(0, i, 1)));
        let diff = max_abs_diff(&both[i * n..(i + 1) * n], &one);
        assert!(diff <= 1e-5, "image {i}: {diff}");
    }
}

#[test]
fn dinov2_host_forward_equals_the_burn_op_forward() {
    let device = Device::flex();
    let model = scramble(tiny().init(&device, 17), 18, 0.5);
    let x = random_images(3, 42, 19, &device);
    let host = values(model.forward_tokens(x.clone()));
    let reference = values(model.forward_tokens_reference(x));
    assert_eq!(host.len(), 3 * 10 * 32);
    let diff = max_abs_diff(&host, &reference);
    assert!(diff < 2e-5, "host vs burn ops: {diff}");
    // A clone shares the host weights, built on the first call.
    assert!(model.clone().host.get().is_some());
}

#[test]
fn dinov2_patch_embedding_is_burns_conv2d() {
    let device = Device::flex();
    let model = scramble(tiny().init(&device, 12), 13, 0.5);
    let x = random_images(2, 42, 14, &device);
    let ours = values(model.embed_patches(x.clone()));
    let conv = burn::tensor::module::conv2d(
        x,
        model.weights.patch_weight.val(),
        Some(model.weights.patch_bias.val()),
        ConvOptions::new([14, 14], [0, 0], [1, 1], 1),
    ); // [2, 32, 3, 3]
    let conv = values(conv.reshape([2, 32, 9]).swap_dims(1, 2));
    assert!(max_abs_diff(&ours, &conv) < 1e-4);
}

#[test]
fn dinov2_runs_on_an_autodiff_device_with_frozen_weights() {
    let device = Device::flex().autodiff();
    let model = tiny().init(&device, 15);
    let x = random_images(1, 42, 16, &device).require_grad();
    let y = model.forward_patch_tokens(x.clone());
    let grads = y.square().sum().backward();
    let dx = x.grad(&grads).expect("gradient w.r.t. the input");
    assert_eq!(dx.dims(), [1, 3, 42, 42]);
    // Frozen: the parameters take no gradient.
    assert!(model.weights.blocks[0]
        .qkv
        .weight
        .val()
        .grad(&grads)
        .is_none());
}

// ---------------------------------------------------------------------------------------------
// Position embedding interpolation.

/// Keys' cubic kernel at distance `d` (A = −0.75), written independently of the library's
/// coefficient functions.
fn keys_kernel(d: f64) -> f64 {
    let a = -0.75;
    let d = d.abs();
    if d <= 1.0 {
        (a + 2.0) * d.powi(3) - (a + 3.0) * d.powi(2) + 1.0
    } else if d < 2.0 {
        a * d.powi(3) - 5.0 * a * d.powi(2) + 8.0 * a * d - 4.0 * a
    } else {
        0.0
    }
}

/// PyTorch bicubic (`align_corners=False`, scale factor `sf`) of a square grid at output
/// `(y, x)`: source `(i + 0.5)/sf − 0.5`, taps ⌊s⌋−1 … ⌊s⌋+2 clamped to the border, weight
/// `K(s − tap)` before clamping.
fn pytorch_bicubic(grid: &[Vec<f64>], sf: f64, y: usize, x: usize) -> f64 {
    let m = grid.len() as i64;
    let src = |i: usize| (i as f64 + 0.5) / sf - 0.5;
    let (sy, sx) = (src(y), src(x));
    let (fy, fx) = (sy.floor() as i64, sx.floor() as i64);
    let mut v = 0.0;
    for ty in fy - 1..=fy + 2 {
        for tx in fx - 1..=fx + 2 {
            let w = keys_kernel(sy - ty as f64) * keys_kernel(sx - tx as f64);
            v += w * grid[ty.clamp(0, m - 1) as usize][tx.clamp(0, m - 1) as usize];
        }
    }
    v
}

#[test]
fn dinov2_pos_embed_is_unchanged_when_the_grid_matches() {
    let table: Vec<f32> = (0..(1 + 9) * 2).map(|i| (i as f32 * 0.37).sin()).collect();
    assert_eq!(interpolate_pos_embed(&table, 2, 3, 3), table);
    // The model at 518 px adds the pretrained table itself.
    let device = Device::flex();
    let config = tiny().with_image_size(56); // grid 4 = the pretrained grid
    let model = config.init(&device, 17);
    assert_eq!(
        values(model.position_embedding()),
        values(model.weights.pos_embed.val())
    );
}

#[test]
fn dinov2_pos_embed_bicubic_matches_pytorch_with_the_offset() {
    // A 3×3 grid of 2 channels to 2×2: scale factor (2 + 0.1)/3 = 0.7, sources 0.5/0.7 − 0.5
    // and 1.5/0.7 − 0.5.
    let grid_values = [[0.3, -1.2, 2.0], [0.7, 1.5, -0.4], [-2.2, 0.9, 1.1]];
    let (m, w) = (3, 2);
    let mut table = vec![9.0f32, -9.0]; // CLS row
    for (r, row) in grid_values.iter().enumerate() {
        for &v in row {
            table.push(v as f32);
            table.push((10.0 * v + r as f64) as f32);
        }
    }
    let out = interpolate_pos_embed(&table, w, 2, 2);
    assert_eq!(out.len(), (1 + 4) * w);
    assert_eq!(&out[..2], &[9.0, -9.0], "CLS row kept");
    let channel = |k: usize| -> Vec<Vec<f64>> {
        (0..m)
            .map(|r| {
                (0..m)
                    .map(|c| f64::from(table[w + (r * m + c) * w + k]))
                    .collect()
            })
            .collect()
    };
    let sf = (2.0 + 0.1) / 3.0;
    for k in 0..w {
        let g = channel(k);
        for y in 0..2 {
            for x in 0..2 {
                let want = pytorch_bicubic(&g, sf, y, x);
                let got = f64::from(out[w + (y * 2 + x) * w + k]);
                assert!((got - want).abs() < 1e-6, "({y},{x},{k}): {got} vs {want}");
            }
        }
    }
    // Without the offset (size-based scale 2/3) the values differ measurably.
    let g = channel(0);
    let offset_effect = (0..4)
        .map(|i| (f64::from(out[w + i * w]) - pytorch_bicubic(&g, 2.0 / 3.0, i / 2, i % 2)).abs())
        .fold(0.0, f64::max);
    assert!(offset_effect > 1e-2, "{offset_effect}");
    // One value by hand: source 0.5/0.7 − 0.5 = 3/14 on both axes, taps −1…2 clamped to 0…2,
    // t = 3/14, weights [K(1 + t), K(t), K(1 − t), K(2 − t)].
    let t: f64 = 3.0 / 14.0;
    let a = -0.75;
    let k1 = |x: f64| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
    let k2 = |x: f64| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
    let wts = [k2(1.0 + t), k1(t), k1(1.0 - t), k2(2.0 - t)];
    let idx = [0usize, 0, 1, 2];
    let mut v = 0.0;
    for (i, wy) in wts.iter().enumerate() {
        for (j, wx) in wts.iter().enumerate() {
            v += wy * wx * grid_values[idx[i]][idx[j]];
        }
    }
    assert!((f64::from(out[w]) - v).abs() < 1e-6, "{} vs {v}", out[w]);
}

#[test]
fn dinov2_pos_embed_of_a_constant_grid_stays_constant() {
    let width = 3;
    for (m, g) in [(37, 16), (4, 3), (3, 5)] {
        let mut table = vec![-1.0f32, 0.0, 1.0];
        for _ in 0..m * m {
            table.extend([0.25f32, -1.5, 4.0]);
        }
        let out = interpolate_pos_embed(&table, width, g, g);
        assert_eq!(out.len(), (1 + g * g) * width);
        assert_eq!(&out[..3], &[-1.0, 0.0, 1.0]);
        for row in out[3..].chunks(3) {
            assert!(
                max_abs_diff(row, &[0.25, -1.5, 4.0]) < 1e-6,
                "{m}→{g}: {row:?}"
            );
        }
    }
    // The real size: 37×37 → 16×16 for 224 px.
    let plain = bicubic_resize(
        &[1.0; 37 * 37],
        (37, 37),
        (16, 16),
        (16.1 / 37.0, 16.1 / 37.0),
        1,
    );
    assert_eq!(plain.len(), 256);
}

// ---------------------------------------------------------------------------------------------
// Preprocessing.

#[test]
fn dinov2_preprocess_normalises_a_constant_image_to_channel_constants() {
    let device = Device::flex();
    let rgb = [200u8, 100, 30];
    let image: Vec<u8> = (0..20 * 20).flat_map(|_| rgb).collect();
    let x = preprocess(&[&image, &image], 20, 20, 28, &device);
    assert_eq!(x.dims(), [2, 3, 28, 28]);
    let v = values(x);
    let expected = [
        (200.0 - 123.675) / 58.395,
        (100.0 - 116.28) / 57.12,
        (30.0 - 103.53) / 57.375,
    ];
    for (plane, chunk) in v.chunks(28 * 28).enumerate() {
        let want = expected[plane % 3] as f32;
        assert!(chunk.iter().all(|&c| (c - want).abs() < 1e-6), "{plane}");
    }
}

#[test]
fn dinov2_bilinear_resize_matches_pytorch_align_corners_false() {
    // F.interpolate([[10, 20], [30, 40]], size=(4, 4), mode="bilinear", align_corners=False):
    // sources (i + 0.5)/2 − 0.5 = −0.25 (clamped to 0), 0.25, 0.75, 1.25 (right tap clamped).
    let image = [10u8, 20, 30, 40];
    let out = resize_bilinear(&image, (2, 2), (4, 4), 1);
    let want = [
        10.0, 12.5, 17.5, 20.0, //
        15.0, 17.5, 22.5, 25.0, //
        25.0, 27.5, 32.5, 35.0, //
        30.0, 32.5, 37.5, 40.0,
    ];
    assert!(max_abs_diff(&out, &want) < 1e-5, "{out:?}");
    // Channels are resized independently (interleaved RGB).
    let rgb: Vec<u8> = image.iter().flat_map(|&v| [v, 255 - v, 7]).collect();
    let out3 = resize_bilinear(&rgb, (2, 2), (4, 4), 3);
    for i in 0..16 {
        assert!((out3[i * 3] - want[i]).abs() < 1e-5);
        assert!((out3[i * 3 + 1] - (255.0 - want[i])).abs() < 1e-4);
        assert!((out3[i * 3 + 2] - 7.0).abs() < 1e-5);
    }
    // Through preprocess: NCHW, normalised.
    let x = values(preprocess(&[&rgb], 2, 2, 4, &Device::flex()));
    for i in 0..16 {
        let want_r = (want[i] - 123.675) / 58.395;
        assert!((x[i] - want_r).abs() < 1e-5);
    }
}

// ---------------------------------------------------------------------------------------------
// Timing (ignored: run with `cargo test -p disco-nn --locked dinov2_vit_small_timing -- --ignored
// --nocapture`).

#[test]
#[ignore]
fn dinov2_vit_small_timing() {
    let device = Device::flex();
    let model = Dinov2Config::vit_small().init(&device, 0);
    assert_eq!(model.position_embedding().dims(), [1, 257, 384]);
    for (batch, calls) in [(1, 3), (8, 2)] {
        let x = random_images(batch, 224, 1, &device);
        // One warm-up call.
        let y = model.forward_patch_tokens(x.clone());
        assert_eq!(y.dims(), [batch, 256, 384]);
        let _ = values(y);
        let mut times = Vec::new();
        for _ in 0..calls {
            let start = std::time::Instant::now();
            let _ = values(model.forward_patch_tokens(x.clone()));
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
        let best = times.iter().cloned().fold(f64::INFINITY, f64::min);
        println!(
            "dinov2 vit_s/14 224px batch {batch}: calls {times:.1?} ms, best {:.1} ms/image",
            best / batch as f64
        );
    }
}
