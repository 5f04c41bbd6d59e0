//! ConditionalUnet1D: agreement with the reference PyTorch output, key names, checkpoints.

use crate::common;

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};
use common::*;
use disco_nn::keys::{KeyMapper, Layout};
use disco_nn::{
    ConditionalUnet1D, ConditionalUnet1DConfig, HostTensor, KeyNaming, KeyProblem, KeyedModule,
    TensorMap, WeightsError,
};

fn reference_config() -> ConditionalUnet1DConfig {
    let json = std::fs::read_to_string(fixture_path("unet_ref_config.json")).unwrap();
    serde_json::from_str(&json).unwrap()
}

fn reference_weights() -> TensorMap {
    TensorMap::read(fixture_path("unet_ref_weights.safetensors")).unwrap()
}

/// Runs `model` on the fixture inputs; returns (ours, reference).
fn run_fixture(model: &ConditionalUnet1D, device: &Device) -> (Vec<f32>, Vec<f32>) {
    let (s_shape, sample) = fixture("unet_ref_io.safetensors", "sample");
    let (_, timestep) = fixture("unet_ref_io.safetensors", "timestep");
    let (g_shape, cond) = fixture("unet_ref_io.safetensors", "global_cond");
    let (_, output) = fixture("unet_ref_io.safetensors", "output");
    let out = model.forward(
        tensor::<3>(&s_shape, sample, device),
        tensor::<1>(&[timestep.len()], timestep, device),
        Some(tensor::<2>(&g_shape, cond, device)),
    );
    assert_eq!(out.dims().to_vec(), s_shape);
    (values(out), output)
}

#[test]
fn reproduces_the_reference_output() {
    let device = Device::flex();
    let config = reference_config();
    assert_eq!(config.down_dims, vec![16, 32, 64]);
    let model = ConditionalUnet1D::from_tensors(
        &config,
        &reference_weights(),
        "",
        KeyNaming::Original,
        &device,
    )
    .unwrap();
    let (ours, reference) = run_fixture(&model, &device);
    let err = max_abs_diff(&ours, &reference);
    let scale = reference.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    println!("U-Net vs PyTorch: max abs error {err:e} (max |output| {scale})");
    assert!(err < 1e-5, "max abs error {err}");
}

#[test]
fn loads_lerobot_naming_with_its_prefix() {
    let device = Device::flex();
    let mut lerobot = TensorMap::new();
    for (k, t) in reference_weights().iter() {
        lerobot.insert(
            format!("diffusion.unet.{}", KeyNaming::Lerobot.rename(k)),
            t.clone(),
        );
    }
    // Other parts of a LeRobot policy file sit outside the prefix and are ignored.
    lerobot.insert(
        "diffusion.rgb_encoder.out.weight",
        HostTensor::new(vec![1], vec![0.0]),
    );
    assert_eq!(
        KeyNaming::detect(&lerobot, "diffusion.unet."),
        KeyNaming::Lerobot
    );
    assert_eq!(
        KeyNaming::detect(&reference_weights(), ""),
        KeyNaming::Original
    );
    let model = ConditionalUnet1D::from_tensors(
        &reference_config(),
        &lerobot,
        "diffusion.unet.",
        KeyNaming::Lerobot,
        &device,
    )
    .unwrap();
    let (ours, reference) = run_fixture(&model, &device);
    assert!(max_abs_diff(&ours, &reference) < 1e-5);
}

/// Collects (key, PyTorch shape) without initialising any parameter.
struct Shapes(Vec<(String, Vec<usize>)>);

impl KeyMapper for Shapes {
    fn map<const D: usize>(
        &mut self,
        key: &str,
        layout: Layout,
        param: Param<Tensor<D>>,
    ) -> Param<Tensor<D>> {
        let dims = layout.torch_shape(&param.lazy_shape().dims::<D>());
        self.0.push((key.to_string(), dims));
        param
    }
}

fn key_file(name: &str) -> Vec<(String, Vec<usize>)> {
    let text = std::fs::read_to_string(fixture_path(name)).unwrap();
    text.lines()
        .filter(|l| !l.starts_with("params="))
        .map(|l| {
            let (key, shape) = l.split_once(' ').unwrap();
            let dims = shape
                .trim_matches(|c| c == '[' || c == ']')
                .split(", ")
                .map(|d| d.parse().unwrap())
                .collect();
            (key.to_string(), dims)
        })
        .collect()
}

#[test]
fn keys_and_shapes_match_the_reference_lists() {
    let device = Device::flex();
    let config = ConditionalUnet1DConfig::new(7, 40)
        .with_kernel_size(5)
        .with_cond_predict_scale(true);
    let model = config.init(&device);
    assert_eq!(model.num_params(), 65_792_263);
    let mut shapes = Shapes(Vec::new());
    let _ = model.map_keys("", &mut shapes);
    assert_eq!(shapes.0.len(), 148);
    // Same keys, shapes and registration order as the reference state dict.
    assert_eq!(shapes.0, key_file("keys_original_in7_gc40_k5_film.txt"));
    let mut ours_lerobot: Vec<_> = shapes
        .0
        .iter()
        .map(|(k, s)| (KeyNaming::Lerobot.rename(k), s.clone()))
        .collect();
    let mut lerobot = key_file("keys_lerobot_in7_gc40_k5_film.txt");
    ours_lerobot.sort();
    lerobot.sort();
    assert_eq!(ours_lerobot, lerobot);

    let small = ConditionalUnet1DConfig::new(7, 40)
        .with_down_dims(vec![64, 128, 256])
        .with_kernel_size(5)
        .with_cond_predict_scale(true)
        .init(&device);
    assert_eq!(small.num_params(), 5_414_407);
}

#[test]
fn our_checkpoint_reloads_bit_for_bit() {
    let device = Device::flex();
    device.seed(7);
    let config = ConditionalUnet1DConfig::new(3, 6)
        .with_diffusion_step_embed_dim(16)
        .with_down_dims(vec![8, 16])
        .with_kernel_size(3)
        .with_n_groups(4)
        .with_cond_predict_scale(true);
    let model = config.init(&device);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("unet.safetensors");
    let saved = model.to_tensors("model.");
    saved.write(&path, None).unwrap();
    // Written through a temporary file that is renamed: nothing else is left beside it.
    let files: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let read = TensorMap::read(&path).unwrap();
    assert_eq!(read, saved);
    let reloaded =
        ConditionalUnet1D::from_tensors(&config, &read, "model.", KeyNaming::Original, &device)
            .unwrap();
    let again = reloaded.to_tensors("model.");
    for ((k1, a), (k2, b)) in saved.iter().zip(again.iter()) {
        assert_eq!(k1, k2);
        assert_eq!(a.shape, b.shape, "{k1}");
        let bits = |t: &HostTensor| t.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(a), bits(b), "{k1}");
    }
    assert_eq!(saved.len(), again.len());
    // Same outputs too.
    let x = Tensor::<3>::from_data([[[0.1f32, -0.2, 0.3]; 8]; 2], &device);
    let t = Tensor::<1>::from_data([3.0f32, 60.0], &device);
    let g = Tensor::<2>::from_data([[0.5f32; 6]; 2], &device);
    let a = values(model.forward(x.clone(), t.clone(), Some(g.clone())));
    let b = values(reloaded.forward(x, t, Some(g)));
    assert_eq!(a, b);
}

fn problems(result: Result<ConditionalUnet1D, WeightsError>) -> Vec<KeyProblem> {
    match result {
        Err(WeightsError::Mismatch(p)) => p,
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("loading should fail"),
    }
}

#[test]
fn missing_and_misshaped_tensors_are_reported_by_key_with_both_shapes() {
    let device = Device::flex();
    let config = reference_config();
    let mut weights = reference_weights();
    let mut rebuilt = TensorMap::new();
    for (k, t) in weights.iter() {
        if k != "final_conv.1.bias" {
            rebuilt.insert(k, t.clone());
        }
    }
    let err = ConditionalUnet1D::from_tensors(&config, &rebuilt, "", KeyNaming::Original, &device)
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("missing tensor `final_conv.1.bias`"),
        "{err}"
    );
    assert_eq!(
        problems(Err(err)),
        vec![KeyProblem::Missing {
            key: "final_conv.1.bias".into()
        }]
    );

    weights.insert(
        "mid_modules.0.cond_encoder.1.weight",
        HostTensor::new(vec![128, 71], vec![0.0; 128 * 71]),
    );
    let err = ConditionalUnet1D::from_tensors(&config, &weights, "", KeyNaming::Original, &device)
        .unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("`mid_modules.0.cond_encoder.1.weight` has shape [128, 71] in the file but the model expects [128, 72]"),
        "{text}"
    );

    // A config that disagrees with the file (no FiLM) fails on every cond encoder.
    let wrong = reference_config().with_cond_predict_scale(false);
    let p = problems(ConditionalUnet1D::from_tensors(
        &wrong,
        &reference_weights(),
        "",
        KeyNaming::Original,
        &device,
    ));
    assert!(p
        .iter()
        .all(|p| matches!(p, KeyProblem::Shape { key, .. } if key.contains("cond_encoder"))));
    assert_eq!(p.len(), 2 * 12);

    // The wrong naming leaves every key unused and every parameter missing.
    let p = problems(ConditionalUnet1D::from_tensors(
        &config,
        &reference_weights(),
        "",
        KeyNaming::Lerobot,
        &device,
    ));
    assert!(p.iter().any(
        |p| matches!(p, KeyProblem::Unexpected { key } if key == "down_modules.0.2.conv.weight")
    ));
    assert!(p
        .iter()
        .any(|p| matches!(p, KeyProblem::Missing { key } if key == "down_modules.0.2.weight")));
}

#[test]
fn a_tensor_of_another_dtype_is_reported_as_such() {
    use safetensors::tensor::{Dtype, TensorView};
    let weights = reference_weights();
    let bytes: Vec<(String, Vec<u8>, Vec<usize>, Dtype)> = weights
        .iter()
        .map(|(k, t)| {
            if k == "final_conv.1.bias" {
                let ints: Vec<u8> = t
                    .data
                    .iter()
                    .flat_map(|v| (*v as i64).to_le_bytes())
                    .collect();
                (k.to_string(), ints, t.shape.clone(), Dtype::I64)
            } else {
                let floats = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (k.to_string(), floats, t.shape.clone(), Dtype::F32)
            }
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(k, b, s, d)| (k.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let file = safetensors::tensor::serialize(views, None).unwrap();
    let map = TensorMap::from_bytes(&file).unwrap();
    assert_eq!(map.other_dtype("final_conv.1.bias"), Some("I64"));
    let p = problems(ConditionalUnet1D::from_tensors(
        &reference_config(),
        &map,
        "",
        KeyNaming::Original,
        &Device::flex(),
    ));
    assert_eq!(
        p,
        vec![KeyProblem::Dtype {
            key: "final_conv.1.bias".into(),
            dtype: "I64".into()
        }]
    );
}
