//! The tasks a policy is steered toward, with CALVIN's success checks (`calvin_env/envs/tasks.py`).
//!
//! A task is judged CALVIN's way: a predicate on the snapshot captured when the task began
//! (`start`) and the current one (`now`), evaluated after every step; the first `true` is a
//! success. The thresholds are CALVIN's (see `reference/calvin.md` §3). Besides the predicate,
//! each task knows the DynaGuide first event that counts as doing it ([`Task::event`]), whether
//! a scene leaves room to do it ([`Task::feasible`], what resets guarantee) and a signed progress
//! measure used to rank teacher rollouts ([`Task::progress`]).

use std::fmt;
use std::str::FromStr;

use crate::events::Event;
use crate::layout::{Block, DOOR_RANGE, DRAWER_RANGE};
use crate::state::{Contacts, SceneObs, Snapshot};

/// CALVIN `move_slider_left/right`: the door must move more than this (m) from its start.
pub const DOOR_DELTA: f32 = 0.15;
/// CALVIN `open/close_drawer`: the drawer must move more than this (m) from its start.
pub const DRAWER_DELTA: f32 = 0.12;
/// CALVIN `lift_{color}_block_table`: the block must rise more than this (m).
pub const LIFT_DZ: f32 = 0.05;
/// CALVIN `push_{color}_block_{left,right}`: the block must move more than this (m) along x.
pub const PUSH_DX: f32 = 0.1;

/// Height of a block's centre when it rests flat on the desk top (or the plank): both surfaces
/// are at z = 0.44 and every block is 0.04 tall.
pub const BLOCK_REST_Z: f32 = 0.46;
/// How far (m) a block's centre may be from [`BLOCK_REST_Z`] and still count as resting: well
/// above physics jitter, well below the 2 cm a block gains sitting on the button pedestal.
pub const REST_TOLERANCE: f32 = 0.01;
/// The desk top's extent in x (table D).
pub const DESK_X: (f32, f32) = (-0.44, 0.44);
/// The desk top's extent in y: from the front edge to the cabinet (beyond it is the plank).
pub const DESK_Y: (f32, f32) = (-0.18, 0.02);
/// The button pedestal (x range, y range): the one obstacle standing on the desk top.
pub const PEDESTAL: ((f32, f32), (f32, f32)) = ((-0.16, -0.08), (-0.16, -0.08));

/// Direction of a push as seen from the robot: right is +x (CALVIN `push_object` docstring).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// +1 for right (+x), −1 for left.
    pub fn sign(self) -> f32 {
        match self {
            Side::Left => -1.0,
            Side::Right => 1.0,
        }
    }
}

/// A task: one of CALVIN's articulated-object and light tasks, or a table-block lift or push.
/// Names are DynaGuide's (`button_on`, `red_lift`, …); serde and `Display` use them too.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Task {
    ButtonOn,
    ButtonOff,
    /// Turn the lightbulb on (CALVIN `turn_on_lightbulb`): the switch lever drives the bulb.
    SwitchOn,
    SwitchOff,
    DrawerOpen,
    DrawerClose,
    /// Slide the door to the left (CALVIN `move_slider_left`): +q moves it left.
    DoorLeft,
    DoorRight,
    /// CALVIN `lift_{color}_block_table`.
    Lift(Block),
    /// CALVIN `push_{color}_block_{left,right}`.
    Push(Block, Side),
}

/// `task.name()` could not be matched; the message lists every valid name so a user can fix a
/// typo in one go.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown task `{name}`; valid tasks: {valid}", valid = Task::valid_names())]
pub struct UnknownTask {
    pub name: String,
}

impl Task {
    /// Every task, articulated ones first (in [`Task::ARTICULATED`] order), then lifts, then
    /// pushes, blocks in `scene_obs` order.
    pub const ALL: [Task; 17] = [
        Task::ButtonOn,
        Task::ButtonOff,
        Task::SwitchOn,
        Task::SwitchOff,
        Task::DrawerOpen,
        Task::DrawerClose,
        Task::DoorLeft,
        Task::DoorRight,
        Task::Lift(Block::Red),
        Task::Lift(Block::Blue),
        Task::Lift(Block::Pink),
        Task::Push(Block::Red, Side::Left),
        Task::Push(Block::Red, Side::Right),
        Task::Push(Block::Blue, Side::Left),
        Task::Push(Block::Blue, Side::Right),
        Task::Push(Block::Pink, Side::Left),
        Task::Push(Block::Pink, Side::Right),
    ];

    /// DynaGuide's Experiment 1 tasks: the articulated objects and the lights.
    pub const ARTICULATED: [Task; 8] = [
        Task::ButtonOn,
        Task::ButtonOff,
        Task::SwitchOn,
        Task::SwitchOff,
        Task::DrawerOpen,
        Task::DrawerClose,
        Task::DoorLeft,
        Task::DoorRight,
    ];

    pub fn name(&self) -> &'static str {
        use {Block::*, Side::*};
        match self {
            Task::ButtonOn => "button_on",
            Task::ButtonOff => "button_off",
            Task::SwitchOn => "switch_on",
            Task::SwitchOff => "switch_off",
            Task::DrawerOpen => "drawer_open",
            Task::DrawerClose => "drawer_close",
            Task::DoorLeft => "door_left",
            Task::DoorRight => "door_right",
            Task::Lift(Red) => "red_lift",
            Task::Lift(Blue) => "blue_lift",
            Task::Lift(Pink) => "pink_lift",
            Task::Push(Red, Left) => "red_push_left",
            Task::Push(Red, Right) => "red_push_right",
            Task::Push(Blue, Left) => "blue_push_left",
            Task::Push(Blue, Right) => "blue_push_right",
            Task::Push(Pink, Left) => "pink_push_left",
            Task::Push(Pink, Right) => "pink_push_right",
        }
    }

    /// All task names, comma separated, in [`Task::ALL`] order.
    fn valid_names() -> String {
        Task::ALL.map(|t| t.name()).join(", ")
    }

    /// What the task moves (`button`, `switch`, `drawer`, `door`, or a block's colour): two
    /// tasks of one object fix it at opposite ends in their resets ([`sample_reset`]), so only
    /// tasks of different objects can both be feasible from one reset.
    ///
    /// [`sample_reset`]: crate::sample_reset
    pub fn object(&self) -> &'static str {
        match *self {
            Task::ButtonOn | Task::ButtonOff => "button",
            Task::SwitchOn | Task::SwitchOff => "switch",
            Task::DrawerOpen | Task::DrawerClose => "drawer",
            Task::DoorLeft | Task::DoorRight => "door",
            Task::Lift(b) | Task::Push(b, _) => b.name(),
        }
    }

    /// The block a lift or push task is about.
    pub fn block(&self) -> Option<Block> {
        match *self {
            Task::Lift(b) | Task::Push(b, _) => Some(b),
            _ => None,
        }
    }

    /// CALVIN's success predicate: has the task been done between `start` and `now`?
    pub fn success(&self, start: &Snapshot, now: &Snapshot) -> bool {
        let (s, n) = (&start.scene, &now.scene);
        match *self {
            Task::ButtonOn => !is_on(s.led()) && is_on(n.led()),
            Task::ButtonOff => is_on(s.led()) && !is_on(n.led()),
            Task::SwitchOn => !is_on(s.bulb()) && is_on(n.bulb()),
            Task::SwitchOff => is_on(s.bulb()) && !is_on(n.bulb()),
            Task::DrawerOpen => n.drawer() - s.drawer() > DRAWER_DELTA,
            Task::DrawerClose => n.drawer() - s.drawer() < -DRAWER_DELTA,
            Task::DoorLeft => n.door() - s.door() > DOOR_DELTA,
            Task::DoorRight => n.door() - s.door() < -DOOR_DELTA,
            Task::Lift(b) => {
                n.block_pos(b)[2] - s.block_pos(b)[2] > LIFT_DZ
                    && now.contacts[b.index()].robot_only()
                    && start.contacts[b.index()].has(Contacts::TABLE)
            }
            Task::Push(b, side) => {
                let dx = n.block_pos(b)[0] - s.block_pos(b)[0];
                let (c0, c1) = (start.contacts[b.index()], now.contacts[b.index()]);
                // Pushing slides the block along its surface: it must stay on something other
                // than the gripper and keep every support it started on (a lift-and-place
                // would lose them).
                side.sign() * dx > PUSH_DX
                    && c0.touches_surface()
                    && c1.touches_surface()
                    && Contacts(c0.0 & !Contacts::ROBOT).subset_of(c1)
            }
        }
    }

    /// The DynaGuide first event that counts as doing this task ("target first" success).
    pub fn event(&self) -> Event {
        match *self {
            Task::ButtonOn => Event::ButtonOn,
            Task::ButtonOff => Event::ButtonOff,
            Task::SwitchOn => Event::SwitchOn,
            Task::SwitchOff => Event::SwitchOff,
            Task::DrawerOpen => Event::DrawerOpen,
            Task::DrawerClose => Event::DrawerClose,
            Task::DoorLeft => Event::DoorLeft,
            Task::DoorRight => Event::DoorRight,
            Task::Lift(b) | Task::Push(b, _) => Event::Block(b),
        }
    }

    /// Whether the scene leaves room to succeed, so an episode started from it is a fair trial.
    ///
    /// - Door and drawer: the joint can still move by the task's Δ inside its range
    ///   (door_left needs q ≤ 0.28 − 0.15, door_right q ≥ 0.15; drawer_open q ≤ 0.22 − 0.12,
    ///   drawer_close q ≥ 0.12).
    /// - Lights: the light starts in the opposite state (button_on needs the LED off, …).
    /// - Lift: the block rests flat on the desk top (centre at z ≈ 0.46 ± 0.01, inside the desk's
    ///   x and y extent, so not on the plank behind it nor on the button pedestal), which is also
    ///   what makes CALVIN's "touched the table at the start" hold.
    /// - Push: as lift, and the block's axis-aligned footprint, swept 0.1 m in the push
    ///   direction, stays on the desk and clear of the button pedestal. Other blocks are not
    ///   obstacles: a block in the way is pushed along, which CALVIN still counts.
    pub fn feasible(&self, s: &SceneObs) -> bool {
        match *self {
            Task::ButtonOn => !is_on(s.led()),
            Task::ButtonOff => is_on(s.led()),
            Task::SwitchOn => !is_on(s.bulb()),
            Task::SwitchOff => is_on(s.bulb()),
            Task::DrawerOpen => s.drawer() <= DRAWER_RANGE.1 - DRAWER_DELTA,
            Task::DrawerClose => s.drawer() >= DRAWER_RANGE.0 + DRAWER_DELTA,
            Task::DoorLeft => s.door() <= DOOR_RANGE.1 - DOOR_DELTA,
            Task::DoorRight => s.door() >= DOOR_RANGE.0 + DOOR_DELTA,
            Task::Lift(b) => resting_on_desk(s, b),
            Task::Push(b, side) => resting_on_desk(s, b) && push_path_clear(s, b, side),
        }
    }

    /// Signed progress toward the goal between `start` and `now`, in the task's own unit: metres
    /// of joint travel in the task's direction (door, drawer), the change of the light's logical
    /// state (−1, 0 or +1), the block's rise (lift) or its x travel toward the push side.
    /// Negative means the wrong way. Used to rank teacher rollouts, not to judge success.
    pub fn progress(&self, start: &Snapshot, now: &Snapshot) -> f32 {
        let (s, n) = (&start.scene, &now.scene);
        match *self {
            Task::ButtonOn => n.led() - s.led(),
            Task::ButtonOff => s.led() - n.led(),
            Task::SwitchOn => n.bulb() - s.bulb(),
            Task::SwitchOff => s.bulb() - n.bulb(),
            Task::DrawerOpen => n.drawer() - s.drawer(),
            Task::DrawerClose => s.drawer() - n.drawer(),
            Task::DoorLeft => n.door() - s.door(),
            Task::DoorRight => s.door() - n.door(),
            Task::Lift(b) => n.block_pos(b)[2] - s.block_pos(b)[2],
            Task::Push(b, side) => side.sign() * (n.block_pos(b)[0] - s.block_pos(b)[0]),
        }
    }
}

/// A light's logical state is stored as 0.0 / 1.0; read it robustly.
pub(crate) fn is_on(state: f32) -> bool {
    state > 0.5
}

/// The block sits flat on the desk top (see [`Task::feasible`]).
fn resting_on_desk(s: &SceneObs, b: Block) -> bool {
    let [x, y, z] = s.block_pos(b);
    (z - BLOCK_REST_Z).abs() <= REST_TOLERANCE
        && (DESK_X.0..=DESK_X.1).contains(&x)
        && (DESK_Y.0..=DESK_Y.1).contains(&y)
}

/// Half extents (x, y) of the axis-aligned box around a flat block turned by `yaw`.
pub fn footprint_half_extents(b: Block, yaw: f32) -> [f32; 2] {
    let [sx, sy, _] = b.size();
    let (sin, cos) = (yaw.sin().abs(), yaw.cos().abs());
    [0.5 * (cos * sx + sin * sy), 0.5 * (sin * sx + cos * sy)]
}

/// The block's footprint swept [`PUSH_DX`] toward `side` stays on the desk and off the pedestal.
fn push_path_clear(s: &SceneObs, b: Block, side: Side) -> bool {
    let [x, y, _] = s.block_pos(b);
    let [hx, hy] = footprint_half_extents(b, s.block_euler(b)[2]);
    let (x0, x1) = match side {
        Side::Left => (x - hx - PUSH_DX, x + hx),
        Side::Right => (x - hx, x + hx + PUSH_DX),
    };
    let ((px0, px1), (py0, py1)) = PEDESTAL;
    let hits_pedestal = x0 < px1 && px0 < x1 && y - hy < py1 && py0 < y + hy;
    x0 >= DESK_X.0 && x1 <= DESK_X.1 && !hits_pedestal
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = UnknownTask;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| UnknownTask {
                name: name.to_owned(),
            })
    }
}

/// Implements serde for a type with `name()` and `FromStr`, as its name string, so configs and
/// result files say `"button_on"` rather than an enum encoding.
macro_rules! serde_as_name {
    ($t:ty) => {
        impl serde::Serialize for $t {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.name())
            }
        }

        impl<'de> serde::Deserialize<'de> for $t {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let name = String::deserialize(d)?;
                name.parse().map_err(serde::de::Error::custom)
            }
        }
    };
}
pub(crate) use serde_as_name;

serde_as_name!(Task);

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::layout;
    use serde::de::{value, IntoDeserializer};
    use serde::Deserialize;

    /// A quiet scene: joints at 0, lights off, blocks resting on the desk touching the table,
    /// the tool far away.
    pub(crate) fn resting_scene() -> Snapshot {
        let mut s = Snapshot::default();
        for (b, x) in Block::ALL.into_iter().zip([0.05, 0.18, 0.30]) {
            set_block(&mut s, b, [x, -0.10, BLOCK_REST_Z]);
            s.contacts[b.index()] = Contacts(Contacts::TABLE);
        }
        s.proprio.0[..3].copy_from_slice(&[0.1, -0.22, 0.57]);
        s
    }

    pub(crate) fn set_block(s: &mut Snapshot, b: Block, pos: [f32; 3]) {
        let o = b.obs_offset();
        s.scene.0[o..o + 3].copy_from_slice(&pos);
    }

    fn with(base: &Snapshot, index: usize, value: f32) -> Snapshot {
        let mut s = *base;
        s.scene.0[index] = value;
        s
    }

    #[test]
    fn joint_tasks_switch_exactly_at_their_thresholds() {
        let base = resting_scene();
        // (task, joint index, start value, end value just past, end value just short)
        let cases = [
            (Task::DoorLeft, layout::DOOR, 0.0, 0.151, 0.149),
            (Task::DoorRight, layout::DOOR, 0.27, 0.119, 0.121),
            (Task::DrawerOpen, layout::DRAWER, 0.0, 0.121, 0.119),
            (Task::DrawerClose, layout::DRAWER, 0.16, 0.039, 0.041),
        ];
        for (task, joint, from, past, short) in cases {
            let start = with(&base, joint, from);
            assert!(
                task.success(&start, &with(&base, joint, past)),
                "{task} past"
            );
            assert!(
                !task.success(&start, &with(&base, joint, short)),
                "{task} short"
            );
            let travelled = task.progress(&start, &with(&base, joint, past));
            assert!(
                (travelled - (past - from).abs()).abs() < 1e-6,
                "{task} progress"
            );
            // The opposite direction is never a success.
            let back = with(&base, joint, 2.0 * from - past);
            assert!(!task.success(&start, &back), "{task} wrong way");
            assert!(
                task.progress(&start, &back) < 0.0,
                "{task} wrong-way progress"
            );
        }
    }

    #[test]
    fn light_tasks_need_the_logical_state_to_flip_the_right_way() {
        let base = resting_scene();
        for (on, off, index) in [
            (Task::ButtonOn, Task::ButtonOff, layout::LED),
            (Task::SwitchOn, Task::SwitchOff, layout::BULB),
        ] {
            let (dark, lit) = (with(&base, index, 0.0), with(&base, index, 1.0));
            assert!(on.success(&dark, &lit) && !on.success(&lit, &dark));
            assert!(off.success(&lit, &dark) && !off.success(&dark, &lit));
            // Staying in the same state, either one, is neither.
            for s in [dark, lit] {
                assert!(!on.success(&s, &s) && !off.success(&s, &s));
            }
            assert_eq!(on.progress(&dark, &lit), 1.0);
            assert_eq!(off.progress(&dark, &lit), -1.0);
        }
        // The button joint moving without the LED toggling is not a button task.
        let pressed = with(&base, layout::BUTTON, 0.02);
        assert!(!Task::ButtonOn.success(&base, &pressed));
    }

    fn lifted(start: &Snapshot, b: Block, dz: f32, contacts: u16) -> Snapshot {
        let mut now = *start;
        let [x, y, z] = start.scene.block_pos(b);
        set_block(&mut now, b, [x, y, z + dz]);
        now.contacts[b.index()] = Contacts(contacts);
        now
    }

    #[test]
    fn lift_needs_height_robot_only_contact_and_a_table_start() {
        let start = resting_scene();
        let task = Task::Lift(Block::Blue);
        assert!(task.success(&start, &lifted(&start, Block::Blue, 0.051, Contacts::ROBOT)));
        assert!(!task.success(&start, &lifted(&start, Block::Blue, 0.049, Contacts::ROBOT)));
        // Held, but also leaning on another block or the door: not robot-only.
        for other in [Contacts::BLOCK, Contacts::DOOR, Contacts::TABLE] {
            let now = lifted(&start, Block::Blue, 0.08, Contacts::ROBOT | other);
            assert!(!task.success(&start, &now));
        }
        // Thrown: nothing touches it.
        assert!(!task.success(&start, &lifted(&start, Block::Blue, 0.08, 0)));
        // Started on the plank, not the table.
        let mut on_plank = start;
        on_plank.contacts[Block::Blue.index()] = Contacts(Contacts::PLANK);
        let now = lifted(&on_plank, Block::Blue, 0.08, Contacts::ROBOT);
        assert!(!task.success(&on_plank, &now));
        // Already gripped at the start is fine as long as it was on the table (CALVIN 37c8abe).
        let mut gripped = start;
        gripped.contacts[Block::Blue.index()] = Contacts(Contacts::TABLE | Contacts::ROBOT);
        assert!(task.success(
            &gripped,
            &lifted(&gripped, Block::Blue, 0.08, Contacts::ROBOT)
        ));
        // Another block rising does not count.
        assert!(!task.success(&start, &lifted(&start, Block::Red, 0.08, Contacts::ROBOT)));
        assert!((task.progress(&start, &lifted(&start, Block::Blue, 0.03, 0)) - 0.03).abs() < 1e-6);
    }

    fn pushed(start: &Snapshot, b: Block, dx: f32, contacts: u16) -> Snapshot {
        let mut now = *start;
        let [x, y, z] = start.scene.block_pos(b);
        set_block(&mut now, b, [x + dx, y, z]);
        now.contacts[b.index()] = Contacts(contacts);
        now
    }

    #[test]
    fn push_needs_distance_direction_and_kept_supports() {
        let start = resting_scene();
        let (left, right) = (
            Task::Push(Block::Red, Side::Left),
            Task::Push(Block::Red, Side::Right),
        );
        let table_robot = Contacts::TABLE | Contacts::ROBOT;
        assert!(right.success(&start, &pushed(&start, Block::Red, 0.101, table_robot)));
        assert!(!right.success(&start, &pushed(&start, Block::Red, 0.099, table_robot)));
        assert!(left.success(&start, &pushed(&start, Block::Red, -0.101, Contacts::TABLE)));
        assert!(!left.success(&start, &pushed(&start, Block::Red, 0.101, Contacts::TABLE)));
        assert!(!right.success(&start, &pushed(&start, Block::Red, -0.101, Contacts::TABLE)));
        // Carried through the air: no surface at the end.
        assert!(!right.success(&start, &pushed(&start, Block::Red, 0.12, Contacts::ROBOT)));
        // Start contacts must be a subset of the end ones: table at start, only a block at end.
        assert!(!right.success(&start, &pushed(&start, Block::Red, 0.12, Contacts::BLOCK)));
        // Gaining a contact is fine, and the robot at the start is ignored.
        let mut touched = start;
        touched.contacts[Block::Red.index()] = Contacts(table_robot);
        let now = pushed(
            &touched,
            Block::Red,
            0.12,
            Contacts::TABLE | Contacts::BLOCK,
        );
        assert!(right.success(&touched, &now));
        // Held in the air at the start: no surface then.
        let mut held = start;
        held.contacts[Block::Red.index()] = Contacts(Contacts::ROBOT);
        assert!(!right.success(&held, &pushed(&held, Block::Red, 0.12, Contacts::TABLE)));
        let moved = pushed(&start, Block::Red, -0.04, Contacts::TABLE);
        assert!((left.progress(&start, &moved) - 0.04).abs() < 1e-6);
        assert!((right.progress(&start, &moved) + 0.04).abs() < 1e-6);
    }

    #[test]
    fn joint_and_light_feasibility_follows_the_room_left() {
        let s = SceneObs::default();
        let set = |i: usize, v: f32| {
            let mut s = s;
            s.0[i] = v;
            s
        };
        assert!(Task::DoorLeft.feasible(&set(layout::DOOR, 0.0)));
        assert!(!Task::DoorLeft.feasible(&set(layout::DOOR, 0.14)));
        assert!(Task::DoorRight.feasible(&set(layout::DOOR, 0.27)));
        assert!(!Task::DoorRight.feasible(&set(layout::DOOR, 0.14)));
        assert!(Task::DrawerOpen.feasible(&set(layout::DRAWER, 0.0)));
        assert!(!Task::DrawerOpen.feasible(&set(layout::DRAWER, 0.16)));
        assert!(Task::DrawerClose.feasible(&set(layout::DRAWER, 0.16)));
        assert!(!Task::DrawerClose.feasible(&set(layout::DRAWER, 0.05)));
        assert!(Task::ButtonOn.feasible(&s) && !Task::ButtonOff.feasible(&s));
        assert!(Task::ButtonOff.feasible(&set(layout::LED, 1.0)));
        assert!(Task::SwitchOn.feasible(&s) && !Task::SwitchOff.feasible(&s));
        assert!(Task::SwitchOff.feasible(&set(layout::BULB, 1.0)));
    }

    #[test]
    fn block_feasibility_needs_the_desk_and_a_clear_path() {
        let base = resting_scene();
        let at = |pos: [f32; 3]| {
            let mut s = base;
            set_block(&mut s, Block::Pink, pos);
            s.scene
        };
        let (lift, left, right) = (
            Task::Lift(Block::Pink),
            Task::Push(Block::Pink, Side::Left),
            Task::Push(Block::Pink, Side::Right),
        );
        let middle = at([0.15, -0.10, 0.46]);
        assert!(lift.feasible(&middle) && left.feasible(&middle) && right.feasible(&middle));
        // On the plank (behind the desk), on the pedestal, or lifted: not resting on the desk.
        for s in [
            at([0.10, 0.08, 0.46]),
            at([-0.12, -0.12, 0.48]),
            at([0.15, -0.10, 0.50]),
        ] {
            assert!(!lift.feasible(&s) && !left.feasible(&s) && !right.feasible(&s));
        }
        // Pink is 0.08 long in x at yaw 0: pushing right from x = 0.31 would leave the desk.
        let edge = at([0.31, -0.10, 0.46]);
        assert!(lift.feasible(&edge) && left.feasible(&edge) && !right.feasible(&edge));
        // Turned 90°, it is only 0.04 wide in x, so there is room again.
        let mut turned = edge;
        turned.0[Block::Pink.obs_offset() + 5] = std::f32::consts::FRAC_PI_2;
        assert!(right.feasible(&turned));
        // Just right of the pedestal, in its y band: pushing left runs into it.
        let beside = at([0.02, -0.12, 0.46]);
        assert!(!left.feasible(&beside) && right.feasible(&beside));
        // The same x behind the pedestal's y band is clear.
        assert!(left.feasible(&at([0.02, -0.03, 0.46])));
    }

    #[test]
    fn names_round_trip_and_are_unique() {
        for task in Task::ALL {
            assert_eq!(task.name().parse::<Task>(), Ok(task));
            assert_eq!(task.to_string(), task.name());
            let d: value::StrDeserializer<value::Error> = task.name().into_deserializer();
            assert_eq!(Task::deserialize(d), Ok(task));
        }
        let mut names = Task::ALL.map(|t| t.name()).to_vec();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Task::ALL.len());
        assert!(Task::ARTICULATED.iter().all(|t| t.block().is_none()));
        assert_eq!(Task::ALL.iter().filter(|t| t.block().is_some()).count(), 9);
    }

    #[test]
    fn unknown_task_error_lists_every_valid_name_on_one_line() {
        let err = "open_drawer".parse::<Task>().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("`open_drawer`"), "{msg}");
        assert!(!msg.contains('\n'), "{msg}");
        for task in Task::ALL {
            assert!(msg.contains(task.name()), "{msg} lacks {task}");
        }
        let d: value::StrDeserializer<value::Error> = "nope".into_deserializer();
        assert!(Task::deserialize(d)
            .unwrap_err()
            .to_string()
            .contains("red_push_left"));
    }

    #[test]
    fn each_task_maps_to_its_first_event() {
        assert_eq!(Task::DoorRight.event(), Event::DoorRight);
        assert_eq!(Task::ButtonOff.event(), Event::ButtonOff);
        assert_eq!(Task::Lift(Block::Pink).event(), Event::Block(Block::Pink));
        assert_eq!(
            Task::Push(Block::Red, Side::Left).event(),
            Event::Block(Block::Red)
        );
        // Articulated tasks have distinct events, each named like the task.
        for task in Task::ARTICULATED {
            assert_eq!(task.event().name(), task.name());
        }
    }
}
