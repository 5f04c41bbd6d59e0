//! `disco-data`'s integration tests as one test binary, each file a module (one link, not
//! one per file).

mod dataset;
mod images;
