//! A loaded policy, steered by DynaGuide or not, as `disco.Policy` and `disco.DynaGuide`
//! answer LeRobot's `reset` / `select_action` / `predict_action_chunk`.
//!
//! On the playtable it is the policy `disco eval` rolls out (`disco::eval::SweepActor`, pointed at the
//! task, with the task's guidance presets); for another environment (a gymnasium environment
//! from Python) it is the plain or guided actor over that environment's frame, DynaGuide
//! aiming at the goal examples labelled with the task. Either runs under [`ActionSelector`],
//! which keeps each row's observation history and action queue as LeRobot's policies do. Row
//! `i` after `reset(seed, first_episode, rows)` draws its noise from the stream the rollout
//! engine gives episode `first_episode + i` of the cell seeded `seed`, so a gymnasium loop
//! over the same resets reproduces `disco eval`'s cell bit for bit.

use std::path::PathBuf;

use disco::guidance::{GuideSpec, Negatives, Steering, Strength};
use disco::rollout::{episode_rngs, ActionSelector, Policy};
use disco_nn::{ComputeDevice, WeightPrecision};
use disco_sim::Task;
use numpy::ndarray::{Array2, Array3};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::errors::{bad_value, check_finite, failed};
use disco::deploy::{self, Meta, Target};

/// DynaGuide's settings as `disco.DynaGuide` passes them; what is None takes the task's
/// preset, exactly as the command line's flags left out do.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
pub struct GuideArgs {
    dynamics: PathBuf,
    examples: PathBuf,
    scale: Option<f32>,
    target_rms: Option<f32>,
    alpha: Option<f32>,
    repeats: Option<usize>,
    /// Behaviours steered away from; `all_other_negatives` steers away from every other one.
    negatives: Vec<String>,
    all_other_negatives: bool,
    max_examples: Option<usize>,
}

impl GuideArgs {
    pub fn steering(&self) -> PyResult<Steering> {
        if self.scale.is_some() && self.target_rms.is_some() {
            return Err(bad_value("give scale or target_rms, not both"));
        }
        if self.all_other_negatives && !self.negatives.is_empty() {
            return Err(bad_value("give negatives or all_other_negatives, not both"));
        }
        let negatives = if self.all_other_negatives {
            Negatives::AllOthers
        } else {
            Negatives::Listed(self.negatives.clone())
        };
        let spec = GuideSpec::new(&self.dynamics, &self.examples)
            .with_strength(Strength::from_options(self.scale, self.target_rms))
            .and_then(|s| match self.max_examples {
                Some(n) => s.with_max_examples(n),
                None => Ok(s),
            })
            .and_then(|s| {
                s.with_negatives(negatives)
                    .with_overrides(self.alpha, self.repeats)
            })
            .map_err(|e| bad_value(e.to_string()))?;
        Ok(Steering::DynaGuide(spec))
    }
}

/// Where a policy loaded from Python runs, how it is steered and on which device: the
/// playtable (with `task` told to a task-conditioned policy) or another environment's frame
/// (`task` the goal examples' label, `proprio_dim` its `observation.state` width), DynaGuide
/// when `guide` is given (which needs a task).
/// `weights=` as a [`WeightPrecision`], a bad value named.
pub fn weight_precision(weights: &str) -> PyResult<WeightPrecision> {
    weights
        .parse()
        .map_err(|e: String| bad_value(format!("weights={weights:?}: {e}")))
}

pub fn loading(
    task: Option<&str>,
    guide: Option<&GuideArgs>,
    playtable: bool,
    proprio_dim: Option<usize>,
    device: &str,
) -> PyResult<(Target, Steering, ComputeDevice)> {
    let target = if playtable {
        let task = task
            .map(|t| t.parse::<Task>().map_err(|e| bad_value(e.to_string())))
            .transpose()?;
        Target::Playtable(task)
    } else {
        Target::Other {
            task: task.map(str::to_string),
            proprio_dim,
        }
    };
    let steering = match guide {
        None => Steering::None,
        Some(_) if task.is_none() => {
            return Err(bad_value("DynaGuide steers towards a task: give task="))
        }
        Some(g) => g.steering()?,
    };
    let device: ComputeDevice = device
        .parse()
        .map_err(|e: disco_nn::DeviceError| bad_value(e.to_string()))?;
    Ok((target, steering, device))
}

/// DynaGuide's settings as the stages' `steering` field (JSON), checked as the command line
/// checks its guidance flags.
#[pyfunction]
pub fn steering_spec(guide: GuideArgs) -> PyResult<String> {
    Ok(serde_json::to_string(&guide.steering()?).expect("a steering serializes"))
}

/// One loaded policy stepped for a batch of environments.
#[pyclass(module = "disco._disco")]
pub struct PolicyCore {
    selector: ActionSelector<Box<dyn Policy + Send + Sync>>,
    meta: Meta,
    task: Option<String>,
    /// Rows of the current episode batch (0 before the first reset).
    rows: usize,
}

#[pymethods]
impl PolicyCore {
    /// Loads the policy at `path` (a run directory or a checkpoint sidecar), steered by
    /// DynaGuide towards `task` when `guide` is given. On the playtable (`playtable`) a
    /// task-conditioned policy is told `task` too; elsewhere `task` is the goal examples'
    /// label and `proprio_dim` the width of `observation.state` in the frame.
    #[new]
    #[pyo3(signature = (path, task = None, guide = None, executed_steps = None, device = "cpu", playtable = true, proprio_dim = None, weights = "f32"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        task: Option<String>,
        guide: Option<GuideArgs>,
        executed_steps: Option<usize>,
        device: &str,
        playtable: bool,
        proprio_dim: Option<usize>,
        weights: &str,
    ) -> PyResult<Self> {
        let weights = weight_precision(weights)?;
        let (target, steering, device) = loading(
            task.as_deref(),
            guide.as_ref(),
            playtable,
            proprio_dim,
            device,
        )?;
        let (selector, meta) = py
            .detach(|| -> anyhow::Result<_> {
                let device = device.device()?;
                let loaded =
                    deploy::load(&path, &target, &steering, executed_steps, weights, &device)?;
                let m = &loaded.meta;
                let selector = ActionSelector::new(loaded.policy, m.obs_dim, m.action_dim)?;
                Ok((selector, loaded.meta))
            })
            .map_err(failed)?;
        Ok(Self {
            selector,
            meta,
            task,
            rows: 0,
        })
    }

    /// Starts a new episode in `rows` rows: row `i` is episode `first_episode + i` of the cell
    /// seeded `seed` (its noise stream), with an empty history and action queue.
    fn reset(&mut self, seed: u64, first_episode: u64, rows: usize) -> PyResult<()> {
        if rows == 0 {
            return Err(bad_value("reset for 0 rows: give at least 1"));
        }
        let rngs = (first_episode..first_episode + rows as u64)
            .map(|e| episode_rngs(seed, e).1)
            .collect();
        self.selector.reset(rngs, first_episode);
        self.rows = rows;
        Ok(())
    }

    /// Starts a new episode in row `row` alone (a vector environment's autoreset): episode
    /// `episode` of the cell seeded `seed`; the other rows go on.
    fn reset_row(&mut self, row: usize, seed: u64, episode: u64) -> PyResult<()> {
        if row >= self.rows {
            return Err(bad_value(format!(
                "row {row} is out of range for the {} rows of the last reset",
                self.rows
            )));
        }
        self.selector
            .reset_row(row, episode_rngs(seed, episode).1, episode)
            .map_err(failed)
    }

    /// The action each row executes now (`rows × 7`), given each row's current observation
    /// frame (`rows × 32`). A row whose queue is empty gets a new chunk; rows that need one
    /// share one batched call.
    fn select_action<'py>(
        &mut self,
        py: Python<'py>,
        obs: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let obs = self.checked(
            "observation",
            obs.as_array().iter().copied().collect(),
            obs.shape(),
            2,
        )?;
        let action_dim = self.meta.action_dim;
        let selector = &mut self.selector;
        let actions = py
            .detach(|| {
                let mut out = Vec::new();
                selector.select_action(&obs, &mut out).map(|_| out)
            })
            .map_err(failed)?;
        let rows = actions.len() / action_dim;
        let actions =
            Array2::from_shape_vec((rows, action_dim), actions).expect("one action per row");
        Ok(actions.into_pyarray(py))
    }

    /// The actions each row would execute from a chunk sampled for its observation history
    /// (`rows × n_obs_steps × 32`, oldest first): `rows × n_action_steps × 7`. Draws from the
    /// rows' noise streams but leaves their histories and queues as they are.
    fn predict_action_chunk<'py>(
        &mut self,
        py: Python<'py>,
        histories: PyReadonlyArray3<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let io = self.selector.policy().io();
        let shape = histories.shape().to_vec();
        let obs_dim = self.meta.obs_dim;
        if shape[1] != io.obs_horizon || shape[2] != obs_dim {
            return Err(bad_value(format!(
                "observation histories have shape {shape:?}; expected [{}, {}, {obs_dim}] (rows × n_obs_steps × observation)",
                self.rows, io.obs_horizon
            )));
        }
        let frames = self.checked(
            "observation history",
            histories.as_array().iter().copied().collect(),
            &shape,
            3,
        )?;
        let selector = &mut self.selector;
        let actions = py
            .detach(|| {
                let mut out = Vec::new();
                selector
                    .predict_action_chunk(&frames, &mut out)
                    .map(|_| out)
            })
            .map_err(failed)?;
        let action_dim = self.meta.action_dim;
        let chunk = Array3::from_shape_vec((self.rows, io.executed_steps, action_dim), actions)
            .expect("n_action_steps actions per row");
        Ok(chunk.into_pyarray(py))
    }

    /// Observation frames the policy is conditioned on (LeRobot's `n_obs_steps`).
    #[getter]
    fn n_obs_steps(&self) -> usize {
        self.selector.policy().io().obs_horizon
    }

    /// Actions executed from each chunk (LeRobot's `n_action_steps`).
    #[getter]
    fn n_action_steps(&self) -> usize {
        self.selector.policy().io().executed_steps
    }

    /// Steps of each sampled chunk (LeRobot's `horizon`).
    #[getter]
    fn horizon(&self) -> usize {
        self.meta.horizon
    }

    #[getter]
    fn rows(&self) -> usize {
        self.rows
    }

    #[getter]
    fn task(&self) -> Option<&str> {
        self.task.as_deref()
    }

    /// The policy's name in reports (`RUN` or `RUN+dynaguide`).
    #[getter]
    fn label(&self) -> &str {
        &self.meta.label
    }

    /// The checkpoint sidecar loaded.
    #[getter]
    fn checkpoint(&self) -> PathBuf {
        self.meta.key.sidecar.clone()
    }

    /// The training step of the checkpoint.
    #[getter]
    fn step(&self) -> u64 {
        self.meta.step
    }

    /// SHA-256 of the policy's inference tensors (what evaluation cells record).
    #[getter]
    fn digest(&self) -> Option<String> {
        self.meta.key.digest.clone()
    }

    #[getter]
    fn guided(&self) -> bool {
        self.meta.label.ends_with("+dynaguide")
    }

    /// Values of one observation frame.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.meta.obs_dim
    }

    /// Values of one action.
    #[getter]
    fn action_dim(&self) -> usize {
        self.meta.action_dim
    }
}

impl PolicyCore {
    /// `values` of an array of `shape` (rank `rank`, first axis the rows) checked: rows as
    /// many as the last reset gave, frames of the playtable's width, every value finite.
    fn checked(
        &self,
        what: &str,
        values: Vec<f32>,
        shape: &[usize],
        rank: usize,
    ) -> PyResult<Vec<f32>> {
        let obs_dim = self.meta.obs_dim;
        if self.rows == 0 {
            return Err(bad_value("the policy was never reset: call reset first"));
        }
        if shape.len() != rank || shape[0] != self.rows || shape[rank - 1] != obs_dim {
            return Err(bad_value(format!(
                "{what} has shape {shape:?}; expected {} rows of {obs_dim} values (the reset was for {} rows)",
                self.rows, self.rows
            )));
        }
        check_finite(what, &values, obs_dim)?;
        Ok(values)
    }
}

/// The whole chunks (`B × horizon × action_dim`) the state policy at `path` samples for the
/// observation histories `histories` (`B × n_obs_steps × obs_dim`, oldest first) from the
/// initial noise `noise` (`B × horizon × action_dim`): for comparing it with another
/// implementation given the same noise (`scripts/lerobot_roundtrip.py`).
#[pyfunction]
pub fn sample_from_noise<'py>(
    py: Python<'py>,
    path: PathBuf,
    histories: PyReadonlyArray3<'py, f32>,
    noise: PyReadonlyArray3<'py, f32>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let (h, n) = (histories.shape().to_vec(), noise.shape().to_vec());
    let obs: Vec<f32> = histories.as_array().iter().copied().collect();
    let noise: Vec<f32> = noise.as_array().iter().copied().collect();
    let chunks = py
        .detach(|| -> anyhow::Result<Vec<f32>> {
            let sidecar = disco::policy::checkpoint::resolve(&path)?;
            let policy = disco::policy::DiffusionPolicy::load(&sidecar, &disco_nn::cpu_device())?;
            let c = policy.config();
            anyhow::ensure!(
                h[0] == n[0]
                    && h[1..] == [c.n_obs_steps, c.obs_dim()]
                    && n[1..] == [c.horizon, c.action_dim()],
                "histories {h:?} and noise {n:?}: the policy takes [B, {}, {}] and [B, {}, {}]",
                c.n_obs_steps,
                c.obs_dim(),
                c.horizon,
                c.action_dim()
            );
            Ok(policy
                .sample_chunks_from_noise(&obs, noise)
                .values()
                .to_vec())
        })
        .map_err(failed)?;
    Ok(Array3::from_shape_vec((n[0], n[1], n[2]), chunks)
        .expect("one chunk per history")
        .into_pyarray(py))
}
