//! The dynamics model end to end on small play datasets: the samples (targets and chunk
//! padding), learning (a falling loss), the held-out evaluation against the copy baseline,
//! exact resume, divergence handling, loading for guidance and the CLI.

use crate::common;

use std::path::{Path, PathBuf};

use disco::dynamics::checkpoint::DynamicsSidecar;
use disco::dynamics::{
    run_train_dynamics, DynamicsData, DynamicsMetricsLine, DynamicsNormalizers,
    DynamicsTrainConfig, DynamicsTrainSummary, DynamicsTrainer, HeldoutReport, HostBatch, Split,
    TrainDynamicsSpec, TrainedDynamics, HELDOUT_FILE,
};
use disco::play_data::{write_play_dataset, PlayArgs};
use disco::policy::Preset;
use disco::recording::state_spec;
use disco::training::checkpoint::list;
use disco::training::ResumeOptions;
use disco_data::{Dataset, DatasetWriter};
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::{cpu_device, DynamicsModelConfig, Modality, TensorMap, TokenLayout};
use disco_sim::play::PlayConfig;

/// A scripted play dataset of `episodes` episodes in `dir` (a third held out).
fn play_dataset(dir: &Path, episodes: usize) -> Dataset {
    let config = PlayConfig {
        skills_per_episode: 3,
        ..PlayConfig::default()
    };
    let args = PlayArgs {
        out: dir.to_path_buf(),
        episodes,
        seed: 3,
        heldout: 0.34,
        goal_examples: 1,
        overwrite: false,
        config,
    };
    write_play_dataset(&args).unwrap();
    Dataset::open(dir).unwrap()
}

fn tiny_model() -> DynamicsModelConfig {
    DynamicsModelConfig::cpu()
        .with_width(32)
        .with_layers(2)
        .with_heads(2)
        .with_feed_forward(64)
}

fn tiny_training(steps: u64, batch_size: usize) -> DynamicsTrainConfig {
    DynamicsTrainConfig::new()
        .with_steps(steps)
        .with_batch_size(batch_size)
        .with_seed(1)
        .with_checkpoint_every(steps)
        .with_log_every(1)
}

fn train(
    data: &Dataset,
    split: Split,
    run: &Path,
    config: DynamicsTrainConfig,
) -> DynamicsTrainSummary {
    DynamicsTrainer::new(data, split, tiny_model(), config, run, &cpu_device())
        .unwrap()
        .run()
        .unwrap()
}

fn files_of(sidecar: &Path) -> (PathBuf, PathBuf) {
    let s = DynamicsSidecar::read(sidecar).unwrap();
    (
        sidecar.with_file_name(&s.weights),
        sidecar.with_file_name(&s.training.optimizer),
    )
}

/// Frame `t`'s values: proprio, scene and action all encode `t`, so a sample shows which
/// frames it was built from.
fn counting_frame(t: usize) -> [Vec<f32>; 3] {
    let t = t as f32;
    [
        (0..8).map(|i| t + 0.01 * i as f32).collect(),
        (0..24).map(|i| 2.0 * t + 0.1 * i as f32).collect(),
        (0..7).map(|i| -t + 0.5 * i as f32).collect(),
    ]
}

#[test]
fn samples_target_the_segment_end_and_repeat_its_last_action() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("counting");
    let mut writer = DatasetWriter::create(&dir, state_spec()).unwrap();
    let mut buf = writer.new_episode("play");
    for (label, frames) in [("drawer_open", 0..5), ("other", 5..15)] {
        buf.begin_segment(label).unwrap();
        for t in frames {
            let [p, s, a] = counting_frame(t);
            buf.push_frame(&[&p, &s, &a]).unwrap();
        }
    }
    writer.add_episode(&buf).unwrap();
    writer.finish().unwrap();
    let dataset = Dataset::open(&dir).unwrap();

    let normalizers = DynamicsNormalizers::fit(&dataset, &[0], Modality::State).unwrap();
    let data = DynamicsData::new(&dataset, &[0], &normalizers, &TokenLayout::playtable()).unwrap();
    assert_eq!(data.len(), 15);
    let mut batch = HostBatch::default();
    data.fill(&[3, 5, 14], &mut batch).unwrap();
    let scene = normalizers.scene().unwrap();
    scene.unnormalize_in_place(&mut batch.observation);
    scene.unnormalize_in_place(&mut batch.target);
    normalizers.action.unnormalize_in_place(&mut batch.actions);
    normalizers.proprio.unnormalize_in_place(&mut batch.proprio);
    let close = |got: &[f32], expected: &[f32]| {
        assert!(
            got.iter().zip(expected).all(|(g, e)| (g - e).abs() < 1e-4),
            "{got:?} vs {expected:?}"
        );
    };
    // (sample frame, its segment's last frame)
    for (i, (frame, last)) in [(3, 4), (5, 14), (14, 14)].into_iter().enumerate() {
        let [p, s, _] = counting_frame(frame);
        close(&batch.proprio[i * 8..(i + 1) * 8], &p);
        close(&batch.observation[i * 24..(i + 1) * 24], &s);
        close(
            &batch.target[i * 24..(i + 1) * 24],
            &counting_frame(last)[1],
        );
        for k in 0..16 {
            let from = (frame + k).min(last);
            close(
                &batch.actions[(i * 16 + k) * 7..(i * 16 + k + 1) * 7],
                &counting_frame(from)[2],
            );
        }
    }
}

#[test]
fn the_scene_normalizer_does_not_stretch_block_wobble_to_full_range() {
    let tmp = tempfile::tempdir().unwrap();
    let dataset = play_dataset(&tmp.path().join("play"), 3);
    let n = DynamicsNormalizers::fit(&dataset, &[0, 1, 2], Modality::State).unwrap();
    let scene = n.scene().unwrap();
    let stats = &scene.input_stats;
    let natural = disco_sim::scene_natural_ranges();
    for (j, &floor) in natural.iter().enumerate() {
        let data_range = stats.max[j] - stats.min[j];
        let expected = 2.0 / data_range.max(floor);
        assert!(
            (scene.scale[j] - expected).abs() <= 1e-4 * expected,
            "dim {j}: scale {} for data range {data_range} and floor {}",
            scene.scale[j],
            floor
        );
    }
    // Red block roll (dim 9) wobbles far less than a half turn: its scale is the floor's.
    assert!(stats.max[9] - stats.min[9] < std::f32::consts::PI);
    assert!((scene.scale[9] - 2.0 / std::f32::consts::PI).abs() < 1e-6);
    // The proprio and action normalizers stay plain limits (the policy's fit).
    let actions = dataset.require_f32("action").unwrap();
    let plain = disco_nn::LinearNormalizer::fit_limits(
        &actions.values[..dataset.episodes()[2].frames().end * 7],
        7,
    );
    assert_eq!(n.action, plain);
}

#[test]
fn loss_falls_and_heldout_error_is_reported_against_the_copy_baseline() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("play");
    let data = play_dataset(&data_dir, 3);
    let split = Split::read(&data_dir).unwrap();
    assert_eq!((split.train.len(), split.heldout.len()), (2, 1));
    let run = tmp.path().join("run");
    let summary = train(
        &data,
        split.clone(),
        &run,
        tiny_training(300, 32).with_lr(1e-3).with_log_every(25),
    );

    let log = common::metrics::<DynamicsMetricsLine>(&run);
    assert_eq!(log.len(), 12);
    let (first, last) = (log[0].loss, log.last().unwrap().loss);
    assert!(last < 0.3 * first, "loss {first} → {last}");
    assert!(log
        .iter()
        .all(|l| l.samples_per_s > 0.0 && l.loss.is_finite()));
    assert!(
        log.last().unwrap().noise_prob > 0.49,
        "the noise ramp reaches its cap"
    );

    let report = summary.heldout.clone().expect("one held-out episode");
    let on_disk: HeldoutReport =
        serde_json::from_slice(&std::fs::read(run.join(HELDOUT_FILE)).unwrap()).unwrap();
    // JSON keeps f64s to within an ulp: compare with the report as it reads back.
    let as_read: HeldoutReport =
        serde_json::from_slice(&serde_json::to_vec_pretty(&report).unwrap()).unwrap();
    assert_eq!(on_disk, as_read);
    assert_eq!(
        DynamicsSidecar::read(&summary.run.checkpoint)
            .unwrap()
            .heldout,
        Some(as_read)
    );
    assert_eq!(report.episodes, split.heldout);
    assert_eq!(report.frames, data.episodes()[split.heldout[0]].len());
    assert_eq!(report.entities.len(), 9);
    assert!(report
        .entities
        .iter()
        .all(|e| e.all.model_mse.is_finite() && e.all.copy_mse >= 0.0));
    assert!(report.overall.model_mse.is_finite());
    let table = report.table();
    assert!(
        table.contains("| door |") && table.contains("| pink_block |"),
        "{table}"
    );
    eprintln!(
        "loss {first:.4} → {last:.4}; held-out MSE model {:.5} vs copy {:.5}\n{table}",
        report.overall.model_mse, report.overall.copy_mse
    );

    // The loaded model reproduces the checkpoint's evaluation and gives action gradients.
    let trained = TrainedDynamics::load(&run, &cpu_device()).unwrap();
    assert_eq!(trained.step(), 300);
    let reeval = disco::dynamics::evaluate(
        trained.model(),
        &DynamicsData::new(
            &data,
            &split.heldout,
            trained.normalizers(),
            &trained.config().tokens,
        )
        .unwrap(),
        &split.heldout,
        trained.device(),
    )
    .unwrap();
    assert_eq!(reeval, report);
    assert!(trained
        .action_map(&trained.normalizers().action)
        .unwrap()
        .is_identity());

    let frame = data.episodes()[split.heldout[0]].start + 5;
    let proprio = data
        .f32_feature("observation.state")
        .unwrap()
        .row(frame)
        .to_vec();
    let scene = data
        .f32_feature("observation.environment_state")
        .unwrap()
        .row(frame)
        .to_vec();
    let actions: Vec<f32> = (0..16)
        .flat_map(|k| data.f32_feature("action").unwrap().row(frame + k).to_vec())
        .collect();
    let predicted = trained.predict(&proprio, &scene, &actions).unwrap();
    assert_eq!(predicted.len(), 24);

    let tape = Device::flex().autodiff();
    let (p, s) = trained.state_tensors(&proprio, &scene, &tape).unwrap();
    let mut normalized = actions.clone();
    trained
        .normalizers()
        .action
        .normalize_in_place(&mut normalized);
    let chunk =
        Tensor::<3>::from_data(TensorData::new(normalized, [1, 16, 7]), &tape).require_grad();
    let prediction = trained.model().forward(s, p, chunk.clone());
    let same: Vec<f32> = prediction.clone().into_data().try_into_vec_as().unwrap();
    assert!(same
        .iter()
        .zip(&predicted)
        .all(|(a, b)| (a - b).abs() < 1e-5));
    let grads = prediction.square().sum().backward();
    let g: Vec<f32> = chunk
        .grad(&grads)
        .unwrap()
        .into_data()
        .try_into_vec_as()
        .unwrap();
    assert!(g.iter().all(|v| v.is_finite()) && g.iter().any(|v| v.abs() > 0.0));
}

#[test]
fn resume_repeats_the_uninterrupted_run_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("play");
    let data = play_dataset(&data_dir, 2);
    let split = Split::read(&data_dir).unwrap();
    let straight = tmp.path().join("straight");
    // Steps 1–3 draw noise augmentation (probability s/4) and every step draws dropout.
    let config = tiny_training(4, 16)
        .with_checkpoint_every(2)
        .with_keep_checkpoints(5);
    train(&data, split, &straight, config);

    // A run that stopped at step 2: its checkpoint and log, plus a stale line from after it.
    let resumed = tmp.path().join("resumed");
    let ckpts = list(&straight).unwrap();
    assert_eq!(ckpts.iter().map(|c| c.0).collect::<Vec<_>>(), vec![2, 4]);
    let (two, four) = (&ckpts[0].1, &ckpts[1].1);
    let (w2, o2) = files_of(two);
    common::interrupted_copy(&straight, &resumed, &[two, &w2, &o2], 3);

    let mut trainer = DynamicsTrainer::resume(
        &data,
        &resumed,
        ResumeOptions::default(),
        None,
        &cpu_device(),
    )
    .unwrap();
    assert_eq!(trainer.step(), 2);
    let summary = trainer.run().unwrap();
    assert_eq!((summary.run.start_step, summary.run.steps), (2, 4));
    let (w4, o4) = files_of(four);
    let (rw4, ro4) = files_of(&summary.run.checkpoint);
    common::assert_same_tensors(&rw4, &w4, "weights");
    common::assert_same_tensors(&ro4, &o4, "Adam moments");
    let (a, b) = (
        DynamicsSidecar::read(four).unwrap(),
        DynamicsSidecar::read(&summary.run.checkpoint).unwrap(),
    );
    assert_eq!((a.training, a.heldout), (b.training, b.heldout));
    common::assert_same_log(&resumed, &straight, |l: &DynamicsMetricsLine| {
        (l.step, l.loss, l.noise_prob)
    });
}

#[test]
fn a_nan_loss_stops_training_and_keeps_the_last_good_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("play");
    let data = play_dataset(&data_dir, 2);
    let run = tmp.path().join("run");
    train(
        &data,
        Split::read(&data_dir).unwrap(),
        &run,
        tiny_training(2, 8).with_checkpoint_every(1),
    );
    let good = list(&run).unwrap();
    // A NaN learning rate never reaches an update: resuming refuses it.
    let options = ResumeOptions {
        steps: Some(6),
        lr: Some(f64::NAN),
    };
    let err = DynamicsTrainer::resume(&data, &run, options, None, &cpu_device())
        .err()
        .expect("a NaN rate is refused up front");
    assert!(err.to_string().contains("lr NaN"), "{err}");

    // A rate that overflows f32: the weights turn non-finite at the first update after step
    // 2, and training stops there with the good checkpoints kept.
    let options = ResumeOptions {
        steps: Some(6),
        lr: Some(1e300),
    };
    let err = DynamicsTrainer::resume(&data, &run, options, None, &cpu_device())
        .unwrap()
        .run()
        .unwrap_err();
    common::assert_nan_stop(err, &run, 3, &good);

    // Weights that are already NaN: refused as they are read, naming the file and the key.
    let (weights_file, _) = files_of(&good.last().unwrap().1);
    let mut weights = TensorMap::read(&weights_file).unwrap();
    let key = "state_decoder_transformer.layers.0.linear1.bias";
    let mut poisoned = weights.get(key).unwrap().clone();
    poisoned.data[0] = f32::NAN;
    weights.insert(key, poisoned);
    weights.write(&weights_file, None).unwrap();
    let options = ResumeOptions {
        steps: Some(6),
        lr: None,
    };
    let err = DynamicsTrainer::resume(&data, &run, options, None, &cpu_device())
        .err()
        .expect("NaN weights are refused at load")
        .to_string();
    assert!(
        err.contains(&weights_file.display().to_string()) && err.contains(key),
        "{err}"
    );
    assert_eq!(list(&run).unwrap(), good, "nothing was written");
}

#[test]
fn cli_trains_on_the_split_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("play");
    play_dataset(&data_dir, 3);
    let split = Split::read(&data_dir).unwrap();
    let out = tmp.path().join("run");
    let args = |extra: &[&str]| -> TrainDynamicsSpec {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            args: disco::cli::TrainDynamicsArgs,
        }
        let base = [
            "disco",
            "--data",
            data_dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        Cli::try_parse_from(base.iter().chain(extra))
            .unwrap()
            .args
            .spec(disco_nn::ComputeDevice::Cpu)
    };
    run_train_dynamics(args(&["--steps", "2", "--batch-size", "4", "--seed", "5"])).unwrap();
    let err = run_train_dynamics(args(&["--steps", "2"]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("already has checkpoints"), "{err}");
    run_train_dynamics(args(&["--resume", "--steps", "3"])).unwrap();
    let sidecar = DynamicsSidecar::read(&list(&out).unwrap().last().unwrap().1).unwrap();
    assert_eq!(sidecar.step, 3);
    assert_eq!(
        (
            sidecar.training.train_episodes,
            sidecar.training.heldout_episodes
        ),
        (split.train, split.heldout)
    );
    assert_eq!(sidecar.training.config.seed, 5);
    assert_eq!(sidecar.model, disco::dynamics::preset_model(Preset::Cpu));
    assert!(out.join(HELDOUT_FILE).is_file());
}
