//! Sampling action chunks from a trained policy: DDIM over the EMA weights, batched, with no
//! autodiff tape, and an optional guidance term on ε (DynaGuide's hook).

use std::path::Path;

use anyhow::{bail, Context, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use disco_nn::burn;
use disco_nn::lora::{adapters, merge_adapters};
use disco_nn::{ConditionalUnet1D, DdimScheduler, WeightPrecision};
use rand::Rng;
use rand_distr::StandardNormal;

use super::checkpoint::{self, Loaded};
use super::config::PolicyConfig;
use super::data::Normalizers;
use super::obs_encoder::{image_tensor, push_unit_chw, ObsEncoder};

/// A steering term for the denoising loop (classifier guidance on ε, as DynaGuide applies it).
///
/// At every DDIM timestep `t` the sampler runs [`repeats`](Self::repeats) updates, each one
/// ```text
/// ε  = U-Net(x, t, obs)
/// ε' = ε − √(1 − ᾱ_t) · gradient(x, t)
/// x  ← DDIM(ε', t, x)          (t does not decrease between repeats)
/// ```
/// so `repeats() = 1` is plain classifier guidance and DynaGuide's M = 4 repeats each step.
pub trait Guidance {
    /// Updates per DDIM timestep (≥ 1).
    fn repeats(&self) -> usize;

    /// `∇ₓ G` at the current noisy chunk `sample` (`[B, horizon, action_dim]`, in the
    /// normalised action space the U-Net works in; [`DiffusionPolicy::normalizers`] maps it
    /// back), for train timestep `t`. Same shape as `sample`, on its device.
    fn gradient(&mut self, sample: &Tensor<3>, t: usize) -> Tensor<3>;
}

/// Sampled chunks: `[batch, horizon, action_dim]` row-major, in the dataset's action units.
///
/// Slot `k` of a chunk is the action for time `t − now_slot + k`, `t` being the time of the
/// newest observation given: slot [`now_slot`](Self::now_slot) (= `n_obs_steps − 1`, 1 by
/// default) is the action to execute now, slot 0 the one for `t − 1`.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionChunks {
    batch: usize,
    horizon: usize,
    action_dim: usize,
    now_slot: usize,
    values: Vec<f32>,
}

impl ActionChunks {
    pub fn batch(&self) -> usize {
        self.batch
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The slot of the current time step.
    pub fn now_slot(&self) -> usize {
        self.now_slot
    }

    /// All values, `[batch, horizon, action_dim]`.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// Chunk `b`: `horizon` actions of `action_dim` values.
    pub fn chunk(&self, b: usize) -> &[f32] {
        let n = self.horizon * self.action_dim;
        &self.values[b * n..(b + 1) * n]
    }

    /// The `n_steps` actions of chunk `b` to execute from now on: slots
    /// `now_slot .. now_slot + n_steps` (the reference's `action_pred[:, To−1 : To−1+Ta]`; 8 by
    /// default, 14 on DynaGuide's path), `n_steps × action_dim` values.
    ///
    /// # Panics
    /// If the slots run past the horizon.
    pub fn executed(&self, b: usize, n_steps: usize) -> &[f32] {
        assert!(
            self.now_slot + n_steps <= self.horizon,
            "{n_steps} actions from slot {} exceed the horizon {}",
            self.now_slot,
            self.horizon
        );
        let d = self.action_dim;
        &self.chunk(b)[self.now_slot * d..(self.now_slot + n_steps) * d]
    }

    /// Appends the `n_steps` executed actions of every chunk to `out`, chunk after chunk: what
    /// [`Policy::predict_action_chunk`](crate::rollout::Policy::predict_action_chunk) answers.
    pub fn push_executed(&self, n_steps: usize, out: &mut Vec<f32>) {
        for b in 0..self.batch {
            out.extend_from_slice(self.executed(b, n_steps));
        }
    }
}

/// A trained low-dim diffusion policy, ready to sample: EMA weights without autodiff (on the
/// device it was loaded onto), its normalizers and a DDIM scheduler.
#[derive(Debug)]
pub struct DiffusionPolicy {
    config: PolicyConfig,
    normalizers: Normalizers,
    unet: ConditionalUnet1D,
    scheduler: DdimScheduler,
    device: Device,
    step: u64,
    /// The current task's condition vector, for a task-conditioned policy ([`Self::set_task`]).
    task: Option<Vec<f32>>,
    /// Classifier-free guidance on the task condition ([`Self::set_goal_guidance`]); None:
    /// the conditioned prediction alone.
    goal_guidance: Option<f32>,
    /// An image policy's camera encoders (EMA weights).
    encoder: Option<ObsEncoder>,
}

impl DiffusionPolicy {
    /// Loads the newest checkpoint of a run directory, or the checkpoint whose sidecar
    /// (`checkpoints/step-N.json`) `path` names, onto `device`. The normalizers come from the
    /// checkpoint.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let sidecar_file = checkpoint::resolve(path.as_ref())?;
        let Loaded {
            sidecar,
            policy_weights,
        } = checkpoint::read_policy(&sidecar_file)?;
        let invalid = |e: String| anyhow::anyhow!("{}: {e}", sidecar_file.display());
        sidecar.policy.validate().map_err(invalid)?;
        let device = device.clone();
        let unet = checkpoint::network(
            &sidecar.policy,
            &policy_weights,
            &sidecar.unet_prefix,
            sidecar.key_naming,
            &device,
        )
        .with_context(|| format!("loading the policy weights of {}", sidecar_file.display()))?;
        let encoder = checkpoint::obs_encoder(&sidecar.policy, &policy_weights, &device)
            .with_context(|| {
                format!("loading the camera encoders of {}", sidecar_file.display())
            })?;
        Self::build(
            sidecar.policy,
            sidecar.normalizer,
            unet,
            encoder,
            sidecar.step,
        )
        .map_err(|e| invalid(e.to_string()))
    }

    /// A policy from its parts (`step`: training updates behind `unet`'s weights), checked
    /// for agreement: the configuration must validate, the network must have adapters exactly
    /// when the configuration says so, and the normalizers must fit its observation and action
    /// dimensions. The network computes on the device it was built on, with any adapters
    /// folded into its kernels (the same outputs, at a plain network's cost).
    pub fn new(
        config: PolicyConfig,
        normalizers: Normalizers,
        unet: ConditionalUnet1D,
        step: u64,
    ) -> Result<Self> {
        Self::build(config, normalizers, unet, None, step)
    }

    /// [`new`](Self::new) for either modality: an image policy needs its camera `encoder`,
    /// a state policy has none.
    pub(crate) fn build(
        config: PolicyConfig,
        normalizers: Normalizers,
        unet: ConditionalUnet1D,
        encoder: Option<ObsEncoder>,
        step: u64,
    ) -> Result<Self> {
        config.validate().map_err(anyhow::Error::msg)?;
        if encoder.is_some() == config.modality.cameras().is_empty() {
            bail!(
                "the policy's modality is {:?}, but it was given {} camera encoders",
                config.modality,
                if encoder.is_some() { "its" } else { "no" }
            );
        }
        if unet.config() != &config.unet {
            bail!("the network's configuration differs from the policy's");
        }
        if adapters(&unet).is_empty() != config.adapters.is_none() {
            bail!(
                "the policy's adapters are {:?}, the network's differ",
                config.adapters
            );
        }
        let unet = merge_adapters(unet);
        let device = unet.devices()[0].clone().inner();
        let n = &normalizers;
        if (n.obs.dim(), n.action.dim()) != (config.lowdim_dim(), config.action_dim()) {
            bail!(
                "normalizers are {}-D / {}-D for a {}-D / {}-D policy",
                n.obs.dim(),
                n.action.dim(),
                config.lowdim_dim(),
                config.action_dim()
            );
        }
        Ok(Self {
            scheduler: config.ddim.init(config.num_inference_steps),
            config,
            normalizers,
            unet,
            device,
            step,
            task: None,
            goal_guidance: None,
            encoder,
        })
    }

    /// Conditions every following sampling call on `task` — a no-op for a policy without a
    /// task condition; for one with, fails naming its tasks when `task` is not among them.
    pub fn set_task(&mut self, task: &str) -> Result<()> {
        let Some(c) = &self.config.task_condition else {
            return Ok(());
        };
        let v = c.vector(task).with_context(|| {
            format!(
                "the policy is conditioned on the tasks {:?}, not on {task}",
                c.tasks
            )
        })?;
        self.task = Some(v.to_vec());
        Ok(())
    }

    /// Conditions every following sampling call on a zero vector, no task at all: the
    /// no-goal control (for goal-demo embeddings, an observation at the middle of every
    /// normalised range; for task IDs, none set). Fails for a policy without a task condition.
    pub fn set_no_task(&mut self) -> Result<()> {
        let Some(c) = &self.config.task_condition else {
            anyhow::bail!("the policy is not task-conditioned: it cannot be shown no task");
        };
        self.task = Some(vec![0.0; c.width()]);
        Ok(())
    }

    /// Steers every following sampling call with classifier-free guidance on the task
    /// condition: ε = ε(no task) + `weight` · (ε(task) − ε(no task)), the unconditioned
    /// prediction from the zero condition ([`set_no_task`](Self::set_no_task)'s) in the same
    /// batched U-Net call. 1 is the conditioned prediction alone (no extra cost), 0 the
    /// unconditioned one, above 1 extrapolates towards the goal. Meaningful for a policy
    /// trained with condition dropout (`TrainConfig::condition_dropout`), which has learned
    /// the unconditioned prediction. Fails for a policy without a task condition or a weight
    /// that is negative or not finite.
    pub fn set_goal_guidance(&mut self, weight: f32) -> Result<()> {
        if self.config.task_condition.is_none() {
            bail!("the policy is not task-conditioned: goal guidance needs a task condition");
        }
        if !(weight.is_finite() && weight >= 0.0) {
            bail!("goal guidance weight {weight} must be finite and not negative");
        }
        self.goal_guidance = (weight != 1.0).then_some(weight);
        Ok(())
    }

    /// Stores the denoising network's convolution kernels in `precision` from now on
    /// ([`WeightPrecision`]: bf16 halves the bytes a batch-1 chunk reads, which bounds its
    /// time on a CPU). Fails off the CPU, where the kernels stay f32.
    pub fn set_weight_precision(&mut self, precision: WeightPrecision) -> Result<()> {
        if self.weight_precision() == precision {
            return Ok(());
        }
        self.unet = self.unet.clone().with_weight_precision(precision);
        if self.unet.weight_precision() != precision {
            bail!("{precision} weights need the CPU device (the fused kernels read them)");
        }
        Ok(())
    }

    /// How the denoising network's convolution kernels are stored.
    pub fn weight_precision(&self) -> WeightPrecision {
        self.unet.weight_precision()
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    pub fn normalizers(&self) -> &Normalizers {
        &self.normalizers
    }

    /// The denoising network (EMA weights, adapters folded in).
    pub fn unet(&self) -> &ConditionalUnet1D {
        &self.unet
    }

    /// An image policy's camera encoders (EMA weights); none for a state policy.
    pub fn obs_encoder(&self) -> Option<&ObsEncoder> {
        self.encoder.as_ref()
    }

    /// The device the policy computes on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Training updates behind the weights.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Samples one chunk per observation history.
    ///
    /// `obs` is `[B, n_obs_steps, obs_dim]` row-major in dataset units, oldest frame first
    /// (each row proprio then scene for the playtable; an [`crate::rollout::ObsBatch`]'s `frames`).
    /// Chunk `b`'s initial noise is drawn from `rngs[b]` alone, so a chunk depends on its own
    /// history and generator, not on the rest of the batch, and seeded generators repeat it.
    ///
    /// # Panics
    /// If `obs` is not `rngs.len()` histories (or `rngs` is empty).
    pub fn sample_chunks<R: Rng + ?Sized>(&self, obs: &[f32], rngs: &mut [&mut R]) -> ActionChunks {
        self.sample(obs, None, rngs, Denoising::default())
    }

    /// [`sample_chunks`](Self::sample_chunks) for an image policy: `lowdim` holds the
    /// histories' low-dim rows (`[B, n_obs_steps, L]` of the policy's `obs_features`, dataset
    /// units) and `images[c]` camera `c`'s frames of the same steps (`B · n_obs_steps` RGB
    /// frames back to back, row-major from the top-left, 3 bytes a pixel, at its encoder's
    /// size), in the policy's camera order. With `guidance`, it steers every denoising step
    /// as in [`sample_chunks_guided`](Self::sample_chunks_guided).
    ///
    /// # Panics
    /// For a state policy, or if a buffer does not hold `rngs.len()` histories.
    pub fn sample_chunks_with_images<R: Rng + ?Sized>(
        &self,
        lowdim: &[f32],
        images: &[&[u8]],
        rngs: &mut [&mut R],
        guidance: Option<&mut dyn Guidance>,
    ) -> ActionChunks {
        let steps = Denoising {
            guidance,
            visit: None,
        };
        self.sample(lowdim, Some(images), rngs, steps)
    }

    /// [`sample_chunks`](Self::sample_chunks) with `guidance` steering every denoising step.
    pub fn sample_chunks_guided<R: Rng + ?Sized>(
        &self,
        obs: &[f32],
        rngs: &mut [&mut R],
        guidance: &mut dyn Guidance,
    ) -> ActionChunks {
        let steps = Denoising {
            guidance: Some(guidance),
            visit: None,
        };
        self.sample(obs, None, rngs, steps)
    }

    /// [`sample_chunks`](Self::sample_chunks), calling `visit(x, t, cond)` before every
    /// denoising step with the noisy chunks `x` (`[B, horizon, A]`, normalised action space),
    /// the train timestep `t` and the normalised observation histories `cond` (`[B,
    /// n_obs_steps · obs_dim]`): the states a student's own sampler visits, where on-policy
    /// noise matching asks the teacher for its ε.
    pub fn sample_chunks_visited<R: Rng + ?Sized>(
        &self,
        obs: &[f32],
        rngs: &mut [&mut R],
        visit: &mut DenoisingVisitor<'_>,
    ) -> ActionChunks {
        let steps = Denoising {
            guidance: None,
            visit: Some(visit),
        };
        self.sample(obs, None, rngs, steps)
    }

    /// The ε the sampler steps with at noisy chunks `x` for train timestep `t` and normalised
    /// histories `cond`: the U-Net's prediction, less `√(1 − ᾱ_t) · guidance.gradient(x, t)`
    /// when guided (DynaGuide's ε').
    pub fn epsilon<G: Guidance + ?Sized>(
        &self,
        x: &Tensor<3>,
        t: usize,
        cond: &Tensor<2>,
        guidance: Option<&mut G>,
    ) -> Tensor<3> {
        let timestep = Tensor::<1>::from_data(TensorData::new(vec![t as f32], [1]), &self.device);
        let eps = match self.goal_guidance {
            None => self.unet.forward(x.clone(), timestep, Some(cond.clone())),
            Some(w) => self.goal_guided_epsilon(x, timestep, cond, w),
        };
        match guidance {
            None => eps,
            Some(g) => {
                let scale = (1.0 - self.scheduler.schedule().alphas_cumprod()[t]).sqrt();
                eps - g.gradient(x, t).mul_scalar(scale)
            }
        }
    }

    /// [`set_goal_guidance`](Self::set_goal_guidance)'s ε: the chunks under `cond` and under
    /// `cond` with its task columns (the last ones) zeroed, stacked into one U-Net call.
    fn goal_guided_epsilon(
        &self,
        x: &Tensor<3>,
        timestep: Tensor<1>,
        cond: &Tensor<2>,
        weight: f32,
    ) -> Tensor<3> {
        let [batch, width] = cond.dims();
        let task = self.config.condition_dim();
        let none = Tensor::cat(
            vec![
                cond.clone().narrow(1, 0, width - task),
                Tensor::zeros([batch, task], &self.device),
            ],
            1,
        );
        let both = self.unet.forward(
            Tensor::cat(vec![x.clone(), x.clone()], 0),
            timestep,
            Some(Tensor::cat(vec![cond.clone(), none], 0)),
        );
        let conditioned = both.clone().narrow(0, 0, batch);
        let unconditioned = both.narrow(0, batch, batch);
        unconditioned.clone() + (conditioned - unconditioned).mul_scalar(weight)
    }

    fn sample<R: Rng + ?Sized>(
        &self,
        obs: &[f32],
        images: Option<&[&[u8]]>,
        rngs: &mut [&mut R],
        steps: Denoising<'_>,
    ) -> ActionChunks {
        let c = &self.config;
        let row = c.n_obs_steps * c.lowdim_dim();
        let batch = rngs.len();
        assert!(
            batch > 0 && obs.len() == batch * row,
            "sample_chunks: {} values for {batch} histories of {} × {}",
            obs.len(),
            c.n_obs_steps,
            c.lowdim_dim()
        );
        let mut cond = obs.to_vec();
        self.normalizers.obs.normalize_in_place(&mut cond);
        let cond = match (&self.encoder, images) {
            (Some(encoder), Some(images)) => self.image_condition(encoder, cond, images, batch),
            (None, None) => self.state_condition(cond, batch),
            _ => panic!(
                "sample_chunks_with_images is for image policies, the other samplers for state ones"
            ),
        };
        let per_chunk = c.horizon * c.action_dim();
        let mut noise = Vec::with_capacity(batch * per_chunk);
        for rng in rngs.iter_mut() {
            noise.extend((0..per_chunk).map(|_| rng.sample::<f32, _>(StandardNormal)));
        }
        self.denoise_noise(cond, noise, steps)
    }

    /// The chunks a state policy samples for the histories `obs` (as in
    /// [`sample_chunks`](Self::sample_chunks)) from the given initial noise (`[B, horizon,
    /// action_dim]`, normalised action space) instead of noise it draws: how another
    /// implementation of the same network (LeRobot's) is compared with this one.
    ///
    /// # Panics
    /// For an image policy, or if `obs` and `noise` are not histories and chunks of one batch.
    pub fn sample_chunks_from_noise(&self, obs: &[f32], noise: Vec<f32>) -> ActionChunks {
        let c = &self.config;
        let batch = noise.len() / (c.horizon * c.action_dim());
        assert!(
            self.encoder.is_none() && obs.len() == batch * c.n_obs_steps * c.lowdim_dim(),
            "sample_chunks_from_noise: a state policy's {batch} histories and chunks"
        );
        let mut cond = obs.to_vec();
        self.normalizers.obs.normalize_in_place(&mut cond);
        let cond = self.state_condition(cond, batch);
        self.denoise_noise(cond, noise, Denoising::default())
    }

    /// Denoises the initial chunks `noise` under the condition `cond` and unnormalises them.
    fn denoise_noise(
        &self,
        cond: Tensor<2>,
        noise: Vec<f32>,
        steps: Denoising<'_>,
    ) -> ActionChunks {
        let c = &self.config;
        let batch = noise.len() / (c.horizon * c.action_dim());
        let shape = [batch, c.horizon, c.action_dim()];
        let x = Tensor::<3>::from_data(TensorData::new(noise, shape), &self.device);
        let x = self.denoise(x, cond, steps);
        let mut values = x
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("float actions");
        self.normalizers.action.unnormalize_in_place(&mut values);
        self.pin_constant_actions(&mut values);
        ActionChunks {
            batch,
            horizon: c.horizon,
            action_dim: c.action_dim(),
            now_slot: c.now_slot(),
            values,
        }
    }

    /// The U-Net's condition for a state policy: the normalised histories `cond` (`[batch,
    /// row]`), with the current task's vector appended for a task-conditioned one.
    fn state_condition(&self, cond: Vec<f32>, batch: usize) -> Tensor<2> {
        let row = cond.len() / batch;
        match &self.config.task_condition {
            None => Tensor::<2>::from_data(TensorData::new(cond, [batch, row]), &self.device),
            Some(_) => {
                let v = self
                    .task
                    .as_ref()
                    .expect("a task-conditioned policy samples after set_task");
                let rows: Vec<f32> = cond
                    .chunks_exact(row)
                    .flat_map(|history| history.iter().chain(v))
                    .copied()
                    .collect();
                Tensor::<2>::from_data(TensorData::new(rows, [batch, row + v.len()]), &self.device)
            }
        }
    }

    /// The U-Net's condition for an image policy: each camera's frames through its encoder
    /// beside the normalised low-dim rows `lowdim` (`[batch · To, L]`).
    fn image_condition(
        &self,
        encoder: &ObsEncoder,
        lowdim: Vec<f32>,
        images: &[&[u8]],
        batch: usize,
    ) -> Tensor<2> {
        let c = &self.config;
        let rows = batch * c.n_obs_steps;
        let cameras = c.modality.cameras();
        assert_eq!(
            images.len(),
            cameras.len(),
            "sample_chunks_with_images: {} image buffers for {} cameras",
            images.len(),
            cameras.len()
        );
        let tensors = cameras
            .iter()
            .zip(images)
            .map(|(camera, rgb)| {
                let (h, w) = (camera.encoder.height, camera.encoder.width);
                assert_eq!(
                    rgb.len(),
                    rows * h * w * 3,
                    "sample_chunks_with_images: {} bytes of camera {:?} for {rows} {w}×{h} frames",
                    rgb.len(),
                    camera.name
                );
                let mut values = Vec::with_capacity(rgb.len());
                for frame in rgb.chunks_exact(h * w * 3) {
                    push_unit_chw(frame, &mut values);
                }
                image_tensor(values, h, w, &self.device)
            })
            .collect();
        let width = lowdim.len() / rows;
        let lowdim = Tensor::<2>::from_data(TensorData::new(lowdim, [rows, width]), &self.device);
        encoder.condition(tensors, lowdim, batch)
    }

    /// Sets every action dimension that was constant in the training data to that constant.
    ///
    /// Deliberate difference from the reference, which returns the network's output there
    /// (`y + c` for a constant `c`): the network has to learn to reproduce pure noise in such a
    /// dimension, and while it is imperfect the residue becomes real motion. Scripted play
    /// never rolls or pitches the tool, and a base policy that emitted roll/pitch residue of
    /// up to 0.7 tilted the tool out of the data within 50 steps.
    fn pin_constant_actions(&self, values: &mut [f32]) {
        let dim = self.config.action_dim();
        for (j, value) in self.normalizers.action.constant_dims() {
            for row in values.chunks_exact_mut(dim) {
                row[j] = value;
            }
        }
    }

    /// The DDIM loop from noise `x` (see [`Guidance`] for the guided update).
    fn denoise(&self, mut x: Tensor<3>, cond: Tensor<2>, steps: Denoising<'_>) -> Tensor<3> {
        let Denoising {
            mut guidance,
            mut visit,
        } = steps;
        let repeats = guidance.as_ref().map_or(1, |g| g.repeats());
        assert!(repeats >= 1, "Guidance::repeats must be at least 1");
        for &t in self.scheduler.timesteps() {
            for _ in 0..repeats {
                if let Some(v) = visit.as_deref_mut() {
                    v(&x, t, &cond);
                }
                let eps = self.epsilon(&x, t, &cond, guidance.as_deref_mut());
                x = self.scheduler.step(eps, t, x);
            }
        }
        x
    }
}

/// What happens around the U-Net in one sampling call: an optional steering term and an
/// optional observer of the visited noisy chunks.
#[derive(Default)]
struct Denoising<'a> {
    guidance: Option<&'a mut dyn Guidance>,
    visit: Option<&'a mut DenoisingVisitor<'a>>,
}

/// Called with `(x, t, cond)` before each denoising step ([`DiffusionPolicy::sample_chunks_visited`]).
pub type DenoisingVisitor<'a> = dyn FnMut(&Tensor<3>, usize, &Tensor<2>) + 'a;

#[cfg(test)]
mod tests {
    use disco_nn::{cpu_device, LinearNormalizer};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::policy::{Preset, TaskCondition};

    /// A randomly initialised policy conditioned on two task IDs, its condition weights
    /// random too (not the zeros a student from the base starts with).
    fn conditioned() -> DiffusionPolicy {
        let config = Preset::Cpu
            .policy_with_history(4, 2, 2)
            .conditioned_on(TaskCondition::task_id(vec!["a".into(), "b".into()], false));
        let unit = |dim: usize| {
            let rows: Vec<f32> = [-1.0f32, 1.0].iter().flat_map(|&v| vec![v; dim]).collect();
            LinearNormalizer::fit_limits(&rows, dim)
        };
        let normalizers = Normalizers {
            obs: unit(4),
            action: unit(2),
        };
        let unet = config.unet.init(&cpu_device());
        DiffusionPolicy::new(config, normalizers, unet, 0).unwrap()
    }

    fn sample(policy: &DiffusionPolicy) -> Vec<f32> {
        let obs: Vec<f32> = (0..2 * 2 * 4).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut rngs: Vec<ChaCha8Rng> = (0..2).map(ChaCha8Rng::seed_from_u64).collect();
        let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
        policy.sample_chunks(&obs, &mut refs).values().to_vec()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn goal_guidance_interpolates_between_no_task_and_the_task() {
        let mut policy = conditioned();
        policy.set_task("a").unwrap();
        let task = sample(&policy);
        policy.set_no_task().unwrap();
        let none = sample(&policy);
        assert!(
            max_diff(&task, &none) > 1e-3,
            "the condition changes the chunks"
        );
        policy.set_task("a").unwrap();
        policy.set_goal_guidance(1.0).unwrap();
        assert_eq!(
            sample(&policy),
            task,
            "weight 1 is the conditioned sampler itself"
        );
        policy.set_goal_guidance(0.0).unwrap();
        assert!(
            max_diff(&sample(&policy), &none) < 1e-4,
            "weight 0 is the unconditioned one"
        );
        policy.set_goal_guidance(3.0).unwrap();
        let pushed = sample(&policy);
        assert!(max_diff(&pushed, &task) > 1e-3 && max_diff(&pushed, &none) > 1e-3);
        for bad in [-1.0, f32::NAN] {
            assert!(policy.set_goal_guidance(bad).is_err(), "{bad}");
        }
    }
}
