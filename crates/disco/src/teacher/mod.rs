//! DiSCo's teacher: DynaGuide rolled out for full episodes, the completion-quality rollouts
//! kept as the student's training data (`disco collect`).

mod collect;
mod select;

pub use collect::{
    run_collect, ChunkRanking, CollectSpec, TeacherSettings, TeacherSummary, TEACHER_FILE,
    TEACHER_FORMAT,
};
pub use select::{cut, select, Kept, Selection};
