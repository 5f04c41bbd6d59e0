//! A trained diffusion policy rolls out through the engine: batched, seeded, one chunk per
//! executed-steps window.

use disco::play_data::{write_play_dataset, PlayArgs};
use disco::policy::{DiffusionPolicy, PolicyConfig, TrainConfig, Trainer};
use disco::rollout::{run_rollouts, DiffusionActor, RolloutConfig};
use disco_data::Dataset;
use disco_nn::ConditionalUnet1DConfig;
use disco_sim::play::PlayConfig;
use disco_sim::{EarlyStop, Task};

#[test]
fn a_trained_policy_rolls_out_reproducibly() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("play");
    let config = PlayConfig { skills_per_episode: 2, ..PlayConfig::default() };
    let args = PlayArgs { out: data_dir.clone(), episodes: 2, seed: 1, heldout: 0.5, goal_examples: 1, overwrite: false, config };
    write_play_dataset(&args).unwrap();
    let data = Dataset::open(&data_dir).unwrap();
    let unet = ConditionalUnet1DConfig::new(7, 64).with_down_dims(vec![16, 32]).with_diffusion_step_embed_dim(32).with_kernel_size(3).with_cond_predict_scale(true);
    let run = tmp.path().join("run");
    let train = TrainConfig::new().with_steps(2).with_batch_size(4).with_seed(1);
    Trainer::new(&data, vec![0, 1], PolicyConfig::new(unet), train, &run).unwrap().run().unwrap();

    let mut cfg = RolloutConfig::new(Task::DrawerOpen, 3, 9);
    cfg.horizon = 24;
    cfg.early_stop = EarlyStop::None;
    cfg.parallel_envs = 3;
    cfg.record = true;
    let mut actor = DiffusionActor::new(DiffusionPolicy::load(&run).unwrap());
    assert_eq!(actor.executed_steps, 8);
    let (a, rec_a) = run_rollouts(&mut actor, &cfg, |_| {}).unwrap();
    for (o, r) in a.iter().zip(&rec_a) {
        assert_eq!(r.action.len(), o.steps);
        assert!(r.action.iter().flatten().all(|v| v.is_finite()));
        // 8 actions per chunk from the "now" slot.
        assert_eq!(r.chunk[..o.steps.min(9)].iter().filter(|&&c| c == 0).count(), o.steps.min(8));
    }
    cfg.parallel_envs = 1;
    let (b, rec_b) = run_rollouts(&mut actor, &cfg, |_| {}).unwrap();
    assert_eq!(a, b, "outcomes do not depend on the batch width");
    assert_eq!(rec_a[2].action, rec_b[2].action);
}
