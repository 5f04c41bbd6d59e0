//! Seeded random initial conditions, as DynaGuide's `generate_reset_state` over CALVIN's random
//! block placement (`reference/dynaguide.md` §4, `reference/calvin.md` §1).
//!
//! Every articulated joint and the LED starts at one end of its range with p = 0.5, except what
//! the task fixes so its goal is reachable; blocks are scattered over CALVIN D's placement
//! surfaces without touching; the tool starts in front of the objects, gripper open.

use std::f32::consts::PI;

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::layout::{self, Block, SWITCH_RANGE, SWITCH_TRIGGER};
use crate::state::{BlockPose, ResetState, SceneObs, NEUTRAL_EULER};
use crate::task::{Task, BLOCK_REST_Z};

/// The door's "open" reset value (DynaGuide's 0.27, just inside the 0.28 limit).
pub const DOOR_OPEN: f32 = 0.27;
/// The drawer's "open" reset value (DynaGuide's 0.16 of 0.22).
pub const DRAWER_OPEN: f32 = 0.16;
/// The switch's "on" reset value: the top of its travel.
pub const SWITCH_ON: f32 = SWITCH_RANGE.1;

/// A rectangle (in xy) over which a block's centre is sampled uniformly.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Surface {
    pub min: [f32; 2],
    pub max: [f32; 2],
}

impl Surface {
    pub fn contains(&self, [x, y]: [f32; 2]) -> bool {
        (self.min[0]..=self.max[0]).contains(&x) && (self.min[1]..=self.max[1]).contains(&y)
    }

    fn sample(&self, rng: &mut impl Rng) -> [f32; 2] {
        [
            rng.random_range(self.min[0]..=self.max[0]),
            rng.random_range(self.min[1]..=self.max[1]),
        ]
    }
}

/// CALVIN D's `table` placement box: the desk top right of the button pedestal.
pub const TABLE: Surface = Surface {
    min: [0.0, -0.15],
    max: [0.35, -0.03],
};
/// CALVIN D's `slider_left` box: the left part of the plank behind the sliding door. CALVIN's
/// box spans y ∈ [0.05, 0.12]; our door panel leans back over the plank's front, so blocks
/// start behind it, y ∈ [0.09, 0.115] (the cabinet's back wall is at 0.16).
pub const SLIDER_LEFT: Surface = Surface {
    min: [-0.32, 0.09],
    max: [-0.16, 0.115],
};
/// CALVIN D's `slider_right` box: the right part of the plank (y narrowed as `SLIDER_LEFT`).
pub const SLIDER_RIGHT: Surface = Surface {
    min: [-0.05, 0.09],
    max: [0.13, 0.115],
};
/// Where a block not fixed by the task may start, each chosen with equal probability.
pub const SURFACES: [Surface; 3] = [TABLE, SLIDER_LEFT, SLIDER_RIGHT];

/// Clearance (m) added to each block's footprint circle, so blocks never start in contact.
pub const FOOTPRINT_MARGIN: f32 = 0.01;
/// CALVIN gives up on a block layout after this many tries.
pub const MAX_TRIES: usize = 1000;

/// Tool start box. In front of every object and above the blocks, the region DynaGuide's reset
/// poses come from (z > 0.53, x ∈ [0, 0.35], gripper open).
pub const TCP_X: (f32, f32) = (-0.05, 0.30);
pub const TCP_Y: (f32, f32) = (-0.26, -0.18);
pub const TCP_Z: (f32, f32) = (0.53, 0.60);
/// Half-width (rad) of the uniform jitter added to the neutral tool yaw.
pub const TCP_YAW_JITTER: f32 = 0.1;

/// The random stream for one episode of a run: `seed` keys a ChaCha8 generator and `episode`
/// selects one of its 2⁶⁴ independent streams. An episode's reset and noise are therefore the
/// same whichever order or thread episodes run in, and no two episodes of a seed share draws.
pub fn rng_for(seed: u64, episode: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(episode);
    rng
}

/// A random initial condition that leaves `task` (if any) feasible.
///
/// Draws happen in a fixed order (door, drawer, switch, LED coins, the tool pose, then blocks)
/// and the coins are drawn even when the task fixes their value. So with one random stream,
/// resets for different tasks share everything the tasks do not constrain except the block
/// layout, which depends on the task's feasibility check: paired comparisons across tasks.
pub fn sample_reset(task: Option<Task>, rng: &mut impl Rng) -> ResetState {
    // `Some(true)` forces the high end of a joint (or the LED on), `Some(false)` the low end.
    let fixed = |high: Task, low: Task| match task {
        Some(t) if t == high => Some(true),
        Some(t) if t == low => Some(false),
        _ => None,
    };
    let door_open = coin(rng, fixed(Task::DoorRight, Task::DoorLeft));
    let drawer_open = coin(rng, fixed(Task::DrawerClose, Task::DrawerOpen));
    let switch_on = coin(rng, fixed(Task::SwitchOff, Task::SwitchOn));
    let led = coin(rng, fixed(Task::ButtonOff, Task::ButtonOn));

    let tcp_pos = [
        rng.random_range(TCP_X.0..=TCP_X.1),
        rng.random_range(TCP_Y.0..=TCP_Y.1),
        rng.random_range(TCP_Z.0..=TCP_Z.1),
    ];
    let mut tcp_euler = NEUTRAL_EULER;
    tcp_euler[2] += rng.random_range(-TCP_YAW_JITTER..=TCP_YAW_JITTER);

    let mut reset = ResetState {
        door: if door_open { DOOR_OPEN } else { 0.0 },
        drawer: if drawer_open { DRAWER_OPEN } else { 0.0 },
        switch: if switch_on { SWITCH_ON } else { 0.0 },
        led,
        blocks: [BlockPose {
            pos: [0.0; 3],
            yaw: 0.0,
        }; 3],
        tcp_pos,
        tcp_euler,
        gripper_open: true,
    };
    place_blocks(task, &mut reset, rng);
    reset
}

/// A fair coin, unless `forced`; drawn either way to keep the stream aligned across tasks.
fn coin(rng: &mut impl Rng, forced: Option<bool>) -> bool {
    let flip = rng.random_bool(0.5);
    forced.unwrap_or(flip)
}

/// Scatters the blocks as CALVIN does, retrying the whole layout until no two footprints
/// overlap and the task is feasible. The task's block always goes on the table box: the only
/// box on the desk top, so the only one a lift or push is feasible from.
fn place_blocks(task: Option<Task>, reset: &mut ResetState, rng: &mut impl Rng) {
    let task_block = task.and_then(|t| t.block());
    for _ in 0..MAX_TRIES {
        for b in Block::ALL {
            let surface = if Some(b) == task_block {
                &TABLE
            } else {
                SURFACES.choose(rng).unwrap()
            };
            let [x, y] = surface.sample(rng);
            reset.blocks[b.index()] = BlockPose {
                pos: [x, y, BLOCK_REST_Z],
                yaw: rng.random_range(-PI..PI),
            };
        }
        if !blocks_overlap(&reset.blocks) && task.is_none_or(|t| t.feasible(&reset.scene_obs())) {
            return;
        }
    }
    // About half of all tries succeed (two on average, at most 19 over 90,000 resets), so
    // reaching this means the surfaces or block sizes were changed into an impossible layout.
    panic!("no valid block layout in {MAX_TRIES} tries for task {task:?}");
}

/// Radius (m) of a conservative circle around a block's footprint at any yaw: half its xy
/// diagonal plus [`FOOTPRINT_MARGIN`].
pub fn footprint_radius(b: Block) -> f32 {
    let [sx, sy, _] = b.size();
    0.5 * sx.hypot(sy) + FOOTPRINT_MARGIN
}

/// Whether any two blocks' footprint circles intersect.
fn blocks_overlap(blocks: &[BlockPose; 3]) -> bool {
    let apart = |a: Block, b: Block| {
        let (p, q) = (blocks[a.index()].pos, blocks[b.index()].pos);
        (p[0] - q[0]).hypot(p[1] - q[1]) >= footprint_radius(a) + footprint_radius(b)
    };
    let [r, g, p] = Block::ALL;
    !(apart(r, g) && apart(r, p) && apart(g, p))
}

impl ResetState {
    /// The `scene_obs` this reset produces at rest: the bulb follows the switch, the button is
    /// released, blocks lie flat (euler = (0, 0, yaw)).
    pub fn scene_obs(&self) -> SceneObs {
        let mut s = [0.0; layout::SCENE_DIM];
        s[layout::DOOR] = self.door;
        s[layout::DRAWER] = self.drawer;
        s[layout::SWITCH] = self.switch;
        s[layout::BULB] = f32::from(u8::from(self.switch > SWITCH_TRIGGER));
        s[layout::LED] = f32::from(u8::from(self.led));
        for b in Block::ALL {
            let (o, pose) = (b.obs_offset(), self.blocks[b.index()]);
            s[o..o + 3].copy_from_slice(&pose.pos);
            s[o + 5] = pose.yaw;
        }
        SceneObs(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::Side;

    const SAMPLES: u64 = 1000;

    fn resets(task: Option<Task>) -> impl Iterator<Item = ResetState> {
        (0..SAMPLES).map(move |e| sample_reset(task, &mut rng_for(42, e)))
    }

    #[test]
    fn resets_are_deterministic_per_seed_and_episode() {
        let a = sample_reset(Some(Task::SwitchOn), &mut rng_for(7, 3));
        assert_eq!(a, sample_reset(Some(Task::SwitchOn), &mut rng_for(7, 3)));
        assert_ne!(a, sample_reset(Some(Task::SwitchOn), &mut rng_for(7, 4)));
        assert_ne!(a, sample_reset(Some(Task::SwitchOn), &mut rng_for(8, 3)));
        // Episode streams do not overlap: episode 1 is not episode 0 shifted by a few draws.
        let mut zero = rng_for(7, 0);
        let first: Vec<u64> = (0..4).map(|_| zero.random()).collect();
        let mut next = rng_for(7, 1);
        assert!((0..64)
            .map(|_| next.random::<u64>())
            .all(|v| !first.contains(&v)));
    }

    #[test]
    fn unconstrained_parts_are_shared_across_tasks() {
        let (a, b) = (Task::SwitchOn, Task::DoorLeft);
        for e in 0..50 {
            let ra = sample_reset(Some(a), &mut rng_for(1, e));
            let rb = sample_reset(Some(b), &mut rng_for(1, e));
            assert_eq!(
                (ra.drawer, ra.led, ra.tcp_pos, ra.tcp_euler),
                (rb.drawer, rb.led, rb.tcp_pos, rb.tcp_euler)
            );
        }
    }

    #[test]
    fn every_task_is_feasible_from_every_reset() {
        for task in Task::ALL {
            for r in resets(Some(task)) {
                assert!(task.feasible(&r.scene_obs()), "{task}: {r:?}");
                if let Some(b) = task.block() {
                    let [x, y, _] = r.blocks[b.index()].pos;
                    assert!(TABLE.contains([x, y]), "{task}: block off the table {r:?}");
                }
            }
        }
    }

    #[test]
    fn tasks_fix_exactly_their_own_joint() {
        for task in Task::ARTICULATED {
            let (mut door, mut drawer, mut switch, mut led) = (0, 0, 0, 0);
            for r in resets(Some(task)) {
                door += usize::from(r.door > 0.0);
                drawer += usize::from(r.drawer > 0.0);
                switch += usize::from(r.switch > 0.0);
                led += usize::from(r.led);
            }
            let all = SAMPLES as usize;
            let expected = |fixed_high: Task, fixed_low: Task| {
                if task == fixed_high {
                    all..=all
                } else if task == fixed_low {
                    0..=0
                } else {
                    400..=600 // a fair coin: 1000 flips land in [400, 600] except with p < 1e-9
                }
            };
            assert!(
                expected(Task::DoorRight, Task::DoorLeft).contains(&door),
                "{task} door {door}"
            );
            assert!(
                expected(Task::DrawerClose, Task::DrawerOpen).contains(&drawer),
                "{task} drawer {drawer}"
            );
            assert!(
                expected(Task::SwitchOff, Task::SwitchOn).contains(&switch),
                "{task} switch {switch}"
            );
            assert!(
                expected(Task::ButtonOff, Task::ButtonOn).contains(&led),
                "{task} led {led}"
            );
        }
    }

    #[test]
    fn joints_take_only_their_two_reset_values() {
        for r in resets(None) {
            assert!(r.door == 0.0 || r.door == DOOR_OPEN);
            assert!(r.drawer == 0.0 || r.drawer == DRAWER_OPEN);
            assert!(r.switch == 0.0 || r.switch == SWITCH_ON);
            assert_eq!(r.scene_obs().bulb() == 1.0, r.switch == SWITCH_ON);
        }
    }

    #[test]
    fn blocks_never_overlap_and_stay_on_their_surfaces() {
        let mut on_table = [0usize; 3];
        for task in [
            None,
            Some(Task::Lift(Block::Pink)),
            Some(Task::Push(Block::Red, Side::Right)),
        ] {
            for r in resets(task) {
                for (i, a) in r.blocks.iter().enumerate() {
                    let [x, y, z] = a.pos;
                    assert!(SURFACES.iter().any(|s| s.contains([x, y])) && z == BLOCK_REST_Z);
                    assert!((-PI..PI).contains(&a.yaw));
                    on_table[i] += usize::from(task.is_none() && TABLE.contains([x, y]));
                    for (j, b) in r.blocks.iter().enumerate().skip(i + 1) {
                        let d = (a.pos[0] - b.pos[0]).hypot(a.pos[1] - b.pos[1]);
                        let clearance =
                            footprint_radius(Block::ALL[i]) + footprint_radius(Block::ALL[j]);
                        assert!(d >= clearance, "{r:?}");
                    }
                }
            }
        }
        // Without a task, every block sometimes lands on the table and sometimes on the plank.
        assert!(on_table.iter().all(|&n| n > 100 && n < 900), "{on_table:?}");
    }

    #[test]
    fn tool_starts_open_in_its_box_with_neutral_orientation() {
        for r in resets(None) {
            let [x, y, z] = r.tcp_pos;
            assert!((TCP_X.0..=TCP_X.1).contains(&x) && (TCP_Y.0..=TCP_Y.1).contains(&y));
            assert!((TCP_Z.0..=TCP_Z.1).contains(&z));
            assert_eq!(r.tcp_euler[..2], NEUTRAL_EULER[..2]);
            assert!((r.tcp_euler[2] - NEUTRAL_EULER[2]).abs() <= TCP_YAW_JITTER + 1e-6);
            assert!(r.gripper_open);
        }
    }
}
