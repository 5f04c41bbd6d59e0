//! Which teacher rollouts become training data, and how much of each.
//!
//! DiSCo keeps *completion-quality* trajectories: the guided rollouts that reached strict
//! success, each ending a few steps after it (the rollout itself stops there, see
//! [`RolloutConfig::steps_after_success`](crate::rollout::RolloutConfig)). Two alternatives
//! are kept for the research's comparisons: ranking by task progress (completion-aware
//! ranking, which also admits near-misses) and the prefix-only teacher that keeps the rollouts
//! whose first motion was the target's.

use disco_sim::{Snapshot, Task};
use serde::{Deserialize, Serialize};

use crate::rollout::{EpisodeOutcome, RecordedEpisode};

/// How teacher rollouts are selected.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// Rollouts that reached strict success, whole (they end shortly after it).
    Strict,
    /// Rollouts ranked by their best progress toward the goal, each cut shortly after its
    /// best frame; with `top_k`, the k best (ties: the earlier success, then the episode).
    Progress,
    /// Rollouts whose first event was the task's, whole: the research's prefix-only teacher
    /// (with first-motion early stop it ends at that first contact).
    TargetFirst,
    /// Strict successes whose first event was also the task's, whole: completion without a
    /// detour. A full-episode teacher also succeeds after moving something else first (a
    /// third of switch_on's successes on the paper base), and BC on those teaches the detour
    /// too; this keeps fewer, cleaner trajectories.
    Direct,
}

impl Selection {
    pub fn name(self) -> &'static str {
        match self {
            Selection::Strict => "strict",
            Selection::Progress => "progress",
            Selection::TargetFirst => "target-first",
            Selection::Direct => "direct",
        }
    }
}

/// A kept rollout: which episode, how many of its frames, and why it ranked where it did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Kept {
    pub episode: u64,
    pub frames: usize,
    pub success: bool,
    /// The best [`Task::progress`] over the recorded frames.
    pub best_progress: f32,
}

/// The best progress of `rec` toward `task` and the frame where it was first reached.
fn best_progress(task: Task, rec: &RecordedEpisode) -> (f32, usize) {
    let at = |t: usize| Snapshot {
        scene: rec.scene[t],
        ..Default::default()
    };
    let start = at(0);
    let mut best = (f32::NEG_INFINITY, 0);
    for t in 0..rec.scene.len() {
        let p = task.progress(&start, &at(t));
        if p > best.0 {
            best = (p, t);
        }
    }
    best
}

/// The rollouts of `task` that `rule` keeps, best first for [`Selection::Progress`] and in
/// episode order otherwise; at most `top_k` when given. `recorded` and `outcomes` are one
/// cell's (matched by episode number); a progress-ranked rollout keeps `after_best` frames
/// past its best one.
pub fn select(
    task: Task,
    rule: Selection,
    top_k: Option<usize>,
    after_best: usize,
    recorded: &[RecordedEpisode],
    outcomes: &[EpisodeOutcome],
) -> Vec<Kept> {
    let mut kept: Vec<(Kept, Option<usize>)> = Vec::new();
    for rec in recorded.iter().filter(|r| !r.action.is_empty()) {
        let Some(outcome) = outcomes.iter().find(|o| o.episode == rec.episode) else {
            continue;
        };
        let (best, best_frame) = best_progress(task, rec);
        let frames = match rule {
            Selection::Strict if outcome.success => rec.action.len(),
            Selection::TargetFirst if outcome.target_first => rec.action.len(),
            Selection::Direct if outcome.success && outcome.target_first => rec.action.len(),
            Selection::Progress => (best_frame + after_best + 1).min(rec.action.len()),
            _ => continue,
        };
        let k = Kept {
            episode: rec.episode,
            frames,
            success: outcome.success,
            best_progress: best,
        };
        kept.push((k, outcome.steps_to_success));
    }
    if rule == Selection::Progress {
        kept.sort_by(|(a, sa), (b, sb)| {
            b.best_progress
                .total_cmp(&a.best_progress)
                .then(sa.unwrap_or(usize::MAX).cmp(&sb.unwrap_or(usize::MAX)))
                .then(a.episode.cmp(&b.episode))
        });
    }
    kept.truncate(top_k.unwrap_or(usize::MAX));
    kept.into_iter().map(|(k, _)| k).collect()
}

/// Copies of the kept rollouts, each cut to its kept frames (and the events inside them).
pub fn cut(recorded: &[RecordedEpisode], kept: &[Kept]) -> Vec<RecordedEpisode> {
    kept.iter()
        .filter_map(|k| {
            let rec = recorded.iter().find(|r| r.episode == k.episode)?;
            let n = k.frames;
            Some(RecordedEpisode {
                episode: rec.episode,
                proprio: rec.proprio[..n].to_vec(),
                scene: rec.scene[..n].to_vec(),
                action: rec.action[..n].to_vec(),
                chunk: rec.chunk[..n].to_vec(),
                events: rec.events.iter().filter(|(t, _)| *t < n).copied().collect(),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use disco_sim::{Proprio, SceneObs};

    use super::*;
    use crate::rollout::StopReason;

    /// An episode of `drawer` positions (the drawer opening as it rises) and its outcome.
    fn episode(
        episode: u64,
        drawer: &[f32],
        success_at: Option<usize>,
    ) -> (RecordedEpisode, EpisodeOutcome) {
        let scene = drawer
            .iter()
            .map(|&d| {
                let mut s = SceneObs::default();
                s.0[disco_sim::layout::DRAWER] = d;
                s
            })
            .collect::<Vec<_>>();
        let n = drawer.len();
        let rec = RecordedEpisode {
            episode,
            proprio: vec![Proprio::default(); n],
            scene,
            action: vec![[0.0; 7]; n],
            chunk: (0..n as u32).collect(),
            events: vec![],
        };
        let outcome = EpisodeOutcome {
            episode,
            success: success_at.is_some(),
            steps_to_success: success_at,
            first_event: None,
            target_first: episode.is_multiple_of(2),
            steps: n,
            stop: if success_at.is_some() {
                StopReason::Success
            } else {
                StopReason::Horizon
            },
        };
        (rec, outcome)
    }

    fn cell() -> (Vec<RecordedEpisode>, Vec<EpisodeOutcome>) {
        [
            episode(0, &[0.0, 0.05, 0.02, 0.01], None),
            episode(1, &[0.0, 0.1, 0.13, 0.14], Some(2)),
            episode(2, &[0.0, 0.08, 0.13, 0.13, 0.13], Some(2)),
            episode(3, &[0.0, -0.05, -0.1], None),
        ]
        .into_iter()
        .unzip()
    }

    #[test]
    fn strict_keeps_the_successes_whole() {
        let (rec, out) = cell();
        let kept = select(Task::DrawerOpen, Selection::Strict, None, 0, &rec, &out);
        let got: Vec<_> = kept.iter().map(|k| (k.episode, k.frames)).collect();
        assert_eq!(got, vec![(1, 4), (2, 5)]);
        assert!((kept[0].best_progress - 0.14).abs() < 1e-6);
    }

    #[test]
    fn progress_ranks_by_best_progress_and_cuts_after_it() {
        let (rec, out) = cell();
        let kept = select(
            Task::DrawerOpen,
            Selection::Progress,
            Some(3),
            1,
            &rec,
            &out,
        );
        // 1 reaches 0.14 (frame 3), 2 reaches 0.13 at frame 2, 0 reaches 0.05 at frame 1.
        let got: Vec<_> = kept.iter().map(|k| (k.episode, k.frames)).collect();
        assert_eq!(got, vec![(1, 4), (2, 4), (0, 3)]);
        // Closing is progress for drawer_close: episode 3 ranks first there.
        let close = select(
            Task::DrawerClose,
            Selection::Progress,
            Some(1),
            0,
            &rec,
            &out,
        );
        assert_eq!((close[0].episode, close[0].frames), (3, 3));
    }

    #[test]
    fn target_first_keeps_the_prefix_teacher() {
        let (rec, out) = cell();
        let kept = select(
            Task::DrawerOpen,
            Selection::TargetFirst,
            None,
            0,
            &rec,
            &out,
        );
        let got: Vec<_> = kept.iter().map(|k| k.episode).collect();
        assert_eq!(got, vec![0, 2]);
    }

    #[test]
    fn direct_keeps_the_successes_whose_first_motion_was_the_targets() {
        let (rec, out) = cell();
        let kept = select(Task::DrawerOpen, Selection::Direct, None, 0, &rec, &out);
        // 1 and 2 succeed; of them only 2 moved the drawer first (0 did, but failed).
        let got: Vec<_> = kept.iter().map(|k| (k.episode, k.frames)).collect();
        assert_eq!(got, vec![(2, 5)]);
    }

    #[test]
    fn cut_keeps_the_kept_frames_and_their_events() {
        let (mut rec, _) = cell();
        rec[1].events = vec![
            (0, disco_sim::Event::DrawerOpen),
            (3, disco_sim::Event::ButtonOn),
        ];
        let kept = vec![Kept {
            episode: 1,
            frames: 2,
            success: true,
            best_progress: 0.1,
        }];
        let c = cut(&rec, &kept);
        assert_eq!(c.len(), 1);
        assert_eq!((c[0].action.len(), c[0].scene.len()), (2, 2));
        assert_eq!(c[0].events, vec![(0, disco_sim::Event::DrawerOpen)]);
    }
}
