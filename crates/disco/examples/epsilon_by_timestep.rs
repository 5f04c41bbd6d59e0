//! The ε objective of a policy checkpoint at single diffusion timesteps, on 256 random
//! training windows: with its EMA weights, with the online weights of the same checkpoint, and
//! with each window's condition taken from another window (how much the prediction uses the
//! observation at all). Assumes the playtable's 32-D observation with 2 history frames.
//!
//! usage: epsilon_by_timestep RUN/checkpoints/step-N.json PLAY_DIR   (results/base_policy.md)
use anyhow::Result;
use disco::policy::{epsilon_mse, read_train_episodes, DiffusionPolicy};
use disco_data::Dataset;
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::{ConditionalUnet1D, KeyNaming, NoiseSchedule, TensorMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let sidecar = std::path::PathBuf::from(&args[1]);
    let dev = Device::flex();
    let policy = DiffusionPolicy::load(&sidecar, &dev)?;
    let train_file = sidecar.with_extension("train.safetensors");
    let online = ConditionalUnet1D::from_tensors(
        &policy.config().unet,
        &TensorMap::read(&train_file)?,
        "model.",
        KeyNaming::Original,
        &dev,
    )?;
    let ds = Dataset::open(&args[2])?;
    let eps = read_train_episodes(ds.root())?;
    let (prop, scene, act) = (
        ds.require_f32("observation.state")?,
        ds.require_f32("observation.environment_state")?,
        ds.require_f32("action")?,
    );
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let b = 256;
    let (mut cond, mut actions) = (Vec::new(), Vec::new());
    for _ in 0..b {
        let e = &ds.episodes()[eps[rng.random_range(0..eps.len())]];
        let f = rng.random_range(e.start + 1..e.end - 16);
        let mut o = Vec::new();
        for g in [f - 1, f] {
            o.extend_from_slice(prop.row(g));
            o.extend_from_slice(scene.row(g));
        }
        policy.normalizers().obs.normalize_in_place(&mut o);
        cond.extend(o);
        for k in 0..16 {
            let mut a = act.row(f - 1 + k).to_vec();
            policy.normalizers().action.normalize_in_place(&mut a);
            actions.extend(a);
        }
    }
    let schedule = NoiseSchedule::squaredcos_cap_v2(100);
    for t in [0usize, 2, 5, 10, 20, 40, 60, 80, 99] {
        let noise: Vec<f32> = (0..actions.len())
            .map(|_| rng.sample(StandardNormal))
            .collect();
        let mk = || {
            (
                Tensor::<3>::from_data(TensorData::new(actions.clone(), [b, 16, 7]), &dev),
                Tensor::<3>::from_data(TensorData::new(noise.clone(), [b, 16, 7]), &dev),
                Tensor::<2>::from_data(TensorData::new(cond.clone(), [b, 64]), &dev),
            )
        };
        let (a, n, c) = mk();
        let l_ema: f32 = epsilon_mse(policy.unet(), &schedule, a, n, c, &vec![t; b]).into_scalar();
        let (a, n, c) = mk();
        let l_on: f32 = epsilon_mse(&online, &schedule, a, n, c, &vec![t; b]).into_scalar();
        // The same with each row's condition taken from another row.
        let mut shuffled = cond[64..].to_vec();
        shuffled.extend_from_slice(&cond[..64]);
        let (a, n, _) = mk();
        let c = Tensor::<2>::from_data(TensorData::new(shuffled, [b, 64]), &dev);
        let l_shuf: f32 = epsilon_mse(policy.unet(), &schedule, a, n, c, &vec![t; b]).into_scalar();
        println!("t={t:3}: eps-MSE ema {l_ema:.4} online {l_on:.4} shuffled-cond {l_shuf:.4}");
    }
    Ok(())
}
