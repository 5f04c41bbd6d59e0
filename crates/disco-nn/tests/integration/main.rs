//! `disco-nn`'s integration tests as one test binary, each file a module: a separate binary
//! per file links burn again, which on CI's clean build costs more than its tests.

mod common;

mod gradients;
mod normalizer_ema;
mod schedulers;
mod unet;
