//! Times the ray-casting renderer on one core: N frames of each camera at the default sizes.
//!
//! `cargo run --release -p disco-sim --example render_bench -- [FRAMES] [SEED] [--save DIR]`
//! prints ms/frame (fastest and median of 10 batches) for the static and gripper cameras, with
//! and without shadow rays; with `--save` it also writes each camera's frame (with shadows) as
//! `DIR/frame_{static,gripper}.png` (how `docs/frame_*.png` were made, with SEED 6).

use std::time::Instant;

use disco_sim::env::PlayTable;
use disco_sim::render::{Camera, Image, Renderer, GRIPPER_SIZE, STATIC_SIZE};
use disco_sim::reset::{rng_for, sample_reset};

/// Renders `frames` frames in 10 batches and returns the fastest and the median batch's
/// ms/frame: on a shared machine the fastest batch is the best estimate of the cost itself.
fn time(
    r: &mut Renderer,
    env: &PlayTable,
    cam: &Camera,
    frames: usize,
    img: &mut Image,
) -> (f64, f64) {
    r.render_into(env, cam, img); // warm-up: sizes the renderer's scratch and the image
    let per_batch = frames.div_ceil(10);
    let mut ms: Vec<f64> = (0..10)
        .map(|_| {
            let t0 = Instant::now();
            for _ in 0..per_batch {
                r.render_into(env, cam, img);
            }
            t0.elapsed().as_secs_f64() * 1e3 / per_batch as f64
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    (ms[0], ms[5])
}

fn main() -> std::io::Result<()> {
    let mut args = std::env::args().skip(1);
    let mut positional = Vec::new();
    let mut save = None;
    while let Some(a) = args.next() {
        if a == "--save" {
            save = args.next();
        } else {
            positional.push(a);
        }
    }
    let frames: usize = positional
        .first()
        .map_or(200, |s| s.parse().expect("FRAMES is a number"));
    let seed: u64 = positional
        .get(1)
        .map_or(0, |s| s.parse().expect("SEED is a number"));

    let mut env = PlayTable::new(&sample_reset(None, &mut rng_for(seed, 0)));
    // A few steps down and forward so the world has been stepped and the tool is in view.
    for _ in 0..5 {
        env.step(&[0.0, 0.3, -0.5, 0.0, 0.0, 0.0, 1.0])
            .expect("finite action");
    }

    let cams = [
        (
            "static",
            Camera::static_calvin(STATIC_SIZE.0, STATIC_SIZE.1),
        ),
        (
            "gripper",
            Camera::gripper(&env, GRIPPER_SIZE.0, GRIPPER_SIZE.1),
        ),
    ];
    let mut r = Renderer::new();
    let mut img = Image::new(1, 1);
    for (name, cam) in &cams {
        for shadows in [true, false] {
            r.shadows = shadows;
            let (best, median) = time(&mut r, &env, cam, frames, &mut img);
            println!(
                "{name:8} {}x{} shadows={shadows:5}: {best:.3} ms/frame best batch, {median:.3} median ({frames} frames)",
                cam.width, cam.height
            );
        }
        if let Some(dir) = &save {
            r.shadows = true;
            r.render_into(&env, cam, &mut img);
            img.save_png(std::path::Path::new(dir).join(format!("frame_{name}.png")))?;
        }
    }
    Ok(())
}
