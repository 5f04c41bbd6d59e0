//! Scripted skills: waypoint controllers that emit the same 7-D relative actions a policy does.
//!
//! A skill is planned from the current scene state into a list of [`Waypoint`]s; a [`Script`]
//! then turns the list into actions step by step. The controller steers the *target* pose
//! (which CALVIN's relative actions integrate), so a blocked gripper never accumulates a
//! runaway target: pushes end at most a few millimetres past the contact, and the force stays
//! bounded by the PD law. Each plan draws its approach offsets, speeds and action noise from
//! the caller's RNG, so play data is varied but reproducible.

use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::geometry;
use crate::layout::{
    Block, ACTION_DIM, DOOR_RANGE, DRAWER_RANGE, MAX_REL_ORN, MAX_REL_POS, SWITCH_RANGE,
};
use crate::state::{Proprio, Snapshot, NEUTRAL_EULER};
use crate::task::{footprint_half_extents, Task};

/// One target of a script: a tool position and yaw, a gripper state, and how to get there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Waypoint {
    pub pos: [f32; 3],
    pub yaw: f32,
    pub open: bool,
    /// Largest |action| on the position axes (1.0 = 2 cm per step).
    pub speed: f32,
    /// Control steps to keep commanding this waypoint once the target has reached it (lets the
    /// gripper settle, the fingers close, or a press complete).
    pub hold: u32,
    /// The manipulated object has stopped once this waypoint is done: the behaviour segment
    /// ends here and the retreat belongs to what follows (DynaGuide's segmentation).
    pub ends_behaviour: bool,
}

/// How far a skill goes: to completion, part way (a push that stops short), or an approach
/// that is abandoned before contact. Play data mixes all three, as human play does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Extent {
    Complete,
    /// Fraction of the full joint travel (articulated parts) or of the push distance.
    Partial(f32),
    Abandon,
}

/// Safe height for moving over the desk (above blocks and the button).
const CRUISE_Z: f32 = 0.54;
/// Tool height for touching a block resting on the desk (block centre 0.46, tips 1 cm lower).
const BLOCK_Z: f32 = 0.463;
/// Half the closed fingers' thickness along the finger axis (two 6 mm pads).
const CLOSED_HALF: f32 = 0.012;

/// Wraps an angle to (−π, π].
pub fn wrap(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f32::consts::PI {
        a -= two_pi;
    } else if a <= -std::f32::consts::PI {
        a += two_pi;
    }
    a
}

/// Turns waypoints into actions. Finishes when the last waypoint has been held.
#[derive(Clone, Debug)]
pub struct Script {
    waypoints: Vec<Waypoint>,
    index: usize,
    held: u32,
    noise: f32,
    steps: u32,
}

/// A script never runs longer than this many control steps (a stuck gripper gives up).
pub const MAX_SCRIPT_STEPS: u32 = 400;

impl Script {
    pub fn new(waypoints: Vec<Waypoint>, noise: f32) -> Self {
        Script {
            waypoints,
            index: 0,
            held: 0,
            noise,
            steps: 0,
        }
    }

    pub fn waypoints(&self) -> &[Waypoint] {
        &self.waypoints
    }

    /// True once the waypoint that ends the behaviour (if any) has been completed.
    pub fn behaviour_done(&self) -> bool {
        self.waypoints[..self.index.min(self.waypoints.len())]
            .iter()
            .any(|w| w.ends_behaviour)
    }

    pub fn is_done(&self) -> bool {
        self.index >= self.waypoints.len() || self.steps >= MAX_SCRIPT_STEPS
    }

    /// The next action given the current target pose (`PlayTable::target`) and proprio, or
    /// `None` when the script is finished.
    pub fn act(
        &mut self,
        target: ([f32; 3], [f32; 3]),
        proprio: &Proprio,
        rng: &mut impl Rng,
    ) -> Option<[f32; ACTION_DIM]> {
        if self.is_done() {
            return None;
        }
        let wp = self.waypoints[self.index];
        let (tpos, teuler) = target;
        let mut a = [0.0f32; ACTION_DIM];
        let mut reached = true;
        for i in 0..3 {
            let e = (wp.pos[i] - tpos[i]) / MAX_REL_POS;
            a[i] = e.clamp(-wp.speed, wp.speed);
            reached &= e.abs() < 0.05;
        }
        let want = [NEUTRAL_EULER[0], NEUTRAL_EULER[1], wp.yaw];
        for i in 0..3 {
            let e = wrap(want[i] - teuler[i]) / MAX_REL_ORN;
            a[3 + i] = e.clamp(-1.0, 1.0);
            reached &= e.abs() < 0.05;
        }
        a[6] = if wp.open { 1.0 } else { -1.0 };
        // Fingers must have finished moving before a waypoint that changed them counts.
        let fingers_settled = !wp.open || proprio.gripper_width() > 0.075 || self.held > 12;
        if reached && fingers_settled {
            self.held += 1;
            if self.held > wp.hold {
                self.index += 1;
                self.held = 0;
            }
        }
        if self.noise > 0.0 {
            let n = Normal::new(0.0, self.noise).expect("noise std is finite and positive");
            for v in a.iter_mut().take(3) {
                *v = (*v + n.sample(rng)).clamp(-1.0, 1.0);
            }
        }
        self.steps += 1;
        Some(a)
    }
}

/// Randomisation of one plan.
struct Style {
    speed: f32,
    slow: f32,
    jitter: [f32; 2],
}

impl Style {
    fn draw(rng: &mut impl Rng) -> Style {
        Style {
            speed: rng.random_range(0.5..1.0),
            slow: rng.random_range(0.3..0.5),
            jitter: [
                rng.random_range(-0.006..0.006),
                rng.random_range(-0.006..0.006),
            ],
        }
    }
}

fn wp(pos: [f32; 3], yaw: f32, open: bool, speed: f32, hold: u32) -> Waypoint {
    Waypoint {
        pos,
        yaw,
        open,
        speed,
        hold,
        ends_behaviour: false,
    }
}

/// Marks the last waypoint pushed so far as the end of the behaviour.
fn end_behaviour(w: &mut [Waypoint]) {
    if let Some(last) = w.last_mut() {
        last.ends_behaviour = true;
    }
}

/// Default action-noise standard deviation on the position axes (in action units).
pub const ACTION_NOISE: f32 = 0.05;

/// Plans `task` from `snap` with the given extent. Returns `None` when the task is not
/// feasible from this state or its approach is blocked (e.g. another block stands where the
/// gripper must descend).
pub fn plan(task: Task, snap: &Snapshot, extent: Extent, rng: &mut impl Rng) -> Option<Script> {
    if !task.feasible(&snap.scene) {
        return None;
    }
    let s = &snap.scene;
    let st = Style::draw(rng);
    let yaw0 = NEUTRAL_EULER[2];
    let frac = |full: f32| match extent {
        Extent::Complete => full,
        Extent::Partial(f) => full * f,
        Extent::Abandon => 0.0,
    };
    let abandon = matches!(extent, Extent::Abandon);
    let [jx, jy] = st.jitter;
    let mut w = Vec::with_capacity(8);
    match task {
        Task::ButtonOn | Task::ButtonOff => {
            let [bx, by, _] = geometry::BUTTON.origin;
            let (x, y) = (bx + jx, by + jy);
            w.push(wp([x, y, CRUISE_Z], yaw0, false, st.speed, 2));
            if !abandon {
                // Cap top is 0.484; full travel needs the tips at 0.464 (TCP 0.474). Aim lower
                // and let the button's limit stop the gripper.
                w.push(wp([x, y, 0.452], yaw0, false, st.slow, 4));
                end_behaviour(&mut w);
            }
            w.push(wp([x, y, CRUISE_Z], yaw0, false, st.speed, 0));
        }
        Task::SwitchOn | Task::SwitchOff => {
            let q = s.switch();
            let axis = geometry::SWITCH.axis;
            let c = geometry::joint_position(&geometry::SWITCH, q);
            let half = geometry::SWITCH_HALF;
            let x = c[0] + jx;
            if task == Task::SwitchOn {
                let face_y = c[1] - half[1];
                let touch = [x, face_y - 0.010, c[2]];
                w.push(wp(
                    [x, face_y - 0.05, c[2] + 0.02],
                    yaw0,
                    false,
                    st.speed,
                    0,
                ));
                w.push(wp([x, face_y - 0.03, c[2]], yaw0, false, st.speed, 1));
                if !abandon {
                    w.push(wp(touch, yaw0, false, st.slow, 1));
                    let d = (frac(SWITCH_RANGE.1 - q) + 0.012).min(SWITCH_RANGE.1 - q + 0.012);
                    let pushed = [x, touch[1] + axis[1] * d + 0.004, touch[2] + axis[2] * d];
                    w.push(wp(pushed, yaw0, false, st.slow, 2));
                    end_behaviour(&mut w);
                    w.push(wp(
                        [x, pushed[1] - 0.06, pushed[2] + 0.01],
                        yaw0,
                        false,
                        st.speed,
                        0,
                    ));
                } else {
                    w.push(wp(
                        [x, face_y - 0.08, c[2] + 0.03],
                        yaw0,
                        false,
                        st.speed,
                        0,
                    ));
                }
            } else {
                let top = c[2] + half[2];
                let over = [x, c[1], top + 0.012];
                w.push(wp([x, c[1] - 0.06, top + 0.06], yaw0, false, st.speed, 0));
                w.push(wp([x, c[1], top + 0.04], yaw0, false, st.speed, 1));
                if !abandon {
                    w.push(wp(over, yaw0, false, st.slow, 1));
                    let d = frac(q) + 0.012;
                    let pushed = [x, over[1] - axis[1] * d, over[2] - axis[2] * d - 0.004];
                    w.push(wp(pushed, yaw0, false, st.slow, 2));
                    end_behaviour(&mut w);
                    w.push(wp(
                        [x, pushed[1] - 0.05, pushed[2] + 0.05],
                        yaw0,
                        false,
                        st.speed,
                        0,
                    ));
                } else {
                    w.push(wp([x, c[1] - 0.08, top + 0.07], yaw0, false, st.speed, 0));
                }
            }
        }
        Task::DrawerOpen | Task::DrawerClose => {
            let q = s.drawer();
            let x = geometry::DRAWER.origin[0] + jx * 0.5;
            // Handle stem spans y ∈ [-0.23, -0.18] − q; its crossbar is in front, to −0.245 − q.
            if task == Task::DrawerOpen {
                let y = -0.205 - q;
                w.push(wp([x, y, 0.45], yaw0, true, st.speed, 1));
                if !abandon {
                    w.push(wp([x, y, 0.375], yaw0, true, st.slow, 1));
                    w.push(wp([x, y, 0.375], yaw0, false, st.slow, 10));
                    let goal = q + frac(DRAWER_RANGE.1 - q);
                    let y1 = -0.205 - goal;
                    w.push(wp([x, y1, 0.375], yaw0, false, st.slow, 2));
                    end_behaviour(&mut w);
                    w.push(wp([x, y1, 0.375], yaw0, true, st.slow, 6));
                    w.push(wp([x, y1 - 0.02, 0.45], yaw0, true, st.speed, 0));
                } else {
                    w.push(wp([x, y - 0.05, 0.47], yaw0, true, st.speed, 0));
                }
            } else {
                // Push the crossbar's front face (y = −0.245 − q) with the closed fingers.
                let y = -0.275 - q;
                w.push(wp([x, y, 0.45], yaw0, false, st.speed, 0));
                if !abandon {
                    w.push(wp([x, y, 0.375], yaw0, false, st.slow, 1));
                    let y1 = -0.255 - (q - frac(q)) + 0.006;
                    w.push(wp([x, y1, 0.375], yaw0, false, st.slow, 3));
                    end_behaviour(&mut w);
                    w.push(wp([x, y1 - 0.05, 0.45], yaw0, false, st.speed, 0));
                } else {
                    w.push(wp([x, y - 0.05, 0.47], yaw0, false, st.speed, 0));
                }
            }
        }
        Task::DoorLeft | Task::DoorRight => {
            let q = s.door();
            let hx = geometry::DOOR.origin[0] - q;
            let (y, z) = (0.03 + jy * 0.3, 0.555 + jx);
            let side = if task == Task::DoorLeft { 1.0 } else { -1.0 };
            let beside = hx + side * 0.045;
            w.push(wp([beside, -0.06, z + 0.01], yaw0, false, st.speed, 0));
            w.push(wp([beside, y, z], yaw0, false, st.speed, 1));
            if !abandon {
                let room = if side > 0.0 { DOOR_RANGE.1 - q } else { q };
                let d = frac(room) + 0.008;
                let x1 = hx - side * d + side * (0.012 + CLOSED_HALF);
                w.push(wp([x1, y, z], yaw0, false, st.slow, 2));
                end_behaviour(&mut w);
                w.push(wp([x1, -0.06, z + 0.01], yaw0, false, st.speed, 0));
            } else {
                w.push(wp([beside, -0.08, z + 0.02], yaw0, false, st.speed, 0));
            }
        }
        Task::Push(b, side) => {
            let [px, py, _] = s.block_pos(b);
            let [hx, _] = footprint_half_extents(b, s.block_euler(b)[2]);
            let sign = side.sign();
            let start = px - sign * (hx + CLOSED_HALF + 0.025);
            if !clear_for_descent(snap, b, [start, py], CLOSED_HALF + 0.01) {
                return None;
            }
            let y = py + jy;
            w.push(wp([start, y, CRUISE_Z], yaw0, false, st.speed, 1));
            if !abandon {
                w.push(wp([start, y, BLOCK_Z], yaw0, false, st.slow, 1));
                let travel = frac(0.15) + 0.025;
                w.push(wp(
                    [start + sign * travel, y, BLOCK_Z],
                    yaw0,
                    false,
                    st.slow,
                    1,
                ));
                end_behaviour(&mut w);
                w.push(wp(
                    [start + sign * (travel - 0.02), y, CRUISE_Z],
                    yaw0,
                    false,
                    st.speed,
                    0,
                ));
            } else {
                w.push(wp(
                    [start - sign * 0.05, y, CRUISE_Z + 0.02],
                    yaw0,
                    false,
                    st.speed,
                    0,
                ));
            }
        }
        Task::Lift(b) => {
            let [px, py, _] = s.block_pos(b);
            let yaw = grasp_yaw(b, s.block_euler(b)[2], yaw0);
            // Open fingers reach 4 cm each side of the TCP along the finger axis.
            if !clear_for_descent(snap, b, [px, py], 0.06) {
                return None;
            }
            w.push(wp([px, py, CRUISE_Z], yaw, true, st.speed, 2));
            if !abandon {
                w.push(wp([px, py, BLOCK_Z], yaw, true, st.slow, 2));
                w.push(wp([px, py, BLOCK_Z], yaw, false, st.slow, 12));
                let lift_z = BLOCK_Z + frac(0.07) + 0.01;
                w.push(wp([px, py, lift_z], yaw, false, st.slow, 6));
                end_behaviour(&mut w);
                // Put it back down where it was, as a player returning the block.
                w.push(wp([px, py, BLOCK_Z + 0.004], yaw, false, st.slow, 2));
                w.push(wp([px, py, BLOCK_Z + 0.004], yaw, true, st.slow, 6));
                w.push(wp([px, py, CRUISE_Z], yaw, true, st.speed, 0));
            } else {
                w.push(wp(
                    [px + 0.05, py - 0.05, CRUISE_Z + 0.02],
                    yaw,
                    true,
                    st.speed,
                    0,
                ));
            }
        }
    }
    Some(Script::new(w, ACTION_NOISE))
}

/// Yaw that puts the finger axis across the block's 4 cm side, closest to `current`.
/// Fingers separate along (sin ψ, −cos ψ) and a block's local y is (−sin β, cos β), so ψ = β
/// modulo π (modulo π/2 for the cube).
fn grasp_yaw(b: Block, block_yaw: f32, current: f32) -> f32 {
    let period = if b == Block::Blue {
        std::f32::consts::FRAC_PI_2
    } else {
        std::f32::consts::PI
    };
    let k = ((current - block_yaw) / period).round();
    block_yaw + k * period
}

/// No other block stands within `radius` (plus its own footprint) of where the gripper
/// descends next to or onto block `b`, and the spot is not over the button pedestal.
fn clear_for_descent(snap: &Snapshot, b: Block, at: [f32; 2], radius: f32) -> bool {
    let (px, py) = crate::task::PEDESTAL;
    let pad = radius + 0.01;
    if at[0] > px.0 - pad && at[0] < px.1 + pad && at[1] > py.0 - pad && at[1] < py.1 + pad {
        return false;
    }
    Block::ALL.iter().filter(|&&o| o != b).all(|&o| {
        let p = snap.scene.block_pos(o);
        let [hx, hy] = footprint_half_extents(o, snap.scene.block_euler(o)[2]);
        (p[0] - at[0]).abs() > hx + radius || (p[1] - at[1]).abs() > hy + radius
    })
}

/// A free motion to a random point in front of the objects (between skills in play data).
pub fn free_motion(rng: &mut impl Rng) -> Script {
    let pos = [
        rng.random_range(-0.25..0.35),
        rng.random_range(-0.28..-0.16),
        rng.random_range(0.50..0.62),
    ];
    let yaw = NEUTRAL_EULER[2] + rng.random_range(-0.15..0.15);
    let open = rng.random_bool(0.7);
    Script::new(
        vec![wp(pos, yaw, open, rng.random_range(0.4..1.0), 2)],
        ACTION_NOISE,
    )
}
