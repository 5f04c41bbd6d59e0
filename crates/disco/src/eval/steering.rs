//! What a sweep rolls out: a trained policy, steered by DynaGuide towards each cell's task or
//! not at all. Shared by `disco eval` and `disco collect`, so a teacher's rollouts are made
//! exactly as a guided evaluation cell's.

use std::path::Path;

use anyhow::{bail, Context, Result};
use disco_nn::burn::tensor::Device;
use disco_nn::WeightPrecision;
use disco_sim::Task;

use super::cell::{GuidanceRecord, PolicyKey};
use super::shown::Shown;
use crate::dynamics::TrainedDynamics;
use crate::env::{Environment, Playtable};
use crate::goals::load_goal_examples;
use crate::guidance::{
    calibrated_scale, other_behaviours, DynaGuide, DynaGuideConfig, GoalTargets, GuidanceStats,
    GuideSpec, GuidedActor, Negatives, Steering, CALIBRATION_STATES,
};
use crate::policy::{checkpoint, DiffusionPolicy};
use crate::rollout::{DiffusionActor, ObsBatch, Policy, PolicyIo};
use rand_chacha::ChaCha8Rng;

/// The name reports give the policy whose checkpoint sidecar is `sidecar`: its run
/// directory's (`.../RUN/checkpoints/step-N.json`), or a LeRobot directory's
/// (`.../DIR/config.json`).
pub fn run_name(sidecar: &Path) -> String {
    let dir = sidecar.parent();
    let run = if sidecar
        .file_name()
        .is_some_and(|n| n == crate::interop::LEROBOT_CONFIG)
    {
        dir
    } else {
        dir.and_then(Path::parent)
    };
    run.and_then(Path::file_name).map_or_else(
        || "policy".to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// The actor of a sweep.
enum Actor {
    Plain(Box<DiffusionActor>),
    Guided(Box<GuidedActor>),
}

impl Actor {
    fn policy(&self) -> &DiffusionPolicy {
        match self {
            Actor::Plain(a) => &a.policy,
            Actor::Guided(a) => a.policy(),
        }
    }

    fn policy_mut(&mut self) -> &mut DiffusionPolicy {
        match self {
            Actor::Plain(a) => &mut a.policy,
            Actor::Guided(a) => &mut a.base.policy,
        }
    }

    fn executed_steps_mut(&mut self) -> &mut usize {
        match self {
            Actor::Plain(a) => &mut a.executed_steps,
            Actor::Guided(a) => &mut a.base.executed_steps,
        }
    }
}

/// One task's guidance in a sweep.
#[derive(Clone)]
struct PlannedTask {
    task: Task,
    targets: GoalTargets,
    config: DynaGuideConfig,
    record: GuidanceRecord,
    /// Whether `config.scale` is calibrated to `record.target_rms` yet (calibration waits for
    /// the task's first cell that is not done already).
    calibrated: bool,
}

/// A loaded policy, steered or not, ready to roll out the cells of a sweep.
pub struct SweepActor {
    actor: Actor,
    /// Per task, its targets and settings (guided sweeps only).
    plan: Option<Vec<PlannedTask>>,
    /// The checkpoint rolled out: its sidecar and weights digest, read once.
    key: PolicyKey,
}

impl SweepActor {
    /// Loads the policy at `policy` (a run directory or a checkpoint sidecar) and, when
    /// `steering` is DynaGuide, the dynamics model and every task's goal targets, so a missing
    /// label or a shape mismatch fails before the first rollout. `executed_steps` overrides
    /// the actions executed per chunk. An image guide's DINOv2 is the file its checkpoint
    /// records. Everything computes on `device`.
    pub fn load(
        policy: &Path,
        steering: &Steering,
        tasks: &[Task],
        executed_steps: Option<usize>,
        device: &Device,
    ) -> Result<Self> {
        Self::load_with(policy, steering, tasks, executed_steps, None, device)
    }

    /// [`load`](Self::load), an image guide's DINOv2 from `dinov2` when given.
    pub fn load_with(
        policy: &Path,
        steering: &Steering,
        tasks: &[Task],
        executed_steps: Option<usize>,
        dinov2: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let sidecar = checkpoint::resolve(policy)?;
        let policy = DiffusionPolicy::load(&sidecar, device)?;
        let (mut actor, plan) = match steering {
            Steering::None => {
                let actor = DiffusionActor::of_any_modality(policy, &Playtable::SPEC)
                    .with_context(|| format!("{}", sidecar.display()))?;
                (Actor::Plain(Box::new(actor)), None)
            }
            Steering::DynaGuide(guide) => {
                let dynamics = TrainedDynamics::load_with(guide.dynamics(), dinov2, device)?;
                let plan = guidance_plan(guide, tasks, &dynamics)?;
                let first = plan[0].clone();
                let steer = DynaGuide::new(
                    dynamics,
                    &policy.normalizers().action,
                    first.targets,
                    first.config,
                )?;
                let actor = GuidedActor::new(policy, steer, &Playtable::SPEC)
                    .with_context(|| format!("{}", sidecar.display()))?;
                (Actor::Guided(Box::new(actor)), Some(plan))
            }
        };
        if let Some(n) = executed_steps {
            let n = actor
                .policy()
                .config()
                .checked_executed_steps(n)
                .map_err(anyhow::Error::msg)?;
            *actor.executed_steps_mut() = n;
        }
        Ok(Self {
            actor,
            plan,
            key: PolicyKey::of(&sidecar)?,
        })
    }

    /// The checkpoint sidecar being rolled out.
    pub fn sidecar(&self) -> &Path {
        &self.key.sidecar
    }

    /// The checkpoint's content key: its sidecar and weights digest.
    pub fn key(&self) -> &PolicyKey {
        &self.key
    }

    /// What reports call this actor by default: the run's name, `+dynaguide` when steered.
    pub fn default_label(&self) -> String {
        match self.plan {
            None => run_name(&self.key.sidecar),
            Some(_) => format!("{}+dynaguide", run_name(&self.key.sidecar)),
        }
    }

    pub fn policy(&self) -> &DiffusionPolicy {
        self.actor.policy()
    }

    /// How `task` is to be steered (None when unguided), before a `--target-rms` scale is
    /// calibrated: what a finished cell is checked against ([`GuidanceRecord::same_as`]
    /// compares calibrated records without their scales), so a done cell costs no calibration.
    pub fn planned(&self, task: Task) -> Result<Option<GuidanceRecord>> {
        let Some(plan) = &self.plan else {
            return Ok(None);
        };
        Ok(Some(plan[planned_index(plan, task)?].record.clone()))
    }

    /// Rolls out `task` from now on: a task-conditioned policy is told it, a guided one steered
    /// towards it, its scale calibrated first when it is to be and is not yet; returns how it
    /// is steered (None when unguided).
    pub fn retarget(&mut self, task: Task) -> Result<Option<GuidanceRecord>> {
        self.actor
            .policy_mut()
            .set_task(task.name())
            .with_context(|| format!("{}", self.key.sidecar.display()))?;
        let (Some(plan), Actor::Guided(a)) = (&mut self.plan, &mut self.actor) else {
            return Ok(None);
        };
        let i = planned_index(plan, task)?;
        let p = &mut plan[i];
        if let (Some(target), false) = (p.record.target_rms, p.calibrated) {
            calibrate(a, p, target)?;
        }
        a.guide.retarget(p.targets.clone(), p.config)?;
        Ok(Some(p.record.clone()))
    }

    /// Conditions a task-conditioned policy on what `shown` says instead of the task of the
    /// last [`retarget`](Self::retarget) (nothing to do for [`Shown::Own`]); fails for a
    /// policy without a task condition, which could not be shown anything else.
    pub fn show(&mut self, shown: Shown) -> Result<()> {
        let policy = self.actor.policy_mut();
        let what = || format!("{}", self.key.sidecar.display());
        match shown {
            Shown::Own => Ok(()),
            Shown::Nothing => policy.set_no_task().with_context(what),
            Shown::Task(task) => {
                if policy.config().task_condition.is_none() {
                    bail!(
                        "{}: the policy is not task-conditioned: it cannot be shown {}",
                        what(),
                        task.name()
                    );
                }
                policy.set_task(task.name()).with_context(what)
            }
        }
    }

    /// Samples with classifier-free guidance of this weight on the task condition from now
    /// on ([`DiffusionPolicy::set_goal_guidance`]).
    pub fn set_goal_guidance(&mut self, weight: f32) -> Result<()> {
        let what = format!("{}", self.key.sidecar.display());
        self.actor
            .policy_mut()
            .set_goal_guidance(weight)
            .context(what)
    }

    /// Samples with the base policy's convolution kernels stored in `precision` from now on
    /// ([`DiffusionPolicy::set_weight_precision`]).
    pub fn set_weight_precision(&mut self, precision: WeightPrecision) -> Result<()> {
        let what = format!("{}", self.key.sidecar.display());
        self.actor
            .policy_mut()
            .set_weight_precision(precision)
            .context(what)
    }

    /// The guidance strength since the last call (None when unguided).
    pub fn take_stats(&mut self) -> Option<GuidanceStats> {
        match &mut self.actor {
            Actor::Guided(a) => Some(a.guide.take_stats()),
            Actor::Plain(_) => None,
        }
    }

    /// The guided actor itself (None when unguided), for callers that drive the policy and
    /// its guide directly rather than through rollouts of the steered policy.
    pub fn into_guided(self) -> Option<GuidedActor> {
        match self.actor {
            Actor::Guided(a) => Some(*a),
            Actor::Plain(_) => None,
        }
    }

    pub fn chunk_policy(&mut self) -> &mut dyn Policy {
        match &mut self.actor {
            Actor::Plain(a) => a.as_mut(),
            Actor::Guided(a) => a.as_mut(),
        }
    }
}

/// The sweep's policy as it stands (pointed at the task of the last
/// [`retarget`](SweepActor::retarget)): what the Python package and a policy server step.
impl Policy for SweepActor {
    fn io(&self) -> PolicyIo {
        match &self.actor {
            Actor::Plain(a) => a.io(),
            Actor::Guided(a) => a.io(),
        }
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        self.chunk_policy().predict_action_chunk(obs, rngs, out)
    }
}

/// Where `task` is in a sweep's plan.
fn planned_index(plan: &[PlannedTask], task: Task) -> Result<usize> {
    plan.iter()
        .position(|p| p.task == task)
        .with_context(|| format!("{} was not planned for guidance", task.name()))
}

/// How `steering` would steer each of `tasks` (in order; None when unguided), planned without
/// a policy and before any calibration ([`SweepActor::planned`]): only the dynamics model and
/// the goal examples are loaded, from the files the dynamics checkpoint records.
pub fn planned_guidance(
    steering: &Steering,
    tasks: &[Task],
    device: &Device,
) -> Result<Option<Vec<GuidanceRecord>>> {
    let Steering::DynaGuide(guide) = steering else {
        return Ok(None);
    };
    let dynamics = TrainedDynamics::load_with(guide.dynamics(), None, device)?;
    let plan = guidance_plan(guide, tasks, &dynamics)?;
    tasks
        .iter()
        .map(|&t| Ok(plan[planned_index(&plan, t)?].record.clone()))
        .collect::<Result<Vec<_>>>()
        .map(Some)
}

/// Sets a planned task's scale to the one that gives the guidance term RMS `target` at the
/// task's reset states ([`calibrated_scale`]), printing it.
fn calibrate(actor: &mut GuidedActor, p: &mut PlannedTask, target: f32) -> Result<()> {
    actor.guide.retarget(p.targets.clone(), p.config)?;
    let scale = calibrated_scale(actor, p.task, target)?;
    crate::say!(
        "{}: guidance scale {scale:.1} gives RMS {target} (calibrated at {CALIBRATION_STATES} resets)",
        p.task.name()
    );
    p.config.scale = scale;
    p.record.scale = scale;
    p.calibrated = true;
    Ok(())
}

/// A guided sweep's targets and settings per task, all computed before the first rollout so
/// a missing label fails early.
fn guidance_plan(
    guide: &GuideSpec,
    tasks: &[Task],
    dynamics: &TrainedDynamics,
) -> Result<Vec<PlannedTask>> {
    let (examples, dataset, file) = load_goal_examples(guide.examples())?;
    let dynamics_digest = dynamics.weights_digest()?;
    let examples_digest = crate::digest::file_digest(&file)?;
    let mut plan: Vec<PlannedTask> = Vec::new();
    for &task in tasks {
        if plan.iter().any(|p| p.task == task) {
            continue;
        }
        let negatives = match guide.negatives() {
            Negatives::AllOthers => other_behaviours(task, &examples),
            Negatives::Listed(listed) => listed.clone(),
        };
        let targets = GoalTargets::from_examples(
            dynamics,
            &dataset,
            &examples,
            task.name(),
            &negatives,
            guide.max_examples(),
        )
        .with_context(|| format!("goal targets for {}", task.name()))?;
        let config = guide.config(task);
        config.validate().map_err(anyhow::Error::msg)?;
        let record = GuidanceRecord {
            method: "dynaguide".into(),
            dynamics: dynamics.checkpoint().to_path_buf(),
            dynamics_step: dynamics.step(),
            dynamics_digest: Some(dynamics_digest.clone()),
            examples: file.clone(),
            examples_digest: Some(examples_digest.clone()),
            target: task.name().to_string(),
            negatives,
            num_positives: targets.num_positives(),
            num_negatives: targets.num_negatives(),
            scale: config.scale,
            target_rms: guide.target_rms(),
            alpha: config.alpha,
            repeats: config.repeats,
        };
        plan.push(PlannedTask {
            task,
            targets,
            config,
            record,
            calibrated: false,
        });
    }
    Ok(plan)
}
