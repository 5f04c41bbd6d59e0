//! The pipeline's configuration: one TOML file, every stage a table, every field optional
//! (missing ones take the built-in quick configuration's value).

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use disco_sim::{EarlyStop, Task};
use serde::{Deserialize, Serialize};

use crate::modality::ModalityChoice;
use crate::noise_matching::VisitSelection;
use crate::policy::stage::policy_cameras;
use crate::policy::Preset;
use crate::progress_model::{ProgressModelConfig, ProgressTrainConfig};
use crate::recording::{parse_camera_request, resolve_cameras, CameraKind, PlayCamera};
use crate::rollout::RolloutSpec;
use crate::teacher::Selection;

/// Everything `disco pipeline` does, stage by stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Tasks that get a teacher, students and evaluations.
    pub tasks: Vec<String>,
    /// One teacher collection, one student and one evaluation cell per policy for each seed;
    /// tables report mean ± std over them.
    pub seeds: Vec<u64>,
    pub play: PlayStage,
    pub base: BaseStage,
    pub dynamics: DynamicsStage,
    /// The progress model that ranks the teacher's candidate chunks (`teacher.candidates`;
    /// absent: none is trained).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub progress: Option<ProgressStage>,
    pub teacher: TeacherStage,
    pub student: StudentStage,
    /// On-policy noise-matching students beside the BC ones (absent: none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_matching: Option<NoiseMatchingStage>,
    /// One goal-conditioned student per seed for every task (absent: none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal_student: Option<GoalStudentStage>,
    pub eval: EvalStage,
}

/// Scripted play data (`disco play`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlayStage {
    pub episodes: usize,
    pub seed: u64,
    /// Fraction of episodes held out (the goal examples come from them).
    pub heldout: f64,
    pub goal_examples: usize,
    /// Cameras rendered at every frame, as `disco play --camera` takes them (`static`,
    /// `gripper`, each optionally `:N` for N × N pixels; CALVIN's size otherwise); none: state
    /// play data. Left out of the stored file when empty, so configurations from before the
    /// visual pipeline read back equal.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<String>,
}

/// The unconditioned base policy (`disco train policy`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaseStage {
    pub preset: Preset,
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub n_obs_steps: usize,
    pub seed: u64,
    pub checkpoint_every: u64,
    /// What the base observes: `state`, or `image` (its `cameras` beside the proprio state).
    /// Students take the base's modality, from the base or from scratch.
    #[serde(skip_serializing_if = "is_default")]
    pub modality: ModalityChoice,
    /// The image base's cameras, by name, each at the size `play.cameras` renders it
    /// (default: static).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<String>,
}

/// DynaGuide's dynamics model (`disco train dynamics`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DynamicsStage {
    pub preset: Preset,
    pub steps: u64,
    pub batch_size: usize,
    pub seed: u64,
    pub checkpoint_every: u64,
    /// What the model reads: `state`, or `image` (the static camera's frozen DINOv2 patch
    /// tokens, as the reference; needs the static camera in `play.cameras` and `dinov2`).
    #[serde(skip_serializing_if = "is_default")]
    pub modality: ModalityChoice,
    /// DINOv2 ViT-S/14 weights (a local safetensors file, torch-hub `dinov2_vits14` or Hugging
    /// Face `facebook/dinov2-small` naming) for the image model; a relative path is taken
    /// from the directory `disco pipeline` runs in.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dinov2: Option<PathBuf>,
    /// What a run does when `dinov2` names no file: stop before any stage (the default), or
    /// `random`: seeded random ViT-S/14 weights, written once under the run directory and
    /// named by every checkpoint and by the report's title — a run of the pipeline, not of
    /// the method, which needs DINOv2's pretrained features.
    #[serde(skip_serializing_if = "is_default")]
    pub dinov2_missing: Dinov2Missing,
}

/// What a pipeline does without its DINOv2 weights file (`[dynamics] dinov2_missing`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dinov2Missing {
    /// Stop before the first stage, saying where to put the file.
    #[default]
    Stop,
    /// Seeded random weights (`dynamics.seed`), which the report names.
    Random,
}

/// The progress model (`disco train progress`) on the play data: one for every task and seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProgressStage {
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub seed: u64,
    pub checkpoint_every: u64,
    /// Actions of the chunk it reads (at most the teacher's executed 14).
    pub chunk: usize,
    /// Per-step discount of its target.
    pub discount: f32,
}

impl Default for ProgressStage {
    /// `disco train progress`'s defaults.
    fn default() -> Self {
        let (model, train) = (
            ProgressModelConfig::default(),
            ProgressTrainConfig::default(),
        );
        ProgressStage {
            steps: train.steps,
            batch_size: train.batch_size,
            lr: train.lr,
            seed: train.seed,
            checkpoint_every: train.checkpoint_every,
            chunk: model.chunk,
            discount: model.discount,
        }
    }
}

/// Whether `v` is its type's default: optional fields added after configurations were stored
/// are left out of the stored file at their default, so older files read back equal.
fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

/// The teacher (`disco collect`), one collection per task and seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TeacherStage {
    /// DynaGuide steers the teacher (true, DiSCo) or the base rolls out alone (false: the
    /// self-imitation control, which separates what guidance adds from what selection does).
    pub guided: bool,
    pub episodes: u64,
    /// `none` (DiSCo's full-episode teacher) or `first-motion` (the prefix-only one).
    pub early_stop: String,
    pub select: Selection,
    pub top_k: Option<usize>,
    pub after_success: usize,
    /// DynaGuide settings; unset ones take the per-task preset (scale, α) and the
    /// reference's M = 4.
    pub scale: Option<f32>,
    /// Instead of `scale`: the RMS of the guidance term each task's scale is calibrated to
    /// (`disco eval --target-rms`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_rms: Option<f32>,
    pub alpha: Option<f32>,
    pub repeats: Option<usize>,
    /// The other articulated behaviours' goal examples as negative targets (`disco eval
    /// --other-negatives`).
    pub other_negatives: bool,
    /// Rounds of consolidation: round 1's teacher steers the base; round r's steers round
    /// r − 1's student (with the same settings, its scale calibrated on it), and round r's
    /// student is trained from the base on round r's teacher alone. On switch_on (paper
    /// base, seed 0) round 2's teacher completed 0.60 against round 1's 0.32, and its
    /// student 0.72 against 0.55 (results/disco.md §5).
    #[serde(skip_serializing_if = "is_one")]
    pub rounds: u32,
    /// Completion-aware teacher: chunks drawn per decision, the one `[progress]`'s model
    /// ranks best executed (1: each call's one chunk, no progress model needed).
    #[serde(skip_serializing_if = "is_one_usize")]
    pub candidates: usize,
}

fn is_one(v: &u32) -> bool {
    *v == 1
}

fn is_one_usize(v: &usize) -> bool {
    *v == 1
}

/// The student (`disco distill`), one per task and seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StudentStage {
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    /// Fine-tune the base policy (true) or train from random weights (false).
    pub from_base: bool,
    pub checkpoint_every: u64,
}

/// The research's Phase 1.1 (`disco match-noise`), one student per task and seed, from the
/// base, labelled by the teacher's DynaGuide settings (with M = 1: one ε' per visited state).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoiseMatchingStage {
    pub rounds: u64,
    pub episodes_per_round: u64,
    pub updates_per_round: u64,
    pub batch_size: usize,
    pub lr: f64,
    /// `all` rollouts' visited states, or only the `successful` ones' (completion-aware).
    pub visits: VisitSelection,
}

impl Default for NoiseMatchingStage {
    /// As many updates of the same size as the BC student's 1,500, over 6 rounds of 50
    /// student rollouts.
    fn default() -> Self {
        NoiseMatchingStage {
            rounds: 6,
            episodes_per_round: 50,
            updates_per_round: 250,
            batch_size: 64,
            lr: 1e-4,
            visits: VisitSelection::All,
        }
    }
}

/// One student per seed that does whichever task it is shown (issue 30): from the base, on the
/// union of that seed's round-1 teachers of every task, conditioned on each episode's
/// goal-example embedding (`disco distill --task-condition goal-demo`: the goal examples
/// DynaGuide steers towards), with the student stage's batch size, rate and checkpoints;
/// evaluated unguided on every task, beside its controls.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalStudentStage {
    /// Updates per task: the student trains `steps_per_task × tasks` (absent: the student
    /// stage's steps, each task the budget of its single-task student).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps_per_task: Option<u64>,
    /// Also the unconditioned merge of the same data and schedule.
    pub merge: bool,
    /// Also evaluate it shown no goal and shown another task's (`disco eval --shown`).
    pub controls: bool,
    /// Tasks held out one at a time: a student trained without the task's teacher data that
    /// knows its goal embedding, `steps_per_task` × the other tasks, evaluated on every task.
    pub heldout: Vec<String>,
}

impl Default for GoalStudentStage {
    fn default() -> Self {
        GoalStudentStage {
            steps_per_task: None,
            merge: true,
            controls: true,
            heldout: Vec::new(),
        }
    }
}

/// Evaluation of base, base + DynaGuide and students (`disco eval`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalStage {
    pub episodes: u64,
    pub horizon: usize,
    pub parallel_envs: usize,
    /// Early-stop rules evaluated (`first-motion`, `none`).
    pub early_stop: Vec<String>,
    /// Offset added to each pipeline seed for the evaluation resets, so students are never
    /// judged on their teacher's own resets.
    pub seed_offset: u64,
}

impl EvalStage {
    /// The rollouts every evaluation cell (and, with the teacher's episodes, every teacher)
    /// of the pipeline runs.
    pub fn rollouts(&self) -> RolloutSpec {
        RolloutSpec {
            episodes: self.episodes,
            horizon: self.horizon,
            parallel_envs: self.parallel_envs,
            executed_steps: None,
        }
    }
}

impl Default for PipelineConfig {
    /// The built-in quick configuration: one task, `cpu` preset, one seed, sized for a
    /// 2-core CPU.
    fn default() -> Self {
        PipelineConfig {
            tasks: vec!["door_left".into()],
            seeds: vec![0],
            play: PlayStage::default(),
            base: BaseStage::default(),
            dynamics: DynamicsStage::default(),
            progress: None,
            teacher: TeacherStage::default(),
            student: StudentStage::default(),
            noise_matching: None,
            goal_student: None,
            eval: EvalStage::default(),
        }
    }
}

impl Default for PlayStage {
    fn default() -> Self {
        PlayStage {
            // 80 held-out episodes: enough segments of every behaviour for 20 goal examples
            // (200 episodes left door_left without).
            episodes: 400,
            seed: 0,
            heldout: 0.2,
            goal_examples: 20,
            cameras: Vec::new(),
        }
    }
}

impl Default for BaseStage {
    fn default() -> Self {
        BaseStage {
            preset: Preset::Cpu,
            steps: 2000,
            batch_size: 64,
            lr: 1e-3,
            n_obs_steps: 8,
            seed: 0,
            checkpoint_every: 500,
            modality: ModalityChoice::State,
            cameras: Vec::new(),
        }
    }
}

impl Default for DynamicsStage {
    fn default() -> Self {
        DynamicsStage {
            preset: Preset::Cpu,
            // 2,000 updates left the score blind to the door and drawer_close chunks at a
            // fixed state (`disco guidance-choice`: 0.16 / 0.11 against 0.25 chance); 6,000
            // pick them 0.93 / 0.86 with negatives (10,000: 0.82 / 0.99; results/dynamics.md).
            // 6,000 keep the quick pipeline within 20 minutes; configs/paper.toml trains 10,000.
            steps: 6000,
            batch_size: 64,
            seed: 0,
            checkpoint_every: 1000,
            modality: ModalityChoice::State,
            dinov2: None,
            dinov2_missing: Dinov2Missing::Stop,
        }
    }
}

impl Default for TeacherStage {
    fn default() -> Self {
        TeacherStage {
            guided: true,
            episodes: 200,
            early_stop: EarlyStop::None.name().into(),
            select: Selection::Strict,
            top_k: None,
            after_success: 8,
            alpha: None,
            // One guidance strength for every task, not one scale: at scale 300 the term's
            // RMS ranged 0.06–0.30 of ε's over the tasks, and first-motion steering peaked
            // where it was 0.1–0.2 on most (the paper base, seed 9: RMS 0.12 beat the best of
            // scales 100/300/1000 on five tasks and came within 0.08 of it on the other three,
            // results/dynaguide.md). Not the
            // reference's presets (scale 1.5, positives only): with our state-space latent the
            // preset's guidance term is ~0.1 % of ε.
            target_rms: Some(0.12),
            // Deliberately not the reference's M = 4: repeating the same-timestep DDIM update
            // leaves our base policy idle even with no guidance at all (scale 0, M 4: 50 of 50
            // door_left rollouts move nothing, against 29 of 50 at M 1; results/disco.md).
            repeats: Some(1),
            scale: None,
            other_negatives: true,
            rounds: 1,
            candidates: 1,
        }
    }
}

impl Default for StudentStage {
    fn default() -> Self {
        StudentStage {
            // 500 updates gave 0.24 strict on door_left, 1500 gave 0.52 (9 teacher
            // trajectories; results/disco.md).
            steps: 1500,
            batch_size: 64,
            lr: 1e-4,
            from_base: true,
            checkpoint_every: 500,
        }
    }
}

impl Default for EvalStage {
    fn default() -> Self {
        EvalStage {
            episodes: 50,
            horizon: 400,
            parallel_envs: 50,
            early_stop: vec![
                EarlyStop::FirstMotion.name().into(),
                EarlyStop::None.name().into(),
            ],
            seed_offset: 1000,
        }
    }
}

/// A configuration with its names resolved.
#[derive(Clone, Debug)]
pub struct Resolved {
    pub tasks: Vec<Task>,
    /// The cameras of `play.cameras`, with their sizes.
    pub play_cameras: Vec<PlayCamera>,
    pub teacher_early_stop: EarlyStop,
    pub eval_early_stop: Vec<EarlyStop>,
    /// `goal_student.heldout`'s tasks.
    pub goal_heldout: Vec<Task>,
}

impl PipelineConfig {
    /// Reads a TOML configuration; unknown keys and bad values fail naming the file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Self::from_toml(&text).with_context(|| format!("{}: bad configuration", path.display()))
    }

    /// A configuration from TOML text, checked as [`load`](Self::load) checks a file.
    pub fn from_toml(text: &str) -> Result<Self> {
        let config = Self::parse(text)?;
        config.resolve()?;
        Ok(config)
    }

    /// A configuration from TOML. A `teacher.scale` given without `teacher.target_rms`
    /// replaces the default strength instead of clashing with it, so files that fix a scale
    /// (run directories made before `target_rms` became the default among them) keep meaning
    /// what they said.
    fn parse(text: &str) -> Result<Self> {
        let mut config: PipelineConfig = toml::from_str(text).map_err(|e| toml_error(text, e))?;
        let table: toml::Table = toml::from_str(text).map_err(|e| toml_error(text, e))?;
        let teacher = table.get("teacher").and_then(toml::Value::as_table);
        if teacher.is_some_and(|t| t.contains_key("scale") && !t.contains_key("target_rms")) {
            config.teacher.target_rms = None;
        }
        Ok(config)
    }

    /// The configuration as TOML (what the pipeline writes beside its results).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a configuration serializes")
    }

    /// Whether this configuration is `earlier` with tasks, seeds, rounds of consolidation,
    /// the noise-matching students or the goal-conditioned students added: every other
    /// stage's settings equal, every earlier task, seed and round still there. (Round r reads
    /// only round r − 1's student, so the finished rounds stay valid.)
    pub fn extends(&self, earlier: &PipelineConfig) -> bool {
        let added_noise_matching = earlier.noise_matching.is_none();
        let added_goal_student = earlier.goal_student.is_none();
        let same_stages = PipelineConfig {
            tasks: earlier.tasks.clone(),
            seeds: earlier.seeds.clone(),
            teacher: TeacherStage {
                rounds: earlier.teacher.rounds,
                ..self.teacher.clone()
            },
            noise_matching: if added_noise_matching {
                None
            } else {
                self.noise_matching.clone()
            },
            goal_student: if added_goal_student {
                None
            } else {
                self.goal_student.clone()
            },
            ..self.clone()
        } == *earlier;
        same_stages
            && self.teacher.rounds >= earlier.teacher.rounds
            && earlier.tasks.iter().all(|t| self.tasks.contains(t))
            && earlier.seeds.iter().all(|s| self.seeds.contains(s))
    }

    /// Parses the names and checks the sizes, so a bad value fails before any work.
    pub fn resolve(&self) -> Result<Resolved> {
        if self.tasks.is_empty() || self.seeds.is_empty() {
            bail!("`tasks` and `seeds` must not be empty");
        }
        let tasks = self
            .tasks
            .iter()
            .map(|t| t.parse::<Task>().map_err(anyhow::Error::msg))
            .collect::<Result<Vec<_>>>()?;
        let rule = |s: &str| s.parse::<EarlyStop>().map_err(anyhow::Error::msg);
        let teacher_early_stop = rule(&self.teacher.early_stop)?;
        let eval_early_stop = self
            .eval
            .early_stop
            .iter()
            .map(|s| rule(s))
            .collect::<Result<Vec<_>>>()?;
        self.check_values()?;
        if self.teacher.scale.is_some() && self.teacher.target_rms.is_some() {
            bail!("`[teacher] scale` and `[teacher] target_rms` exclude each other: give one");
        }
        if eval_early_stop.is_empty() {
            bail!("`eval.early_stop` must name at least one rule");
        }
        let play_cameras = self.check_modalities()?;
        let goal_heldout = match &self.goal_student {
            Some(g) => check_goal_student(g, &tasks)?,
            None => Vec::new(),
        };
        Ok(Resolved {
            tasks,
            play_cameras,
            teacher_early_stop,
            eval_early_stop,
            goal_heldout,
        })
    }
}

/// `[goal_student]` against the configured `tasks`: two at least (one student for one task is
/// the single-task student), held-out tasks among them with another left to train on;
/// returns the held-out tasks.
fn check_goal_student(stage: &GoalStudentStage, tasks: &[Task]) -> Result<Vec<Task>> {
    if tasks.len() < 2 {
        bail!(
            "`[goal_student]` needs at least two `tasks`: one student for one task is `[student]`"
        );
    }
    if stage.steps_per_task == Some(0) {
        bail!("`[goal_student] steps_per_task` must be at least 1");
    }
    let heldout = stage
        .heldout
        .iter()
        .map(|name| match name.parse::<Task>() {
            Ok(task) if tasks.contains(&task) => Ok(task),
            Ok(_) => bail!("`[goal_student] heldout`: {name} is not one of `tasks`"),
            Err(e) => Err(anyhow!("`[goal_student] heldout`: {e}")),
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(heldout)
}

/// A TOML error in one line: the line it is on, quoted (so the key is named), and what is
/// wrong, instead of the multi-line excerpt `toml` draws.
fn toml_error(text: &str, e: toml::de::Error) -> anyhow::Error {
    let message = e.message().trim_end();
    let Some(span) = e.span() else {
        return anyhow!("{message}");
    };
    let start = span.start.min(text.len());
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[start..].find('\n').map_or(text.len(), |i| start + i);
    let number = text[..start].matches('\n').count() + 1;
    anyhow!(
        "line {number} (`{}`): {message}",
        text[line_start..line_end].trim()
    )
}

impl PipelineConfig {
    /// Checks every count, rate and fraction of every stage, naming `[section] key`, so a
    /// value that its stage would refuse fails before the stages ahead of it run for hours.
    fn check_values(&self) -> Result<()> {
        let (play, base, dynamics, teacher, student, eval) = (
            &self.play,
            &self.base,
            &self.dynamics,
            &self.teacher,
            &self.student,
            &self.eval,
        );
        let mut counts = vec![
            ("play", "episodes", play.episodes as u64),
            ("play", "goal_examples", play.goal_examples as u64),
            ("base", "steps", base.steps),
            ("base", "batch_size", base.batch_size as u64),
            ("base", "n_obs_steps", base.n_obs_steps as u64),
            ("base", "checkpoint_every", base.checkpoint_every),
            ("dynamics", "steps", dynamics.steps),
            ("dynamics", "batch_size", dynamics.batch_size as u64),
            ("dynamics", "checkpoint_every", dynamics.checkpoint_every),
            ("teacher", "episodes", teacher.episodes),
            ("teacher", "rounds", u64::from(teacher.rounds)),
            ("teacher", "candidates", teacher.candidates as u64),
            ("student", "steps", student.steps),
            ("student", "batch_size", student.batch_size as u64),
            ("student", "checkpoint_every", student.checkpoint_every),
            ("eval", "episodes", eval.episodes),
            ("eval", "horizon", eval.horizon as u64),
            ("eval", "parallel_envs", eval.parallel_envs as u64),
        ];
        let optional = [("top_k", teacher.top_k), ("repeats", teacher.repeats)];
        counts.extend(
            optional
                .into_iter()
                .filter_map(|(key, v)| v.map(|v| ("teacher", key, v as u64))),
        );
        let mut rates = vec![("base", "lr", base.lr), ("student", "lr", student.lr)];
        if let Some(n) = &self.noise_matching {
            counts.extend([
                ("noise_matching", "rounds", n.rounds),
                ("noise_matching", "episodes_per_round", n.episodes_per_round),
                ("noise_matching", "updates_per_round", n.updates_per_round),
                ("noise_matching", "batch_size", n.batch_size as u64),
            ]);
            rates.push(("noise_matching", "lr", n.lr));
        }
        match &self.progress {
            Some(p) => {
                counts.extend([
                    ("progress", "steps", p.steps),
                    ("progress", "batch_size", p.batch_size as u64),
                    ("progress", "checkpoint_every", p.checkpoint_every),
                    ("progress", "chunk", p.chunk as u64),
                ]);
                rates.push(("progress", "lr", p.lr));
                if !(p.discount > 0.0 && p.discount <= 1.0) {
                    bail!("`[progress] discount` = {} must be in (0, 1]", p.discount);
                }
            }
            None if teacher.candidates > 1 => bail!(
                "`[teacher] candidates` = {} ranks chunks with the progress model: add a `[progress]` table",
                teacher.candidates
            ),
            None => {}
        }
        if let Some((section, key, _)) = counts.iter().find(|(_, _, v)| *v == 0) {
            bail!("`[{section}] {key}` must be at least 1");
        }
        let guidance = [("target_rms", teacher.target_rms), ("alpha", teacher.alpha)];
        rates.extend(
            guidance
                .into_iter()
                .filter_map(|(key, v)| v.map(|v| ("teacher", key, f64::from(v)))),
        );
        if let Some((section, key, v)) = rates.iter().find(|(_, _, v)| !(v.is_finite() && *v > 0.0))
        {
            bail!("`[{section}] {key}` = {v} must be finite and positive");
        }
        if let Some(scale) = teacher.scale.filter(|s| !(s.is_finite() && *s >= 0.0)) {
            bail!("`[teacher] scale` = {scale} must be finite and not negative");
        }
        if !(play.heldout > 0.0 && play.heldout < 1.0) {
            bail!(
                "`[play] heldout` = {} must be in (0, 1): the goal examples come from the held-out episodes",
                play.heldout
            );
        }
        // The base's horizons against its network; the observation width plays no part.
        base.preset
            .policy_with_history(1, 1, base.n_obs_steps)
            .validate()
            .map_err(|e| anyhow!("`[base] n_obs_steps` = {}: {e}", base.n_obs_steps))?;
        Ok(())
    }

    /// The play cameras, after checking that they render what the base and the dynamics
    /// model observe, so a visual configuration fails here and not after play data and
    /// training.
    fn check_modalities(&self) -> Result<Vec<PlayCamera>> {
        let requests = self
            .play
            .cameras
            .iter()
            .map(|c| parse_camera_request(c).map_err(|e| anyhow!("`play.cameras`: {e}")))
            .collect::<Result<Vec<_>>>()?;
        let cameras = resolve_cameras(&requests, None).context("`play.cameras`")?;
        let rendered = |name: &str| cameras.iter().any(|c| c.kind.name() == name);
        let names: Vec<&str> = cameras.iter().map(|c| c.kind.name()).collect();
        let missing = |what: &str, name: &str| {
            anyhow!(
                "`{what}` needs the {name} camera, which `play.cameras` does not render \
                 (it renders: {})",
                if names.is_empty() {
                    "none".to_string()
                } else {
                    names.join(", ")
                }
            )
        };
        match self.base.modality {
            ModalityChoice::State if !self.base.cameras.is_empty() => {
                bail!("`base.cameras` needs `base.modality = \"image\"`")
            }
            ModalityChoice::State => {}
            ModalityChoice::Image => {
                let wanted = policy_cameras(&self.base.cameras);
                if let Some(name) = wanted.iter().find(|c| !rendered(c)) {
                    return Err(missing("base.modality = \"image\"", name));
                }
                if self.noise_matching.is_some() {
                    bail!(
                        "`[noise_matching]` students are state policies: drop it, or use \
                         `base.modality = \"state\"`"
                    );
                }
            }
        }
        match (self.dynamics.modality, &self.dynamics.dinov2) {
            (ModalityChoice::State, Some(_)) => {
                bail!("`dynamics.dinov2` is for `dynamics.modality = \"image\"` (a state model reads no images)")
            }
            (ModalityChoice::State, None) | (ModalityChoice::Image, None)
                if self.dynamics.dinov2_missing != Dinov2Missing::Stop =>
            {
                bail!("`dynamics.dinov2_missing` is for the file `dynamics.dinov2` names")
            }
            (ModalityChoice::State, None) => {}
            (ModalityChoice::Image, None) => bail!(
                "`dynamics.modality = \"image\"` needs `dynamics.dinov2`: the path of DINOv2 ViT-S/14 weights (safetensors)"
            ),
            (ModalityChoice::Image, Some(_)) => {
                let name = CameraKind::Static.name();
                if !rendered(name) {
                    return Err(missing("dynamics.modality = \"image\"", name));
                }
            }
        }
        Ok(cameras)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn configs_dir() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs")
    }

    #[test]
    fn the_quick_file_is_the_built_in_default_and_every_shipped_config_loads() {
        let quick = PipelineConfig::load(&configs_dir().join("quick.toml")).unwrap();
        assert_eq!(quick, PipelineConfig::default());
        for entry in std::fs::read_dir(configs_dir()).unwrap() {
            let path = entry.unwrap().path();
            PipelineConfig::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
        }
        // Written out and read back, a configuration is unchanged.
        let again = PipelineConfig::parse(&quick.to_toml()).unwrap();
        assert_eq!(again, quick);
    }

    #[test]
    fn the_visual_file_runs_the_image_modality_and_state_files_store_none_of_it() {
        let visual = PipelineConfig::load(&configs_dir().join("visual.toml")).unwrap();
        let resolved = visual.resolve().unwrap();
        let cameras: Vec<(&str, usize)> = resolved
            .play_cameras
            .iter()
            .map(|c| (c.kind.name(), c.size))
            .collect();
        assert_eq!(cameras, [("static", 84), ("gripper", 84)]);
        assert_eq!(visual.base.modality, ModalityChoice::Image);
        assert_eq!(visual.base.cameras, ["static", "gripper"]);
        assert_eq!(visual.dynamics.modality, ModalityChoice::Image);
        assert_eq!(
            visual.dynamics.dinov2.as_deref(),
            Some(Path::new("weights/dinov2_vits14.safetensors"))
        );
        assert_eq!(visual.dynamics.dinov2_missing, Dinov2Missing::Random);
        assert_eq!(PipelineConfig::parse(&visual.to_toml()).unwrap(), visual);
        // A state configuration (the quick one, or a file stored before the visual fields)
        // writes none of them, so it reads back as it was stored.
        let text = PipelineConfig::default().to_toml();
        for field in ["cameras", "modality", "dinov2", "dinov2_missing"] {
            assert!(!text.contains(field), "{field} in\n{text}");
        }
    }

    #[test]
    fn visual_settings_that_cannot_run_fail_naming_the_key() {
        for (text, needle) in [
            ("[play]\ncameras = [\"side\"]\n", "unknown camera 'side'"),
            ("[play]\ncameras = [\"static\", \"static:8\"]\n", "play.cameras"),
            ("[base]\ncameras = [\"static\"]\n", "`base.cameras` needs"),
            (
                "[play]\ncameras = [\"static\"]\n[base]\nmodality = \"image\"\ncameras = [\"gripper\"]\n",
                "needs the gripper camera",
            ),
            ("[base]\nmodality = \"image\"\n", "needs the static camera"),
            ("[base]\nmodality = \"pixels\"\n", "pixels"),
            (
                "[play]\ncameras = [\"static\"]\n[base]\nmodality = \"image\"\n[noise_matching]\n",
                "state policies",
            ),
            ("[dynamics]\nmodality = \"image\"\n", "needs `dynamics.dinov2`"),
            ("[dynamics]\ndinov2_missing = \"random\"\n", "`dynamics.dinov2_missing` is for"),
            (
                "[dynamics]\nmodality = \"image\"\ndinov2_missing = \"random\"\n",
                "`dynamics.dinov2_missing` is for",
            ),
            ("[dynamics]\ndinov2_missing = \"zeros\"\n", "zeros"),
            ("[dynamics]\ndinov2 = \"w.safetensors\"\n", "`dynamics.dinov2` is for"),
            (
                "[dynamics]\nmodality = \"image\"\ndinov2 = \"w.safetensors\"\n",
                "needs the static camera",
            ),
        ] {
            let err = PipelineConfig::parse(text)
                .and_then(|c| c.resolve().map(|_| ()))
                .unwrap_err();
            let err = format!("{err:#}");
            assert!(err.contains(needle), "{text:?}: {err}");
        }
    }

    #[test]
    fn ranked_teachers_need_the_progress_stage() {
        let err = PipelineConfig::parse("[teacher]\ncandidates = 4\n")
            .and_then(|c| c.resolve().map(|_| ()))
            .unwrap_err();
        assert!(
            format!("{err:#}").contains("add a `[progress]` table"),
            "{err:#}"
        );
        let ranked = PipelineConfig::parse("[progress]\n[teacher]\ncandidates = 4\n").unwrap();
        ranked.resolve().unwrap();
        assert_eq!(ranked.progress, Some(ProgressStage::default()));
        let err = PipelineConfig::parse("[progress]\ndiscount = 1.5\n")
            .and_then(|c| c.resolve().map(|_| ()))
            .unwrap_err();
        assert!(
            format!("{err:#}").contains("`[progress] discount` = 1.5"),
            "{err:#}"
        );
        // Stored without the keys at their defaults, a file without them reads back equal.
        let text = PipelineConfig::default().to_toml();
        assert!(
            !text.contains("candidates") && !text.contains("[progress]"),
            "{text}"
        );
    }

    #[test]
    fn a_given_scale_replaces_the_default_guidance_strength() {
        let default = PipelineConfig::default().teacher;
        assert_eq!((default.scale, default.target_rms), (None, Some(0.12)));
        let fixed = PipelineConfig::parse("[teacher]\nscale = 300.0\n").unwrap();
        assert_eq!(
            (fixed.teacher.scale, fixed.teacher.target_rms),
            (Some(300.0), None)
        );
        fixed.resolve().unwrap();
        let both = PipelineConfig::parse("[teacher]\nscale = 300.0\ntarget_rms = 0.2\n").unwrap();
        let err = both.resolve().unwrap_err().to_string();
        assert!(err.contains("exclude each other"), "{err}");
    }

    #[test]
    fn only_added_tasks_seeds_or_rounds_extend_a_configuration() {
        let base = PipelineConfig::default();
        let mut more = base.clone();
        more.seeds.push(7);
        more.tasks.push("button_on".into());
        assert!(more.extends(&base));
        assert!(
            !base.extends(&more),
            "dropping a seed or task does not extend"
        );
        let mut other = more.clone();
        other.base.steps += 1;
        assert!(!other.extends(&base), "another base is another pipeline");
        let mut matched = more.clone();
        matched.noise_matching = Some(NoiseMatchingStage::default());
        assert!(
            matched.extends(&base),
            "noise-matching students may be added"
        );
        let mut changed = matched.clone();
        changed.noise_matching.as_mut().unwrap().rounds += 1;
        assert!(!changed.extends(&matched), "but not changed once there");
        assert!(!more.extends(&matched), "nor dropped");
        let mut goals = more.clone();
        goals.goal_student = Some(GoalStudentStage::default());
        assert!(goals.extends(&more), "goal students may be added");
        let mut merged_only = goals.clone();
        merged_only.goal_student.as_mut().unwrap().controls = false;
        assert!(!merged_only.extends(&goals), "but not changed once there");
        let mut longer = more.clone();
        longer.teacher.rounds += 1;
        assert!(longer.extends(&more), "a round may be added");
        assert!(!more.extends(&longer), "but not dropped");
        longer.teacher.episodes += 1;
        assert!(!longer.extends(&more), "nor the teacher changed with it");
    }

    #[test]
    fn partial_files_take_the_defaults_and_bad_ones_name_the_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let c =
            PipelineConfig::load(&write("a.toml", "seeds = [1, 2]\n[base]\nsteps = 7\n")).unwrap();
        assert_eq!((c.seeds.clone(), c.base.steps), (vec![1, 2], 7));
        assert_eq!(c.base.batch_size, BaseStage::default().batch_size);
        assert_eq!(c.tasks, PipelineConfig::default().tasks);

        for (text, needle) in [
            ("[base]\nstep = 7\n", "unknown field `step`"),
            ("tasks = [\"drawer_opn\"]\n", "drawer_opn"),
            ("[teacher]\nearly_stop = \"sometimes\"\n", "sometimes"),
            ("[teacher]\nselect = \"best\"\n", "best"),
            ("[student]\nsteps = 0\n", "`[student] steps`"),
            (
                "[noise_matching]\nrounds = 0\n",
                "`[noise_matching] rounds`",
            ),
            ("[teacher]\nrounds = 0\n", "`[teacher] rounds`"),
            ("[eval]\nparallel_envs = 0\n", "`[eval] parallel_envs`"),
            ("[base]\nbatch_size = 0\n", "`[base] batch_size`"),
            ("[student]\nlr = 0.0\n", "`[student] lr` = 0"),
            ("[base]\nlr = -1.0\n", "`[base] lr` = -1"),
            (
                "[noise_matching]\nlr = nan\n",
                "`[noise_matching] lr` = NaN",
            ),
            ("[teacher]\nalpha = 0.0\n", "`[teacher] alpha`"),
            ("[teacher]\ntop_k = 0\n", "`[teacher] top_k`"),
            ("[play]\nheldout = 1.0\n", "`[play] heldout`"),
            ("[base]\nn_obs_steps = 20\n", "`[base] n_obs_steps` = 20"),
            ("seeds = []\n", "seeds"),
            ("[goal_student]\n", "at least two `tasks`"),
            (
                "tasks = [\"door_left\", \"switch_on\"]\n[goal_student]\nsteps_per_task = 0\n",
                "`[goal_student] steps_per_task`",
            ),
            (
                "tasks = [\"door_left\", \"switch_on\"]\n[goal_student]\nheldout = [\"button_on\"]\n",
                "button_on is not one of `tasks`",
            ),
            (
                "tasks = [\"door_left\", \"switch_on\"]\n[goal_student]\nheldout = [\"switchon\"]\n",
                "switchon",
            ),
        ] {
            let p = write("bad.toml", text);
            let err = format!("{:#}", PipelineConfig::load(&p).unwrap_err());
            assert!(
                err.contains("bad.toml") && err.contains(needle),
                "{text:?}: {err}"
            );
        }
    }
}
