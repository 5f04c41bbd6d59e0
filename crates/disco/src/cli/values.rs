//! The library's choice enums as command-line values: each variant under the name its flag
//! takes, with its help (the first paragraph of the variant's documentation). The enums
//! themselves know nothing of `clap`.

use crate::continual::Method;
use crate::modality::ModalityChoice;
use crate::noise_matching::VisitSelection;
use crate::pipeline::Stage;
use crate::policy::Preset;
use crate::policy::TaskConditionKind;
use crate::teacher::Selection;

/// `impl clap::ValueEnum` for a library enum: `Type { Variant = "name": "help", … }`.
macro_rules! value_enum {
    ($ty:ident { $($variant:ident = $name:literal: $help:literal),+ $(,)? }) => {
        impl clap::ValueEnum for $ty {
            fn value_variants<'a>() -> &'a [Self] {
                &[$($ty::$variant),+]
            }

            fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
                Some(match self {
                    $($ty::$variant => clap::builder::PossibleValue::new($name).help($help)),+
                })
            }
        }
    };
}

value_enum!(Method {
    Sequential = "sequential": "The stage's task alone",
    Replay = "replay": "The stage's task plus every earlier one's, balanced by frames",
    Heads = "heads": "A frozen-backbone task head per task: the base's weights frozen but for the final block and convolution ([`HEAD_PARTS`]), trained on the task alone; each task is evaluated with its own head (the task is known at test time). Nothing is shared between tasks, so nothing is forgotten and the ordering does not matter: what it measures is what a head alone can learn",
    Adapters = "adapters": "Low-rank adapters per task on the frozen base: rank [`ADAPTER_RANK`] adapters (α = rank) on every convolution, trained on the task alone; each task is evaluated with its own adapters. Like heads, nothing is shared and the ordering does not matter; the adapters reach every layer where a head reaches the last two",
});

value_enum!(TaskConditionKind {
    TaskId = "task-id": "A one-hot task ID",
    GoalDemo = "goal-demo": "An embedding of the task's goal examples (the guidance demos): the mean final scene state of its goal segments, in the policy's normalised units",
});

value_enum!(Preset {
    Cpu = "cpu": "Small networks that train on a 2-core CPU: U-Net down_dims [64, 128, 256]; dynamics transformer 3 layers × 128. Tests and the quick pipeline",
    Paper = "paper": "The reference's sizes: U-Net down_dims [256, 512, 1024]; dynamics 6 layers × 384",
});

value_enum!(Stage {
    Play = "play": "The play dataset and its goal examples",
    Base = "base": "The base policy (needs the play data)",
    Dynamics = "dynamics": "The dynamics model (needs the play data)",
    Shared = "shared": "Play data, base and dynamics model: what every shard needs",
    Goals = "goals": "The goal-conditioned students ([goal_student]) and their cells, once every shard has collected its teachers (refused before)",
    Report = "report": "The report, once every task and seed is evaluated (refused before)",
});

value_enum!(ModalityChoice {
    State = "state": "The simulator's state vectors (the reference's lowdim networks)",
    Image = "image": "Camera images (a policy's cameras beside its proprio state; the dynamics model's static camera through frozen DINOv2)",
});

value_enum!(Selection {
    Strict = "strict": "Rollouts that reached strict success, whole (they end shortly after it)",
    Progress = "progress": "Rollouts ranked by their best progress toward the goal, each cut shortly after its best frame; with --top-k, the k best (ties: the earlier success, then the episode)",
    TargetFirst = "target-first": "Rollouts whose first event was the task's, whole: the research's prefix-only teacher (with first-motion early stop it ends at that first contact)",
    Direct = "direct": "Strict successes whose first event was also the task's, whole: completion without a detour",
    FastestHalf = "fastest-half": "The faster half of the strict successes, whole, fastest first: those at or under the median steps to success",
});

value_enum!(VisitSelection {
    All = "all": "Every rollout's (plain on-policy noise matching)",
    Successful = "successful": "Only the rollouts that succeeded strictly: completion-aware noise matching, the teacher's ε' on the states of the student's own successes. A round with no success falls back to every rollout's states (and says so)",
});
