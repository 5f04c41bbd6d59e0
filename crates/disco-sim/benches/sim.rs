//! Simulator throughput: `cargo bench -p disco-sim --bench sim`.
//!
//! Reports control steps per second on one core (8 physics substeps each) for an idle gripper,
//! for scripted play (contact-rich: pushes, grasps, presses), and rendering time per frame.
//! Single-threaded on purpose: rollouts parallelise across environments, one per core.

use std::time::Instant;

use disco_sim::env::PlayTable;
use disco_sim::play::{play_episode, PlayConfig};
use disco_sim::render::{Camera, Renderer, RgbImage};
use disco_sim::reset::{rng_for, sample_reset};

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

fn main() {
    println!(
        "machine: {} ({} logical cores), single thread",
        cpu_name(),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );

    let reset = sample_reset(None, &mut rng_for(0, 0));
    let mut env = PlayTable::new(&reset);
    let n = 3000;
    let t0 = Instant::now();
    for _ in 0..n {
        env.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
    }
    let idle = n as f64 / t0.elapsed().as_secs_f64();
    println!(
        "idle gripper:    {idle:8.0} control steps/s ({:.0} physics steps/s)",
        idle * 8.0
    );

    let cfg = PlayConfig::default();
    let t0 = Instant::now();
    let mut steps = 0;
    for i in 0..12 {
        steps += play_episode(&cfg, 1, i).unwrap().len();
    }
    let play = steps as f64 / t0.elapsed().as_secs_f64();
    println!("scripted play:   {play:8.0} control steps/s over {steps} steps (12 episodes, incl. resets)");

    for (name, mut cam, frames) in [
        ("static 128x128", Camera::static_calvin(128, 128), 200),
        ("static 200x200", Camera::static_calvin(200, 200), 100),
        ("gripper 84x84", Camera::gripper(&env, 84, 84), 200),
    ] {
        let mut renderer = Renderer::default();
        let mut img = RgbImage::new(cam.width, cam.height);
        let t0 = Instant::now();
        for _ in 0..frames {
            if name.starts_with("gripper") {
                cam = Camera::gripper(&env, 84, 84);
            }
            renderer.render_into(&env, &cam, &mut img);
        }
        println!(
            "render {name}: {:6.2} ms/frame",
            t0.elapsed().as_secs_f64() * 1e3 / frames as f64
        );
    }
}
