//! `disco match-noise`: on-policy noise matching (the research's Phase 1.1, after SDFT's
//! on-policy self-distillation: Shenfeld, Damani, Hübotter & Agrawal, "Self-Distillation
//! Enables Continual Learning", arXiv 2601.19897).
//!
//! Behaviour cloning (`disco distill`) trains the student on the teacher's *executed* chunks:
//! the states it learns from are the teacher's. Here the student learns where it actually
//! goes. Each round
//!
//! 1. rolls out the current student (its EMA weights, unguided, full episodes) on the task;
//! 2. at every denoising step of every sampling call, records the student's noisy chunk
//!    `x_t`, the timestep and the observation history, and asks the teacher — the base
//!    policy steered by DynaGuide — for its guided noise prediction there,
//!    `ε'(x_t) = ε_base(x_t, t, obs) − √(1 − ᾱ_t) · scale · ∇ₓG` (the ε the guided sampler
//!    would step with from the same point);
//! 3. regresses the student's ε on those targets (MSE, AdamW with the student's BC schedule
//!    and EMA), one pass-ish over the round's visits.
//!
//! The student starts from the base policy, so at round 0 its target differs from its own
//! prediction by exactly the guidance term: noise matching folds the steering into the
//! weights, state by state, on the student's own distribution (SDFT's reverse-KL-on-own-samples
//! idea in ε-space; the teacher is fixed, not an EMA of the student, because here the teacher's
//! extra context is the dynamics model, not an in-context demonstration).
//!
//! One teacher ε' per visited state: the reference's M same-timestep repeats belong to its
//! sampler, not to the ε a state is labelled with, so the teacher's `--repeats` must be 1.
//!
//! The run directory is a policy run: its checkpoints load with `disco eval --policy RUN`.
//! A checkpoint is written at every round's end and a run resumes from it (`--resume`),
//! repeating exactly what the uninterrupted run did next (the round's rollouts are seeded by
//! the run's seed and the round).

mod actor;
mod visits;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_data::Dataset;
use disco_nn::burn::tensor::{Device, Tensor};
use disco_nn::ComputeDevice;
use disco_sim::{EarlyStop, Task};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use self::actor::MatchingActor;
use self::visits::Visits;
use crate::eval::{GuidanceRecord, SweepActor};
use crate::goals::load_goal_examples;
use crate::guidance::{GuideSpec, GuidedActor, Negatives, Steering, Strength};
use crate::output::write_file_atomic;
use crate::policy::{
    checkpoint, DiffusionPolicy, Learner, MetricsLine, Normalizers, PolicyConfig, TrainConfig,
};
use crate::rollout::{run_rollouts, CellSummary, RolloutConfig};
use crate::training::{
    self, create_run_dir, stream, EpochOrder, MetricsEntry, MetricsLog, RunState, Schedule,
    Trainable,
};

/// The run's settings besides the training schedule, in `RUN/`[`SPEC_FILE`]; written when
/// the run starts and read back on resume.
pub const SPEC_FILE: &str = crate::training::NOISE_MATCHING_SPEC_FILE;
/// Format tag of [`SPEC_FILE`].
pub const SPEC_FORMAT: &str = "disco-noise-matching/1";

/// What a noise-matching run learns from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoiseMatchingSpec {
    pub format: String,
    /// The base policy's checkpoint: the student's initial weights and the teacher's policy.
    pub base: PathBuf,
    pub task: String,
    /// The teacher's steering (its `repeats` is 1).
    pub guidance: GuidanceRecord,
    /// Goal examples per behaviour.
    pub max_examples: usize,
    /// Student rollouts per round.
    pub episodes_per_round: u64,
    /// Optimiser updates per round (the rounds' checkpoint cadence).
    pub updates_per_round: u64,
    /// Control steps per rollout.
    pub horizon: usize,
    /// Environments stepped side by side.
    pub parallel_envs: usize,
    /// Which rollouts' visited states a round learns from.
    #[serde(default)]
    pub visits: VisitSelection,
}

/// Which of a round's student rollouts label its training states.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VisitSelection {
    /// Every rollout's (plain on-policy noise matching).
    #[default]
    All,
    /// Only the rollouts that succeeded strictly: completion-aware noise matching, the
    /// teacher's ε' on the states of the student's own successes. A round with no success
    /// falls back to every rollout's states (and says so).
    Successful,
}

impl NoiseMatchingSpec {
    fn read(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join(SPEC_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "cannot read {} (not a `disco match-noise` run?)",
                path.display()
            )
        })?;
        let spec: Self = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a noise-matching spec", path.display()))?;
        if spec.format != SPEC_FORMAT {
            bail!(
                "{}: format {:?}, expected {SPEC_FORMAT:?}",
                path.display(),
                spec.format
            );
        }
        Ok(spec)
    }

    fn task(&self) -> Result<Task> {
        self.task.parse().map_err(anyhow::Error::msg)
    }

    /// The steering that rebuilds this teacher: the scale as recorded (a calibrated one
    /// included, which is not redone).
    fn steering(&self) -> Result<Steering> {
        let g = &self.guidance;
        let spec = GuideSpec::new(&g.dynamics, &g.examples)
            .with_strength(Strength::Scale(g.scale))?
            .with_alpha(g.alpha)?
            .with_repeats(g.repeats)?
            .with_negatives(Negatives::Listed(g.negatives.clone()))
            .with_max_examples(self.max_examples)?;
        Ok(Steering::DynaGuide(spec))
    }
}

/// What `disco match-noise` trains: a student by on-policy noise matching against its guided teacher, or a run resumed.
#[derive(Clone, Debug, PartialEq)]
pub struct MatchNoiseSpec {
    /// The base policy (run directory or checkpoint sidecar): the student's initial weights
    /// and, steered by --guide, the teacher.
    pub policy: Option<PathBuf>,
    /// The task the teacher steers towards and the student is rolled out on.
    pub task: Option<Task>,
    /// The student's run directory.
    pub out: PathBuf,
    /// Rounds of (rollouts, updates); on --resume, extends the run to this many.
    pub rounds: Option<u64>,
    /// Student rollouts per round.
    pub episodes_per_round: u64,
    /// Optimiser updates per round.
    pub updates_per_round: u64,
    /// Control steps per rollout.
    pub horizon: usize,
    /// Environments stepped side by side (the policies' batch).
    pub parallel_envs: usize,
    /// Visited states per update.
    pub batch_size: usize,
    /// Peak learning rate (cosine schedule over the whole run, the student's warmup).
    pub lr: f64,
    /// Which rollouts' states a round learns from.
    pub visits: VisitSelection,
    /// Seed of the rounds' rollouts and of the update order.
    pub seed: u64,
    /// Continue the run in --out from its newest checkpoint.
    pub resume: bool,
    /// The teacher's DynaGuide steering (required for a new run; its repeats M must be 1 or
    /// unset: a visited state is labelled with one teacher ε').
    pub steering: Steering,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// Rounds of a new run unless --rounds says otherwise.
pub const DEFAULT_ROUNDS: u64 = 8;

/// Runs `disco match-noise` to its last round and returns the final checkpoint's sidecar.
pub fn run_match_noise(args: &MatchNoiseSpec) -> Result<PathBuf> {
    let mut matcher = if args.resume {
        NoiseMatcher::resume(&args.out, args.rounds, &args.device.device()?)?
    } else {
        NoiseMatcher::new(args)?
    };
    matcher.run()
}

/// A student being trained by noise matching.
struct NoiseMatcher {
    run: RunState,
    spec: NoiseMatchingSpec,
    policy: PolicyConfig,
    normalizers: Normalizers,
    train: TrainConfig,
    learner: Learner,
    teacher: GuidedActor,
    visits: Visits,
    /// The round `visits` come from and the student's rollouts in it.
    round: Option<RoundStats>,
    order: Option<EpochOrder<Purpose>>,
}

/// What one round's student rollouts did.
#[derive(Clone, Copy, Debug)]
struct RoundStats {
    round: u64,
    strict_success: f64,
    target_first_motion: f64,
    visits: usize,
    /// RMS of the teacher's guidance term `scale · ∇ₓG` over the round's visits.
    guidance_rms: f64,
}

/// The random streams of a run: a round's seeds (its rollouts', its visit order's), and
/// the permutations of that order.
#[derive(Clone, Copy)]
enum Purpose {
    Shuffle = 1,
    Round = 2,
}

impl training::Purpose for Purpose {
    const DOMAIN: [u8; 8] = *b"noisemat";
    const SHUFFLE: Self = Purpose::Shuffle;

    fn id(self) -> u64 {
        self as u64
    }
}

impl NoiseMatcher {
    fn new(args: &MatchNoiseSpec) -> Result<Self> {
        let (Some(base), Some(task)) = (&args.policy, args.task) else {
            bail!("a new run needs --policy and --task");
        };
        let Steering::DynaGuide(guide) = &args.steering else {
            bail!("a new run needs the teacher's --guide DYNAMICS_RUN and --examples DIR");
        };
        if guide.repeats().is_some_and(|m| m != 1) {
            bail!("--repeats must be 1: a visited state is labelled with one teacher ε'");
        }
        if args.episodes_per_round == 0 || args.updates_per_round == 0 || args.parallel_envs == 0 {
            bail!(
                "--episodes-per-round, --updates-per-round and --parallel-envs must be at least 1"
            );
        }
        let steering = Steering::DynaGuide(guide.clone().with_repeats(1)?);
        let base = checkpoint::resolve(base)?;
        let device = args.device.device()?;
        let (teacher, guidance) = teacher(&base, &steering, task, &device)?;
        let spec = NoiseMatchingSpec {
            format: SPEC_FORMAT.to_string(),
            base: base.clone(),
            task: task.name().to_string(),
            guidance,
            max_examples: guide.max_examples(),
            episodes_per_round: args.episodes_per_round,
            updates_per_round: args.updates_per_round,
            horizon: args.horizon,
            parallel_envs: args.parallel_envs,
            visits: args.visits,
        };
        let rounds = args.rounds.unwrap_or(DEFAULT_ROUNDS);
        let train = TrainConfig::student()
            .with_steps(rounds * args.updates_per_round)
            .with_batch_size(args.batch_size)
            .with_lr(args.lr)
            .with_seed(args.seed)
            .with_checkpoint_every(args.updates_per_round);
        train.validate().map_err(anyhow::Error::msg)?;
        training::checkpoint::ensure_none(&args.out)?;
        let (learner, sidecar) = Learner::init_from(&base, &train, None, &device)?;
        let examples = examples_dataset(&spec)?;
        create_run_dir::<Line>(&args.out)?;
        write_file_atomic(
            &args.out.join(SPEC_FILE),
            &serde_json::to_vec_pretty(&spec)?,
        )?;
        Ok(Self::assemble(
            RunState::fresh(&args.out, &examples),
            spec,
            (sidecar.policy, sidecar.normalizer),
            train,
            learner,
            teacher,
        ))
    }

    fn resume(run_dir: &Path, rounds: Option<u64>, device: &Device) -> Result<Self> {
        let spec = NoiseMatchingSpec::read(run_dir)?;
        let sidecar_file = checkpoint::resolve(run_dir)?;
        let (sidecar, policy_weights) =
            training::checkpoint::read_weights::<checkpoint::Sidecar>(&sidecar_file)?;
        let mut train = sidecar.training.config.clone();
        if let Some(r) = rounds {
            train.steps = r * spec.updates_per_round;
        }
        train.validate().map_err(anyhow::Error::msg)?;
        let learner = Learner::resume(&sidecar_file, &sidecar, &policy_weights, &train, device)?;
        let (teacher, mut guidance) = teacher(&spec.base, &spec.steering()?, spec.task()?, device)?;
        guidance.target_rms = spec.guidance.target_rms;
        if guidance != spec.guidance {
            bail!(
                "{}: the teacher's dynamics model or goal examples changed since the run started",
                run_dir.join(SPEC_FILE).display()
            );
        }
        let examples = examples_dataset(&spec)?;
        MetricsLog::<Line>::truncate(run_dir, sidecar.step)?;
        Ok(Self::assemble(
            RunState::resumed(run_dir, &examples, sidecar.step, sidecar_file),
            spec,
            (sidecar.policy, sidecar.normalizer),
            train,
            learner,
            teacher,
        ))
    }

    /// A run at `run`'s step with nothing collected for its round yet.
    fn assemble(
        run: RunState,
        spec: NoiseMatchingSpec,
        (policy, normalizers): (PolicyConfig, Normalizers),
        train: TrainConfig,
        learner: Learner,
        teacher: GuidedActor,
    ) -> Self {
        Self {
            run,
            spec,
            policy,
            normalizers,
            train,
            learner,
            teacher,
            visits: Visits::default(),
            round: None,
            order: None,
        }
    }

    /// Round after round to the last update; returns the final checkpoint.
    fn run(&mut self) -> Result<PathBuf> {
        let (u, total) = (self.spec.updates_per_round, self.train.steps);
        if self.run.step >= total {
            bail!(
                "the run is already at step {} of {total}: give more --rounds to extend it",
                self.run.step
            );
        }
        crate::say!(
            "noise matching on {} into {}: rounds {}..{} of {} rollouts and {u} updates",
            self.spec.task,
            self.run.dir.display(),
            self.run.step / u,
            total.div_ceil(u),
            self.spec.episodes_per_round
        );
        while self.run.step < total {
            let round = self.run.step / u;
            let stats = self.collect(round)?;
            crate::say!(
                "round {round}: student strict {:.3}, target-first {:.3}; {} visited states, guidance RMS {:.4}",
                stats.strict_success,
                stats.target_first_motion,
                stats.visits,
                stats.guidance_rms
            );
            training::run(self)?;
        }
        Ok(self
            .run
            .last_checkpoint
            .clone()
            .expect("every round ends with a checkpoint"))
    }

    /// Rolls the current student out for round `round`, labelling every visited state.
    fn collect(&mut self, round: u64) -> Result<RoundStats> {
        let student = DiffusionPolicy::new(
            self.policy.clone(),
            self.normalizers.clone(),
            self.learner.ema_model(),
            self.run.step,
        )?;
        let mut seeds = stream(self.train.seed, Purpose::Round, round);
        let (rollout_seed, order_seed) = (seeds.next_u64(), seeds.next_u64());
        let mut cfg = RolloutConfig::new(
            self.spec.task()?,
            self.spec.episodes_per_round,
            rollout_seed,
        );
        cfg.horizon = self.spec.horizon;
        cfg.early_stop = EarlyStop::None;
        cfg.parallel_envs = self.spec.parallel_envs;
        self.visits.clear();
        self.teacher.guide.take_stats();
        let mut actor = MatchingActor::new(&student, &mut self.teacher, &mut self.visits)?;
        let (outcomes, _) = run_rollouts(&mut actor, &cfg, |_| {})?;
        let summary = CellSummary::from_outcomes(&outcomes);
        if self.spec.visits == VisitSelection::Successful {
            let won: Vec<u64> = outcomes
                .iter()
                .filter(|o| o.success)
                .map(|o| o.episode)
                .collect();
            if won.is_empty() {
                crate::say!(
                    "round {round}: no student rollout succeeded; learning from all {} visited states",
                    self.visits.len()
                );
            } else {
                self.visits.retain_episodes(|e| won.contains(&e));
            }
        }
        let stats = RoundStats {
            round,
            strict_success: summary.strict_success,
            target_first_motion: summary.target_first_motion,
            visits: self.visits.len(),
            guidance_rms: self.teacher.guide.take_stats().gradient_rms,
        };
        self.order = Some(EpochOrder::new(order_seed, self.visits.len()));
        self.round = Some(stats);
        Ok(stats)
    }
}

/// The base policy steered towards `task` as `steering` says, and how.
fn teacher(
    base: &Path,
    steering: &Steering,
    task: Task,
    device: &Device,
) -> Result<(GuidedActor, GuidanceRecord)> {
    let mut sweep = SweepActor::load(base, steering, &[task], None, device)?;
    let record = sweep
        .retarget(task)?
        .context("the teacher needs --guide and --examples")?;
    let actor = sweep.into_guided().context("the teacher is guided")?;
    Ok((actor, record))
}

/// The dataset behind the teacher's goal examples (the run's recorded provenance).
fn examples_dataset(spec: &NoiseMatchingSpec) -> Result<Dataset> {
    let (_, dataset, _) = load_goal_examples(&spec.guidance.examples)?;
    Ok(dataset)
}

/// One line of the run's metrics log: BC's fields (the loss being the ε-MSE to the
/// teacher's targets) and the round's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Line {
    #[serde(flatten)]
    pub training: MetricsLine,
    /// The round and its student rollouts (before its updates).
    pub round: u64,
    pub round_strict_success: f64,
    pub round_target_first_motion: f64,
    pub round_visits: usize,
    pub round_guidance_rms: f64,
}

impl MetricsEntry for Line {
    fn step(&self) -> u64 {
        self.training.step
    }

    fn progress(&self) -> String {
        format!(
            "round {}  student strict {:.2}  {}",
            self.round,
            self.round_strict_success,
            self.training.progress()
        )
    }
}

impl Trainable for NoiseMatcher {
    type Line = Line;
    type Buffers = Vec<usize>;

    /// The shared loop runs one round at a time: up to the end of the current round.
    fn schedule(&self) -> Schedule {
        let u = self.spec.updates_per_round;
        let round_end = (self.run.step / u + 1) * u;
        Schedule {
            steps: round_end.min(self.train.steps),
            ..self.train.schedule()
        }
    }

    fn run_state(&self) -> &RunState {
        &self.run
    }

    fn loss(&mut self, s: u64, rows: &mut Vec<usize>) -> Tensor<1> {
        let u = self.spec.updates_per_round;
        let order = self
            .order
            .as_mut()
            .expect("collect before training a round");
        order.batch(s % u, self.train.batch_size, rows);
        let (x, t, cond, target) = self.visits.batch(rows, &self.learner.device);
        let eps = self.learner.model.forward(x, t, Some(cond));
        (eps - target).square().mean()
    }

    fn checkpoint(&mut self, loss: f32) -> Result<()> {
        self.learner.save(
            &mut self.run,
            &self.policy,
            &self.normalizers,
            &self.train,
            loss,
            &[],
            Some(&self.spec.base),
        )
    }

    fn update(&mut self, s: u64, loss: Tensor<1>) {
        self.learner.update(loss, self.train.lr_at(s));
        self.run.step = s + 1;
    }

    fn metrics_line(&self, s: u64, loss: f32, samples_per_s: f64) -> Line {
        let r = self.round.expect("collect before training a round");
        Line {
            training: MetricsLine {
                step: s + 1,
                loss,
                lr: self.train.lr_at(s),
                samples_per_s,
                ema_decay: self.learner.ema_decay(),
            },
            round: r.round,
            round_strict_success: r.strict_success,
            round_target_first_motion: r.target_first_motion,
            round_visits: r.visits,
            round_guidance_rms: r.guidance_rms,
        }
    }
}
