//! DynaGuide's latent dynamics model h(s, a): from the current observation and proprio state and
//! an action chunk, predict the observation at the end of the current behaviour segment.
//!
//! The architecture is the reference's `FinalStatePredictionDino` (DynaGuide
//! `core/dynamics_models.py`). One model type serves two observation modalities, chosen by
//! [`TokenLayout::modality`]:
//!
//! ```text
//! tokens = [obs_1 … obs_N, proprio, action] + pos_embedding               [B, N + 2, W]
//!   state: obs_i = Linear(dim_i → W)(normalised state slice of entity i)    N = entities
//!   image: obs_i = patch token i of the frozen encoder (DINOv2 ViT-S/14:   N = 256, width 384),
//!                  as it is when W equals its width (the reference), else Linear(384 → W)
//!   proprio  = Linear(proprio_dim → W)(normalised proprio)
//!   action   = Conv1d(action_dim → W/H, kernel 1) over the H-step chunk, flattened
//!              channel-major (index c·H + t) into one W-vector
//! out    = post-norm TransformerEncoder(tokens)                          [B, N + 2, W]
//! state: ŝ_end = concat_i Linear(W → dim_i)(out[:, i])                   [B, scene_dim]
//! image: ẑ_end = out[:, :N] (or Linear(W → 384) of it)                   [B, 256, 384]
//! ```
//!
//! The state modality works in the normalised spaces of the training data (limits normalizers,
//! fitted and stored by the trainer); the image modality predicts the encoder's raw patch tokens,
//! as the reference (whose guidance distance is over the flattened 256 × 384 prediction). The
//! prediction is differentiable in the action chunk, which is what DynaGuide's guidance needs
//! (∇ w.r.t. the noisy chunk).
//!
//! **Observation tokens.** [`DynamicsModel::observation_tokens`] embeds an observation (scene or
//! patches) into its `[B, N, W]` tokens, [`DynamicsModel::encode`] runs any observation tokens
//! with the proprio and action tokens through the encoder, and [`DynamicsModel::decode`] reads
//! the flattened prediction back. The split is what lets guidance embed an observation once per
//! policy query and reuse it for every denoising step: only the action token changes.
//!
//! Weight keys follow the reference where the parts are shared (`action_embedder.patch_embed`,
//! `proprio_embedder`, `pos_embedding` `[1, N + 2, W]`, `state_decoder_transformer.layers.{i}`
//! in `nn.TransformerEncoderLayer` naming), so an image model of the paper's width has exactly
//! the reference's tensors (less its unused `action_embedder.out_project` and the visualisation
//! decoder). The state modality's parts are `entity_embedders.{name}` and `entity_heads.{name}`;
//! an image model narrower than its patches adds `patch_embedder` and `patch_head`.

use std::ops::Range;

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::WeightsError;
use crate::keys::{join_key, keyed_tensors, load_keyed, KeyMapper, KeyNaming, KeyedModule, Layout};
use crate::seeded_init::{Init, SeededInit};
use crate::tensor_map::TensorMap;
use crate::transformer::{DropoutMasks, PostNormEncoder, PostNormEncoderShape};

/// One entity of the scene state: `dim` consecutive values of the scene vector.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SceneEntity {
    /// Its name, used in the weight keys (`entity_embedders.{name}`).
    pub name: String,
    /// How many scene values it has.
    pub dim: usize,
}

impl SceneEntity {
    pub fn new(name: impl Into<String>, dim: usize) -> Self {
        Self {
            name: name.into(),
            dim,
        }
    }
}

/// What a [`DynamicsModel`]'s observation tokens are, and so what it predicts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Modality {
    /// One token per scene entity ([`TokenLayout::entities`]); predicts the normalised scene.
    #[default]
    State,
    /// The patch tokens of a frozen image encoder (the reference's DINOv2 ViT-S/14 at 224 px:
    /// 256 patches of width 384); predicts the patch tokens at the segment's end.
    Image {
        /// Patch tokens per image.
        patches: usize,
        /// Their width (the encoder's).
        patch_width: usize,
    },
}

/// What the tokens are made of: the observation modality (for the state modality, the scene
/// entities in scene-vector order, tiling it), the proprio width, and the action chunk's shape.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TokenLayout {
    /// State or image observation tokens. Checkpoints from before the image modality have no
    /// such key and are state models.
    #[serde(default)]
    pub modality: Modality,
    /// The scene vector is these entities' values back to back, in this order (state modality;
    /// none for the image modality, which does not read the scene).
    pub entities: Vec<SceneEntity>,
    pub proprio_dim: usize,
    pub action_dim: usize,
    /// Actions per chunk (the reference's 16); must divide the width.
    pub horizon: usize,
}

impl TokenLayout {
    /// The playtable's layout: the CALVIN scene order (door, drawer, button, switch, bulb, LED:
    /// one value each; red, blue, pink block: xyz + euler each, 24 values in all), DiSCo's 8-D
    /// proprio, 7-D actions in chunks of 16.
    pub fn playtable() -> Self {
        let one = ["door", "drawer", "button", "switch", "bulb", "led"];
        let blocks = ["red_block", "blue_block", "pink_block"];
        let entities = one
            .iter()
            .map(|n| SceneEntity::new(*n, 1))
            .chain(blocks.iter().map(|n| SceneEntity::new(*n, 6)))
            .collect();
        Self {
            modality: Modality::State,
            entities,
            proprio_dim: 8,
            action_dim: 7,
            horizon: 16,
        }
    }

    /// The playtable's image layout: `patches` tokens of width `patch_width` from the static
    /// camera (256 × 384 for DINOv2 ViT-S/14 at 224 px), DiSCo's 8-D proprio (the reference's
    /// is CALVIN's 15-D `robot_obs`), 7-D actions in chunks of 16.
    pub fn playtable_image(patches: usize, patch_width: usize) -> Self {
        Self {
            modality: Modality::Image {
                patches,
                patch_width,
            },
            entities: Vec::new(),
            ..Self::playtable()
        }
    }

    /// Width of the scene vector (the sum of the entity widths; 0 for the image modality).
    pub fn scene_dim(&self) -> usize {
        self.entities.iter().map(|e| e.dim).sum()
    }

    /// Each entity's range in the scene vector.
    pub fn entity_ranges(&self) -> Vec<Range<usize>> {
        let mut start = 0;
        self.entities
            .iter()
            .map(|e| {
                start += e.dim;
                start - e.dim..start
            })
            .collect()
    }

    /// Observation tokens per sample: one per entity, or one per patch.
    pub fn num_observation_tokens(&self) -> usize {
        match self.modality {
            Modality::State => self.entities.len(),
            Modality::Image { patches, .. } => patches,
        }
    }

    /// Tokens per sample: the observation's, proprio, action.
    pub fn num_tokens(&self) -> usize {
        self.num_observation_tokens() + 2
    }

    /// Values of one flattened prediction (and of one flattened observation, which has the
    /// same form): the scene's, or `patches × patch_width` (98,304 for ViT-S/14).
    pub fn prediction_dim(&self) -> usize {
        match self.modality {
            Modality::State => self.scene_dim(),
            Modality::Image {
                patches,
                patch_width,
            } => patches * patch_width,
        }
    }
}

/// Configuration of a [`DynamicsModel`] (a burn `Config`: `with_*` builders and serde, so a
/// checkpoint stores it verbatim). The defaults are the reference's (= [`Self::paper`]).
#[derive(Config, Debug, PartialEq)]
pub struct DynamicsModelConfig {
    #[config(default = "TokenLayout::playtable()")]
    pub tokens: TokenLayout,
    /// Token width (`d_model`; the reference's 384, DINOv2-S's width).
    #[config(default = 384)]
    pub width: usize,
    /// Encoder layers.
    #[config(default = 6)]
    pub layers: usize,
    /// Attention heads.
    #[config(default = 8)]
    pub heads: usize,
    /// Feed-forward hidden width (PyTorch's default `dim_feedforward`).
    #[config(default = 2048)]
    pub feed_forward: usize,
    /// Dropout at every encoder site, in training only (PyTorch's default).
    #[config(default = 0.1)]
    pub dropout: f64,
}

impl DynamicsModelConfig {
    /// The reference's size: 6 layers, width 384, 8 heads, feed-forward 2048, dropout 0.1.
    pub fn paper() -> Self {
        Self::new()
    }

    /// A small model that trains on a CPU: 3 layers, width 128, 4 heads, feed-forward 512.
    pub fn cpu() -> Self {
        Self::new()
            .with_width(128)
            .with_layers(3)
            .with_heads(4)
            .with_feed_forward(512)
    }

    /// Checks the sizes against each other, so that a bad configuration fails with a message
    /// instead of a panic inside the model.
    pub fn validate(&self) -> Result<(), String> {
        let t = &self.tokens;
        if self.width == 0 || self.heads == 0 || self.feed_forward == 0 || self.layers == 0 {
            return Err(format!(
                "width {}, heads {}, feed_forward {} and layers {} must be positive",
                self.width, self.heads, self.feed_forward, self.layers
            ));
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(format!(
                "{} heads do not divide width {}",
                self.heads, self.width
            ));
        }
        if t.horizon == 0 || !self.width.is_multiple_of(t.horizon) {
            return Err(format!(
                "the action horizon {} does not divide width {} (the action token is width/horizon channels × horizon steps)",
                t.horizon, self.width
            ));
        }
        match t.modality {
            Modality::State => {
                if t.entities.is_empty() || t.entities.iter().any(|e| e.dim == 0) {
                    return Err(
                        "every scene entity needs at least one value, and there must be one".into(),
                    );
                }
            }
            Modality::Image {
                patches,
                patch_width,
            } => {
                if patches == 0 || patch_width == 0 {
                    return Err(format!(
                        "{patches} patches of width {patch_width}: both must be positive"
                    ));
                }
                if !t.entities.is_empty() {
                    return Err(format!(
                        "an image-modality layout has no scene entities, this one has {}",
                        t.entities.len()
                    ));
                }
            }
        }
        if t.proprio_dim == 0 || t.action_dim == 0 {
            return Err("proprio_dim and action_dim must be positive".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} is outside [0, 1)", self.dropout));
        }
        Ok(())
    }

    /// A freshly initialised model with PyTorch's initialisation (`nn.Linear`/`nn.Conv1d`
    /// defaults, `randn` positional embedding; the encoder as [`PostNormEncoder`]), every weight
    /// drawn from `seed` alone, lazily.
    ///
    /// # Panics
    /// If the configuration does not [`validate`](Self::validate).
    pub fn init(&self, device: &Device, seed: u64) -> DynamicsModel {
        if let Err(e) = self.validate() {
            panic!("DynamicsModelConfig: {e}");
        }
        let mut init = SeededInit::new(seed, device);
        let (w, t) = (self.width, &self.tokens);
        // In the state modality's order: the observation embedders first, the heads last.
        let entity_embedders = t.entities.iter().map(|e| init.linear(e.dim, w)).collect();
        let patch_embedder = self.projected_patch_width().map(|p| init.linear(p, w));
        let proprio_embedder = init.linear(t.proprio_dim, w);
        let channels = w / t.horizon;
        // nn.Conv1d's default: weight and bias U(±1/√(C_in·kernel)).
        let bound = 1.0 / (t.action_dim as f32).sqrt();
        let action_embedder = ActionEmbedding {
            weight: init.param([1, t.action_dim, channels], Init::Uniform(bound)),
            bias: init.param([channels], Init::Uniform(bound)),
        };
        let pos_embedding = init.param([1, t.num_tokens(), w], Init::Normal);
        let transformer = PostNormEncoderShape {
            width: w,
            layers: self.layers,
            heads: self.heads,
            feed_forward: self.feed_forward,
            dropout: self.dropout,
        }
        .init_with(&mut init, device);
        let entity_heads = t.entities.iter().map(|e| init.linear(w, e.dim)).collect();
        let patch_head = self.projected_patch_width().map(|p| init.linear(w, p));
        DynamicsModel {
            entity_embedders,
            patch_embedder,
            proprio_embedder,
            action_embedder,
            pos_embedding,
            transformer,
            entity_heads,
            patch_head,
            config: self.clone(),
        }
    }

    /// The patch width of an image model whose patches must be projected to and from the model
    /// width (none when they are equal, as in the reference, or for the state modality).
    fn projected_patch_width(&self) -> Option<usize> {
        match self.tokens.modality {
            Modality::Image { patch_width, .. } if patch_width != self.width => Some(patch_width),
            _ => None,
        }
    }
}

/// The observation a [`DynamicsModel`] predicts from, in its modality's form.
#[derive(Clone, Debug)]
pub enum DynamicsObservation {
    /// `[B, scene_dim]` normalised scene states (state modality).
    Scene(Tensor<2>),
    /// `[B, patches, patch_width]` patch tokens of the frozen encoder (image modality).
    Patches(Tensor<3>),
}

/// The reference's `ActionEmbedding`: `Conv1d(action_dim → C, kernel 1)` applied to every step
/// of the chunk, computed as one matrix product over all steps of the batch.
#[derive(Module, Debug)]
struct ActionEmbedding {
    /// `[1, action_dim, C]` (kernel-major; PyTorch's `[C, action_dim, 1]`).
    weight: Param<Tensor<3>>,
    bias: Param<Tensor<1>>,
}

impl ActionEmbedding {
    /// `[B, H, action_dim]` → `[B, C·H]`, element `c·H + t` being channel `c` at step `t`.
    fn forward(&self, actions: Tensor<3>) -> Tensor<2> {
        let [batch, horizon, dim] = actions.dims();
        let [_, _, channels] = self.weight.dims();
        let per_step = actions
            .reshape([batch * horizon, dim])
            .matmul(self.weight.val().reshape([dim, channels]))
            + self.bias.val().reshape([1, channels]);
        per_step
            .reshape([batch, horizon, channels])
            .swap_dims(1, 2)
            .reshape([batch, channels * horizon])
    }
}

impl KeyedModule for ActionEmbedding {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.weight = mapper.map(
            &join_key(prefix, "weight"),
            Layout::KernelMajor,
            self.weight,
        );
        self.bias = mapper.map(&join_key(prefix, "bias"), Layout::Same, self.bias);
        self
    }
}

/// DynaGuide's dynamics model h(s, a): predicts the observation at the end of the current
/// behaviour segment from the current observation and proprio and an action chunk. See the
/// module docs (in its source) for the two modalities.
///
/// [`observation_tokens`](Self::observation_tokens), [`encode`](Self::encode) and
/// [`decode`](Self::decode) are the parts; [`predict`](Self::predict) chains them. Weight keys:
/// `entity_embedders.{name}` (state), `patch_embedder` (image narrower than its patches),
/// `proprio_embedder`, `action_embedder.patch_embed`, `pos_embedding`,
/// `state_decoder_transformer.layers.{i}` (PyTorch `nn.TransformerEncoderLayer` names),
/// `entity_heads.{name}` (state), `patch_head` (image narrower than its patches).
#[derive(Module, Debug)]
pub struct DynamicsModel {
    entity_embedders: Vec<Linear>,
    /// `Linear(patch_width → width)` of an image model narrower than its patches.
    patch_embedder: Option<Linear>,
    proprio_embedder: Linear,
    /// Conv1d(action_dim → width/horizon, kernel 1): the reference's `ActionEmbedding.patch_embed`.
    action_embedder: ActionEmbedding,
    /// `[1, tokens, width]`, added to every sample's tokens.
    pos_embedding: Param<Tensor<3>>,
    transformer: PostNormEncoder,
    entity_heads: Vec<Linear>,
    /// `Linear(width → patch_width)` of an image model narrower than its patches.
    patch_head: Option<Linear>,
    #[module(skip)]
    config: DynamicsModelConfig,
}

impl DynamicsModel {
    /// A model with `config`'s shape and the weights in `tensors`, each looked up as `prefix` +
    /// its key (strict, as [`load_keyed`]: every key present, shaped right, none left over).
    pub fn from_tensors(
        config: &DynamicsModelConfig,
        tensors: &TensorMap,
        prefix: &str,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        // Parameters are lazy, so the random initialisation is never drawn.
        load_keyed(config.init(device, 0), tensors, prefix, KeyNaming::Original)
    }

    /// The weights on the host, under `prefix` + their keys (PyTorch layout).
    pub fn to_tensors(&self, prefix: &str) -> TensorMap {
        keyed_tensors(self, prefix)
    }

    pub fn config(&self) -> &DynamicsModelConfig {
        &self.config
    }

    /// State modality: the predicted normalised scene state at the end of the segment,
    /// `[B, scene_dim]`, with no dropout (evaluation, inference, guidance).
    ///
    /// - `scene`: `[B, scene_dim]` normalised current scene state;
    /// - `proprio`: `[B, proprio_dim]` normalised current proprio;
    /// - `actions`: `[B, horizon, action_dim]` normalised action chunk, possibly noisy.
    ///
    /// Differentiable in every input: give `actions` an autodiff device and `require_grad` for
    /// ∇ w.r.t. the chunk.
    ///
    /// # Panics
    /// On shapes that contradict the configuration, or for an image model.
    pub fn forward(&self, scene: Tensor<2>, proprio: Tensor<2>, actions: Tensor<3>) -> Tensor<2> {
        let observation = DynamicsObservation::Scene(scene);
        self.predict(observation, proprio, actions, &mut DropoutMasks::none())
    }

    /// Image modality: the predicted patch tokens at the end of the segment,
    /// `[B, patches, patch_width]`, from the current ones `patches` (same shape), with no
    /// dropout. Otherwise as [`forward`](Self::forward).
    ///
    /// # Panics
    /// On shapes that contradict the configuration, or for a state model.
    pub fn forward_image(
        &self,
        patches: Tensor<3>,
        proprio: Tensor<2>,
        actions: Tensor<3>,
    ) -> Tensor<3> {
        let dims = patches.dims();
        let observation = DynamicsObservation::Patches(patches);
        self.predict(observation, proprio, actions, &mut DropoutMasks::none())
            .reshape(dims)
    }

    /// The flattened prediction `[B, prediction_dim]` (the scene, or the patch tokens row-major)
    /// from `observation`, with `dropout` (none for inference; sampled for training).
    pub fn predict(
        &self,
        observation: DynamicsObservation,
        proprio: Tensor<2>,
        actions: Tensor<3>,
        dropout: &mut DropoutMasks,
    ) -> Tensor<2> {
        let tokens = self.observation_tokens(observation);
        self.decode(self.encode(tokens, proprio, actions, dropout))
    }

    /// The observation tokens `[B, N, width]`: each entity's embedding, or the patch tokens
    /// (projected to the width when it differs from theirs). They do not depend on the action
    /// chunk, so guidance computes them once per policy query.
    ///
    /// # Panics
    /// If the observation is not of the model's modality or shape.
    pub fn observation_tokens(&self, observation: DynamicsObservation) -> Tensor<3> {
        match (observation, self.config.tokens.modality) {
            (DynamicsObservation::Scene(scene), Modality::State) => self.scene_tokens(scene),
            (
                DynamicsObservation::Patches(patches),
                Modality::Image {
                    patches: n,
                    patch_width,
                },
            ) => {
                let [_, got_n, got_w] = patches.dims();
                assert_eq!(
                    (got_n, got_w),
                    (n, patch_width),
                    "DynamicsModel: {got_n} patch tokens of width {got_w} for a model of {n} × {patch_width}"
                );
                match &self.patch_embedder {
                    Some(embed) => embed.forward(patches),
                    None => patches,
                }
            }
            (observation, modality) => panic!(
                "DynamicsModel: a {} observation for a {modality:?} model",
                match observation {
                    DynamicsObservation::Scene(_) => "scene",
                    DynamicsObservation::Patches(_) => "patch-token",
                }
            ),
        }
    }

    /// The entity tokens `[B, entities, width]` of a normalised scene `[B, scene_dim]`.
    fn scene_tokens(&self, scene: Tensor<2>) -> Tensor<3> {
        let layout = &self.config.tokens;
        let [batch, dim] = scene.dims();
        assert_eq!(
            dim,
            layout.scene_dim(),
            "DynamicsModel: scene has {dim} values, the layout {}",
            layout.scene_dim()
        );
        let tokens = layout
            .entity_ranges()
            .into_iter()
            .zip(&self.entity_embedders)
            .map(|(range, embed)| {
                embed
                    .forward(scene.clone().slice([0..batch, range]))
                    .unsqueeze_dim::<3>(1)
            })
            .collect();
        Tensor::cat(tokens, 1)
    }

    /// The action token `[B, width]` of a chunk `[B, horizon, action_dim]`: the kernel-1
    /// convolution per step, flattened channel-major (element `c·horizon + t` is channel `c` at
    /// step `t`), as the reference's `rearrange("b d t -> b 1 (d t)")`.
    pub fn action_token(&self, actions: Tensor<3>) -> Tensor<2> {
        let layout = &self.config.tokens;
        let [_, horizon, dim] = actions.dims();
        assert_eq!(
            [horizon, dim],
            [layout.horizon, layout.action_dim],
            "DynamicsModel: action chunk shape"
        );
        self.action_embedder.forward(actions)
    }

    /// The modality-independent core: observation tokens `[B, N, width]`, then the proprio and
    /// action tokens, plus the positional embedding, through the encoder; returns the outputs at
    /// the `N` observation positions, `[B, N, width]`.
    ///
    /// # Panics
    /// If `N + 2` is not the positional embedding's length or a shape is off.
    pub fn encode(
        &self,
        observation: Tensor<3>,
        proprio: Tensor<2>,
        actions: Tensor<3>,
        dropout: &mut DropoutMasks,
    ) -> Tensor<3> {
        let [batch, n_obs, width] = observation.dims();
        let [_, n_tokens, _] = self.pos_embedding.lazy_shape().dims();
        assert_eq!(
            (n_obs + 2, width),
            (n_tokens, self.config.width),
            "DynamicsModel: {n_obs} observation tokens of width {width} for a positional embedding of {n_tokens} × {}",
            self.config.width
        );
        assert_eq!(
            proprio.dims(),
            [batch, self.config.tokens.proprio_dim],
            "DynamicsModel: proprio shape"
        );
        let proprio = self.proprio_embedder.forward(proprio).unsqueeze_dim::<3>(1);
        let action = self.action_token(actions).unsqueeze_dim::<3>(1);
        let tokens = Tensor::cat(vec![observation, proprio, action], 1) + self.pos_embedding.val();
        self.transformer
            .forward(tokens, dropout)
            .slice([0..batch, 0..n_obs, 0..width])
    }

    /// The flattened prediction `[B, prediction_dim]` read from the observation positions'
    /// outputs `[B, N, width]`: the scene from the entity heads, or the patch tokens row-major
    /// (through the patch head when the model is narrower than its patches).
    pub fn decode(&self, outputs: Tensor<3>) -> Tensor<2> {
        match self.config.tokens.modality {
            Modality::State => self.decode_scene(outputs),
            Modality::Image { .. } => {
                let patches = match &self.patch_head {
                    Some(head) => head.forward(outputs),
                    None => outputs,
                };
                let [batch, n, width] = patches.dims();
                patches.reshape([batch, n * width])
            }
        }
    }

    /// The scene `[B, scene_dim]` read from the entity positions' outputs `[B, entities, width]`.
    fn decode_scene(&self, outputs: Tensor<3>) -> Tensor<2> {
        let [batch, n, width] = outputs.dims();
        assert_eq!(
            n,
            self.entity_heads.len(),
            "DynamicsModel: one output per entity"
        );
        let parts = self
            .entity_heads
            .iter()
            .enumerate()
            .map(|(i, head)| {
                head.forward(
                    outputs
                        .clone()
                        .slice([0..batch, i..i + 1, 0..width])
                        .reshape([batch, width]),
                )
            })
            .collect();
        Tensor::cat(parts, 1)
    }
}

impl KeyedModule for DynamicsModel {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        let names: Vec<String> = self
            .config
            .tokens
            .entities
            .iter()
            .map(|e| e.name.clone())
            .collect();
        let keyed = |layers: Vec<Linear>, group: &str, mapper: &mut M| -> Vec<Linear> {
            layers
                .into_iter()
                .zip(&names)
                .map(|(l, name)| l.map_keys(&join_key(prefix, &format!("{group}.{name}")), mapper))
                .collect()
        };
        self.entity_embedders = keyed(self.entity_embedders, "entity_embedders", mapper);
        self.patch_embedder = self
            .patch_embedder
            .map(|l| l.map_keys(&join_key(prefix, "patch_embedder"), mapper));
        self.proprio_embedder = self
            .proprio_embedder
            .map_keys(&join_key(prefix, "proprio_embedder"), mapper);
        self.action_embedder = self
            .action_embedder
            .map_keys(&join_key(prefix, "action_embedder.patch_embed"), mapper);
        self.pos_embedding = mapper.map(
            &join_key(prefix, "pos_embedding"),
            Layout::Same,
            self.pos_embedding,
        );
        self.transformer = self
            .transformer
            .map_keys(&join_key(prefix, "state_decoder_transformer"), mapper);
        self.entity_heads = keyed(self.entity_heads, "entity_heads", mapper);
        self.patch_head = self
            .patch_head
            .map(|l| l.map_keys(&join_key(prefix, "patch_head"), mapper));
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn tiny() -> DynamicsModelConfig {
        DynamicsModelConfig::cpu()
            .with_width(32)
            .with_layers(2)
            .with_heads(2)
            .with_feed_forward(24)
    }

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_into_vec_as::<f32>().unwrap()
    }

    /// A seeded batch: scene `[B, 24]`, proprio `[B, 8]`, actions `[B, 16, 7]` (host vectors).
    fn batch(b: usize, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut draw = |n: usize| {
            (0..n)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect::<Vec<_>>()
        };
        (draw(b * 24), draw(b * 8), draw(b * 16 * 7))
    }

    fn tensors(
        (scene, proprio, actions): &(Vec<f32>, Vec<f32>, Vec<f32>),
        b: usize,
        device: &Device,
    ) -> (Tensor<2>, Tensor<2>, Tensor<3>) {
        (
            Tensor::from_data(TensorData::new(scene.clone(), [b, 24]), device),
            Tensor::from_data(TensorData::new(proprio.clone(), [b, 8]), device),
            Tensor::from_data(TensorData::new(actions.clone(), [b, 16, 7]), device),
        )
    }

    #[test]
    fn presets_validate_and_shapes_follow_the_layout() {
        DynamicsModelConfig::paper().validate().unwrap();
        DynamicsModelConfig::cpu().validate().unwrap();
        assert!(tiny()
            .with_width(40)
            .validate()
            .unwrap_err()
            .contains("horizon 16"));
        assert!(tiny()
            .with_heads(3)
            .validate()
            .unwrap_err()
            .contains("heads"));
        let layout = TokenLayout::playtable();
        assert_eq!((layout.scene_dim(), layout.num_tokens()), (24, 11));
        assert_eq!(layout.entity_ranges()[6], 6..12);
        assert_eq!(layout.entity_ranges()[8], 18..24);

        let device = Device::flex();
        let model = tiny().init(&device, 1);
        let (s, p, a) = tensors(&batch(3, 0), 3, &device);
        assert_eq!(model.scene_tokens(s.clone()).dims(), [3, 9, 32]);
        assert_eq!(model.action_token(a.clone()).dims(), [3, 32]);
        let out = model.forward(s, p, a);
        assert_eq!(out.dims(), [3, 24]);
        assert!(values(out).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn action_token_is_flattened_channel_major() {
        let device = Device::flex();
        let model = tiny().init(&device, 2);
        let (_, _, actions) = batch(2, 5);
        let (_, _, a) = tensors(&batch(2, 5), 2, &device);
        let got = values(model.action_token(a));
        let keys = model.to_tensors("");
        let w = &keys.get("action_embedder.patch_embed.weight").unwrap().data; // [C, 7, 1]
        let bias = &keys.get("action_embedder.patch_embed.bias").unwrap().data;
        let (c_n, h, d) = (2, 16, 7);
        for b in 0..2 {
            for c in 0..c_n {
                for t in 0..h {
                    let expected = bias[c]
                        + (0..d)
                            .map(|i| w[c * d + i] * actions[(b * h + t) * d + i])
                            .sum::<f32>();
                    let channel_major = got[b * 32 + c * h + t];
                    assert!(
                        (channel_major - expected).abs() < 1e-5,
                        "b{b} c{c} t{t}: {channel_major} vs {expected}"
                    );
                }
            }
        }
        // A time-major flatten (t·C + c) puts other values there.
        let time_major_mismatch = (0..c_n)
            .flat_map(|c| (0..h).map(move |t| (c, t)))
            .filter(|&(c, t)| (got[t * c_n + c] - got[c * h + t]).abs() > 1e-4)
            .count();
        assert!(
            time_major_mismatch > 20,
            "the test can tell the two orders apart"
        );
    }

    #[test]
    fn keys_round_trip_bit_exactly_and_loading_is_strict() {
        let device = Device::flex();
        let model = tiny().init(&device, 3);
        let saved = model.to_tensors("dyn.");
        let n_params: usize = saved.iter().map(|(_, t)| t.data.len()).sum();
        assert_eq!(n_params, model.num_params());
        for key in [
            "dyn.pos_embedding",
            "dyn.entity_embedders.door.weight",
            "dyn.entity_heads.pink_block.bias",
            "dyn.proprio_embedder.weight",
            "dyn.action_embedder.patch_embed.weight",
            "dyn.state_decoder_transformer.layers.1.self_attn.in_proj_weight",
        ] {
            assert!(saved.get(key).is_some(), "{key}");
        }
        assert_eq!(
            saved.get("dyn.pos_embedding").unwrap().shape,
            vec![1, 11, 32]
        );
        assert_eq!(
            saved
                .get("dyn.entity_embedders.red_block.weight")
                .unwrap()
                .shape,
            vec![32, 6]
        );

        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("dyn.safetensors");
        saved.write(&file, None).unwrap();
        let loaded =
            DynamicsModel::from_tensors(&tiny(), &TensorMap::read(&file).unwrap(), "dyn.", &device)
                .unwrap();
        assert_eq!(loaded.to_tensors("dyn."), saved, "bit-exact round trip");
        let (s, p, a) = tensors(&batch(4, 1), 4, &device);
        assert_eq!(
            values(loaded.forward(s.clone(), p.clone(), a.clone())),
            values(model.forward(s, p, a))
        );

        let err = DynamicsModel::from_tensors(&tiny().with_layers(1), &saved, "dyn.", &device)
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("unexpected tensor `dyn.state_decoder_transformer.layers.1"),
            "{err}"
        );
    }

    /// Image layout of 9 patches of width `patch_width` on the tiny model (width 32).
    fn tiny_image(patch_width: usize) -> DynamicsModelConfig {
        tiny().with_tokens(TokenLayout::playtable_image(9, patch_width))
    }

    fn patches(b: usize, patch_width: usize, seed: u64, device: &Device) -> Tensor<3> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..b * 9 * patch_width)
            .map(|_| rng.random_range(-2.0f32..2.0))
            .collect();
        Tensor::from_data(TensorData::new(v, [b, 9, patch_width]), device)
    }

    #[test]
    fn image_models_predict_patch_tokens_and_project_only_when_narrower() {
        let device = Device::flex();
        let (_, p, a) = tensors(&batch(3, 0), 3, &device);
        for (patch_width, projected) in [(48, true), (32, false)] {
            let config = tiny_image(patch_width);
            config.validate().unwrap();
            assert_eq!(
                (config.tokens.num_tokens(), config.tokens.prediction_dim()),
                (11, 9 * patch_width)
            );
            let model = config.init(&device, 1);
            let x = patches(3, patch_width, 2, &device);
            let out = model.forward_image(x.clone(), p.clone(), a.clone());
            assert_eq!(out.dims(), [3, 9, patch_width]);
            let flat = model.predict(
                DynamicsObservation::Patches(x),
                p.clone(),
                a.clone(),
                &mut DropoutMasks::none(),
            );
            assert_eq!(flat.dims(), [3, 9 * patch_width]);
            let (out, flat) = (values(out.reshape([3, 9 * patch_width])), values(flat));
            assert_eq!(out, flat, "forward_image is predict, reshaped");
            assert!(out.iter().all(|v| v.is_finite()));

            let keys = model.to_tensors("");
            assert_eq!(keys.get("pos_embedding").unwrap().shape, vec![1, 11, 32]);
            assert!(!keys.keys().any(|k| k.starts_with("entity_")));
            for key in ["patch_embedder.weight", "patch_head.weight"] {
                assert_eq!(keys.get(key).is_some(), projected, "{key}");
            }
            if projected {
                assert_eq!(
                    keys.get("patch_embedder.weight").unwrap().shape,
                    vec![32, 48]
                );
            }
            let loaded = DynamicsModel::from_tensors(&config, &keys, "", &device).unwrap();
            assert_eq!(loaded.to_tensors(""), keys, "image weights round-trip");
        }
        // The reference's width: the patch tokens are the observation tokens as they are.
        let model = tiny_image(32).init(&device, 3);
        let x = patches(2, 32, 4, &device);
        let tokens = model.observation_tokens(DynamicsObservation::Patches(x.clone()));
        assert_eq!(
            values(tokens.reshape([2, 9 * 32])),
            values(x.reshape([2, 9 * 32]))
        );

        assert!(tiny_image(0).validate().unwrap_err().contains("positive"));
        let mut with_entities = tiny_image(32);
        with_entities.tokens.entities = TokenLayout::playtable().entities;
        assert!(with_entities
            .validate()
            .unwrap_err()
            .contains("no scene entities"));
    }

    #[test]
    fn state_layouts_from_before_the_image_modality_still_deserialize() {
        let mut json = serde_json::to_value(tiny()).unwrap();
        json["tokens"].as_object_mut().unwrap().remove("modality");
        let old: DynamicsModelConfig = serde_json::from_value(json).unwrap();
        assert_eq!(old, tiny());
        assert_eq!(old.tokens.modality, Modality::State);
        let image: DynamicsModelConfig =
            serde_json::from_value(serde_json::to_value(tiny_image(48)).unwrap()).unwrap();
        assert_eq!(image, tiny_image(48));
    }

    #[test]
    fn initialisation_depends_on_the_seed_only() {
        let device = Device::flex();
        let a = tiny().init(&device, 7).to_tensors("");
        assert_eq!(a, tiny().init(&device, 7).to_tensors(""));
        assert_ne!(a, tiny().init(&device, 8).to_tensors(""));
    }

    #[test]
    fn gradient_wrt_the_action_chunk_is_finite_and_nonzero() {
        let device = Device::flex().autodiff();
        let model = tiny().init(&device, 4);
        let data = batch(3, 2);
        let (s, p, a) = tensors(&data, 3, &device);
        let a = a.require_grad();
        let grads = model.forward(s, p, a.clone()).sum().backward();
        let g: Vec<f32> = a
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_into_vec_as()
            .unwrap();
        assert_eq!(g.len(), 3 * 16 * 7);
        assert!(g.iter().all(|v| v.is_finite()));
        // Every step of every sample influences the prediction.
        for chunk in g.chunks(7) {
            assert!(chunk.iter().any(|v| v.abs() > 1e-7), "{chunk:?}");
        }

        // A model without a tape (valid()) still gives ∇ w.r.t. an autodiff chunk, the same one.
        let frozen = model.valid();
        let (s, p, a) = tensors(&data, 3, &device);
        let a = a.require_grad();
        let grads = frozen.forward(s, p, a.clone()).sum().backward();
        let g2: Vec<f32> = a
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_into_vec_as()
            .unwrap();
        for (x, y) in g.iter().zip(&g2) {
            assert!((x - y).abs() <= 1e-6 * (1.0 + x.abs()), "{x} vs {y}");
        }
    }

    #[test]
    fn dropout_acts_only_in_training() {
        let device = Device::flex().autodiff();
        let model = tiny().with_dropout(0.5).init(&device, 5);
        let data = batch(2, 3);
        let run = |m: &DynamicsModel, dev: &Device| {
            let (s, p, a) = tensors(&data, 2, dev);
            values(m.forward(s, p, a))
        };
        let eval = run(&model, &device);
        assert_eq!(
            eval,
            run(&model, &device),
            "no dropout in forward on an autodiff device"
        );
        let plain = run(&model.valid(), &Device::flex());
        for (x, y) in eval.iter().zip(&plain) {
            assert!((x - y).abs() < 1e-5, "valid() computes the same function");
        }
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (s, p, a) = tensors(&data, 2, &device);
        let train_step = |s: Tensor<2>, p, a, rng: &mut ChaCha8Rng| {
            let observation = DynamicsObservation::Scene(s);
            values(model.predict(observation, p, a, &mut DropoutMasks::sampled(rng)))
        };
        let train = train_step(s.clone(), p.clone(), a.clone(), &mut rng);
        assert!(
            train.iter().zip(&eval).any(|(x, y)| (x - y).abs() > 1e-3),
            "dropout changes training outputs"
        );
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        assert_eq!(
            train,
            train_step(s, p, a, &mut rng),
            "masks follow the generator"
        );
    }
}
