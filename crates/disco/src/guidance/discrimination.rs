//! Does the guidance score single out a behaviour from its action chunk?
//!
//! DynaGuide can only steer towards a behaviour if `G(h(s_t, a))` is higher for the chunks that
//! lead to it than for chunks that lead elsewhere. This measures that directly on held-out play
//! data, without a policy: for each behaviour, the score against its goal targets is computed at
//! frames of every labelled segment with the segment's own (clean, repeat-padded) chunk, and the
//! AUC says how well it ranks the behaviour's own frames above all the others. It is split by
//! the frame's phase in its segment, because a segment starts with the retreat and free motion
//! after the previous behaviour (where no model can tell what follows) and the guidance has to
//! act early, during the approach.

use std::path::PathBuf;

use anyhow::{bail, Result};
use disco_data::{Dataset, GoalExamples};
use disco_nn::ComputeDevice;
use disco_sim::Task;
use serde::{Deserialize, Serialize};

use super::config::DynaGuideConfig;
use super::targets::GoalTargets;
use crate::dynamics::{Split, TrainedDynamics, ACTION_FEATURE, PROPRIO_FEATURE, SCENE_FEATURE};
use crate::goals::load_goal_examples;
use crate::output::{check_writable_file, write_file_atomic};

/// `disco guidance-auc`.
#[derive(Clone, Debug, PartialEq)]
pub struct GuidanceAucSpec {
    /// Dynamics run (its newest checkpoint) or checkpoint sidecar.
    pub guide: PathBuf,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file. The
    /// frames scored are that dataset's held-out episodes.
    pub examples: PathBuf,
    /// Behaviours to score, comma-separated.
    pub task: Vec<Task>,
    /// Equal phases each segment is split into.
    pub phases: usize,
    /// Score every n-th frame.
    pub stride: usize,
    /// Goal examples per behaviour.
    pub max_examples: usize,
    /// Also write the results as JSON here.
    pub out: Option<PathBuf>,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// Prints the table (and writes the JSON when asked).
pub fn run_guidance_auc(args: &GuidanceAucSpec) -> Result<()> {
    if let Some(out) = &args.out {
        check_writable_file(out)?;
    }
    let dynamics = TrainedDynamics::load(&args.guide, &args.device.device()?)?;
    let (examples, dataset, _) = load_goal_examples(&args.examples)?;
    let split = Split::read(dataset.root())?;
    let results = discrimination(
        &dynamics,
        &dataset,
        &examples,
        &split.heldout,
        &AucSettings {
            tasks: args.task.clone(),
            phases: args.phases,
            stride: args.stride,
            max_examples: args.max_examples,
        },
    )?;
    crate::say!(
        "Guidance-score AUC of each behaviour's own chunks against all others, {} held-out episodes of {}, {}\n",
        split.heldout.len(),
        dataset.root().display(),
        dynamics.checkpoint().display()
    );
    crate::say!("{}", table(&results).trim_end());
    if let Some(out) = &args.out {
        write_file_atomic(out, &serde_json::to_vec_pretty(&results)?)?;
    }
    Ok(())
}

/// Frames per dynamics forward pass.
const BATCH: usize = 512;

/// The AUC of one behaviour's score over one phase of the segments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhaseAuc {
    /// The phase as fractions of the segment: frames with `start ≤ (t − seg.start)/len < end`.
    pub start: f32,
    pub end: f32,
    /// Frames of the behaviour's own segments, and of all other segments.
    pub positives: usize,
    pub negatives: usize,
    /// P(score of a random own frame > score of a random other frame), ties counting ½; 0.5
    /// is chance, below 0.5 the score prefers the other behaviours' chunks.
    pub auc: f64,
}

/// One behaviour's AUC by phase, with the α it was scored at.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Discrimination {
    pub task: String,
    pub alpha: f32,
    pub phases: Vec<PhaseAuc>,
}

/// What [`discrimination`] scores: which behaviours, how finely, against how many examples.
#[derive(Clone, Debug, PartialEq)]
pub struct AucSettings {
    pub tasks: Vec<Task>,
    /// Equal phases each segment is split into.
    pub phases: usize,
    /// Every `stride`-th frame of a segment is scored.
    pub stride: usize,
    /// Goal examples per behaviour.
    pub max_examples: usize,
}

/// Scores each task of `settings` on the labelled segments of `episodes`, against its goal
/// examples at its preset α.
pub fn discrimination(
    dynamics: &TrainedDynamics,
    dataset: &Dataset,
    examples: &GoalExamples,
    episodes: &[usize],
    settings: &AucSettings,
) -> Result<Vec<Discrimination>> {
    let AucSettings {
        ref tasks,
        phases,
        stride,
        max_examples,
    } = *settings;
    if phases == 0 || stride == 0 {
        bail!("phases and stride must be at least 1");
    }
    let frames = sample_frames(dataset, episodes, phases, stride);
    if frames.is_empty() {
        bail!(
            "{}: episodes {episodes:?} have no labelled segment frames",
            dataset.root().display()
        );
    }
    let z = predictions(dynamics, dataset, &frames)?;
    let labels = dataset.segment_labels();
    let mut out = Vec::with_capacity(tasks.len());
    for &task in tasks {
        let name = task.name();
        let targets =
            GoalTargets::from_examples(dynamics, dataset, examples, name, &[], max_examples)?;
        let alpha = DynaGuideConfig::preset(task).alpha;
        let scores = targets.score(&z, alpha);
        let phases = (0..phases)
            .map(|p| {
                let (mut own, mut other) = (Vec::new(), Vec::new());
                for (f, s) in frames.iter().zip(&scores) {
                    if f.phase == p {
                        if labels[f.label] == name {
                            own.push(*s);
                        } else {
                            other.push(*s);
                        }
                    }
                }
                PhaseAuc {
                    start: p as f32 / phases as f32,
                    end: (p + 1) as f32 / phases as f32,
                    positives: own.len(),
                    negatives: other.len(),
                    auc: auc(&own, &other),
                }
            })
            .collect();
        out.push(Discrimination {
            task: name.to_string(),
            alpha,
            phases,
        });
    }
    Ok(out)
}

/// A markdown table: one row per behaviour, one AUC column per phase.
pub fn table(results: &[Discrimination]) -> String {
    let Some(first) = results.first() else {
        return String::new();
    };
    let mut out = String::from("| behaviour | α |");
    for p in &first.phases {
        out += &format!(" AUC {:.0}–{:.0} % |", 100.0 * p.start, 100.0 * p.end);
    }
    out += "\n| --- | --- |";
    out += &" --- |".repeat(first.phases.len());
    out.push('\n');
    for r in results {
        out += &format!("| {} | {} |", r.task, r.alpha);
        for p in &r.phases {
            out += &format!(" {:.3} ({}) |", p.auc, p.positives);
        }
        out.push('\n');
    }
    out
}

/// A sampled frame: its dataset index, its segment's last frame and label, its phase.
struct Frame {
    frame: usize,
    last: usize,
    label: usize,
    phase: usize,
}

fn sample_frames(
    dataset: &Dataset,
    episodes: &[usize],
    phases: usize,
    stride: usize,
) -> Vec<Frame> {
    let mut frames = Vec::new();
    for seg in dataset.segments() {
        if !episodes.contains(&seg.episode) {
            continue;
        }
        for frame in (seg.start..seg.end).step_by(stride) {
            let phase = (frame - seg.start) * phases / seg.len();
            frames.push(Frame {
                frame,
                last: seg.final_frame(),
                label: seg.label,
                phase,
            });
        }
    }
    frames
}

/// `h(s_t, a[t..t+H])` for every frame (chunks repeat-padded at the segment's end, as in
/// training), in batches: `[F, S]` row-major.
fn predictions(
    dynamics: &TrainedDynamics,
    dataset: &Dataset,
    frames: &[Frame],
) -> Result<Vec<f32>> {
    let proprio = dataset.require_f32(PROPRIO_FEATURE)?;
    let scene = dataset.require_f32(SCENE_FEATURE)?;
    let action = dataset.require_f32(ACTION_FEATURE)?;
    let h = dynamics.config().tokens.horizon;
    let mut z = Vec::new();
    for batch in frames.chunks(BATCH) {
        let (mut p, mut s, mut a) = (Vec::new(), Vec::new(), Vec::new());
        for f in batch {
            p.extend_from_slice(proprio.row(f.frame));
            s.extend_from_slice(scene.row(f.frame));
            for k in 0..h {
                a.extend_from_slice(action.row((f.frame + k).min(f.last)));
            }
        }
        z.extend(dynamics.predict(&p, &s, &a)?);
    }
    Ok(z)
}

/// The Mann–Whitney AUC of `own` over `other` (NaN when either is empty), by ranks.
pub(super) fn auc(own: &[f32], other: &[f32]) -> f64 {
    if own.is_empty() || other.is_empty() {
        return f64::NAN;
    }
    let mut all: Vec<(f32, bool)> = own
        .iter()
        .map(|&s| (s, true))
        .chain(other.iter().map(|&s| (s, false)))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Sum of the own scores' ranks, ties given their average rank.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < all.len() {
        let mut j = i;
        while j < all.len() && all[j].0 == all[i].0 {
            j += 1;
        }
        let average_rank = (i + j + 1) as f64 / 2.0; // ranks i+1 ..= j
        rank_sum += average_rank * all[i..j].iter().filter(|x| x.1).count() as f64;
        i = j;
    }
    let (n, m) = (own.len() as f64, other.len() as f64);
    (rank_sum - n * (n + 1.0) / 2.0) / (n * m)
}

#[cfg(test)]
mod tests {
    use super::auc;

    #[test]
    fn auc_counts_ordered_pairs_and_half_ties() {
        assert_eq!(auc(&[3.0, 4.0], &[1.0, 2.0]), 1.0);
        assert_eq!(auc(&[1.0, 2.0], &[3.0, 4.0]), 0.0);
        // Pairs: (2>1) (2<3) (2=2 → ½) over 3 others for one own score.
        assert!((auc(&[2.0], &[1.0, 3.0, 2.0]) - 0.5).abs() < 1e-12);
        // Brute force on a mixed case.
        let own = [0.3, 0.9, 0.5, 0.5];
        let other = [0.1, 0.5, 0.7, 0.2, 0.9];
        let mut wins = 0.0;
        for o in own {
            for t in other {
                wins += if o > t {
                    1.0
                } else if o == t {
                    0.5
                } else {
                    0.0
                };
            }
        }
        assert!((auc(&own, &other) - wins / 20.0).abs() < 1e-12);
        assert!(auc(&[], &[1.0]).is_nan());
    }
}
