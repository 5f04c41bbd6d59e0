//! DynaGuide: steering a frozen diffusion policy towards goal outcomes at sampling time with
//! the gradient of a latent-dynamics score (reference: `core/dynaguide.py` of DynaGuide's
//! public implementation, github.com/MaxDu17/DynaGuide; Du & Song 2025, arXiv 2506.13922).
//!
//! - [`GoalTargets`]: the guidance targets `z_i = h(s_T, a_pad)`, the dynamics model's own
//!   prediction at the last frame of each success segment with that frame's action repeated
//!   over the chunk (not the raw final state, as the reference: the score then compares the
//!   model's predictions with its own predictions), and optional negatives.
//! - [`score`]: `G(ẑ) = LSE_i(−‖z_i⁺ − ẑ‖/α) − LSE_j(−‖z_j⁻ − ẑ‖/α)`, un-squared Euclidean.
//! - [`DynaGuide`]: the [`crate::policy::Guidance`] hook, `scale · ∇_a G` at the noisy chunk,
//!   one dynamics forward and backward per call for the whole batch.
//! - [`discrimination`]: how well the score ranks each behaviour's own chunks above the
//!   others on held-out play data (`disco guidance-auc`), a policy-free check of the model.
//! - [`choice`]: at one state, whether the score prefers the scripted chunk of the target
//!   behaviour over the chunks of the other behaviours feasible there (`disco
//!   guidance-choice`): the comparison DynaGuide actually makes.
//! - [`calibrated_scale`]: the scale that gives a target RMS of the guidance term at a
//!   task's reset states (`--target-rms`), so steering strength carries across tasks.
//! - [`GuidedActor`]: a rollout actor that hands each call's current observations to the
//!   guide and samples with it (14 executed actions per chunk by default, as the reference's
//!   guided path).

mod actor;
mod calibrate;
pub mod choice;
mod config;
pub mod discrimination;
mod dynaguide;
mod score;
mod spec;
mod targets;

pub use actor::{GuidedActor, GUIDED_EXECUTED_STEPS};
pub use calibrate::{calibrated_scale, ResetStates, CALIBRATION_STATES};
pub use config::DynaGuideConfig;
pub use dynaguide::{DynaGuide, GuidanceStats};
pub use score::{score, MIN_SQUARED_DISTANCE};
pub use spec::{GuideSpec, Negatives, SpecError, Steering, Strength};
pub use targets::{other_behaviours, GoalTargets, DEFAULT_MAX_EXAMPLES};
