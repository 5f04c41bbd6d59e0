//! A disco state policy as a LeRobot `DiffusionPolicy` pretrained directory, the files
//! `save_pretrained` writes (lerobot 0.4): `config.json`, `model.safetensors` (the U-Net under
//! `diffusion.unet.` in LeRobot's key names) and the pre/post-processor pipelines with their
//! normalisation statistics, so that `DiffusionPolicy.from_pretrained` and
//! `make_pre_post_processors(config, pretrained_path=...)` load it.
//!
//! The two projects normalise alike (`2 (x − min) / (max − min) − 1` per dimension), except
//! that LeRobot divides a constant dimension by 1e-8 where disco maps it by `x − min`, and
//! disco may widen a narrow range. The exported `min` and `max` are therefore not the data's:
//! they are the pair whose LeRobot map is exactly disco's affine map (`min = −(offset + 1) /
//! scale`, `max = min + 2 / scale`), so both sample the same chunk from the same noise; an
//! action dimension that was constant in the data is pinned to its value by disco's sampler,
//! and exported as `min = max =` that value, which LeRobot's unnormaliser returns. LeRobot
//! leaves `observation.environment_state` (feature type `ENV`) unnormalised by default; the
//! export maps `ENV` to `MIN_MAX` as disco normalises it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_data::{ACTION, OBS_ENV_STATE, OBS_STATE};
use disco_nn::{cpu_device, keyed_tensors, HostTensor, KeyNaming, LinearNormalizer, TensorMap};
use serde_json::{json, Value};

use crate::policy::{checkpoint, DiffusionPolicy, Modality};

/// Where LeRobot's `DiffusionModel` keeps the U-Net's parameters.
pub const LEROBOT_MODEL_PREFIX: &str = "diffusion.unet.";
/// The processors' state files, named as lerobot 0.4 names them (the step index is the
/// normaliser's position in each pipeline below).
const PREPROCESSOR_STATE: &str = "policy_preprocessor_step_3_normalizer_processor.safetensors";
const POSTPROCESSOR_STATE: &str = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";

/// Exports the policy of the run directory (or checkpoint sidecar) `run` to the new
/// directory `out` (written beside it and renamed into place: all or nothing). `state_dim`
/// is the width of `observation.state` in the policy's frame, the rest being
/// `observation.environment_state` (default: the playtable's 8 of its 32). Returns `out`.
pub fn export_lerobot(run: &Path, out: &Path, state_dim: Option<usize>) -> Result<PathBuf> {
    if out.exists() {
        bail!("{} exists: export into a new directory", out.display());
    }
    let sidecar = checkpoint::resolve(run)?;
    let policy = DiffusionPolicy::load(&sidecar, &cpu_device())?;
    let c = policy.config();
    let refuse = |what: &str| -> Result<()> {
        bail!(
            "{}: {what} has no LeRobot DiffusionPolicy equivalent",
            sidecar.display()
        )
    };
    if c.modality != Modality::State {
        refuse("an image policy (the encoders differ)")?;
    }
    if c.task_condition.is_some() {
        refuse("a task-conditioned policy")?;
    }
    if c.adapters.is_some() {
        refuse("a policy with low-rank adapters")?;
    }
    if c.obs_features != [OBS_STATE, OBS_ENV_STATE] || c.action_feature != ACTION {
        bail!(
            "{}: the policy observes {:?}; LeRobot's state policy observes {OBS_STATE} and {OBS_ENV_STATE}",
            sidecar.display(),
            c.obs_features
        );
    }
    let obs_dim = c.obs_dim();
    let state = state_dim.unwrap_or(8);
    if state == 0 || state >= obs_dim {
        bail!("--state-dim {state}: the policy's frame has {obs_dim} values, observation.state must leave some to observation.environment_state");
    }
    let action_dim = c.action_dim();
    let features = json!({
        OBS_STATE: {"type": "STATE", "shape": [state]},
        OBS_ENV_STATE: {"type": "ENV", "shape": [obs_dim - state]},
    });
    let action = json!({ACTION: {"type": "ACTION", "shape": [action_dim]}});
    let norm_map =
        json!({"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MIN_MAX", "ACTION": "MIN_MAX"});
    let u = &c.unet;
    let config = json!({
        "type": "diffusion",
        "n_obs_steps": c.n_obs_steps,
        "input_features": features,
        "output_features": action,
        "device": "cpu",
        "use_amp": false,
        "horizon": c.horizon,
        "n_action_steps": c.n_action_steps,
        "normalization_mapping": norm_map,
        "down_dims": u.down_dims,
        "kernel_size": u.kernel_size,
        "n_groups": u.n_groups,
        "diffusion_step_embed_dim": u.diffusion_step_embed_dim,
        "use_film_scale_modulation": u.cond_predict_scale,
        "noise_scheduler_type": "DDIM",
        "num_train_timesteps": c.ddim.num_train_timesteps,
        "beta_schedule": "squaredcos_cap_v2",
        "prediction_type": "epsilon",
        "clip_sample": c.ddim.clip_sample,
        "clip_sample_range": 1.0,
        "num_inference_steps": c.num_inference_steps,
    });
    let mut all_features = features.as_object().expect("an object").clone();
    all_features.extend(action.as_object().expect("an object").clone());
    let normalizer = |name: &str, features: Value| json!({"registry_name": name, "config": {"eps": 1e-8, "features": features, "norm_map": norm_map}});
    let device = json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}});
    let mut pre_normalizer =
        normalizer("normalizer_processor", Value::Object(all_features.clone()));
    pre_normalizer["state_file"] = json!(PREPROCESSOR_STATE);
    let preprocessor = json!({
        "name": "policy_preprocessor",
        "steps": [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            device,
            pre_normalizer,
        ],
    });
    let mut post_normalizer = normalizer("unnormalizer_processor", action.clone());
    post_normalizer["state_file"] = json!(POSTPROCESSOR_STATE);
    let postprocessor = json!({"name": "policy_postprocessor", "steps": [post_normalizer, device]});

    let norms = policy.normalizers();
    let mut stats = TensorMap::new();
    insert_stats(&mut stats, OBS_STATE, &norms.obs, 0..state, false);
    insert_stats(&mut stats, OBS_ENV_STATE, &norms.obs, state..obs_dim, false);
    insert_stats(&mut stats, ACTION, &norms.action, 0..action_dim, true);
    let mut model = TensorMap::new();
    for (key, tensor) in keyed_tensors(policy.unet(), "").iter() {
        let name = format!("{LEROBOT_MODEL_PREFIX}{}", KeyNaming::Lerobot.rename(key));
        model.insert(name, tensor.clone());
    }

    let name = out
        .file_name()
        .with_context(|| format!("{}: name a directory to export into", out.display()))?;
    let dir = out.with_file_name(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("cannot clear {}", dir.display()))?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let written = write_export(&dir, &config, &preprocessor, &postprocessor, &model, &stats);
    let placed = written.and_then(|()| {
        std::fs::rename(&dir, out)
            .with_context(|| format!("cannot move the export to {}", out.display()))
    });
    if placed.is_err() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    placed?;
    Ok(out.to_path_buf())
}

/// The export's files, written into `dir`.
fn write_export(
    dir: &Path,
    config: &Value,
    preprocessor: &Value,
    postprocessor: &Value,
    model: &TensorMap,
    stats: &TensorMap,
) -> Result<()> {
    let write_json = |name: &str, value: &Value| -> Result<()> {
        let text = serde_json::to_string_pretty(value).expect("JSON serializes");
        disco_io::write_atomic(dir.join(name), text.as_bytes()).map_err(anyhow::Error::from)
    };
    write_json("config.json", config)?;
    write_json("policy_preprocessor.json", preprocessor)?;
    write_json("policy_postprocessor.json", postprocessor)?;
    model.write(dir.join("model.safetensors"), None)?;
    stats.write(dir.join(PREPROCESSOR_STATE), None)?;
    stats.write(dir.join(POSTPROCESSOR_STATE), None)?;
    Ok(())
}

/// LeRobot's statistics of `feature`, dimensions `dims` of `norm`: the `min` / `max` whose
/// MIN_MAX map is `norm`'s affine map (see the module documentation), and the data's mean
/// and std. With `pin` (the actions), a dimension that was constant in the data gets `min =
/// max =` its value, so LeRobot's unnormaliser returns that value whatever the network says,
/// as disco's sampler pins it.
fn insert_stats(
    stats: &mut TensorMap,
    feature: &str,
    norm: &LinearNormalizer,
    dims: std::ops::Range<usize>,
    pin: bool,
) {
    let n = dims.len();
    let constant: Vec<(usize, f32)> = if pin {
        norm.constant_dims().collect()
    } else {
        Vec::new()
    };
    let (min, max): (Vec<f32>, Vec<f32>) = dims
        .clone()
        .map(|j| {
            if let Some(&(_, value)) = constant.iter().find(|(d, _)| *d == j) {
                return (value, value);
            }
            let (scale, offset) = (f64::from(norm.scale[j]), f64::from(norm.offset[j]));
            let min = -(offset + 1.0) / scale;
            (min as f32, (min + 2.0 / scale) as f32)
        })
        .unzip();
    let s = &norm.input_stats;
    for (stat, values) in [
        ("min", min),
        ("max", max),
        ("mean", s.mean[dims.clone()].to_vec()),
        ("std", s.std[dims.clone()].to_vec()),
    ] {
        stats.insert(
            format!("{feature}.{stat}"),
            HostTensor::new(vec![n], values),
        );
    }
}
