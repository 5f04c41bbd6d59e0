//! Does a policy follow the data in open loop? At mid-segment play frames (10 in from either
//! end, every 15th, at most 512), the cosine between the policy's summed 8 executed xyz
//! actions (one sample) and the data's, plus the action MSE against always-zero actions.
//! Held-out episodes by default; `TRAIN=1` uses the training episodes, `NOVEL=1` feeds every
//! history slot the current frame (no motion to read), to test whether the policy uses it.
//!
//! usage: policy_open_loop POLICY PLAY_DIR   (results/base_policy.md)
use anyhow::Result;
use disco::policy::DiffusionPolicy;
use disco_data::Dataset;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let policy = DiffusionPolicy::load(&args[1], &disco_nn::cpu_device())?;
    let ds = Dataset::open(&args[2])?;
    let split: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(
        ds.root().join("meta/disco_split.json"),
    )?)?;
    let held: Vec<usize> = split["heldout"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let (prop, scene, act) = (
        ds.require_f32("observation.state")?,
        ds.require_f32("observation.environment_state")?,
        ds.require_f32("action")?,
    );
    let mut frames = Vec::new();
    for seg in ds.segments() {
        if (held.contains(&seg.episode) != std::env::var("TRAIN").is_ok()) && seg.len() > 40 {
            for f in (seg.start + 10..seg.end - 10).step_by(15) {
                if f < 8 {
                    continue;
                }
                frames.push(f);
            }
        }
    }
    frames.truncate(512);
    let mut obs = Vec::new();
    for &f in &frames {
        let to = policy.config().n_obs_steps;
        for j in 0..to {
            // NOVEL: every history slot is the current frame (no motion to read).
            let g = if std::env::var("NOVEL").is_ok() {
                f
            } else {
                f + 1 + j - to
            };
            obs.extend_from_slice(prop.row(g));
            obs.extend_from_slice(scene.row(g));
        }
    }
    let mut rngs: Vec<ChaCha8Rng> = (0..frames.len() as u64)
        .map(ChaCha8Rng::seed_from_u64)
        .collect();
    let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
    let chunks = policy.sample_chunks(&obs, &mut refs);
    let (mut cos_sum, mut n, mut mse, mut mse0) = (0.0f64, 0, 0.0f64, 0.0f64);
    for (b, &f) in frames.iter().enumerate() {
        let ex = chunks.executed(b, 8);
        let (mut dp, mut dd) = ([0.0f64; 3], [0.0f64; 3]);
        for k in 0..8 {
            let a = act.row(f + k);
            for i in 0..3 {
                dp[i] += f64::from(ex[k * 7 + i]);
                dd[i] += f64::from(a[i]);
            }
            for i in 0..7 {
                mse += f64::from(ex[k * 7 + i] - a[i]).powi(2);
                mse0 += f64::from(a[i]).powi(2);
            }
        }
        let (np, nd) = (
            dp.iter().map(|x| x * x).sum::<f64>().sqrt(),
            dd.iter().map(|x| x * x).sum::<f64>().sqrt(),
        );
        if nd > 0.5 && np > 1e-6 {
            cos_sum += (0..3).map(|i| dp[i] * dd[i]).sum::<f64>() / (np * nd);
            n += 1;
        }
    }
    println!("{} frames: mean cosine of 8-step displacement {:.3} over {n} moving frames; action MSE {:.4} vs zero {:.4}", frames.len(), cos_sum / n as f64, mse / (frames.len() * 56) as f64, mse0 / (frames.len() * 56) as f64);
    Ok(())
}
