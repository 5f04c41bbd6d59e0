//! Does the guidance score prefer the chunk that goes to the goal, at the same state?
//!
//! [`super::discrimination`] ranks held-out frames of different segments, so each comparison
//! mixes two states with two chunks; a score that mostly reads the state (a switch_on segment
//! starts with the switch off) can rank well or badly for reasons guidance cannot use. DynaGuide
//! only ever compares chunks at ONE state — the current one — so this test holds the state
//! fixed: from each sampled reset, every articulated behaviour feasible there is started by its
//! scripted skill (the play data's own generator), the first `horizon` actions are the
//! behaviour's chunk, and the score against a behaviour's goal targets is compared across
//! those chunks. If the target's own chunk does not win clearly more often than chance, no
//! guidance scale can steer toward it.

use std::path::PathBuf;

use anyhow::{bail, Result};
use disco_data::{Dataset, GoalExamples};
use disco_nn::ComputeDevice;
use disco_sim::skills::{plan, Extent};
use disco_sim::{rng_for, sample_reset, PlayTable, Task, ACTION_DIM};
use serde::{Deserialize, Serialize};

use super::config::DynaGuideConfig;
use super::discrimination::auc;
use super::targets::{other_behaviours, GoalTargets};
use crate::dynamics::TrainedDynamics;
use crate::goals::load_goal_examples;
use crate::output::{check_writable_file, write_file_atomic};

/// `disco guidance-choice`.
#[derive(Clone, Debug, PartialEq)]
pub struct GuidanceChoiceSpec {
    /// Dynamics run (its newest checkpoint) or checkpoint sidecar.
    pub guide: PathBuf,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file.
    pub examples: PathBuf,
    /// Reset states sampled (each compares the chunks of the behaviours feasible there).
    pub states: usize,
    /// Seed of the reset states and the scripts' noise.
    pub seed: u64,
    /// Goal examples per behaviour.
    pub max_examples: usize,
    /// Score each behaviour with the goal examples of all other articulated behaviours as
    /// negative targets (the score's second log-sum-exp).
    pub other_negatives: bool,
    /// Also write the results as JSON here.
    pub out: Option<PathBuf>,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// One behaviour's result over the states where it was feasible with at least one other.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Choice {
    pub task: String,
    pub alpha: f32,
    /// States compared.
    pub states: usize,
    /// Fraction of states where the behaviour's own chunk scores highest.
    pub top1: f64,
    /// The same under random scores: mean of 1 / (feasible behaviours).
    pub top1_chance: f64,
    /// P(own chunk's score > another feasible behaviour's chunk's score), ties ½; chance 0.5.
    pub pairwise: f64,
    /// How often each behaviour's chunk scored highest, most often first.
    pub winners: Vec<(String, usize)>,
}

/// Prints the table (and writes the JSON when asked).
pub fn run_guidance_choice(args: &GuidanceChoiceSpec) -> Result<()> {
    if let Some(out) = &args.out {
        check_writable_file(out)?;
    }
    if args.states == 0 {
        bail!("--states must be at least 1");
    }
    let dynamics = TrainedDynamics::load(&args.guide, &args.device.device()?)?;
    let (examples, dataset, _) = load_goal_examples(&args.examples)?;
    let results = choice(&dynamics, &dataset, &examples, args)?;
    crate::say!(
        "Guidance-score choice among the chunks of the feasible behaviours at one state, {} reset states (seed {}), {}{}\n",
        args.states,
        args.seed,
        dynamics.checkpoint().display(),
        if args.other_negatives {
            ", the other behaviours' goals as negatives"
        } else {
            ""
        }
    );
    crate::say!("{}", table(&results).trim_end());
    if let Some(out) = &args.out {
        write_file_atomic(out, &serde_json::to_vec_pretty(&results)?)?;
    }
    Ok(())
}

/// One sampled state: its observation and, per feasible behaviour, its scripted chunk.
struct Candidates {
    proprio: Vec<f32>,
    scene: Vec<f32>,
    /// `(behaviour, chunk [horizon × ACTION_DIM])`.
    chunks: Vec<(Task, Vec<f32>)>,
}

/// The first `horizon` actions of `task`'s scripted skill from `reset` (the last one repeated
/// if the script ends sooner, as training pads chunks), or `None` when it cannot be planned.
fn scripted_chunk(
    reset: &disco_sim::ResetState,
    task: Task,
    horizon: usize,
    rng: &mut impl rand::Rng,
) -> Result<Option<Vec<f32>>> {
    let mut env = PlayTable::new(reset);
    let Some(mut script) = plan(task, &env.snapshot(), Extent::Complete, rng) else {
        return Ok(None);
    };
    let mut chunk = Vec::with_capacity(horizon * ACTION_DIM);
    let mut last = None;
    for _ in 0..horizon {
        let action = match script.act(env.target(), &env.proprio(), rng) {
            Some(a) => a,
            None => match last {
                Some(a) => a,
                None => return Ok(None),
            },
        };
        env.step(&action)?;
        chunk.extend_from_slice(&action);
        last = Some(action);
    }
    Ok(Some(chunk))
}

fn sample_states(args: &GuidanceChoiceSpec, horizon: usize) -> Result<Vec<Candidates>> {
    let mut out = Vec::with_capacity(args.states);
    for i in 0..args.states as u64 {
        let mut rng = rng_for(args.seed, i);
        let reset = sample_reset(None, &mut rng);
        let env = PlayTable::new(&reset);
        let snap = env.snapshot();
        let mut chunks = Vec::new();
        for task in Task::ARTICULATED {
            if task.feasible(&snap.scene) {
                if let Some(chunk) = scripted_chunk(&reset, task, horizon, &mut rng)? {
                    chunks.push((task, chunk));
                }
            }
        }
        if chunks.len() >= 2 {
            out.push(Candidates {
                proprio: env.proprio().0.to_vec(),
                scene: env.scene_obs().0.to_vec(),
                chunks,
            });
        }
    }
    Ok(out)
}

/// Scores every candidate chunk against each articulated behaviour's targets and counts how
/// often the behaviour's own chunk wins.
pub fn choice(
    dynamics: &TrainedDynamics,
    dataset: &Dataset,
    examples: &GoalExamples,
    args: &GuidanceChoiceSpec,
) -> Result<Vec<Choice>> {
    let horizon = dynamics.config().tokens.horizon;
    let states = sample_states(args, horizon)?;
    if states.is_empty() {
        bail!("no sampled state had two feasible behaviours that could be planned");
    }
    let (mut p, mut s, mut a) = (Vec::new(), Vec::new(), Vec::new());
    for state in &states {
        for (_, chunk) in &state.chunks {
            p.extend_from_slice(&state.proprio);
            s.extend_from_slice(&state.scene);
            a.extend_from_slice(chunk);
        }
    }
    let z = dynamics.predict(&p, &s, &a)?;
    let mut out = Vec::new();
    for task in Task::ARTICULATED {
        let name = task.name();
        if examples.get(name).is_none() {
            continue;
        }
        let negatives = if args.other_negatives {
            other_behaviours(task, examples)
        } else {
            Vec::new()
        };
        let targets = GoalTargets::from_examples(
            dynamics,
            dataset,
            examples,
            name,
            &negatives,
            args.max_examples,
        )?;
        let alpha = DynaGuideConfig::preset(task).alpha;
        let scores = targets.score(&z, alpha);
        let (mut compared, mut top1, mut chance, mut pairwise) = (0usize, 0.0, 0.0, 0.0);
        let mut winners: Vec<(String, usize)> = Vec::new();
        let mut row = 0;
        for state in &states {
            let here = &scores[row..row + state.chunks.len()];
            row += state.chunks.len();
            let Some(own) = state.chunks.iter().position(|(t, _)| *t == task) else {
                continue;
            };
            let others: Vec<f32> = (0..here.len())
                .filter(|&j| j != own)
                .map(|j| here[j])
                .collect();
            compared += 1;
            chance += 1.0 / here.len() as f64;
            let best = (0..here.len())
                .max_by(|&i, &j| here[i].total_cmp(&here[j]))
                .expect("at least two chunks");
            let best = state.chunks[best].0.name();
            match winners.iter_mut().find(|(w, _)| w == best) {
                Some((_, count)) => *count += 1,
                None => winners.push((best.to_string(), 1)),
            }
            if others.iter().all(|&o| here[own] > o) {
                top1 += 1.0;
            }
            // P(own > another), ties ½: the Mann–Whitney AUC of one score against the others.
            pairwise += auc(&[here[own]], &others);
        }
        if compared == 0 {
            continue;
        }
        let n = compared as f64;
        winners.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        out.push(Choice {
            task: name.to_string(),
            alpha,
            states: compared,
            top1: top1 / n,
            top1_chance: chance / n,
            pairwise: pairwise / n,
            winners,
        });
    }
    Ok(out)
}

/// A markdown table, one row per behaviour.
pub fn table(results: &[Choice]) -> String {
    let mut out = String::from(
        "| behaviour | α | states | own chunk scores highest | chance | own beats another | highest most often |\n| --- | --- | ---: | ---: | ---: | ---: | --- |\n",
    );
    for r in results {
        let (best, count) = r
            .winners
            .first()
            .map_or(("–", 0), |(w, c)| (w.as_str(), *c));
        out += &format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {best} ({:.2}) |\n",
            r.task,
            r.alpha,
            r.states,
            r.top1,
            r.top1_chance,
            r.pairwise,
            count as f64 / r.states as f64
        );
    }
    out
}
