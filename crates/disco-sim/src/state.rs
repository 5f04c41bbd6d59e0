//! Plain-data views of the simulator state: what task predicates, event detectors and datasets
//! read. Nothing here touches physics, so predicates are testable on hand-made states.

use crate::layout::{self, Block, PROPRIO_DIM, SCENE_DIM};

/// CALVIN `scene_obs`: 24 floats in CALVIN's order (see [`crate::layout`]).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct SceneObs(pub [f32; SCENE_DIM]);

impl SceneObs {
    pub fn door(&self) -> f32 {
        self.0[layout::DOOR]
    }
    pub fn drawer(&self) -> f32 {
        self.0[layout::DRAWER]
    }
    pub fn button(&self) -> f32 {
        self.0[layout::BUTTON]
    }
    pub fn switch(&self) -> f32 {
        self.0[layout::SWITCH]
    }
    /// Lightbulb logical state, 0 or 1.
    pub fn bulb(&self) -> f32 {
        self.0[layout::BULB]
    }
    /// Green LED logical state, 0 or 1.
    pub fn led(&self) -> f32 {
        self.0[layout::LED]
    }
    pub fn block_pos(&self, b: Block) -> [f32; 3] {
        let o = b.obs_offset();
        [self.0[o], self.0[o + 1], self.0[o + 2]]
    }
    pub fn block_euler(&self, b: Block) -> [f32; 3] {
        let o = b.obs_offset() + 3;
        [self.0[o], self.0[o + 1], self.0[o + 2]]
    }
}

/// Proprioception: tool position, tool euler (R = Rz·Ry·Rx, as PyBullet), gripper width, last
/// gripper action (−1 closed, +1 open).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Proprio(pub [f32; PROPRIO_DIM]);

impl Proprio {
    pub fn tcp_pos(&self) -> [f32; 3] {
        [self.0[0], self.0[1], self.0[2]]
    }
    pub fn tcp_euler(&self) -> [f32; 3] {
        [self.0[3], self.0[4], self.0[5]]
    }
    pub fn gripper_width(&self) -> f32 {
        self.0[6]
    }
    pub fn gripper_action(&self) -> f32 {
        self.0[7]
    }
}

/// What a block touches, as bit flags (CALVIN's contact lists reduced to the links its task
/// checks name).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Hash)]
pub struct Contacts(pub u16);

impl Contacts {
    /// Any part of the gripper.
    pub const ROBOT: u16 = 1 << 0;
    /// The table's base link: desk top and cabinet body (CALVIN `base_link`).
    pub const TABLE: u16 = 1 << 1;
    /// The cabinet shelf behind the sliding door (CALVIN `plank_link`).
    pub const PLANK: u16 = 1 << 2;
    /// The drawer (CALVIN `drawer_link`).
    pub const DRAWER: u16 = 1 << 3;
    /// The sliding door (CALVIN `slide_link`).
    pub const DOOR: u16 = 1 << 4;
    /// Button or switch.
    pub const CONTROL: u16 = 1 << 5;
    /// Another block.
    pub const BLOCK: u16 = 1 << 6;
    /// The floor under the table.
    pub const FLOOR: u16 = 1 << 7;

    pub fn has(self, flag: u16) -> bool {
        self.0 & flag != 0
    }
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
    /// True when the block touches nothing but the robot (and touches the robot).
    pub fn robot_only(self) -> bool {
        self.0 == Self::ROBOT
    }
    /// Touches some surface other than the robot.
    pub fn touches_surface(self) -> bool {
        self.0 & !Self::ROBOT != 0
    }
    /// Every contact in `self` is also in `other`.
    pub fn subset_of(self, other: Contacts) -> bool {
        self.0 & !other.0 == 0
    }
}

/// Everything a task predicate or event detector reads at one instant.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Snapshot {
    pub scene: SceneObs,
    pub proprio: Proprio,
    /// Contacts of each block, in `scene_obs` order.
    pub contacts: [Contacts; 3],
}

/// A block's resting pose: position and yaw (blocks are reset flat on a surface).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BlockPose {
    pub pos: [f32; 3],
    pub yaw: f32,
}

/// A full initial condition: articulated joints, LED, block poses and the tool pose.
/// The bulb follows the switch and the button always starts released.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ResetState {
    pub door: f32,
    pub drawer: f32,
    pub switch: f32,
    pub led: bool,
    /// Red, blue, pink.
    pub blocks: [BlockPose; 3],
    pub tcp_pos: [f32; 3],
    pub tcp_euler: [f32; 3],
    pub gripper_open: bool,
}

/// CALVIN's neutral tool orientation (from the neutral evaluation `robot_obs`).
pub const NEUTRAL_EULER: [f32; 3] = [3.090_454, -0.029_086, 1.500_136];
