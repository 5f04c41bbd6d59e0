//! Training samples for the dynamics model: one per frame of the chosen episodes, each the
//! normalised current proprio and observation, the action chunk from that frame, and the
//! observation at the last frame of the frame's behaviour segment. The observation is the
//! normalised scene (state modality) or the static camera's cached DINOv2 patch tokens (image
//! modality, read from the [`TokenCache`] as they are: the reference's latents).
//!
//! **Chunk padding.** A chunk `a[t .. t+H]` that runs past the segment's end repeats the
//! segment's last action (the reference's training script hardcodes zero padding "for delta
//! control", but its released `…_padsame` checkpoint, and its guidance targets
//! `z_i = h(s_T, last action × H)`, use repeat padding). Repeating keeps every chunk inside the
//! action distribution the policy produces, and makes a segment's last training sample exactly
//! the query the guidance targets are made of.

use std::ops::Range;
use std::sync::Arc;

use anyhow::{bail, Result};
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::{Dataset, ACTION, OBS_ENV_STATE, OBS_STATE};
use disco_nn::burn;
use disco_nn::{DynamicsObservation, LinearNormalizer, Modality, TokenLayout};
use disco_sim::{scene_natural_ranges, SCENE_DIM};
use serde::{Deserialize, Serialize};

use crate::env::PLAYTABLE_ROBOT_TYPE;
use crate::visual::TokenCache;

/// The proprio, scene and action features of a play dataset.
pub const PROPRIO_FEATURE: &str = OBS_STATE;
pub const SCENE_FEATURE: &str = OBS_ENV_STATE;
pub const ACTION_FEATURE: &str = ACTION;

/// The dynamics model's "limits" normalizers, fitted on the training episodes' frames and
/// stored in every checkpoint (never refitted at load): proprio and action, and the scene for
/// the state modality (the image modality's patch tokens are used raw, as the reference's).
///
/// **The scene normalizer has a floor** (a deliberate difference; the reference's latents are
/// image features and need none): each dimension is normalised over at least its
/// [`scene_natural_ranges`] range. Plain "limits" stretch block roll and pitch, which wobble
/// by a few hundredths of a radian, ×35–60 into [−1, 1]; that noise then dominated both the
/// training loss and the guidance distance, whose targets are this normalised space.
///
/// `action` is fitted the same way as the diffusion policy's action normalizer, so on the same
/// dataset and split the two coincide and the policy's normalised chunks are already in this
/// model's action space; [`super::ActionMap`] converts when they differ.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsNormalizers {
    pub proprio: LinearNormalizer,
    /// The scene's (state modality only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<LinearNormalizer>,
    pub action: LinearNormalizer,
}

impl DynamicsNormalizers {
    /// Fits them on the frames of `episodes` for a model of `modality`; the playtable's scene
    /// gets its natural ranges as a floor (a 24-D scene of a playtable dataset).
    pub fn fit(dataset: &Dataset, episodes: &[usize], modality: Modality) -> Result<Self> {
        let rows = |name: &str| -> Result<(Vec<f32>, usize)> {
            let view = dataset.require_f32(name)?;
            let dim = view.dim();
            let mut rows = Vec::new();
            for &e in episodes {
                let ep = episode(dataset, e)?;
                rows.extend_from_slice(&view.values[ep.start * dim..ep.end * dim]);
            }
            if rows.is_empty() {
                bail!(
                    "{}: the training episodes have no frames",
                    dataset.root().display()
                );
            }
            Ok((rows, dim))
        };
        let limits = |name: &str| -> Result<LinearNormalizer> {
            let (rows, dim) = rows(name)?;
            Ok(LinearNormalizer::fit_limits(&rows, dim))
        };
        let scene = match modality {
            Modality::Image { .. } => None,
            Modality::State => {
                let (scene, dim) = rows(SCENE_FEATURE)?;
                Some(match scene_floor(dataset, dim) {
                    Some(natural) => {
                        LinearNormalizer::fit_limits_with_min_range(&scene, dim, &natural)
                    }
                    None => LinearNormalizer::fit_limits(&scene, dim),
                })
            }
        };
        Ok(Self {
            proprio: limits(PROPRIO_FEATURE)?,
            scene,
            action: limits(ACTION_FEATURE)?,
        })
    }

    /// The scene normalizer, which only state-modality models have.
    pub fn scene(&self) -> Result<&LinearNormalizer> {
        self.scene.as_ref().ok_or_else(|| {
            anyhow::anyhow!(
                "an image-modality dynamics model has no scene normalizer (it reads patch tokens)"
            )
        })
    }
}

/// The floor of the scene normalizer: the playtable's natural ranges when `dataset` holds the
/// playtable's `dim`-wide scene (24-D, and a playtable robot type or none, as datasets written
/// before the type was recorded); none for another environment's, whose scene is normalised by
/// its plain limits.
fn scene_floor(dataset: &Dataset, dim: usize) -> Option<[f32; SCENE_DIM]> {
    let natural = scene_natural_ranges();
    let robot = dataset.spec().robot_type.as_deref();
    let playtable = dim == natural.len() && robot.is_none_or(|r| r == PLAYTABLE_ROBOT_TYPE);
    playtable.then_some(natural)
}

/// The `train` and `heldout` episodes of a play dataset's split file (written by `disco play`):
/// disco-data's typed split file, [`disco_data::EpisodeSplit`] (`Split::read(root)`).
pub use disco_data::EpisodeSplit as Split;

fn episode(dataset: &Dataset, e: usize) -> Result<Range<usize>> {
    match dataset.episodes().get(e) {
        Some(ep) => Ok(ep.frames()),
        None => bail!(
            "{}: episode {e} does not exist ({} episodes)",
            dataset.root().display(),
            dataset.num_episodes()
        ),
    }
}

/// One sample: a frame and the last frame of its segment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Sample {
    frame: usize,
    last: usize,
}

/// Host buffers of one batch, row-major: `proprio [B, P]`, `observation [B, O]`,
/// `actions [B, H, A]`, `target [B, O]`, where `O` is the layout's prediction width (the
/// normalised scene, or the flattened patch tokens).
#[derive(Clone, Debug, Default)]
pub struct HostBatch {
    pub proprio: Vec<f32>,
    pub observation: Vec<f32>,
    pub actions: Vec<f32>,
    pub target: Vec<f32>,
    /// Raw bytes of cached tokens on their way to `observation` and `target`.
    scratch: Vec<u8>,
}

impl HostBatch {
    /// The batch's observations as the model's input on `device`: `[B, scene_dim]` scenes or
    /// `[B, patches, patch_width]` patch tokens, as `layout` says.
    pub fn observation_input(&self, layout: &TokenLayout, device: &Device) -> DynamicsObservation {
        let values = self.observation.clone();
        let b = values.len() / layout.prediction_dim().max(1);
        match layout.modality {
            Modality::State => DynamicsObservation::Scene(Tensor::from_data(
                TensorData::new(values, [b, layout.scene_dim()]),
                device,
            )),
            Modality::Image {
                patches,
                patch_width,
            } => DynamicsObservation::Patches(Tensor::from_data(
                TensorData::new(values, [b, patches, patch_width]),
                device,
            )),
        }
    }

    fn clear(&mut self) {
        self.proprio.clear();
        self.observation.clear();
        self.actions.clear();
        self.target.clear();
    }
}

/// Where the samples' observations come from.
enum Observations {
    /// Every frame's normalised scene, row-major.
    Scene(Vec<f32>),
    /// The static camera's cached patch tokens.
    Tokens(Arc<TokenCache>),
}

/// The normalised frames of a dataset and the samples of some of its episodes.
pub struct DynamicsData {
    proprio: Vec<f32>,
    observations: Observations,
    actions: Vec<f32>,
    samples: Vec<Sample>,
    layout: TokenLayout,
}

impl DynamicsData {
    /// Every frame of `episodes` as a state-modality sample, normalised with `normalizers`.
    /// The dataset's features must have the layout's widths and every frame must lie in a
    /// behaviour segment.
    pub fn new(
        dataset: &Dataset,
        episodes: &[usize],
        normalizers: &DynamicsNormalizers,
        layout: &TokenLayout,
    ) -> Result<Self> {
        let scene = normalizers.scene()?;
        check_width(dataset, SCENE_FEATURE, layout.scene_dim(), scene.dim())?;
        let mut values = dataset.require_f32(SCENE_FEATURE)?.values.to_vec();
        scene.normalize_in_place(&mut values);
        Self::with_observations(
            dataset,
            episodes,
            normalizers,
            layout,
            Observations::Scene(values),
        )
    }

    /// Every frame of `episodes` as an image-modality sample, its observation and target the
    /// patch tokens in `cache` (the dataset's static camera), proprio and actions normalised
    /// with `normalizers`.
    pub fn with_tokens(
        dataset: &Dataset,
        episodes: &[usize],
        normalizers: &DynamicsNormalizers,
        layout: &TokenLayout,
        cache: Arc<TokenCache>,
    ) -> Result<Self> {
        let Modality::Image {
            patches,
            patch_width,
        } = layout.modality
        else {
            bail!("patch tokens for a state-modality dynamics model");
        };
        if (cache.patches(), cache.width(), cache.frames())
            != (patches, patch_width, dataset.num_frames())
        {
            bail!(
                "{}: {} frames of {} × {} tokens, but the dataset has {} frames and the model takes {patches} × {patch_width}",
                cache.file_path().display(),
                cache.frames(),
                cache.patches(),
                cache.width(),
                dataset.num_frames()
            );
        }
        Self::with_observations(
            dataset,
            episodes,
            normalizers,
            layout,
            Observations::Tokens(cache),
        )
    }

    fn with_observations(
        dataset: &Dataset,
        episodes: &[usize],
        normalizers: &DynamicsNormalizers,
        layout: &TokenLayout,
        observations: Observations,
    ) -> Result<Self> {
        let root = dataset.root().display();
        let features = [
            (
                PROPRIO_FEATURE,
                layout.proprio_dim,
                normalizers.proprio.dim(),
            ),
            (ACTION_FEATURE, layout.action_dim, normalizers.action.dim()),
        ];
        for (name, model_dim, norm_dim) in features {
            check_width(dataset, name, model_dim, norm_dim)?;
        }
        let normalized = |name: &str, normalizer: &LinearNormalizer| -> Result<Vec<f32>> {
            let mut values = dataset.require_f32(name)?.values.to_vec();
            normalizer.normalize_in_place(&mut values);
            Ok(values)
        };
        let mut samples = Vec::new();
        for &e in episodes {
            for frame in episode(dataset, e)? {
                let Some(segment) = dataset.segment_at(frame) else {
                    bail!(
                        "{root}: frame {frame} (episode {e}) is in no behaviour segment; the dynamics model needs segment labels"
                    );
                };
                samples.push(Sample {
                    frame,
                    last: segment.final_frame(),
                });
            }
        }
        if samples.is_empty() {
            bail!("{root}: episodes {episodes:?} have no frames");
        }
        Ok(Self {
            proprio: normalized(PROPRIO_FEATURE, &normalizers.proprio)?,
            observations,
            actions: normalized(ACTION_FEATURE, &normalizers.action)?,
            samples,
            layout: layout.clone(),
        })
    }

    /// Number of samples (frames).
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn layout(&self) -> &TokenLayout {
        &self.layout
    }

    /// Writes samples `ids` into `batch` (cleared first). Fails only if the token cache can
    /// no longer be read (it was checked when opened).
    pub fn fill(&self, ids: &[usize], batch: &mut HostBatch) -> Result<()> {
        batch.clear();
        let (p, s, a, h) = (
            self.layout.proprio_dim,
            self.layout.scene_dim(),
            self.layout.action_dim,
            self.layout.horizon,
        );
        for &id in ids {
            let Sample { frame, last } = self.samples[id];
            batch
                .proprio
                .extend_from_slice(&self.proprio[frame * p..(frame + 1) * p]);
            match &self.observations {
                Observations::Scene(scene) => {
                    batch
                        .observation
                        .extend_from_slice(&scene[frame * s..(frame + 1) * s]);
                    batch
                        .target
                        .extend_from_slice(&scene[last * s..(last + 1) * s]);
                }
                Observations::Tokens(cache) => {
                    cache.read_frame(frame, &mut batch.observation, &mut batch.scratch)?;
                    cache.read_frame(last, &mut batch.target, &mut batch.scratch)?;
                }
            }
            for k in 0..h {
                let f = (frame + k).min(last);
                batch
                    .actions
                    .extend_from_slice(&self.actions[f * a..(f + 1) * a]);
            }
        }
        Ok(())
    }
}

/// Fails unless the dataset's feature `name` is as wide as the model and its normalizer expect.
fn check_width(dataset: &Dataset, name: &str, model_dim: usize, norm_dim: usize) -> Result<()> {
    let dim = dataset.require_f32(name)?.dim();
    if dim != model_dim || dim != norm_dim {
        bail!(
            "{}: `{name}` is {dim}-D, but the dynamics model expects {model_dim} and its normalizer {norm_dim}",
            dataset.root().display()
        );
    }
    Ok(())
}

/// What a random stream of a dynamics run is for; each purpose has its own key.
#[derive(Clone, Copy, Debug)]
#[repr(u64)]
pub(super) enum Purpose {
    /// The sample permutation of one epoch.
    Shuffle = 1,
    /// Which samples of one update are noised, their timesteps and noise.
    Noise = 2,
    /// The dropout masks of one update.
    Dropout = 3,
}

impl crate::training::Purpose for Purpose {
    /// Its own, so a dynamics model and a policy trained with the same seed draw
    /// independently.
    const DOMAIN: [u8; 8] = *b"dynamics";
    const SHUFFLE: Self = Purpose::Shuffle;

    fn id(self) -> u64 {
        self as u64
    }
}
