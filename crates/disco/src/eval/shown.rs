//! What a task-conditioned policy is told in a cell, when it is not the cell's own task: the
//! controls that show what its condition carries.
//!
//! - [`Shown::Task`] (the shuffled-goal control): the episodes are posed as the cell's task
//!   (its resets, its strict predicate, its stop rule) while the policy is conditioned on
//!   another task. Besides the cell's own success, each episode is replayed from its reset and
//!   the shown task's strict predicate judged after every action, counted over the episodes
//!   whose reset leaves the shown task feasible ([`Task::feasible`]): a policy that follows its
//!   condition does the shown task, one that reads the task off the scene does the cell's.
//! - [`Shown::Nothing`] (the no-goal control): a zero condition vector, which for goal-demo
//!   embeddings is an observation at the middle of every normalised range (the normalizer
//!   maps each dimension's range onto [−1, 1]), for task IDs no task at all.

use std::fmt;
use std::str::FromStr;

use anyhow::Result;
use disco_sim::Task;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::env::{Environment, Playtable};
use crate::rollout::{RecordedEpisode, RolloutConfig};

/// What a task-conditioned policy is conditioned on in a cell.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum Shown {
    /// The cell's own task (every ordinary cell).
    #[default]
    Own,
    /// A zero condition: no task.
    Nothing,
    /// Another task's condition.
    Task(Task),
}

impl Shown {
    /// The name flags, file names and cells use: `own`, `none` or the task's.
    pub fn name(&self) -> &'static str {
        match self {
            Shown::Own => "own",
            Shown::Nothing => "none",
            Shown::Task(t) => t.name(),
        }
    }

    /// The report label of a cell of the policy `label` that shows this: `label` itself for
    /// its own task, `label+no-goal` for none, `label+shuffled-goal` for another task, so a
    /// control never shares a column (nor a duplicate check) with the policy's own cells.
    pub fn label(&self, label: &str) -> String {
        match self {
            Shown::Own => label.to_string(),
            Shown::Nothing => format!("{label}+no-goal"),
            Shown::Task(_) => format!("{label}+shuffled-goal"),
        }
    }
}

impl fmt::Display for Shown {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Shown {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "own" => Ok(Shown::Own),
            "none" => Ok(Shown::Nothing),
            task => task
                .parse()
                .map(Shown::Task)
                .map_err(|e| format!("{e}; or `own`, `none`")),
        }
    }
}

impl From<Shown> for String {
    fn from(s: Shown) -> String {
        s.name().to_string()
    }
}

impl TryFrom<String> for Shown {
    type Error = String;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

/// The shuffled-goal control's pairing of `tasks`: each task's cells show the task `k` places
/// on in the list (cyclically), for the smallest `k` that pairs every task with one of
/// another object ([`Task::object`]), so both can be feasible in one reset and every task is
/// shown exactly once. None when no rotation does (fewer than two objects).
pub fn shuffled_goals(tasks: &[Task]) -> Option<Vec<Task>> {
    let n = tasks.len();
    (1..n).find_map(|k| {
        let shown: Vec<Task> = (0..n).map(|i| tasks[(i + k) % n]).collect();
        let apart = tasks
            .iter()
            .zip(&shown)
            .all(|(a, b)| a.object() != b.object());
        apart.then_some(shown)
    })
}

/// A cell's record of what its policy was shown, when that was not its own task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShownRecord {
    /// `none`, or the task whose condition the policy was given.
    pub condition: Shown,
    /// The shown task's strict success (absent for `none`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success: Option<ShownSuccess>,
}

/// The shown task's strict success over the episodes whose reset left it feasible.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShownSuccess {
    /// Episodes whose reset left the shown task feasible.
    pub feasible: usize,
    /// Of those, the episodes in which the shown task's predicate held after some action.
    pub successes: usize,
    /// `successes / feasible` (0 when none was feasible).
    pub strict_success: f64,
    pub outcomes: Vec<ShownOutcome>,
}

/// One episode judged for the shown task.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShownOutcome {
    pub episode: u64,
    /// The reset left the shown task feasible.
    pub feasible: bool,
    /// Actions until the shown task's predicate first held (1-based), if it did.
    pub steps_to_success: Option<usize>,
}

impl ShownSuccess {
    /// Judges the recorded episodes of the cell `cfg` for `shown`: each replayed from the
    /// reset it started from, the shown task's predicate checked after every action.
    pub fn judge(cfg: &RolloutConfig, shown: Task, recorded: &[RecordedEpisode]) -> Result<Self> {
        let outcomes = recorded
            .par_iter()
            .map(|r| {
                let mut env: Playtable = cfg.episode_start(r.episode);
                let start = *env.snapshot();
                let feasible = shown.feasible(&start.scene);
                let mut steps_to_success = None;
                for (t, action) in r.action.chunks_exact(r.action_dim).enumerate() {
                    env.step(action)?;
                    if shown.success(&start, env.snapshot()) {
                        steps_to_success = Some(t + 1);
                        break;
                    }
                }
                Ok(ShownOutcome {
                    episode: r.episode,
                    feasible,
                    steps_to_success,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let feasible = outcomes.iter().filter(|o| o.feasible).count();
        let successes = outcomes
            .iter()
            .filter(|o| o.feasible && o.steps_to_success.is_some())
            .count();
        Ok(Self {
            feasible,
            successes,
            strict_success: if feasible == 0 {
                0.0
            } else {
                successes as f64 / feasible as f64
            },
            outcomes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_own_none_and_tasks_and_refuses_the_rest() {
        assert_eq!("own".parse::<Shown>(), Ok(Shown::Own));
        assert_eq!("none".parse::<Shown>(), Ok(Shown::Nothing));
        assert_eq!(
            "door_left".parse::<Shown>(),
            Ok(Shown::Task(Task::DoorLeft))
        );
        let err = "doorleft".parse::<Shown>().unwrap_err();
        assert!(
            err.contains("`doorleft`") && err.contains("door_left"),
            "{err}"
        );
        let json = serde_json::to_string(&Shown::Task(Task::SwitchOn)).unwrap();
        assert_eq!(json, "\"switch_on\"");
        assert_eq!(
            serde_json::from_str::<Shown>(&json).unwrap(),
            Shown::Task(Task::SwitchOn)
        );
    }

    #[test]
    fn shuffled_goals_rotate_onto_other_objects() {
        use Task::*;
        let eight = Task::ARTICULATED;
        // One place on pairs button_on with button_off: two places on is the first rotation.
        let shown = shuffled_goals(&eight).unwrap();
        assert_eq!(&shown[..3], [SwitchOn, SwitchOff, DrawerOpen]);
        assert_eq!(&shown[6..], [ButtonOn, ButtonOff]);
        assert_eq!(
            shuffled_goals(&[DrawerOpen, SwitchOn]).unwrap(),
            [SwitchOn, DrawerOpen]
        );
        assert_eq!(shuffled_goals(&[DrawerOpen, DrawerClose]), None);
        assert_eq!(shuffled_goals(&[DrawerOpen]), None);
    }

    /// Episodes judged for another task: the predicate is the shown task's, from each
    /// episode's own reset, and resets that leave it infeasible are not counted.
    #[test]
    fn judges_the_shown_task_from_each_reset() {
        use disco_sim::skills::{plan, Extent};
        use rand::SeedableRng;
        let cfg = RolloutConfig::new(Task::DrawerOpen, 8, 3);
        // Each episode either sits still or, where the LED is off, runs the scripted
        // button press: the shown task, button_on, is done exactly in those.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut pressed = Vec::new();
        let recorded = (0..8)
            .map(|e| {
                let mut env: Playtable = cfg.episode_start(e);
                let mut actions = Vec::new();
                let script = (e % 2 == 0)
                    .then(|| plan(Task::ButtonOn, env.snapshot(), Extent::Complete, &mut rng))
                    .flatten();
                if let Some(mut script) = script {
                    pressed.push(e);
                    while let Some(a) =
                        script.act(env.table().target(), &env.table().proprio(), &mut rng)
                    {
                        env.step(&a).unwrap();
                        actions.extend_from_slice(&a);
                    }
                } else {
                    actions = [0.0; 7].repeat(5);
                }
                RecordedEpisode {
                    action: actions,
                    ..RecordedEpisode::new(e, 32, 7)
                }
            })
            .collect::<Vec<_>>();
        let judged = ShownSuccess::judge(&cfg, Task::ButtonOn, &recorded).unwrap();
        let led_off = |e: u64| {
            let env: Playtable = cfg.episode_start(e);
            env.snapshot().scene.led() < 0.5
        };
        let feasible: Vec<u64> = (0..8).filter(|&e| led_off(e)).collect();
        assert!(
            !pressed.is_empty() && feasible.len() < 8,
            "seed 3 should give both LED states"
        );
        assert_eq!(judged.feasible, feasible.len());
        let done: Vec<u64> = judged
            .outcomes
            .iter()
            .filter(|o| o.steps_to_success.is_some())
            .map(|o| o.episode)
            .collect();
        assert_eq!(done, pressed);
        assert_eq!(judged.successes, pressed.len());
    }
}
