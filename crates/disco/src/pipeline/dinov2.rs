//! The DINOv2 weights a visual pipeline runs with: the configured file, or — where it is
//! missing and `[dynamics] dinov2_missing = "random"` — seeded random ViT-S/14 weights
//! written once under the run directory.
//!
//! Why a file and not weights made in memory: every image checkpoint records its encoder's
//! weights file and fingerprint, and every later stage loads the encoder from that record.
//! Random weights in a file of their own travel through that machinery unchanged, and no
//! checkpoint can be mistaken for one made with the pretrained encoder.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use disco_nn::{cpu_device, Dinov2Config, Dinov2LoadError, Dinov2Naming};

use super::config::{Dinov2Missing, DynamicsStage};

/// Where the run's DINOv2 weights are, and whether they are random.
pub(super) struct Dinov2Weights {
    pub path: PathBuf,
    /// The configured file that was missing, when `path` holds random weights instead.
    pub instead_of: Option<PathBuf>,
}

impl Dinov2Weights {
    /// What the report's title says of the encoder (None for the pretrained file).
    pub fn note(&self) -> Option<String> {
        self.instead_of.as_ref().map(|missing| {
            format!(
                "DINOv2 with random weights ({}), not pretrained: no file at {}",
                self.path.display(),
                missing.display()
            )
        })
    }
}

/// The weights `stage` will read, checked before any stage runs: None for a state model; an
/// error naming the file when it is missing and the configuration says stop; otherwise the
/// file, or the random weights' path under `out` (made by [`write_random`]).
pub(super) fn resolve(stage: &DynamicsStage, out: &Path) -> Result<Option<Dinov2Weights>> {
    let Some(file) = &stage.dinov2 else {
        return Ok(None);
    };
    if file.exists() {
        return Ok(Some(Dinov2Weights {
            path: file.clone(),
            instead_of: None,
        }));
    }
    match stage.dinov2_missing {
        Dinov2Missing::Stop => Err(Dinov2LoadError::NotFound { path: file.clone() })
            .context("`dynamics.dinov2` (or set `dynamics.dinov2_missing = \"random\"` to run the pipeline on random DINOv2 weights)"),
        Dinov2Missing::Random => Ok(Some(Dinov2Weights {
            path: out
                .join("dinov2")
                .join(format!("random-vits14-seed{}.safetensors", stage.seed)),
            instead_of: Some(file.clone()),
        })),
    }
}

/// Writes ViT-S/14 weights drawn from `seed` to `path` (torch-hub naming) unless the file is
/// there: the same seed always gives the same file, so a resumed run finds its own.
pub(super) fn write_random(path: &Path, seed: u64) -> Result<()> {
    if path.exists() {
        return Ok(());
    }
    crate::say!(
        "no pretrained DINOv2: random ViT-S/14 weights (seed {seed}) → {}",
        path.display()
    );
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let metadata = HashMap::from([(
        "disco".to_string(),
        format!("random DINOv2 ViT-S/14 weights, seed {seed}: not pretrained"),
    )]);
    Dinov2Config::vit_small()
        .init(&cpu_device(), seed)
        .to_tensors(Dinov2Naming::TorchHub)
        .write(path, Some(metadata))
        .with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::modality::ModalityChoice;

    fn image_stage(file: &Path, missing: Dinov2Missing) -> DynamicsStage {
        DynamicsStage {
            modality: ModalityChoice::Image,
            dinov2: Some(file.to_path_buf()),
            dinov2_missing: missing,
            seed: 3,
            ..DynamicsStage::default()
        }
    }

    #[test]
    fn a_present_file_is_used_a_missing_one_stops_or_turns_random() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        assert!(resolve(&DynamicsStage::default(), &out).unwrap().is_none());

        let present = dir.path().join("vits14.safetensors");
        std::fs::write(&present, b"x").unwrap();
        let w = resolve(&image_stage(&present, Dinov2Missing::Random), &out)
            .unwrap()
            .unwrap();
        assert_eq!(
            (w.path.as_path(), &w.instead_of),
            (present.as_path(), &None)
        );
        assert!(w.note().is_none());

        let missing = dir.path().join("nowhere.safetensors");
        let err = resolve(&image_stage(&missing, Dinov2Missing::Stop), &out)
            .err()
            .unwrap();
        let text = format!("{err:#}");
        assert!(
            text.contains("nowhere.safetensors") && text.contains("dinov2_missing"),
            "{text}"
        );

        let w = resolve(&image_stage(&missing, Dinov2Missing::Random), &out)
            .unwrap()
            .unwrap();
        assert_eq!(w.path, out.join("dinov2/random-vits14-seed3.safetensors"));
        let note = w.note().unwrap();
        assert!(
            note.contains("random") && note.contains("nowhere.safetensors"),
            "{note}"
        );
    }

    /// The random file loads as a ViT-S/14, and writing again keeps the file (a resumed run).
    #[test]
    fn random_weights_load_as_vit_small_and_are_written_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dinov2/random.safetensors");
        write_random(&path, 3).unwrap();
        let written = std::fs::metadata(&path).unwrap().modified().unwrap();
        write_random(&path, 3).unwrap();
        assert_eq!(
            std::fs::metadata(&path).unwrap().modified().unwrap(),
            written
        );
        let model = disco_nn::Dinov2::load(&path, &cpu_device()).unwrap();
        assert_eq!(model.config(), &Dinov2Config::vit_small());
    }
}
