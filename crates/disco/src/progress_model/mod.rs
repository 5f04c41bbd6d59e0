//! The progress model: a learned prediction of how soon each task is completed from the
//! current state if the next chunk of actions is executed, and the completion-aware teacher
//! that uses it to choose among candidate chunks ([`RankedPolicy`]).
//!
//! The research's first open problem is a teacher that "chooses the right method and
//! finishes the task": DynaGuide steers toward the goal examples' outcome, but a third of the
//! switch_on teacher's successes detour and two thirds of its rollouts fail. The progress
//! model is trained on play data ([`completion_targets`]: per frame and task, γ^Δ for the Δ
//! steps until the task's CALVIN predicate next holds), with the chunk as input, so it tells
//! chunks that head for the task from those that do not and near completions from far ones.
//! During
//! collection (`disco collect --progress-model RUN --candidates K`, the pipeline's
//! `teacher.candidates`) DynaGuide draws K chunks per decision and the best-ranked one runs.

mod labels;
mod model;
mod ranked;
mod train;

pub use labels::completion_targets;
pub use model::{
    InputDims, ProgressHeldout, ProgressModel, ProgressModelConfig, ProgressSidecar, SIDECAR_FORMAT,
};
pub use ranked::{RankedPolicy, RankingStats};
pub use train::{
    run_train_progress, ProgressMetricsLine, ProgressTrainConfig, ProgressTrainer,
    TrainProgressSpec,
};
