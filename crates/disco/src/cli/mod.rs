//! The command line's flags, each command's made into the library's typed spec
//! (args → spec → call → print): the only place `clap` types appear in the library. Commands
//! not moved here yet still derive their flags beside their stage (see issue 27).

pub mod collect;
pub mod eval;
pub mod guide;

pub use collect::CollectArgs;
pub use eval::EvalArgs;
pub use guide::{GuideArgs, GuideEncoderArgs};
