//! A batch of playtable episodes stepped inside Rust: what `disco.PlaytableEnv` (one) and
//! `disco.PlaytableVectorEnv` (N, one call per step for the batch) are made of.
//!
//! Episodes reset exactly as `disco eval`'s: episode `e` of the cell seeded `s` starts from
//! the reset stream the rollout engine gives it ([`episode_rngs`]), and each step is judged
//! by the engine's own rules ([`EpisodeTrack`]): strict success ends it (`terminated`), so
//! does the early-stop rule when there is no success, and the horizon truncates it.

use disco::env::{CameraView, Environment, Playtable};
use disco::rollout::{episode_rngs, EpisodeTrack, StopReason, StopRule};
use disco_sim::render::Renderer;
use disco_sim::{EarlyStop, Task};
use numpy::ndarray::{Array2, Array4};
use numpy::{IntoPyArray, PyArray2, PyArray4, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use rayon::prelude::*;

use crate::errors::{bad_value, check_finite, failed};

/// One environment of the batch.
struct Slot {
    /// None until the first reset.
    env: Option<Playtable>,
    track: EpisodeTrack,
    episode: u64,
    renderer: Renderer,
}

impl Slot {
    fn reset(&mut self, task: Task, seed: u64, episode: u64) {
        self.env = Some(Playtable::reset(task, &mut episode_rngs(seed, episode).0));
        self.track = EpisodeTrack::default();
        self.episode = episode;
    }
}

/// `num_envs` playtable episodes of one task, stepped side by side.
#[pyclass(module = "disco._disco")]
pub struct Playtables {
    task: Task,
    rule: StopRule,
    slots: Vec<Slot>,
}

/// The names of every playtable task, in the order `disco` lists them.
#[pyfunction]
pub fn tasks() -> Vec<&'static str> {
    Task::ALL.iter().map(|t| t.name()).collect()
}

fn parse_task(name: &str) -> PyResult<Task> {
    name.parse::<Task>().map_err(|e| bad_value(e.to_string()))
}

impl Playtables {
    fn slot(&self, index: usize) -> PyResult<&Slot> {
        self.slots.get(index).ok_or_else(|| {
            bad_value(format!(
                "environment index {index} is out of range for {} environments",
                self.slots.len()
            ))
        })
    }

    fn env(&self, index: usize) -> PyResult<&Playtable> {
        self.slot(index)?.env.as_ref().ok_or_else(|| {
            bad_value(format!(
                "environment {index} was never reset: call reset first"
            ))
        })
    }

    fn observations_array(&self) -> PyResult<Array2<f32>> {
        let d = Playtable::SPEC.obs_dim();
        let mut obs = Array2::zeros((self.slots.len(), d));
        for (i, mut row) in obs.rows_mut().into_iter().enumerate() {
            self.env(i)?.observe(
                row.as_slice_mut()
                    .expect("rows of a standard array are contiguous"),
            );
        }
        Ok(obs)
    }
}

#[pymethods]
impl Playtables {
    #[new]
    #[pyo3(signature = (num_envs, task, early_stop = "first-motion", horizon = 400))]
    fn new(num_envs: usize, task: &str, early_stop: &str, horizon: usize) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(bad_value("num_envs 0: give at least 1"));
        }
        if horizon == 0 {
            return Err(bad_value("horizon 0: give at least 1 step"));
        }
        let early_stop = early_stop
            .parse::<EarlyStop>()
            .map_err(|e| bad_value(e.to_string()))?;
        Ok(Self {
            task: parse_task(task)?,
            rule: StopRule {
                horizon,
                early_stop,
                steps_after_success: 0,
            },
            slots: (0..num_envs)
                .map(|_| Slot {
                    env: None,
                    track: EpisodeTrack::default(),
                    episode: 0,
                    renderer: Renderer::default(),
                })
                .collect(),
        })
    }

    /// Starts episode `episode` of the cell seeded `seed` in environment `index`.
    fn reset(&mut self, index: usize, seed: u64, episode: u64) -> PyResult<()> {
        self.slot(index)?;
        let task = self.task;
        self.slots[index].reset(task, seed, episode);
        Ok(())
    }

    /// Starts episodes `first_episode + i` of the cell seeded `seed` in every environment `i`.
    fn reset_all(&mut self, py: Python<'_>, seed: u64, first_episode: u64) {
        let task = self.task;
        let slots = &mut self.slots;
        py.detach(|| {
            slots
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, s)| s.reset(task, seed, first_episode + i as u64));
        });
    }

    /// Asks a new task of every environment; it applies from each one's next reset.
    fn set_task(&mut self, task: &str) -> PyResult<()> {
        self.task = parse_task(task)?;
        Ok(())
    }

    /// Applies one action per environment (`num_envs × 7`, each clipped to [-1, 1] as
    /// CALVIN's action space) in parallel, to every environment whose episode still runs (an
    /// ended one is left as it is until its reset); returns the observations and, per environment,
    /// whether the task succeeded, whether the episode terminated (success, or the early-stop
    /// rule without success) and whether it was truncated at the horizon.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, Vec<bool>, Vec<bool>, Vec<bool>)> {
        let action_dim = Playtable::SPEC.action_dim;
        let shape = actions.shape();
        if shape != [self.slots.len(), action_dim] {
            return Err(bad_value(format!(
                "actions have shape {shape:?}; expected [{}, {action_dim}] (one action of {action_dim} values per environment)",
                self.slots.len()
            )));
        }
        let actions = actions.as_array().to_owned();
        let actions = actions.as_slice().expect("an owned array is contiguous");
        check_finite("action", actions, action_dim)?;
        for i in 0..self.slots.len() {
            self.env(i)?;
        }
        let rule = self.rule;
        let slots = &mut self.slots;
        py.detach(|| {
            slots
                .par_iter_mut()
                .zip(actions.par_chunks_exact(action_dim))
                .filter(|(s, _)| s.track.stop.is_none())
                .try_for_each(|(s, a)| -> anyhow::Result<()> {
                    let env = s.env.as_mut().expect("checked above");
                    env.step(a)?;
                    s.track.record_step(env, &rule);
                    Ok(())
                })
        })
        .map_err(failed)?;
        let obs = self.observations_array()?.into_pyarray(py);
        let success = self
            .slots
            .iter()
            .map(|s| s.track.success_step.is_some())
            .collect();
        let stop = |reasons: &[StopReason]| -> Vec<bool> {
            self.slots
                .iter()
                .map(|s| s.track.stop.is_some_and(|r| reasons.contains(&r)))
                .collect()
        };
        let terminated = stop(&[StopReason::Success, StopReason::EarlyStop]);
        let truncated = stop(&[StopReason::Horizon]);
        Ok((obs, success, terminated, truncated))
    }

    /// Every environment's current observation frame (`num_envs × 32`: the 8 proprio values,
    /// then the 24 scene values).
    fn observations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        Ok(self.observations_array()?.into_pyarray(py))
    }

    /// Every environment seen by `camera` (`static` or `gripper`) at `size` × `size` pixels:
    /// `num_envs × size × size × 3` RGB bytes, rendered in parallel.
    fn render<'py>(
        &mut self,
        py: Python<'py>,
        camera: &str,
        size: usize,
    ) -> PyResult<Bound<'py, PyArray4<u8>>> {
        let spec = Playtable::SPEC;
        if !(1..=1024).contains(&size) {
            return Err(bad_value(format!(
                "image size {size}: give 1 to 1024 pixels"
            )));
        }
        let view: CameraView = spec.camera(camera, size).ok_or_else(|| {
            bad_value(format!(
                "unknown camera {camera:?}: the playtable has {}",
                spec.cameras.join(", ")
            ))
        })?;
        for i in 0..self.slots.len() {
            self.env(i)?;
        }
        let mut rgb = Array4::<u8>::zeros((self.slots.len(), size, size, 3));
        let frames = rgb.as_slice_mut().expect("a new array is contiguous");
        let slots = &mut self.slots;
        py.detach(|| {
            frames
                .par_chunks_exact_mut(view.frame_len())
                .zip(slots.par_iter_mut())
                .for_each(|(frame, s)| {
                    let env = s.env.as_ref().expect("checked above");
                    env.render(view, &mut s.renderer, frame);
                });
        });
        Ok(rgb.into_pyarray(py))
    }

    /// What environment `index` has shown so far: its episode, steps, whether it succeeded
    /// (and at which step), its first event (name and step) and why it stopped (None while it
    /// runs).
    #[allow(clippy::type_complexity)]
    fn status(
        &self,
        index: usize,
    ) -> PyResult<(
        u64,
        usize,
        Option<usize>,
        Option<(String, usize)>,
        Option<&'static str>,
    )> {
        self.env(index)?;
        let s = self.slot(index)?;
        let first = s
            .track
            .first_event
            .as_ref()
            .map(|f| (f.event.to_string(), f.step));
        Ok((
            s.episode,
            s.track.steps,
            s.track.success_step,
            first,
            s.track.stop.map(|r| r.name()),
        ))
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    #[getter]
    fn task(&self) -> &'static str {
        self.task.name()
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.rule.horizon
    }

    #[getter]
    fn early_stop(&self) -> &'static str {
        self.rule.early_stop.name()
    }

    /// The observation features in frame order: `(name, start, end)` of each.
    #[staticmethod]
    fn features() -> Vec<(&'static str, usize, usize)> {
        let spec = Playtable::SPEC;
        spec.features
            .iter()
            .zip(spec.feature_ranges())
            .map(|(f, r)| (f.name, r.start, r.end))
            .collect()
    }

    #[staticmethod]
    fn cameras() -> Vec<&'static str> {
        Playtable::SPEC.cameras.to_vec()
    }

    /// Control steps per second (CALVIN's 30 Hz).
    #[staticmethod]
    fn fps() -> f32 {
        disco_sim::layout::CONTROL_HZ
    }

    #[staticmethod]
    fn action_dim() -> usize {
        Playtable::SPEC.action_dim
    }
}
