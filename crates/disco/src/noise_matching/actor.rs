//! The student acting in the playtable while the guided teacher labels what it visits.

use anyhow::{bail, Result};
use rand_chacha::ChaCha8Rng;

use super::visits::Visits;
use crate::guidance::GuidedActor;
use crate::policy::DiffusionPolicy;
use crate::rollout::{ObsBatch, Policy, PolicyIo};

/// A rollout actor that samples and executes the **student's** chunks (unguided, its own
/// executed length, as it is evaluated), and at every denoising step of every call asks the
/// teacher — the base policy steered by DynaGuide — for its ε' at the student's noisy chunk,
/// recording both in `visits`. The teacher never acts; it only labels.
pub(crate) struct MatchingActor<'a> {
    student: &'a DiffusionPolicy,
    teacher: &'a mut GuidedActor,
    visits: &'a mut Visits,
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
        })
    }
}

impl Policy for MatchingActor<'_> {
    fn io(&self) -> PolicyIo {
        let c = self.student.config();
        PolicyIo::state(c.n_obs_steps, c.n_action_steps)
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let GuidedActor {
            base,
            guide,
            states,
        } = &mut *self.teacher;
        let policy = &base.policy;
        states.set_on(guide, obs)?;
        let (visits, episodes) = (&mut *self.visits, obs.episodes);
        let chunks = self
            .student
            .sample_chunks_visited(obs.frames, rngs, &mut |x, t, cond| {
                let target = policy.epsilon(x, t, cond, Some(&mut *guide));
                visits.push(x, t, cond, target, episodes);
            });
        chunks.push_executed(self.student.config().n_action_steps, out);
        Ok(())
    }
}
