//! A policy loaded to be stepped from outside the rollout engine (the Python package, the
//! policy server): the playtable's [`SweepActor`] (the task's guidance presets, exactly what
//! `disco eval` rolls out), or for any other environment the plain or guided actor over that
//! environment's frame.

use std::path::Path;

use crate::dynamics::TrainedDynamics;
use crate::env::{EnvSpec, Environment, ObsFeature, Playtable};
use crate::eval::{PolicyKey, SweepActor};
use crate::goals::load_goal_examples;
use crate::guidance::{
    DynaGuide, DynaGuideConfig, GoalTargets, GuideSpec, GuidedActor, Negatives, Steering,
};
use crate::policy::{checkpoint, DiffusionPolicy};
use crate::rollout::{DiffusionActor, Policy};
use anyhow::{bail, Context, Result};
use disco_data::{OBS_ENV_STATE, OBS_STATE};
use disco_nn::burn::tensor::Device;
use disco_nn::WeightPrecision;
use disco_sim::Task;

/// What a loaded policy is (what the Python getters and the server's `Describe` report).
pub struct Meta {
    /// The name reports give it (`RUN` or `RUN+dynaguide`).
    pub label: String,
    pub key: PolicyKey,
    pub step: u64,
    /// Steps of each sampled chunk.
    pub horizon: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// What an observation frame holds, feature by feature in frame order.
    pub features: &'static [ObsFeature],
    /// The features of the frame the policy reads: every one for a state policy, an image
    /// policy's low-dim features alone (its cameras carry the rest).
    pub observed: Vec<ObsFeature>,
    /// The environment's camera names, which a [`crate::env::CameraView`]'s index points into.
    pub camera_names: &'static [&'static str],
}

/// A loaded policy and what it is.
pub struct Loaded {
    pub policy: Box<dyn Policy + Send + Sync>,
    pub meta: Meta,
}

/// Where a policy runs: the playtable, or another environment whose frame is
/// `observation.state` (`proprio_dim` values, the whole frame when None) followed by
/// `observation.environment_state`.
#[derive(Clone, Debug)]
pub enum Target {
    Playtable(Option<Task>),
    Other {
        task: Option<String>,
        proprio_dim: Option<usize>,
    },
}

/// Loads the policy at `path` for `target`, steered as `steering` says, executing
/// `executed_steps` actions per chunk when given, its convolution kernels stored in `weights`
/// ([`DiffusionPolicy::set_weight_precision`]).
pub fn load(
    path: &Path,
    target: &Target,
    steering: &Steering,
    executed_steps: Option<usize>,
    weights: WeightPrecision,
    device: &Device,
) -> Result<Loaded> {
    let (policy, meta): (Box<dyn Policy + Send + Sync>, Meta) = match target {
        Target::Playtable(task) => {
            let tasks: Vec<Task> = task.iter().copied().collect();
            let mut actor = SweepActor::load(path, steering, &tasks, executed_steps, device)?;
            actor.set_weight_precision(weights)?;
            if let Some(t) = task {
                actor.retarget(*t)?;
            }
            let c = actor.policy().config();
            let spec = Playtable::SPEC;
            let meta = Meta {
                label: actor.default_label(),
                key: actor.key().clone(),
                step: actor.policy().step(),
                horizon: c.horizon,
                obs_dim: spec.obs_dim(),
                action_dim: spec.action_dim,
                features: spec.features,
                observed: spec
                    .features
                    .iter()
                    .filter(|f| c.obs_features.iter().any(|n| n == f.name))
                    .copied()
                    .collect(),
                camera_names: spec.cameras,
            };
            (Box::new(actor), meta)
        }
        Target::Other { task, proprio_dim } => other(
            path,
            task.as_deref(),
            *proprio_dim,
            steering,
            executed_steps,
            weights,
            device,
        )?,
    };
    Ok(Loaded { policy, meta })
}

/// An environment spec for a frame of `proprio` + `obs_dim - proprio` values. Specs hold
/// `'static` feature lists, so each is leaked: a few bytes per policy loaded.
fn frame_spec(proprio: usize, obs_dim: usize, action_dim: usize) -> Result<&'static EnvSpec> {
    if proprio == 0 || proprio > obs_dim {
        bail!("observation.state has {proprio} values; the policy observes {obs_dim} in all");
    }
    let mut features = vec![ObsFeature {
        name: OBS_STATE,
        dim: proprio,
    }];
    if obs_dim > proprio {
        features.push(ObsFeature {
            name: OBS_ENV_STATE,
            dim: obs_dim - proprio,
        });
    }
    Ok(Box::leak(Box::new(EnvSpec {
        name: "the environment",
        features: Box::leak(features.into_boxed_slice()),
        action_dim,
        cameras: &[],
    })))
}

fn other(
    path: &Path,
    task: Option<&str>,
    proprio_dim: Option<usize>,
    steering: &Steering,
    executed_steps: Option<usize>,
    weights: WeightPrecision,
    device: &Device,
) -> Result<(Box<dyn Policy + Send + Sync>, Meta)> {
    let sidecar = checkpoint::resolve(path)?;
    let mut policy = DiffusionPolicy::load(&sidecar, device)?;
    policy
        .set_weight_precision(weights)
        .with_context(|| sidecar.display().to_string())?;
    let key = PolicyKey::of(&sidecar)?;
    let c = policy.config();
    let (obs_dim, action_dim, horizon, step) =
        (c.obs_dim(), c.action_dim(), c.horizon, policy.step());
    let run = crate::eval::run_name(&sidecar);
    let (actor, label, features): (Box<dyn Policy + Send + Sync>, String, _) = match steering {
        Steering::None => {
            let spec = frame_spec(proprio_dim.unwrap_or(obs_dim), obs_dim, action_dim)?;
            let mut actor =
                DiffusionActor::new(policy, spec).with_context(|| sidecar.display().to_string())?;
            if let Some(n) = executed_steps {
                actor.executed_steps = actor
                    .policy
                    .config()
                    .checked_executed_steps(n)
                    .map_err(anyhow::Error::msg)?;
            }
            (Box::new(actor), run, spec.features)
        }
        Steering::DynaGuide(guide) => {
            let task = task.context(
                "DynaGuide steers towards a task: give task= (the goal examples' label)",
            )?;
            let dynamics = TrainedDynamics::load(guide.dynamics(), device)?;
            let proprio = dynamics.config().tokens.proprio_dim;
            if proprio_dim.is_some_and(|p| p != proprio) {
                bail!(
                    "the dynamics model reads {proprio} proprio values, the environment has {}",
                    proprio_dim.unwrap_or(0)
                );
            }
            let spec = frame_spec(proprio, obs_dim, action_dim)?;
            let steer = steer_towards(guide, task, dynamics, &policy)?;
            let mut actor = GuidedActor::new(policy, steer, spec)
                .with_context(|| sidecar.display().to_string())?;
            if let Some(n) = executed_steps {
                actor.base.executed_steps = actor
                    .policy()
                    .config()
                    .checked_executed_steps(n)
                    .map_err(anyhow::Error::msg)?;
            }
            (Box::new(actor), format!("{run}+dynaguide"), spec.features)
        }
    };
    let meta = Meta {
        label,
        key,
        step,
        horizon,
        obs_dim,
        action_dim,
        features,
        observed: features.to_vec(),
        camera_names: &[],
    };
    Ok((actor, meta))
}

/// DynaGuide towards the goal examples labelled `label`, with DynaGuide's default settings
/// overridden by what `guide` sets (another environment has no playtable presets, and no
/// playtable resets to calibrate a target RMS on).
fn steer_towards(
    guide: &GuideSpec,
    label: &str,
    dynamics: TrainedDynamics,
    policy: &DiffusionPolicy,
) -> Result<DynaGuide> {
    if guide.target_rms().is_some() {
        bail!("target_rms is calibrated on playtable resets; give scale= for another environment");
    }
    let (examples, dataset, _) = load_goal_examples(guide.examples())?;
    let negatives = match guide.negatives() {
        Negatives::Listed(listed) => listed.clone(),
        Negatives::AllOthers => examples
            .labels
            .iter()
            .map(|l| l.label.clone())
            .filter(|l| l != label)
            .collect(),
    };
    let targets = GoalTargets::from_examples(
        &dynamics,
        &dataset,
        &examples,
        label,
        &negatives,
        guide.max_examples(),
    )
    .with_context(|| format!("goal targets for {label}"))?;
    let config = guide.config_over(DynaGuideConfig::default());
    config.validate().map_err(anyhow::Error::msg)?;
    DynaGuide::new(dynamics, &policy.normalizers().action, targets, config)
}
