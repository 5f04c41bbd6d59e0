//! Which teacher rollouts become training data, and how much of each.
//!
//! DiSCo keeps *completion-quality* trajectories: the guided rollouts that reached strict
//! success, each ending a few steps after it (the rollout itself stops there, see
//! [`RolloutConfig::steps_after_success`](crate::rollout::RolloutConfig)). Two alternatives
//! are kept for the research's comparisons: ranking by task progress (completion-aware
//! ranking, which also admits near-misses) and the prefix-only teacher that keeps the rollouts
//! whose first motion was the target's. Two refine the strict successes: those with no detour
//! ([`Selection::Direct`]) and the faster half ([`Selection::FastestHalf`]).

use disco_sim::{SceneObs, Snapshot, Task, PROPRIO_DIM};
use serde::{Deserialize, Serialize};

use crate::rollout::{EpisodeOutcome, RecordedEpisode};

/// How teacher rollouts are selected.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// Rollouts that reached strict success, whole (they end shortly after it).
    Strict,
    /// Rollouts ranked by their best progress toward the goal, each cut shortly after its
    /// best frame; with --top-k, the k best (ties: the earlier success, then the episode).
    Progress,
    /// Rollouts whose first event was the task's, whole: the research's prefix-only teacher
    /// (with first-motion early stop it ends at that first contact).
    TargetFirst,
    /// Strict successes whose first event was also the task's, whole: completion without a
    /// detour.
    ///
    /// A full-episode teacher also succeeds after moving something else first (a third of
    /// switch_on's successes on the paper base), and BC on those teaches the detour too; this
    /// keeps fewer, cleaner trajectories.
    Direct,
    /// The faster half of the strict successes, whole, fastest first: those at or under the
    /// median steps to success.
    ///
    /// Ties at the median are kept. A switch_on teacher on the paper base (round 2) completes
    /// 2–3 steps after it first touches the switch, yet first touches it at step 119–141 in
    /// the median success and after step 216–226 in a quarter of them: its slow successes
    /// teach wandering before the approach, and its students fail by not reaching the switch.
    /// The median adapts to the task and the teacher, as a fixed step limit would not. On
    /// the paper base it lifts round 1's students (4 seeds) from 0.557 / 0.790 / 0.645 to
    /// 0.887 / 0.910 / 0.885 strict on switch_on / drawer_close / door_left, and the paper
    /// configuration uses it.
    FastestHalf,
}

impl Selection {
    pub fn name(self) -> &'static str {
        match self {
            Selection::Strict => "strict",
            Selection::Progress => "progress",
            Selection::TargetFirst => "target-first",
            Selection::Direct => "direct",
            Selection::FastestHalf => "fastest-half",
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

/// The best progress of `rec` (a playtable episode) toward `task` and the frame where it was
/// first reached.
fn best_progress(task: Task, rec: &RecordedEpisode) -> (f32, usize) {
    let at = |t: usize| Snapshot {
        scene: SceneObs(
            rec.frame(t)[PROPRIO_DIM..]
                .try_into()
                .expect("a playtable frame ends with its scene state"),
        ),
        ..Default::default()
    };
    let start = at(0);
    let mut best = (f32::NEG_INFINITY, 0);
    for t in 0..rec.len() {
        let p = task.progress(&start, &at(t));
        if p > best.0 {
            best = (p, t);
        }
    }
    best
}

/// The rollouts of `task` that `rule` keeps, best first for [`Selection::Progress`], fastest
/// first for [`Selection::FastestHalf`] and in episode order otherwise; at most `top_k` when
/// given. `recorded` and `outcomes` are one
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
    for rec in recorded.iter().filter(|r| !r.is_empty()) {
        let Some(outcome) = outcomes.iter().find(|o| o.episode == rec.episode) else {
            continue;
        };
        let (best, best_frame) = best_progress(task, rec);
        let frames = match rule {
            Selection::Strict if outcome.success => rec.len(),
            Selection::TargetFirst if outcome.target_first => rec.len(),
            Selection::Direct if outcome.success && outcome.target_first => rec.len(),
            Selection::FastestHalf if outcome.success => rec.len(),
            Selection::Progress => (best_frame + after_best + 1).min(rec.len()),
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
    match rule {
        Selection::Progress => kept.sort_by(|(a, sa), (b, sb)| {
            b.best_progress
                .total_cmp(&a.best_progress)
                .then(sa.unwrap_or(usize::MAX).cmp(&sb.unwrap_or(usize::MAX)))
                .then(a.episode.cmp(&b.episode))
        }),
        Selection::FastestHalf => {
            kept.sort_by_key(|(k, steps)| (*steps, k.episode));
            // The lower median: of an even count, the last of the faster half.
            if let Some(&(_, median)) = kept.get(kept.len().saturating_sub(1) / 2) {
                kept.retain(|(_, steps)| *steps <= median);
            }
        }
        Selection::Strict | Selection::TargetFirst | Selection::Direct => {}
    }
    kept.truncate(top_k.unwrap_or(usize::MAX));
    kept.into_iter().map(|(k, _)| k).collect()
}

/// Copies of the kept rollouts, each cut to its kept frames (and the events inside them).
pub fn cut(recorded: &[RecordedEpisode], kept: &[Kept]) -> Vec<RecordedEpisode> {
    kept.iter()
        .filter_map(|k| {
            let rec = recorded.iter().find(|r| r.episode == k.episode)?;
            Some(rec.truncated(k.frames))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use disco_sim::{ACTION_DIM, SCENE_DIM};

    use super::*;
    use crate::rollout::StopReason;

    /// An episode of `drawer` positions (the drawer opening as it rises) and its outcome.
    fn episode(
        episode: u64,
        drawer: &[f32],
        success_at: Option<usize>,
    ) -> (RecordedEpisode, EpisodeOutcome) {
        let n = drawer.len();
        let mut rec = RecordedEpisode::new(episode, PROPRIO_DIM + SCENE_DIM, ACTION_DIM);
        for &d in drawer {
            let mut frame = [0.0; PROPRIO_DIM + SCENE_DIM];
            frame[PROPRIO_DIM + disco_sim::layout::DRAWER] = d;
            rec.obs.extend_from_slice(&frame);
        }
        rec.action = vec![0.0; n * ACTION_DIM];
        rec.chunk = (0..n as u32).collect();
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
    fn fastest_half_keeps_the_successes_at_or_under_the_median_fastest_first() {
        let drawer = [0.0, 0.13, 0.13, 0.13, 0.13, 0.13, 0.13];
        let (rec, out): (Vec<_>, Vec<_>) = [
            (0, Some(5)),
            (1, Some(1)),
            (2, None),
            (3, Some(3)),
            (4, Some(3)),
            (5, Some(6)),
        ]
        .into_iter()
        .map(|(e, at)| episode(e, &drawer, at))
        .unzip();
        let kept = |top_k| {
            select(
                Task::DrawerOpen,
                Selection::FastestHalf,
                top_k,
                0,
                &rec,
                &out,
            )
            .iter()
            .map(|k| (k.episode, k.frames))
            .collect::<Vec<_>>()
        };
        // Successes at 1, 3, 3, 5, 6 steps: the median is 3, both ties at it are kept.
        assert_eq!(kept(None), vec![(1, 7), (3, 7), (4, 7)]);
        assert_eq!(kept(Some(2)), vec![(1, 7), (3, 7)]);
        // Of an even count the faster half: 1, 3 of 1, 3, 5, 6 (episode 3 left out).
        let even: Vec<_> = out.iter().filter(|o| o.episode != 3).cloned().collect();
        let got: Vec<_> = select(
            Task::DrawerOpen,
            Selection::FastestHalf,
            None,
            0,
            &rec,
            &even,
        )
        .iter()
        .map(|k| k.episode)
        .collect();
        assert_eq!(got, vec![1, 4]);
        let none: Vec<_> = out.iter().filter(|o| !o.success).cloned().collect();
        assert!(select(
            Task::DrawerOpen,
            Selection::FastestHalf,
            None,
            0,
            &rec,
            &none
        )
        .is_empty());
    }

    #[test]
    fn cut_keeps_the_kept_frames_and_their_events() {
        let (mut rec, _) = cell();
        rec[1].events = vec![(0, "drawer_open"), (3, "button_on")];
        let kept = vec![Kept {
            episode: 1,
            frames: 2,
            success: true,
            best_progress: 0.1,
        }];
        let c = cut(&rec, &kept);
        assert_eq!(c.len(), 1);
        assert_eq!(
            (c[0].len(), c[0].obs.len()),
            (2, 2 * (PROPRIO_DIM + SCENE_DIM))
        );
        assert_eq!(c[0].events, vec![(0, "drawer_open")]);
    }
}
