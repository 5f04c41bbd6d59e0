//! The student acting in the playtable while the guided teacher labels what it visits.

use anyhow::{bail, Result};
use disco_sim::ACTION_DIM;
use rand_chacha::ChaCha8Rng;

use super::visits::Visits;
use crate::guidance::{set_newest_states, GuidedActor};
use crate::policy::DiffusionPolicy;
use crate::rollout::{push_executed, ChunkPolicy, ObsFrame};

/// A rollout actor that samples and executes the **student's** chunks (unguided, its own
/// executed length, as it is evaluated), and at every denoising step of every call asks the
/// teacher — the base policy steered by DynaGuide — for its ε' at the student's noisy chunk,
/// recording both in `visits`. The teacher never acts; it only labels.
pub(crate) struct MatchingActor<'a> {
    student: &'a DiffusionPolicy,
    teacher: &'a mut GuidedActor,
    visits: &'a mut Visits,
    /// The episode of each row of the coming call.
    episodes: Vec<u64>,
}

impl<'a> MatchingActor<'a> {
    /// Fails unless student and teacher share the configuration and normalizers (the
    /// student starts from the teacher's base policy), so ε targets mean the same in both.
    pub(crate) fn new(
        student: &'a DiffusionPolicy,
        teacher: &'a mut GuidedActor,
        visits: &'a mut Visits,
    ) -> Result<Self> {
        if student.config() != teacher.policy().config()
            || student.normalizers() != teacher.policy().normalizers()
        {
            bail!("the student and the teacher's policy differ in configuration or normalizers");
        }
        Ok(Self {
            student,
            teacher,
            visits,
            episodes: Vec::new(),
        })
    }
}

impl ChunkPolicy for MatchingActor<'_> {
    fn obs_horizon(&self) -> usize {
        self.student.config().n_obs_steps
    }

    fn executed_steps(&self) -> usize {
        self.student.config().n_action_steps
    }

    fn act(
        &mut self,
        obs: &[ObsFrame],
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<[f32; ACTION_DIM]>,
    ) -> Result<()> {
        let GuidedActor { base, guide, .. } = &mut *self.teacher;
        let policy = &base.policy;
        set_newest_states(guide, obs, self.student.config().n_obs_steps)?;
        let (visits, episodes) = (&mut *self.visits, &self.episodes);
        let chunks =
            self.student
                .sample_chunks_visited(obs.as_flattened(), rngs, &mut |x, t, cond| {
                    let target = policy.epsilon(x, t, cond, Some(&mut *guide));
                    visits.push(x, t, cond, target, episodes);
                });
        push_executed(&chunks, self.executed_steps(), out);
        Ok(())
    }

    fn rows_are_episodes(&mut self, episodes: &[u64]) {
        self.episodes.clear();
        self.episodes.extend_from_slice(episodes);
    }
}
