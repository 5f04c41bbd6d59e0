//! The DynaGuide flags every steered command shares (`eval`, `collect`, `match-noise`), made
//! into a [`Steering`].

use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::guidance::{GuideSpec, Negatives, SpecError, Steering, Strength, DEFAULT_MAX_EXAMPLES};

/// DynaGuide options of `disco eval`; the default is no guidance.
#[derive(Clone, Debug, clap::Args)]
pub struct GuideArgs {
    /// Steer the policy with DynaGuide through this dynamics run (its newest checkpoint) or
    /// checkpoint sidecar.
    #[arg(long, requires = "examples")]
    pub guide: Option<PathBuf>,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file. Each
    /// cell steers towards its task's examples.
    #[arg(long, requires = "guide")]
    pub examples: Option<PathBuf>,
    /// Guidance scale (default: the reference's per-task preset).
    #[arg(long, requires = "guide", conflicts_with = "target_rms")]
    pub scale: Option<f32>,
    /// Instead of a scale, the RMS the guidance term scale·∇G should have (ε has unit RMS):
    /// each task's scale is calibrated to it at 32 seeded resets of the task before its first
    /// cell that is not done already.
    #[arg(long, requires = "guide")]
    pub target_rms: Option<f32>,
    /// Distance temperature α (default: the per-task preset).
    #[arg(long, requires = "guide")]
    pub alpha: Option<f32>,
    /// DDIM updates per timestep M (default 4).
    #[arg(long, requires = "guide")]
    pub repeats: Option<usize>,
    /// Behaviours to steer away from, comma-separated (their goal examples become negative
    /// targets).
    #[arg(long, value_delimiter = ',', requires = "guide")]
    pub negatives: Vec<String>,
    /// Steer away from every other articulated behaviour that has goal examples (each
    /// cell's task excluded); `disco guidance-choice --other-negatives` shows where it helps.
    #[arg(long, requires = "guide", conflicts_with = "negatives")]
    pub other_negatives: bool,
    /// Goal examples used per behaviour.
    #[arg(long, default_value_t = DEFAULT_MAX_EXAMPLES)]
    pub max_examples: usize,
}

impl Default for GuideArgs {
    /// No guidance; [`DEFAULT_MAX_EXAMPLES`] examples per behaviour once `guide` is set.
    fn default() -> Self {
        Self {
            guide: None,
            examples: None,
            scale: None,
            target_rms: None,
            alpha: None,
            repeats: None,
            negatives: Vec::new(),
            other_negatives: false,
            max_examples: DEFAULT_MAX_EXAMPLES,
        }
    }
}

/// Where an image-modality guide's frozen DINOv2 comes from, for `disco eval`: beside
/// [`GuideArgs`] rather than in it because only `eval` takes it; other guides, like any image
/// guide run without `--dinov2`, load the weights file their dynamics checkpoint records.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct GuideEncoderArgs {
    /// DINOv2 ViT-S/14 weights (a local safetensors file) for an image-modality `--guide`,
    /// instead of the file its checkpoint records; they must be the same weights.
    #[arg(long, requires = "guide")]
    pub dinov2: Option<PathBuf>,
}

impl GuideArgs {
    /// The steering these options ask for, each setting checked and a bad one named by its
    /// flag and value.
    pub fn steering(&self) -> Result<Steering> {
        let (Some(dynamics), Some(examples)) = (&self.guide, &self.examples) else {
            return Ok(Steering::None);
        };
        let spec = self.spec(dynamics, examples).map_err(|e| e.as_flag())?;
        Ok(Steering::DynaGuide(spec))
    }

    fn spec(&self, dynamics: &Path, examples: &Path) -> Result<GuideSpec, SpecError> {
        let negatives = if self.other_negatives {
            Negatives::AllOthers
        } else {
            Negatives::Listed(self.negatives.clone())
        };
        GuideSpec::new(dynamics, examples)
            .with_strength(Strength::from_options(self.scale, self.target_rms))?
            .with_negatives(negatives)
            .with_max_examples(self.max_examples)?
            .with_overrides(self.alpha, self.repeats)
    }
}
