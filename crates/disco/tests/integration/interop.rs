//! `disco export lerobot`: the directory LeRobot's `DiffusionPolicy.from_pretrained` loads.
//! (That LeRobot then samples disco's chunks is `scripts/lerobot_roundtrip.py`, which needs
//! torch; `results/interop.md` records it.)

use disco::interop::{export_lerobot, LEROBOT_MODEL_PREFIX};
use disco::policy::DiffusionPolicy;
use disco_data::Dataset;
use disco_nn::{cpu_device, TensorMap};

use crate::tiny::write_two_episode_play;

#[test]
fn an_exported_policy_is_a_lerobot_directory_with_disco_s_normalisation() {
    let tmp = tempfile::tempdir().unwrap();
    let data = Dataset::open(write_two_episode_play(&tmp.path().join("play"), &[])).unwrap();
    let run = crate::tiny::train_policy(&data, &tmp.path().join("run"));
    let out = tmp.path().join("lerobot");
    export_lerobot(&run, &out, None).unwrap();

    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["type"], "diffusion");
    assert_eq!(config["noise_scheduler_type"], "DDIM");
    assert_eq!(config["num_inference_steps"], 10);
    assert_eq!(config["down_dims"], serde_json::json!([16, 32]));
    assert_eq!(
        config["input_features"]["observation.state"]["shape"],
        serde_json::json!([8])
    );
    assert_eq!(
        config["input_features"]["observation.environment_state"]["shape"],
        serde_json::json!([24])
    );
    assert_eq!(config["normalization_mapping"]["ENV"], "MIN_MAX");

    let model = TensorMap::read(out.join("model.safetensors")).unwrap();
    assert!(model.keys().all(|k| k.starts_with(LEROBOT_MODEL_PREFIX)));
    assert!(model.keys().any(|k| k.contains(".conv1.block.0.weight")));
    assert!(!model
        .keys()
        .any(|k| k.contains(".blocks.") || k.contains(".2.conv.")));

    // LeRobot's MIN_MAX over the exported min/max is disco's own normalisation.
    let policy = DiffusionPolicy::load(&run, &cpu_device()).unwrap();
    let obs = &policy.normalizers().obs;
    let stats =
        TensorMap::read(out.join("policy_preprocessor_step_3_normalizer_processor.safetensors"))
            .unwrap();
    let (min, max) = (
        &stats.get("observation.environment_state.min").unwrap().data,
        &stats.get("observation.environment_state.max").unwrap().data,
    );
    let frame = data
        .f32_feature("observation.environment_state")
        .unwrap()
        .row(5)
        .to_vec();
    for (j, x) in frame.iter().enumerate() {
        let lerobot = 2.0 * (x - min[j]) / (max[j] - min[j]) - 1.0;
        let disco = x * obs.scale[8 + j] + obs.offset[8 + j];
        assert!(
            (lerobot - disco).abs() < 1e-3 * obs.scale[8 + j].max(1.0),
            "dim {j}: {lerobot} vs {disco}"
        );
    }
    // A constant action dimension comes back as its value.
    let action = &policy.normalizers().action;
    let (amin, amax) = (
        &stats.get("action.min").unwrap().data,
        &stats.get("action.max").unwrap().data,
    );
    for (j, value) in action.constant_dims() {
        assert_eq!((amin[j], amax[j]), (value, value));
    }

    // The export loads back as a disco policy (a LeRobot directory is a `--policy`), and
    // samples the original's chunks from the same noise, to f32 rounding of the statistics.
    let imported = DiffusionPolicy::load(&out, &cpu_device()).unwrap();
    assert_eq!(imported.config().unet, policy.config().unet);
    assert_eq!(imported.step(), 0);
    let c = policy.config();
    let history: Vec<f32> = (0..c.n_obs_steps)
        .flat_map(|t| {
            let f = |name| data.f32_feature(name).unwrap().row(3 + t).to_vec();
            [f("observation.state"), f("observation.environment_state")].concat()
        })
        .collect();
    let noise: Vec<f32> = (0..c.horizon * c.action_dim())
        .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
        .collect();
    let a = policy.sample_chunks_from_noise(&history, noise.clone());
    let b = imported.sample_chunks_from_noise(&history, noise);
    let diff = a
        .values()
        .iter()
        .zip(b.values())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-3, "imported chunk differs by {diff}");
    assert_eq!(
        disco::eval::run_name(&disco::policy::checkpoint::resolve(&out).unwrap()),
        "lerobot"
    );

    let err = export_lerobot(&run, &out, None).unwrap_err();
    assert!(err.to_string().contains("exists"), "{err}");
    let err = export_lerobot(&run, &tmp.path().join("x"), Some(32)).unwrap_err();
    assert!(err.to_string().contains("--state-dim 32"), "{err}");
}
