//! LeRobot `DiffusionPolicy` directories both ways: a LeRobot state policy loads wherever a
//! disco policy does (`sidecar_of`: `--policy LEROBOT_DIR`, `disco.Policy.load`), and
//! [`export_lerobot`] writes a disco state policy as such a directory, the files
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
use disco_nn::{
    cpu_device, keyed_tensors, ConditionalUnet1DConfig, DdimConfig, HostTensor, InputStats,
    KeyNaming, LinearNormalizer, TensorMap,
};
use serde_json::{json, Value};

use crate::policy::checkpoint::{Sidecar, TrainingState};
use crate::policy::{checkpoint, DiffusionPolicy, Modality, Normalizers, PolicyConfig};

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
    let unsupported = if c.modality != Modality::State {
        Some("an image policy (the encoders differ)")
    } else if c.task_condition.is_some() {
        Some("a task-conditioned policy")
    } else if c.adapters.is_some() {
        Some("a policy with low-rank adapters")
    } else {
        None
    };
    if let Some(what) = unsupported {
        bail!(
            "{}: {what} has no LeRobot DiffusionPolicy equivalent",
            sidecar.display()
        );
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

/// The file a LeRobot `DiffusionPolicy` directory is read through: its `config.json`.
pub const LEROBOT_CONFIG: &str = "config.json";
const LEROBOT_WEIGHTS: &str = "model.safetensors";
const LEROBOT_PREPROCESSOR: &str = "policy_preprocessor.json";
/// LeRobot's MIN_MAX denominator for a constant dimension.
const LEROBOT_EPS: f64 = 1e-8;

/// Whether `dir` is a LeRobot policy directory (`config.json` beside `model.safetensors`,
/// no disco checkpoints).
pub fn is_lerobot_dir(dir: &Path) -> bool {
    dir.join(LEROBOT_CONFIG).is_file()
        && dir.join(LEROBOT_WEIGHTS).is_file()
        && !dir
            .join(crate::training::checkpoint::CHECKPOINT_DIR)
            .exists()
}

/// A LeRobot `DiffusionPolicy` directory's `config.json` read as a disco checkpoint sidecar:
/// the U-Net of `model.safetensors` (LeRobot's key names under `diffusion.unet.`), its
/// configuration, and the normalisers of its preprocessor's statistics, as LeRobot applies
/// them (MIN_MAX with its 1e-8 for a constant dimension, MEAN_STD, or IDENTITY for a feature
/// type its `norm_map` does not name, as LeRobot leaves `ENV` by default). State policies
/// only. A policy trained with LeRobot's default DDPM sampler is sampled here with DDIM over
/// the same 100-step schedule (`num_inference_steps`, 10 when the config leaves it unset): the
/// same trained network, the project's deterministic sampler. The result has no training
/// state: it evaluates, steers and distils, it does not resume.
pub(crate) fn sidecar_of(config_file: &Path) -> Result<Sidecar> {
    let dir = config_file.parent().unwrap_or(Path::new("."));
    let read = |name: &str| -> Result<Value> {
        let path = dir.join(name);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
    };
    let c = read(LEROBOT_CONFIG)?;
    let bad = |what: String| anyhow::anyhow!("{}: {what}", config_file.display());
    if c["type"] != "diffusion" {
        return Err(bad(format!(
            "type {}, expected \"diffusion\" (a LeRobot DiffusionPolicy)",
            c["type"]
        )));
    }
    let features = c["input_features"]
        .as_object()
        .ok_or_else(|| bad("no input_features".into()))?;
    let dim_of = |f: &Value| f["shape"][0].as_u64().map(|d| d as usize);
    let mut obs_features = Vec::new();
    let mut dims = Vec::new();
    for name in [OBS_STATE, OBS_ENV_STATE] {
        if let Some(f) = features.get(name) {
            obs_features.push(name.to_string());
            dims.push(dim_of(f).ok_or_else(|| bad(format!("{name} has no shape")))?);
        }
    }
    if let Some(other) = features.keys().find(|k| !obs_features.contains(k)) {
        return Err(bad(format!(
            "input feature {other:?}: only state policies ({OBS_STATE}, {OBS_ENV_STATE}) load, not image ones"
        )));
    }
    if obs_features.first().map(String::as_str) != Some(OBS_STATE) {
        return Err(bad(format!("no {OBS_STATE} input feature")));
    }
    let action_dim = dim_of(&c["output_features"][ACTION])
        .ok_or_else(|| bad("no action output feature".into()))?;
    for (key, want) in [
        ("beta_schedule", "squaredcos_cap_v2"),
        ("prediction_type", "epsilon"),
    ] {
        if c[key] != want {
            return Err(bad(format!("{key} {}: only {want:?} is supported", c[key])));
        }
    }
    if c["clip_sample_range"].as_f64().is_some_and(|r| r != 1.0) {
        return Err(bad(format!(
            "clip_sample_range {}: only 1.0 is supported",
            c["clip_sample_range"]
        )));
    }
    let usize_of = |key: &str| -> Result<usize> {
        c[key]
            .as_u64()
            .map(|v| v as usize)
            .ok_or_else(|| bad(format!("{key} is missing or not a count")))
    };
    let (n_obs_steps, horizon) = (usize_of("n_obs_steps")?, usize_of("horizon")?);
    let obs_dim: usize = dims.iter().sum();
    let down_dims: Vec<usize> = serde_json::from_value(c["down_dims"].clone())
        .map_err(|e| bad(format!("down_dims: {e}")))?;
    let unet = ConditionalUnet1DConfig::new(action_dim, n_obs_steps * obs_dim)
        .with_down_dims(down_dims)
        .with_kernel_size(usize_of("kernel_size")?)
        .with_n_groups(usize_of("n_groups")?)
        .with_diffusion_step_embed_dim(usize_of("diffusion_step_embed_dim")?)
        .with_cond_predict_scale(c["use_film_scale_modulation"].as_bool().unwrap_or(true));
    let ddim = DdimConfig::new()
        .with_num_train_timesteps(usize_of("num_train_timesteps")?)
        .with_clip_sample(c["clip_sample"].as_bool().unwrap_or(true));
    let policy = PolicyConfig::new(unet)
        .with_obs_features(obs_features.clone())
        .with_n_obs_steps(n_obs_steps)
        .with_horizon(horizon)
        .with_n_action_steps(usize_of("n_action_steps")?)
        .with_num_inference_steps(c["num_inference_steps"].as_u64().map_or(10, |n| n as usize))
        .with_ddim(ddim);
    policy.validate().map_err(|e| bad(e.to_string()))?;

    let pre = read(LEROBOT_PREPROCESSOR)?;
    let step = pre["steps"]
        .as_array()
        .and_then(|steps| {
            steps
                .iter()
                .find(|s| s["registry_name"] == "normalizer_processor")
        })
        .ok_or_else(|| {
            bad(format!(
                "{LEROBOT_PREPROCESSOR} has no normalizer_processor step"
            ))
        })?;
    let state_file = step["state_file"]
        .as_str()
        .ok_or_else(|| bad("the normaliser has no state_file".into()))?;
    let stats = TensorMap::read(dir.join(state_file))?;
    let modes = &step["config"]["norm_map"];
    let types = &step["config"]["features"];
    let normalizer = |names: &[String]| -> Result<LinearNormalizer> {
        let mut parts = Vec::new();
        for name in names {
            let kind = types[name.as_str()]["type"].as_str().unwrap_or("");
            let mode = modes[kind].as_str().unwrap_or("IDENTITY");
            parts.push(
                lerobot_normalizer(&stats, name, mode).map_err(|e| bad(format!("{name}: {e}")))?,
            );
        }
        Ok(concat_normalizers(parts))
    };
    let normalizers = Normalizers {
        obs: normalizer(&obs_features)?,
        action: normalizer(&[ACTION.to_string()])?,
    };
    Ok(Sidecar {
        format: checkpoint::SIDECAR_FORMAT.to_string(),
        step: 0,
        policy_weights: LEROBOT_WEIGHTS.to_string(),
        unet_prefix: LEROBOT_MODEL_PREFIX.to_string(),
        key_naming: KeyNaming::Lerobot,
        policy,
        normalizer: normalizers,
        training: TrainingState::none(),
        git_revision: None,
        created_unix_s: 0,
    })
}

/// The normaliser LeRobot applies to `feature` in `mode`, from its statistics in `stats`.
fn lerobot_normalizer(stats: &TensorMap, feature: &str, mode: &str) -> Result<LinearNormalizer> {
    let stat = |s: &str| -> Result<Vec<f32>> {
        Ok(stats
            .get(&format!("{feature}.{s}"))
            .with_context(|| format!("no {feature}.{s} statistic"))?
            .data
            .clone())
    };
    let (min, max, mean, std) = (stat("min")?, stat("max")?, stat("mean")?, stat("std")?);
    let (scale, offset): (Vec<f32>, Vec<f32>) = match mode {
        "MIN_MAX" => min
            .iter()
            .zip(&max)
            .map(|(&lo, &hi)| {
                let denom = f64::from(hi) - f64::from(lo);
                let scale = 2.0 / if denom == 0.0 { LEROBOT_EPS } else { denom };
                (scale as f32, (-1.0 - scale * f64::from(lo)) as f32)
            })
            .unzip(),
        "MEAN_STD" => mean
            .iter()
            .zip(&std)
            .map(|(&m, &s)| {
                let scale = 1.0 / (f64::from(s) + LEROBOT_EPS);
                (scale as f32, (-f64::from(m) * scale) as f32)
            })
            .unzip(),
        "IDENTITY" => (vec![1.0; min.len()], vec![0.0; min.len()]),
        other => bail!("normalisation mode {other} is not supported (MIN_MAX, MEAN_STD, IDENTITY)"),
    };
    Ok(LinearNormalizer {
        scale,
        offset,
        input_stats: InputStats {
            min,
            max,
            mean,
            std,
        },
    })
}

/// One normaliser over `parts`' dimensions side by side.
fn concat_normalizers(parts: Vec<LinearNormalizer>) -> LinearNormalizer {
    let mut all = LinearNormalizer {
        scale: Vec::new(),
        offset: Vec::new(),
        input_stats: InputStats {
            min: Vec::new(),
            max: Vec::new(),
            mean: Vec::new(),
            std: Vec::new(),
        },
    };
    for p in parts {
        all.scale.extend(p.scale);
        all.offset.extend(p.offset);
        all.input_stats.min.extend(p.input_stats.min);
        all.input_stats.max.extend(p.input_stats.max);
        all.input_stats.mean.extend(p.input_stats.mean);
        all.input_stats.std.extend(p.input_stats.std);
    }
    all
}
