//! `disco-sim`'s integration tests as one test binary, each file a module (one link, not
//! one per file).

mod physics;
mod skills;
