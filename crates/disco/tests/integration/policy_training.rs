//! The low-dim diffusion policy end to end on small datasets written in the play format:
//! learning (two modes, falling loss), checkpoints (bit-exact reload, named key errors),
//! divergence handling, exact resume, the CLI and the guidance hook.

use crate::common;

use std::path::{Path, PathBuf};

use disco::modality::ModalityChoice;
use disco::play_data::SPLIT_FILE;
use disco::policy::checkpoint::{self, Sidecar};
use disco::policy::stage::{
    run_distill, run_train_policy, DistillSpec, Observation, ScheduleOverrides, TrainPolicySpec,
};
use disco::policy::{
    ActionChunks, DiffusionPolicy, Guidance, MetricsLine, PolicyConfig, Preset, ResumeOptions,
    TrainConfig, TrainSummary, Trainer,
};
use disco::recording::state_spec;
use disco_data::{Dataset, DatasetSpec, DatasetWriter, FeatureSpec};
use disco_nn::burn::tensor::Tensor;
use disco_nn::{
    cpu_device, ComputeDevice, ConditionalUnet1DConfig, HostTensor, LinearNormalizer, TensorMap,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const OBS_DIM: usize = 32;
const ACTION_DIM: usize = 7;

/// One frame: proprio (8), scene (24), action (7).
type Frame = ([f32; 8], [f32; 24], [f32; ACTION_DIM]);

/// Writes a dataset of `spec` with one episode per element of `lengths`, frame `t` of episode
/// `e` holding the float features `frame(e, t)` in declaration order, and a split that trains
/// on every episode.
fn write_dataset(
    dir: &Path,
    spec: DatasetSpec,
    lengths: &[usize],
    frame: impl Fn(usize, usize) -> Vec<Vec<f32>>,
) -> Dataset {
    let labelled = spec.segment_labels.is_some();
    let mut writer = DatasetWriter::create(dir, spec).unwrap();
    for (e, &len) in lengths.iter().enumerate() {
        let mut buf = writer.new_episode("play");
        if labelled {
            buf.begin_segment("other").unwrap();
        }
        for t in 0..len {
            let values = frame(e, t);
            let refs: Vec<&[f32]> = values.iter().map(Vec::as_slice).collect();
            buf.push_frame(&refs).unwrap();
        }
        writer.add_episode(&buf).unwrap();
    }
    writer.finish().unwrap();
    write_split(dir, &(0..lengths.len()).collect::<Vec<_>>(), &[]);
    Dataset::open(dir).unwrap()
}

/// A play-format dataset (proprio 8, scene 24, action 7) of smooth trajectories.
fn play_dataset(dir: &Path, lengths: &[usize]) -> Dataset {
    write_dataset(dir, state_spec(), lengths, |e, t| {
        let (p, s, a) = smooth_frame(e, t);
        vec![p.to_vec(), s.to_vec(), a.to_vec()]
    })
}

/// [`play_dataset`] with every value multiplied by `k` (other normalizer limits).
fn play_dataset_scaled(dir: &Path, lengths: &[usize], k: f32) -> Dataset {
    write_dataset(dir, state_spec(), lengths, |e, t| {
        let (p, s, a) = smooth_frame(e, t);
        [&p[..], &s[..], &a[..]]
            .map(|v| v.iter().map(|x| x * k).collect())
            .to_vec()
    })
}

/// A 2-D state / `A`-D action dataset: the learning tests' size, where a tiny U-Net learns
/// in a few hundred updates (seven action channels need a wider one and many more).
fn toy_dataset<const A: usize>(
    dir: &Path,
    lengths: &[usize],
    frame: impl Fn(usize, usize) -> ([f32; 2], [f32; A]),
) -> Dataset {
    let spec = DatasetSpec::new(10)
        .with_feature(FeatureSpec::float32(TOY_OBS, 2))
        .with_feature(FeatureSpec::float32(disco_data::ACTION, A));
    write_dataset(dir, spec, lengths, |e, t| {
        let (o, a) = frame(e, t);
        vec![o.to_vec(), a.to_vec()]
    })
}

const TOY_OBS: &str = disco_data::OBS_STATE;

fn write_split(dir: &Path, train: &[usize], heldout: &[usize]) {
    let json = serde_json::json!({ "train": train, "heldout": heldout });
    std::fs::write(dir.join(SPLIT_FILE), json.to_string()).unwrap();
}

/// A smooth, fully determined toy trajectory: the action is a function of the state.
fn smooth_frame(e: usize, t: usize) -> Frame {
    let phase = e as f32 * 0.7 + t as f32 * 0.15;
    let mut p = [0.0; 8];
    let mut s = [0.0; 24];
    let mut a = [0.0; ACTION_DIM];
    for (i, v) in p.iter_mut().enumerate() {
        *v = (phase + i as f32).sin();
    }
    for (i, v) in s.iter_mut().enumerate() {
        *v = 0.3 * (0.5 * phase + i as f32).cos();
    }
    for (i, v) in a.iter_mut().enumerate() {
        *v = 0.5 * (phase + 0.3 * i as f32).cos();
    }
    (p, s, a)
}

/// A policy small enough for tests (two levels, so horizon 16 works) on `obs_dim`-D
/// observations of `obs_features` and `action_dim`-D actions.
fn tiny_policy(obs_features: &[&str], obs_dim: usize, action_dim: usize) -> PolicyConfig {
    let unet = ConditionalUnet1DConfig::new(action_dim, 2 * obs_dim)
        .with_down_dims(vec![16, 32])
        .with_diffusion_step_embed_dim(32)
        .with_kernel_size(3)
        .with_cond_predict_scale(true);
    PolicyConfig::new(unet).with_obs_features(obs_features.iter().map(|f| f.to_string()).collect())
}

fn play_policy() -> PolicyConfig {
    tiny_policy(&disco::policy::OBS_FEATURES, OBS_DIM, ACTION_DIM)
}

fn toy_policy(action_dim: usize) -> PolicyConfig {
    tiny_policy(&[TOY_OBS], 2, action_dim)
}

fn tiny_training(steps: u64, batch_size: usize) -> TrainConfig {
    TrainConfig::new()
        .with_steps(steps)
        .with_batch_size(batch_size)
        .with_seed(3)
        .with_log_every(1)
}

fn all_episodes(data: &Dataset) -> Vec<usize> {
    (0..data.num_episodes()).collect()
}

fn train(data: &Dataset, policy: PolicyConfig, run: &Path, train: TrainConfig) -> TrainSummary {
    Trainer::new(data, all_episodes(data), policy, train, run, &cpu_device())
        .unwrap()
        .run()
        .unwrap()
}

/// The files of the checkpoint whose sidecar is `sidecar_file`.
fn weight_files(sidecar_file: &Path) -> (PathBuf, PathBuf) {
    let s = Sidecar::read(sidecar_file).unwrap();
    (
        sidecar_file.with_file_name(s.policy_weights),
        sidecar_file.with_file_name(s.training.weights),
    )
}

fn seeded_rngs(n: usize, seed: u64) -> Vec<ChaCha8Rng> {
    (0..n)
        .map(|i| {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            r.set_stream(i as u64);
            r
        })
        .collect()
}

fn sample(policy: &DiffusionPolicy, obs: &[f32], rngs: &mut [ChaCha8Rng]) -> ActionChunks {
    let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
    policy.sample_chunks(obs, &mut refs)
}

#[test]
fn checkpoints_reload_bit_for_bit_without_the_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("data");
    let data = play_dataset(&data_dir, &[30, 25, 40]);
    let run = tmp.path().join("run");
    let summary = train(
        &data,
        play_policy(),
        &run,
        tiny_training(3, 8).with_checkpoint_every(2),
    );
    let steps: Vec<u64> = checkpoint::list(&run)
        .unwrap()
        .iter()
        .map(|c| c.0)
        .collect();
    assert_eq!(steps, vec![2, 3], "periodic and final checkpoints");

    // The normalizers a fresh fit gives, to compare with what the checkpoint stored.
    let rows = |name: &str| data.require_f32(name).unwrap();
    let (state, env) = (rows(disco_data::OBS_STATE), rows(disco_data::OBS_ENV_STATE));
    let obs: Vec<f32> = (0..data.num_frames())
        .flat_map(|f| state.row(f).iter().chain(env.row(f)).copied())
        .collect();
    let expected_obs = LinearNormalizer::fit_limits(&obs, OBS_DIM);
    let expected_action = LinearNormalizer::fit_limits(rows(disco_data::ACTION).values, ACTION_DIM);
    drop(data);
    std::fs::remove_dir_all(&data_dir).unwrap();

    let policy = DiffusionPolicy::load(&run, &cpu_device()).unwrap();
    assert_eq!(policy.step(), 3);
    assert_eq!(policy.normalizers().obs, expected_obs);
    assert_eq!(policy.normalizers().action, expected_action);
    let (policy_file, _) = weight_files(&summary.checkpoint);
    let on_disk = TensorMap::read(&policy_file).unwrap();
    assert_eq!(
        policy.unet().to_tensors("model."),
        on_disk,
        "EMA weights bit for bit"
    );
    // An explicit sidecar selects an older checkpoint.
    let older =
        DiffusionPolicy::load(&checkpoint::list(&run).unwrap()[0].1, &cpu_device()).unwrap();
    assert_eq!(older.step(), 2);
    assert_ne!(older.unet().to_tensors("model."), on_disk);
}

#[test]
fn missing_or_misshaped_tensors_are_named_with_their_shapes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = play_dataset(&tmp.path().join("data"), &[24]);
    let run = tmp.path().join("run");
    let summary = train(&data, play_policy(), &run, tiny_training(1, 4));
    let (policy_file, _) = weight_files(&summary.checkpoint);
    let good = TensorMap::read(&policy_file).unwrap();
    let mut bad = TensorMap::new();
    for (key, t) in good.iter() {
        match key {
            "model.final_conv.1.bias" => {}
            "model.mid_modules.0.blocks.0.block.0.weight" => {
                bad.insert(
                    key,
                    HostTensor::new(vec![32, 32, 5], vec![0.0; 32 * 32 * 5]),
                );
            }
            _ => bad.insert(key, t.clone()),
        }
    }
    assert_eq!(
        good.get("model.mid_modules.0.blocks.0.block.0.weight")
            .unwrap()
            .shape,
        vec![32, 32, 3]
    );
    bad.write(&policy_file, None).unwrap();
    let err = format!(
        "{:#}",
        DiffusionPolicy::load(&run, &cpu_device()).unwrap_err()
    );
    assert!(
        err.contains("missing tensor `model.final_conv.1.bias`"),
        "{err}"
    );
    assert!(
        err.contains("`model.mid_modules.0.blocks.0.block.0.weight` has shape [32, 32, 5]")
            && err.contains("expects [32, 32, 3]"),
        "{err}"
    );
}

/// Every episode starts from the same state and either goes left (dx = +0.8) or right
/// (dx = −0.8): a regression to the mean would predict dx ≈ 0, which no episode does.
///
/// Sharp modes need an accurate ε at high noise, which takes a U-Net thousands of updates at
/// horizon 16; a one-level U-Net (no down/up-sampling) on an 8-step horizon gets there in 600
/// (seeds 3–7 all give ≥ 28 chunks per mode and ≤ 3 in between, of 64). Same code either way.
#[test]
fn two_mode_data_gives_both_modes_and_not_their_average() {
    let tmp = tempfile::tempdir().unwrap();
    let state = [0.1, 0.2];
    let data = toy_dataset(&tmp.path().join("data"), &[24; 8], |e, _| {
        (state, [if e % 2 == 0 { 0.8 } else { -0.8 }])
    });
    let run = tmp.path().join("run");
    let mut policy = toy_policy(1).with_horizon(8).with_n_action_steps(4);
    policy.unet.down_dims = vec![32];
    let config = tiny_training(600, 32)
        .with_lr(1e-3)
        .with_warmup_steps(20)
        .with_log_every(100)
        .with_checkpoint_every(1000);
    train(&data, policy, &run, config);
    let policy = DiffusionPolicy::load(&run, &cpu_device()).unwrap();
    let n = 64;
    let obs = state.repeat(2 * n);
    let chunks = sample(&policy, &obs, &mut seeded_rngs(n, 11));
    let dx: Vec<f32> = (0..n)
        .map(|b| chunks.executed(b, 4).iter().sum::<f32>() / 4.0)
        .collect();
    let left = dx.iter().filter(|&&v| v > 0.6).count();
    let right = dx.iter().filter(|&&v| v < -0.6).count();
    let between = dx.iter().filter(|&&v| v.abs() < 0.4).count();
    assert!(
        left >= n / 5 && right >= n / 5,
        "modes {left} / {right} of {n}: {dx:?}"
    );
    assert!(
        between <= n / 10,
        "{between} of {n} chunks near the average: {dx:?}"
    );
}

#[test]
fn loss_falls_tenfold_on_a_tiny_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let data = toy_dataset(&tmp.path().join("data"), &[40, 40], |e, t| {
        let phase = e as f32 * 0.7 + t as f32 * 0.15;
        (
            [phase.sin(), phase.cos()],
            [0.5 * phase.cos(), 0.5 * (phase + 0.3).cos()],
        )
    });
    let run = tmp.path().join("run");
    let config = tiny_training(300, 16)
        .with_lr(3e-3)
        .with_warmup_steps(20)
        .with_log_every(30)
        .with_checkpoint_every(1000);
    let summary = train(&data, toy_policy(2), &run, config);
    let log = common::metrics::<MetricsLine>(&run);
    assert_eq!(log.last().unwrap().step, 300);
    let last = log.last().unwrap().loss;
    assert!(
        last * 10.0 < summary.first_loss,
        "loss {} → {last} (mean of the last 30 updates)",
        summary.first_loss
    );
    assert!(log.iter().all(|l| l.samples_per_s > 0.0 && l.lr > 0.0));
}

#[test]
fn a_nan_loss_stops_training_and_keeps_the_last_good_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let data = play_dataset(&tmp.path().join("data"), &[30, 30]);
    let run = tmp.path().join("run");
    train(
        &data,
        play_policy(),
        &run,
        tiny_training(2, 8).with_checkpoint_every(1),
    );
    let good = checkpoint::list(&run).unwrap();
    // A learning rate that overflows f32 (a NaN one is refused up front) turns the weights
    // non-finite at the first update after step 2.
    let options = ResumeOptions {
        steps: Some(6),
        lr: Some(1e300),
    };
    let err = Trainer::resume(&data, &run, options, &cpu_device())
        .unwrap()
        .run()
        .unwrap_err();
    common::assert_nan_stop(err, &run, 3, &good);
    let policy = DiffusionPolicy::load(&run, &cpu_device()).unwrap();
    assert_eq!(policy.step(), 2);
    let chunks = sample(&policy, &vec![0.0; 2 * OBS_DIM], &mut seeded_rngs(1, 0));
    assert!(chunks.values().iter().all(|v| v.is_finite()));
}

#[test]
fn resume_repeats_the_uninterrupted_run_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = play_dataset(&tmp.path().join("data"), &[30, 20, 26]);
    let straight = tmp.path().join("straight");
    let config = tiny_training(4, 8)
        .with_checkpoint_every(2)
        .with_keep_checkpoints(5)
        .with_warmup_steps(2);
    train(&data, play_policy(), &straight, config);

    // A run that stopped at step 2: its first checkpoint and log, plus a stale log line from
    // after that checkpoint (work lost in the interruption).
    let resumed = tmp.path().join("resumed");
    let ckpts = checkpoint::list(&straight).unwrap();
    let (two, four) = (&ckpts[0].1, &ckpts[1].1);
    let (p2, t2) = weight_files(two);
    common::interrupted_copy(&straight, &resumed, &[two, &p2, &t2], 3);

    let mut trainer =
        Trainer::resume(&data, &resumed, ResumeOptions::default(), &cpu_device()).unwrap();
    assert_eq!(trainer.step(), 2);
    let summary = trainer.run().unwrap();
    assert_eq!((summary.start_step, summary.steps), (2, 4));

    let (p4, t4) = weight_files(four);
    let (rp4, rt4) = weight_files(&summary.checkpoint);
    common::assert_same_tensors(&rp4, &p4, "EMA weights");
    common::assert_same_tensors(&rt4, &t4, "weights + AdamW");
    let (a, b) = (
        Sidecar::read(four).unwrap(),
        Sidecar::read(&summary.checkpoint).unwrap(),
    );
    assert_eq!(a.training, b.training);
    common::assert_same_log(&resumed, &straight, |l: &MetricsLine| {
        (l.step, l.loss, l.lr, l.ema_decay)
    });
}

#[test]
fn cli_trains_on_the_train_split_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("data");
    play_dataset(&data_dir, &[20, 20, 20]);
    write_split(&data_dir, &[0, 2], &[1]);
    let run = tmp.path().join("run");
    let args = TrainPolicySpec {
        device: ComputeDevice::Cpu,
        data: data_dir.clone(),
        out: run.clone(),
        preset: Preset::Cpu,
        down_dims: Vec::new(),
        n_obs_steps: 2,
        observe: Observation {
            modality: ModalityChoice::State,
            cameras: Vec::new(),
        },
        resume: false,
        schedule: ScheduleOverrides {
            steps: Some(1),
            batch_size: Some(2),
            seed: Some(5),
            ..Default::default()
        },
    };
    run_train_policy(args.clone()).unwrap();
    let err = run_train_policy(args.clone()).unwrap_err().to_string();
    assert!(err.contains("already has checkpoints"), "{err}");
    run_train_policy(TrainPolicySpec {
        resume: true,
        schedule: ScheduleOverrides {
            steps: Some(2),
            ..Default::default()
        },
        ..args.clone()
    })
    .unwrap();
    let sidecar = Sidecar::read(&checkpoint::resolve(&run).unwrap()).unwrap();
    assert_eq!(sidecar.step, 2);
    assert_eq!(sidecar.training.train_episodes, vec![0, 2]);
    assert_eq!(sidecar.training.config.seed, 5);
    assert_eq!(sidecar.policy, Preset::Cpu.policy(OBS_DIM, ACTION_DIM));

    // A longer history widens the condition; one that leaves no room for the executed
    // actions in the chunk is refused before any training.
    let long = tmp.path().join("long");
    run_train_policy(TrainPolicySpec {
        out: long.clone(),
        n_obs_steps: 4,
        ..args.clone()
    })
    .unwrap();
    let sidecar = Sidecar::read(&checkpoint::resolve(&long).unwrap()).unwrap();
    assert_eq!(sidecar.policy.n_obs_steps, 4);
    assert_eq!(sidecar.policy.unet.global_cond_dim, 4 * OBS_DIM);
    let err = run_train_policy(TrainPolicySpec {
        out: tmp.path().join("too_long"),
        n_obs_steps: 10,
        ..args
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("--n-obs-steps 10"), "{err}");
    assert!(!tmp.path().join("too_long").exists());
}

#[test]
fn distill_starts_from_the_base_policy_and_merges_teacher_data() {
    let tmp = tempfile::tempdir().unwrap();
    let play = tmp.path().join("play");
    play_dataset(&play, &[20, 20]);
    write_split(&play, &[0, 1], &[]);
    let base = tmp.path().join("base");
    run_train_policy(TrainPolicySpec {
        device: ComputeDevice::Cpu,
        data: play.clone(),
        out: base.clone(),
        preset: Preset::Cpu,
        down_dims: Vec::new(),
        n_obs_steps: 3,
        observe: Observation {
            modality: ModalityChoice::State,
            cameras: Vec::new(),
        },
        resume: false,
        schedule: ScheduleOverrides {
            steps: Some(2),
            batch_size: Some(2),
            ..Default::default()
        },
    })
    .unwrap();
    let base_sidecar = Sidecar::read(&checkpoint::resolve(&base).unwrap()).unwrap();
    // Two "teacher" datasets of the play layout, with other statistics than the play data.
    let (t1, t2) = (tmp.path().join("t1"), tmp.path().join("t2"));
    play_dataset_scaled(&t1, &[18], 3.0);
    write_split(&t1, &[0], &[]);
    play_dataset_scaled(&t2, &[17, 19], 3.0);
    write_split(&t2, &[0, 1], &[]);
    let student = tmp.path().join("student");
    let args = DistillSpec {
        init: Some(base.clone()),
        schedule: ScheduleOverrides {
            steps: Some(1),
            batch_size: Some(2),
            ..Default::default()
        },
        ..DistillSpec::new(vec![t1.clone(), t2.clone()], student.clone())
    };
    run_distill(args.clone()).unwrap();
    let s = Sidecar::read(&checkpoint::resolve(&student).unwrap()).unwrap();
    // The base's architecture (To = 3, not the flag's 2) and normalizers, not refitted.
    assert_eq!(s.policy, base_sidecar.policy);
    assert_eq!(s.normalizer, base_sidecar.normalizer);
    assert_eq!(s.training.init, Some(checkpoint::resolve(&base).unwrap()));
    assert_eq!(s.training.dataset, student.join("data"));
    assert_eq!(s.training.dataset_frames, 18 + 17 + 19);
    assert_eq!(s.training.train_episodes, vec![0, 1, 2]);
    // It resumes on the merged data it wrote.
    run_distill(DistillSpec {
        init: None,
        resume: true,
        schedule: ScheduleOverrides {
            steps: Some(2),
            ..Default::default()
        },
        ..args.clone()
    })
    .unwrap();
    let s = Sidecar::read(&checkpoint::resolve(&student).unwrap()).unwrap();
    assert_eq!((s.step, s.training.init.is_some()), (2, true));
    // From scratch: its own normalizers and the preset's architecture.
    let scratch = tmp.path().join("scratch");
    run_distill(DistillSpec {
        data: vec![t1.clone()],
        out: scratch.clone(),
        init: None,
        ..args.clone()
    })
    .unwrap();
    let s = Sidecar::read(&checkpoint::resolve(&scratch).unwrap()).unwrap();
    assert_eq!(s.policy, Preset::Cpu.policy(OBS_DIM, ACTION_DIM));
    assert_ne!(s.normalizer, base_sidecar.normalizer);
    assert_eq!(s.training.init, None);
}

#[test]
fn a_resumed_head_run_keeps_its_backbone_frozen() {
    let tmp = tempfile::tempdir().unwrap();
    let data = play_dataset(&tmp.path().join("data"), &[30, 20]);
    let base = tmp.path().join("base");
    train(&data, play_policy(), &base, tiny_training(2, 4));
    let config = tiny_training(2, 4)
        .with_lr(1e-2)
        .with_warmup_steps(0)
        .with_checkpoint_every(1)
        .with_keep_checkpoints(5)
        .with_trainable(Some(vec!["final_block".into(), "final_conv".into()]));
    let straight = tmp.path().join("straight");
    Trainer::from_init(
        &data,
        all_episodes(&data),
        &base,
        None,
        config,
        &straight,
        &cpu_device(),
    )
    .unwrap()
    .run()
    .unwrap();
    let ckpts = checkpoint::list(&straight).unwrap();
    let (one, two) = (&ckpts[0].1, &ckpts[1].1);
    let resumed = tmp.path().join("resumed");
    let (p1, t1) = weight_files(one);
    common::interrupted_copy(&straight, &resumed, &[one, &p1, &t1], 1);
    let summary = Trainer::resume(&data, &resumed, ResumeOptions::default(), &cpu_device())
        .unwrap()
        .run()
        .unwrap();
    let (p2, t2) = weight_files(two);
    let (rp2, rt2) = weight_files(&summary.checkpoint);
    common::assert_same_tensors(&rp2, &p2, "EMA weights");
    common::assert_same_tensors(&rt2, &t2, "weights + AdamW");
}

/// Whether `key` names an adapter tensor (`….lora_a`, `….lora_b`).
fn is_adapter(key: &str) -> bool {
    key.ends_with(".lora_a") || key.ends_with(".lora_b")
}

#[test]
fn adapters_train_alone_on_the_frozen_base_resume_exactly_and_load_as_a_policy() {
    use disco_nn::lora::{with_adapters, LoraConfig};

    let tmp = tempfile::tempdir().unwrap();
    let data = play_dataset(&tmp.path().join("data"), &[30, 20, 26]);
    let base = tmp.path().join("base");
    train(&data, play_policy(), &base, tiny_training(2, 4));
    let base_file = checkpoint::resolve(&base).unwrap();
    let base_weights = TensorMap::read(weight_files(&base_file).0).unwrap();

    // Four updates with a checkpoint at 2 and 4; a rate that moves rank-4 adapters visibly.
    let lora = LoraConfig::new(4).with_alpha(8.0);
    let config = tiny_training(4, 4)
        .with_lr(1e-2)
        .with_warmup_steps(1)
        .with_checkpoint_every(2)
        .with_keep_checkpoints(5)
        .with_adapters(Some(lora.clone()));
    let straight = tmp.path().join("straight");
    Trainer::from_init(
        &data,
        all_episodes(&data),
        &base,
        None,
        config,
        &straight,
        &cpu_device(),
    )
    .unwrap()
    .run()
    .unwrap();
    let ckpts = checkpoint::list(&straight).unwrap();
    let (two, four) = (&ckpts[0].1, &ckpts[1].1);
    let s = Sidecar::read(four).unwrap();
    assert_eq!(s.policy.adapters, Some(lora.clone()));
    assert_eq!(s.training.config.adapters, Some(lora.clone()));
    assert_eq!(
        s.policy.unet,
        Sidecar::read(&base_file).unwrap().policy.unet
    );

    // The trunk is the base's, bit for bit, in both files (nothing averages or decays it); the
    // adapters moved; AdamW's moments are the adapters' alone.
    let (p4, t4) = weight_files(four);
    let (policy_weights, train_weights) =
        (TensorMap::read(&p4).unwrap(), TensorMap::read(&t4).unwrap());
    let adapter_keys: Vec<&str> = policy_weights.keys().filter(|k| is_adapter(k)).collect();
    assert!(!adapter_keys.is_empty());
    assert_eq!(
        policy_weights.len(),
        base_weights.len() + adapter_keys.len()
    );
    for (key, t) in base_weights.iter() {
        assert_eq!(policy_weights.get(key), Some(t), "EMA file: {key}");
        assert_eq!(train_weights.get(key), Some(t), "training file: {key}");
    }
    assert!(policy_weights
        .iter()
        .any(|(k, t)| k.ends_with(".lora_b") && t.data.iter().any(|&v| v != 0.0)));
    let moments: Vec<&str> = train_weights
        .keys()
        .filter(|k| k.starts_with("optimizer."))
        .collect();
    assert_eq!(moments.len(), 2 * adapter_keys.len());
    assert!(moments.iter().all(|k| is_adapter(k)), "{moments:?}");

    // Resumed from step 2, it repeats steps 3 and 4 exactly.
    let resumed = tmp.path().join("resumed");
    let (p2, t2) = weight_files(two);
    common::interrupted_copy(&straight, &resumed, &[two, &p2, &t2], 2);
    let summary = Trainer::resume(&data, &resumed, ResumeOptions::default(), &cpu_device())
        .unwrap()
        .run()
        .unwrap();
    assert_eq!((summary.start_step, summary.steps), (2, 4));
    let (rp4, rt4) = weight_files(&summary.checkpoint);
    common::assert_same_tensors(&rp4, &p4, "EMA weights");
    common::assert_same_tensors(&rt4, &t4, "weights + AdamW");

    // A policy loads it with the adapters folded in: the adapted network's outputs, plain keys.
    let policy = DiffusionPolicy::load(&straight, &cpu_device()).unwrap();
    let merged = policy.unet().to_tensors("model.");
    assert!(merged.keys().all(|k| !is_adapter(k)));
    assert_ne!(merged, base_weights, "the adapters change the function");
    let device = disco_nn::burn::tensor::Device::flex();
    let adapted = with_adapters(s.policy.unet.init(&device), &lora, 0);
    let adapted = disco_nn::load_keyed(
        adapted,
        &policy_weights,
        "model.",
        disco_nn::KeyNaming::Original,
    )
    .unwrap();
    let [b, h, a, g] = [
        2,
        s.policy.horizon,
        ACTION_DIM,
        s.policy.unet.global_cond_dim,
    ];
    let input = |n: usize, shape: Vec<usize>| {
        let v: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
        disco_nn::burn::tensor::TensorData::new(v, shape)
    };
    let run = |unet: &disco_nn::ConditionalUnet1D| {
        let out = unet.forward(
            Tensor::from_data(input(b * h * a, vec![b, h, a]), &device),
            Tensor::from_data(input(b, vec![b]), &device),
            Some(Tensor::from_data(input(b * g, vec![b, g]), &device)),
        );
        out.into_data().try_into_vec_as::<f32>().unwrap()
    };
    assert_eq!(run(policy.unet()), run(&adapted));

    // Fine-tuning an adapted policy without adapters starts from that function as a plain
    // network, every weight trainable.
    let plain = tmp.path().join("plain");
    Trainer::from_init(
        &data,
        all_episodes(&data),
        &straight,
        None,
        tiny_training(2, 4).with_lr(1e-2).with_warmup_steps(1),
        &plain,
        &cpu_device(),
    )
    .unwrap()
    .run()
    .unwrap();
    let s = Sidecar::read(&checkpoint::resolve(&plain).unwrap()).unwrap();
    assert_eq!(s.policy.adapters, None);
    let tuned = DiffusionPolicy::load(&plain, &cpu_device())
        .unwrap()
        .unet()
        .to_tensors("model.");
    assert_eq!(
        tuned.keys().collect::<Vec<_>>(),
        merged.keys().collect::<Vec<_>>()
    );
    let moved = merged
        .iter()
        .filter(|(k, t)| tuned.get(k) != Some(t))
        .count();
    assert!(
        moved > merged.len() / 2,
        "{moved} of {} tensors moved",
        merged.len()
    );
}

/// Pulls every action dimension 0 upward with a constant gradient, counting its calls.
struct PushDx {
    calls: usize,
}

impl Guidance for PushDx {
    fn repeats(&self) -> usize {
        2
    }

    fn gradient(&mut self, sample: &Tensor<3>, _t: usize) -> Tensor<3> {
        self.calls += 1;
        let [b, h, a] = sample.dims();
        let mut g = vec![0.0f32; b * h * a];
        g.iter_mut().step_by(a).for_each(|v| *v = 5.0);
        Tensor::from_data(
            disco_nn::burn::tensor::TensorData::new(g, [b, h, a]),
            &sample.device(),
        )
    }
}

#[test]
fn sampling_is_seeded_per_chunk_and_guidance_steers_every_step() {
    let tmp = tempfile::tempdir().unwrap();
    let data = play_dataset(&tmp.path().join("data"), &[30, 30]);
    let run = tmp.path().join("run");
    train(&data, play_policy(), &run, tiny_training(2, 8));
    let policy = DiffusionPolicy::load(&run, &cpu_device()).unwrap();
    let history: Vec<f32> = (0..2)
        .flat_map(|t| {
            let (p, s, _) = smooth_frame(0, t);
            p.into_iter().chain(s)
        })
        .collect();
    let obs = history.repeat(3);

    let a = sample(&policy, &obs, &mut seeded_rngs(3, 1));
    assert_eq!(
        a,
        sample(&policy, &obs, &mut seeded_rngs(3, 1)),
        "same seeds, same chunks"
    );
    assert_eq!(
        (a.batch(), a.horizon(), a.action_dim(), a.now_slot()),
        (3, 16, 7, 1)
    );
    assert_eq!(a.executed(2, 8), &a.chunk(2)[7..9 * 7], "slots 1..9");
    assert_eq!(
        a.executed(0, 14).len(),
        14 * 7,
        "DynaGuide's 14 steps: slots 1..15"
    );
    // Chunk 1 alone, with chunk 1's generator, is chunk 1 of the batch.
    let single = sample(&policy, &history, &mut seeded_rngs(3, 1)[1..2]);
    let diff = single
        .chunk(0)
        .iter()
        .zip(a.chunk(1))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(diff < 1e-4, "batch composition changed a chunk by {diff}");

    let mut push = PushDx { calls: 0 };
    let mut rngs = seeded_rngs(3, 1);
    let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
    let guided = policy.sample_chunks_guided(&obs, &mut refs, &mut push);
    assert_eq!(push.calls, 2 * policy.config().num_inference_steps);
    let mean_dx = |c: &ActionChunks| c.values().iter().step_by(7).sum::<f32>() / 48.0;
    let max_dx = policy.normalizers().action.input_stats.max[0];
    assert!(
        mean_dx(&guided) > mean_dx(&a) + 0.1,
        "{} vs {}",
        mean_dx(&guided),
        mean_dx(&a)
    );
    assert!(
        guided
            .values()
            .iter()
            .step_by(7)
            .all(|&v| v <= max_dx + 1e-5),
        "x₀ stays clipped"
    );
}

#[test]
fn action_dimensions_constant_in_the_data_are_sampled_as_that_constant() {
    // 7-D actions whose dim 3 was always 0.25 in the data; random (untrained) weights.
    let rows: Vec<f32> = (0..40)
        .flat_map(|i| {
            [
                i as f32 / 40.0,
                -0.5,
                0.3,
                0.25,
                0.1 * i as f32,
                1.0,
                -1.0 + 0.05 * i as f32,
            ]
        })
        .collect();
    let action = disco_nn::LinearNormalizer::fit_limits(&rows, 7);
    let obs = disco_nn::LinearNormalizer::fit_limits(
        &[-1.0; 4]
            .iter()
            .chain(&[1.0; 4])
            .copied()
            .collect::<Vec<_>>(),
        4,
    );
    let unet = ConditionalUnet1DConfig::new(7, 8)
        .with_down_dims(vec![16, 32])
        .with_diffusion_step_embed_dim(32)
        .with_kernel_size(3);
    let config = PolicyConfig::new(unet.clone()).with_obs_features(vec!["a".into(), "b".into()]);
    let policy = DiffusionPolicy::new(
        config,
        disco::policy::Normalizers { obs, action },
        unet.init(&disco_nn::burn::tensor::Device::flex()),
        0,
    );
    let policy = match policy {
        Ok(p) => p,
        Err(e) => panic!("{e}"),
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let chunks = policy.sample_chunks(
        &[0.0; 2 * 2 * 4],
        &mut [&mut rng, &mut rand_chacha::ChaCha8Rng::seed_from_u64(2)],
    );
    for step in chunks.values().chunks_exact(7) {
        assert_eq!(
            (step[1], step[3], step[5]),
            (-0.5, 0.25, 1.0),
            "constant dims pinned"
        );
    }
    let free: Vec<f32> = chunks.values().chunks_exact(7).map(|s| s[0]).collect();
    assert!(
        free.iter().any(|&v| (v - free[0]).abs() > 1e-3),
        "varying dims still vary"
    );
}
