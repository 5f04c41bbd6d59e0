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

/// An operating-system error on a file, with the file's path.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct IoError {
    /// The file the operation was for (the target of an atomic write, not its temporary).
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

impl IoError {
    pub fn new(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        IoError {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
}
