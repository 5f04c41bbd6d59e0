//! How hard does DynaGuide push? The RMS of `scale · ∇_a G` per action element (ε has unit
//! RMS) at 256 held-out play states, for each articulated task at its preset, at pure-noise
//! chunks (the first denoising step) and at the data's own chunks.
//!
//! usage: guidance_strength DYNAMICS_RUN PLAY_DIR   (results/dynamics.md)
use anyhow::Result;
use disco::dynamics::{Split, TrainedDynamics, ACTION_FEATURE, PROPRIO_FEATURE, SCENE_FEATURE};
use disco::goals::load_goal_examples;
use disco::guidance::{DynaGuide, DynaGuideConfig, GoalTargets};
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const STATES: usize = 256;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, run, play] = &args[..] else {
        anyhow::bail!("usage: guidance_strength DYNAMICS_RUN PLAY_DIR");
    };
    let (examples, ds, _) = load_goal_examples(std::path::Path::new(play))?;
    let split = Split::read(ds.root())?;
    let (prop, scene, act) = (
        ds.require_f32(PROPRIO_FEATURE)?,
        ds.require_f32(SCENE_FEATURE)?,
        ds.require_f32(ACTION_FEATURE)?,
    );
    // Every 16th frame of the held-out episodes' segments, chunks repeat-padded at the end.
    let (mut p, mut s, mut a) = (Vec::new(), Vec::new(), Vec::new());
    'outer: for seg in ds
        .segments()
        .iter()
        .filter(|g| split.heldout.contains(&g.episode))
    {
        for f in (seg.start..seg.end).step_by(16) {
            if p.len() == STATES * 8 {
                break 'outer;
            }
            p.extend_from_slice(prop.row(f));
            s.extend_from_slice(scene.row(f));
            for k in 0..16 {
                a.extend_from_slice(act.row((f + k).min(seg.final_frame())));
            }
        }
    }
    let b = p.len() / 8;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let noise: Vec<f32> = (0..a.len()).map(|_| rng.sample(StandardNormal)).collect();
    println!(
        "| behaviour | scale / α | RMS at noise | RMS at data chunks |\n| --- | --- | --- | --- |"
    );
    for task in disco_sim::Task::ARTICULATED {
        let dynamics = TrainedDynamics::load(run, &Device::flex())?;
        let targets = GoalTargets::from_examples(&dynamics, &ds, &examples, task.name(), &[], 20)?;
        let action = dynamics.normalizers().action.clone();
        let mut data = a.clone();
        action.normalize_in_place(&mut data);
        let config = DynaGuideConfig::preset(task);
        let mut guide = DynaGuide::new(dynamics, &action, targets, config)?;
        guide.set_states(&p, &s)?;
        let rms = |chunks: &[f32]| -> Result<f64> {
            let x = Tensor::<3>::from_data(
                TensorData::new(chunks.to_vec(), [b, 16, 7]),
                &Device::flex(),
            );
            let (_, g) = guide.score_and_gradient(&x);
            let g: Vec<f32> = g
                .into_data()
                .try_into_vec_as()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let ss: f64 = g.iter().map(|v| f64::from(v * config.scale).powi(2)).sum();
            Ok((ss / g.len() as f64).sqrt())
        };
        println!(
            "| {} | {} / {} | {:.5} | {:.5} |",
            task.name(),
            config.scale,
            config.alpha,
            rms(&noise)?,
            rms(&data)?
        );
    }
    Ok(())
}
