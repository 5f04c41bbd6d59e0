//! What the progress model learns to predict: for a frame and a task, how soon the task is
//! done from there.
//!
//! The target of frame `t` for task `T` is `γ^Δ`, `Δ` the first step count in `1..=horizon`
//! after which `T`'s CALVIN predicate holds between the scene at `t` and the scene at `t + Δ`
//! (the same episode), and 0 when none does. It is 1 just before a completion, falls by `γ`
//! per step of distance from one, and is 0 where the task is not done within the horizon —
//! or cannot be (the LED already on, for button_on): a value of "completion from here",
//! discounted by how long it takes. Fast completions score higher, which is what the
//! fastest-half selection found students need (`results/disco.md` §5).

use disco_sim::{SceneObs, Snapshot, Task, SCENE_DIM};

/// Appends the targets of every frame of one episode to `out`, frame after frame, one value
/// per task of `tasks` in order: `scenes` holds the episode's scene states, `SCENE_DIM` values
/// a frame.
///
/// # Panics
/// If `scenes` is not whole frames.
pub fn completion_targets(
    scenes: &[f32],
    tasks: &[Task],
    discount: f32,
    horizon: usize,
    out: &mut Vec<f32>,
) {
    assert!(
        scenes.len().is_multiple_of(SCENE_DIM),
        "completion_targets: scenes must be whole frames"
    );
    let snapshots: Vec<Snapshot> = scenes
        .chunks_exact(SCENE_DIM)
        .map(|row| Snapshot {
            scene: SceneObs(row.try_into().expect("a scene row")),
            ..Default::default()
        })
        .collect();
    let frames = snapshots.len();
    out.reserve(frames * tasks.len());
    for t in 0..frames {
        for task in tasks {
            let last = (t + horizon).min(frames - 1);
            let first = (t + 1..=last).find(|&u| task.success(&snapshots[t], &snapshots[u]));
            out.push(first.map_or(0.0, |u| discount.powi((u - t) as i32)));
        }
    }
}

#[cfg(test)]
mod tests {
    use disco_sim::layout::{DRAWER, LED};

    use super::*;

    /// An episode whose drawer follows `drawer` and whose LED follows `led`.
    fn scenes(drawer: &[f32], led: &[f32]) -> Vec<f32> {
        drawer
            .iter()
            .zip(led)
            .flat_map(|(&d, &l)| {
                let mut s = [0.0; SCENE_DIM];
                s[DRAWER] = d;
                s[LED] = l;
                s
            })
            .collect()
    }

    #[test]
    fn the_target_is_the_discount_to_the_power_of_the_steps_to_completion() {
        // The drawer opens by 0.13 (> 0.12) between frames 0 and 3, the LED turns on at 2.
        let s = scenes(&[0.0, 0.05, 0.1, 0.13, 0.13], &[0.0, 0.0, 1.0, 1.0, 1.0]);
        let tasks = [Task::DrawerOpen, Task::ButtonOn, Task::DrawerClose];
        let mut out = Vec::new();
        completion_targets(&s, &tasks, 0.5, 10, &mut out);
        let rows: Vec<&[f32]> = out.chunks(3).collect();
        assert_eq!(rows[0], [0.125, 0.25, 0.0]);
        // From frame 1 the drawer must pass 0.17: it never does; the LED is 1 step away.
        assert_eq!(rows[1], [0.0, 0.5, 0.0]);
        // The LED is on from frame 2: button_on cannot be done from there.
        assert_eq!(rows[2], [0.0, 0.0, 0.0]);
        assert_eq!(rows[4], [0.0, 0.0, 0.0], "the last frame looks at nothing");
        // A horizon of 2 steps does not reach frame 3 from frame 0.
        out.clear();
        completion_targets(&s, &tasks, 0.5, 2, &mut out);
        assert_eq!(&out[..3], [0.0, 0.25, 0.0]);
    }
}
