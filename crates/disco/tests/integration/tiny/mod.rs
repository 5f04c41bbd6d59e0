//! The tiny fixtures several test files build alike: a two-episode play dataset (optionally
//! with both cameras), a three-update dynamics model and a two-update state policy on it.

use std::path::{Path, PathBuf};

use disco::dynamics::{DynamicsTrainConfig, DynamicsTrainer, Split};
use disco::play_data::{write_play_dataset_with_cameras, PlayArgs};
use disco::policy::{PolicyConfig, TrainConfig, Trainer};
use disco::recording::{CameraKind, PlayCamera};
use disco_data::Dataset;
use disco_nn::{cpu_device, ConditionalUnet1DConfig, DynamicsModelConfig};
use disco_sim::play::PlayConfig;

/// Both cameras at side `size`.
pub fn both_cameras(size: usize) -> [PlayCamera; 2] {
    [CameraKind::Static, CameraKind::Gripper].map(|kind| PlayCamera { kind, size })
}

/// Two play episodes of two skills each from seed 3 (episode 1 held out, one goal example
/// per label), rendered by `cameras`, written to `out`.
pub fn write_two_episode_play(out: &Path, cameras: &[PlayCamera]) -> PathBuf {
    let args = PlayArgs {
        out: out.to_path_buf(),
        episodes: 2,
        seed: 3,
        heldout: 0.5,
        goal_examples: 1,
        overwrite: false,
        config: PlayConfig {
            skills_per_episode: 2,
            ..PlayConfig::default()
        },
    };
    write_play_dataset_with_cameras(&args, cameras).unwrap();
    out.to_path_buf()
}

/// The tests' state dynamics model: width 32, 2 layers of 2 heads, feed-forward 64.
pub fn dynamics_model() -> DynamicsModelConfig {
    DynamicsModelConfig::cpu()
        .with_width(32)
        .with_layers(2)
        .with_heads(2)
        .with_feed_forward(64)
}

/// Three updates of batch 4 (seed 1), one checkpoint at the end, every update logged.
pub fn dynamics_training() -> DynamicsTrainConfig {
    DynamicsTrainConfig::new()
        .with_steps(3)
        .with_batch_size(4)
        .with_seed(1)
        .with_checkpoint_every(3)
        .with_log_every(1)
}

/// Episode 0 trains, episode 1 is held out.
pub fn two_episode_split() -> Split {
    Split {
        train: vec![0],
        heldout: vec![1],
    }
}

/// [`dynamics_model`] trained by [`dynamics_training`] on `data`'s [`two_episode_split`],
/// into `run`: enough for a guidance gradient, not for a meaningful one.
pub fn train_dynamics(data: &Dataset, run: &Path) -> PathBuf {
    DynamicsTrainer::new(
        data,
        two_episode_split(),
        dynamics_model(),
        dynamics_training(),
        run,
        &cpu_device(),
    )
    .unwrap()
    .run()
    .unwrap();
    run.to_path_buf()
}

/// A two-update state policy (U-Net down_dims [16, 32], kernel 3, FiLM, 2 frames of the
/// playtable's 32 values) on `data`'s episode 0, into `run`.
pub fn train_policy(data: &Dataset, run: &Path) -> PathBuf {
    let unet = ConditionalUnet1DConfig::new(7, 64)
        .with_down_dims(vec![16, 32])
        .with_diffusion_step_embed_dim(32)
        .with_kernel_size(3)
        .with_cond_predict_scale(true);
    let train = TrainConfig::new()
        .with_steps(2)
        .with_batch_size(4)
        .with_seed(1);
    Trainer::new(
        data,
        vec![0],
        PolicyConfig::new(unet),
        train,
        run,
        &cpu_device(),
    )
    .unwrap()
    .run()
    .unwrap();
    run.to_path_buf()
}
