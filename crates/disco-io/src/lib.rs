//! Files for DiSCo, one way each: atomic writes ([`write_atomic`], [`AtomicFile`]) and the
//! 8-bit RGB image ([`RgbImage`], borrowed as [`ImageView`]) with its PNG encoding
//! ([`encode_png`], [`RgbImage::from_png`], [`RgbImage::save_png`]).
//!
//! A leaf crate: the simulator's renderer, the dataset crate, the model crate and the `disco`
//! crate all write their files and images through it.

mod atomic;
mod image;

pub use atomic::{write_atomic, AtomicFile};
pub use image::{encode_png, ImageView, PngCompression, PngError, RgbImage};

use std::path::{Path, PathBuf};

/// An operating-system error on a file, with the file's path: `<path>: <OS message>`.
///
/// The OS error is part of the message and not also reported as the error's `source()`, so a
/// chain printed whole (anyhow's `{:#}`) says it once.
#[derive(Debug)]
pub struct IoError {
    /// The file the operation was for (the target of an atomic write, not its temporary).
    pub path: PathBuf,
    pub source: std::io::Error,
}

impl std::fmt::Display for IoError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.source)
    }
}

impl std::error::Error for IoError {}

impl IoError {
    pub fn new(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        IoError {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
}
