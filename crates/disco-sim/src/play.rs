//! Undirected play data: random feasible skills from random resets, recorded every control
//! step, each frame labelled with its behaviour segment.
//!
//! Like CALVIN's teleoperated play, the data is not a set of perfect demonstrations. The
//! default mix ([`PlayConfig::default`]) is 75 % completed skills, 12 % pushes or pulls that
//! stop part way, 13 % approaches abandoned before contact, with a free motion before a skill
//! half of the time. Completed skills dominate so every behaviour is well covered; partial and
//! abandoned attempts teach the base policy (and the dynamics model) that approaching an object
//! does not imply finishing the behaviour, which is what makes the base policy undirected
//! rather than a collection of task experts. Behaviours are drawn by *category* (button,
//! switch, drawer, door, lift, push) and then uniformly among the feasible tasks in it, so no
//! category dominates because it has more task variants.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::env::{PlayTable, SimError};
use crate::layout::ACTION_DIM;
use crate::reset::{rng_for, sample_reset};
use crate::skills::{free_motion, plan, Extent, Script};
use crate::state::{Proprio, SceneObs, Snapshot};
use crate::task::Task;

/// Settings of a play episode generator.
#[derive(Clone, Debug)]
pub struct PlayConfig {
    /// Skill attempts per episode.
    pub skills_per_episode: usize,
    pub partial_fraction: f64,
    pub abandon_fraction: f64,
    /// Probability of a free motion before each skill attempt.
    pub free_motion_prob: f64,
}

impl Default for PlayConfig {
    fn default() -> Self {
        PlayConfig {
            skills_per_episode: 7,
            partial_fraction: 0.12,
            abandon_fraction: 0.13,
            free_motion_prob: 0.5,
        }
    }
}

impl PlayConfig {
    /// Checks the mix: each probability in [0, 1] and partial + abandoned attempts at most all
    /// of them.
    pub fn validate(&self) -> Result<(), String> {
        for (name, p) in [
            ("free-motion probability", self.free_motion_prob),
            ("partial fraction", self.partial_fraction),
            ("abandon fraction", self.abandon_fraction),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{name} {p} is not in [0, 1]"));
            }
        }
        if self.partial_fraction + self.abandon_fraction > 1.0 {
            return Err(format!(
                "partial ({}) and abandoned ({}) attempts add up to more than all of them",
                self.partial_fraction, self.abandon_fraction
            ));
        }
        Ok(())
    }
}

/// Label of a segment where no behaviour reached its threshold (DynaGuide's "other").
pub const OTHER: &str = "other";

/// A behaviour segment: frames `[start, end)` of an episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub start: usize,
    pub end: usize,
    /// The task name when the attempted task's CALVIN predicate holds between the segment's
    /// first and last frame, otherwise [`OTHER`].
    pub label: String,
}

/// One recorded episode. `proprio[t]` and `scene[t]` are observed before `action[t]` is applied.
#[derive(Clone, Debug, Default)]
pub struct PlayEpisode {
    pub proprio: Vec<Proprio>,
    pub scene: Vec<SceneObs>,
    pub action: Vec<[f32; ACTION_DIM]>,
    pub segments: Vec<Segment>,
}

impl PlayEpisode {
    pub fn len(&self) -> usize {
        self.action.len()
    }
    pub fn is_empty(&self) -> bool {
        self.action.is_empty()
    }
}

/// Categories of behaviour, drawn uniformly before a task within the category.
const CATEGORIES: [&[Task]; 6] = [
    &[Task::ButtonOn, Task::ButtonOff],
    &[Task::SwitchOn, Task::SwitchOff],
    &[Task::DrawerOpen, Task::DrawerClose],
    &[Task::DoorLeft, Task::DoorRight],
    &[
        Task::Lift(crate::Block::Red),
        Task::Lift(crate::Block::Blue),
        Task::Lift(crate::Block::Pink),
    ],
    &[
        Task::Push(crate::Block::Red, crate::task::Side::Left),
        Task::Push(crate::Block::Red, crate::task::Side::Right),
        Task::Push(crate::Block::Blue, crate::task::Side::Left),
        Task::Push(crate::Block::Blue, crate::task::Side::Right),
        Task::Push(crate::Block::Pink, crate::task::Side::Left),
        Task::Push(crate::Block::Pink, crate::task::Side::Right),
    ],
];

/// Records frames and cuts them into behaviour segments.
struct Recorder {
    ep: PlayEpisode,
    seg_start: usize,
    seg_snapshot: Snapshot,
}

impl Recorder {
    /// Ends the current segment here, labelled `task` if its predicate holds between the
    /// segment's first frame and now, otherwise [`OTHER`].
    fn cut(&mut self, env: &PlayTable, task: Option<Task>) {
        let now = env.snapshot();
        if self.ep.len() > self.seg_start {
            let label = match task {
                Some(t) if t.success(&self.seg_snapshot, &now) => t.name(),
                _ => OTHER,
            };
            self.ep.segments.push(Segment {
                start: self.seg_start,
                end: self.ep.len(),
                label: label.to_string(),
            });
        }
        self.seg_start = self.ep.len();
        self.seg_snapshot = now;
    }

    /// Runs `script` to its end, recording every step; cuts the segment when the script's
    /// behaviour is done (the moved object has stopped), so its retreat starts the next one.
    fn run(
        &mut self,
        env: &mut PlayTable,
        script: &mut Script,
        task: Option<Task>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), SimError> {
        let mut cut = false;
        loop {
            if !cut && task.is_some() && script.behaviour_done() {
                self.cut(env, task);
                cut = true;
            }
            let proprio = env.proprio();
            let Some(a) = script.act(env.target(), &proprio, rng) else {
                return Ok(());
            };
            self.ep.proprio.push(proprio);
            self.ep.scene.push(env.scene_obs());
            self.ep.action.push(a);
            env.step(&a)?;
        }
    }
}

/// Generates play episode `index` of the stream `seed`. Episodes are independent of each
/// other (each has its own RNG stream), so they can be generated in parallel and in any order.
///
/// Segments follow DynaGuide's rule that a segment ends when the moving object stops: each
/// skill's segment runs from the end of the previous behaviour (its retreat, any free motion,
/// the approach) to the end of the manipulation. An abandoned approach moves nothing, so it
/// merges into the next segment.
pub fn play_episode(cfg: &PlayConfig, seed: u64, index: u64) -> Result<PlayEpisode, SimError> {
    let mut rng = rng_for(seed, index);
    let reset = sample_reset(None, &mut rng);
    let mut env = PlayTable::new(&reset);
    let mut rec = Recorder {
        ep: PlayEpisode::default(),
        seg_start: 0,
        seg_snapshot: env.snapshot(),
    };
    let mut last_task = None;
    for _ in 0..cfg.skills_per_episode {
        if rng.random_bool(cfg.free_motion_prob) {
            rec.run(&mut env, &mut free_motion(&mut rng), None, &mut rng)?;
        }
        let snap = env.snapshot();
        let category = CATEGORIES[rng.random_range(0..CATEGORIES.len())];
        let feasible: Vec<Task> = category
            .iter()
            .copied()
            .filter(|t| t.feasible(&snap.scene))
            .collect();
        let r: f64 = rng.random();
        let extent = if r < cfg.abandon_fraction {
            Extent::Abandon
        } else if r < cfg.abandon_fraction + cfg.partial_fraction {
            Extent::Partial(rng.random_range(0.2..0.6))
        } else {
            Extent::Complete
        };
        if feasible.is_empty() {
            continue;
        }
        let task = feasible[rng.random_range(0..feasible.len())];
        if let Some(mut script) = plan(task, &snap, extent, &mut rng) {
            rec.run(&mut env, &mut script, Some(task), &mut rng)?;
            last_task = Some(task);
        }
    }
    rec.cut(&env, last_task);
    Ok(rec.ep)
}
