//! CALVIN's observation and action layouts, and the numbers that scale them.
//!
//! `scene_obs` (24-D) is CALVIN's exact order: door, drawer, button, switch, bulb, LED, then the
//! red, blue and pink blocks as position + euler (scene D order).
//!
//! Proprio (8-D) is CALVIN's `robot_no_joints` subset of `robot_obs`: tool position (3), tool
//! euler (3), gripper opening width (1), last gripper action (1). Our robot is a free-floating
//! Panda-like gripper with no arm, so CALVIN's 7 arm-joint slots (`robot_obs[7..14]`) do not exist.

/// Length of the scene state vector (CALVIN `scene_obs`).
pub const SCENE_DIM: usize = 24;
/// Length of the proprioceptive vector (CALVIN `robot_obs[0..7] ++ robot_obs[14]`).
pub const PROPRIO_DIM: usize = 8;
/// Length of a relative action: Δposition (3), Δeuler (3), gripper (1).
pub const ACTION_DIM: usize = 7;

/// Index of the sliding-door joint position in `scene_obs`.
pub const DOOR: usize = 0;
/// Index of the drawer joint position.
pub const DRAWER: usize = 1;
/// Index of the button joint position.
pub const BUTTON: usize = 2;
/// Index of the switch joint position.
pub const SWITCH: usize = 3;
/// Index of the lightbulb logical state (0/1).
pub const BULB: usize = 4;
/// Index of the green LED logical state (0/1).
pub const LED: usize = 5;
/// Index of the first block pose (red); each block takes 6 slots.
pub const BLOCKS: usize = 6;

/// Metres of tool motion per unit of action (CALVIN `max_rel_pos`).
pub const MAX_REL_POS: f32 = 0.02;
/// Radians of tool rotation per unit of action (CALVIN `max_rel_orn`).
pub const MAX_REL_ORN: f32 = 0.05;

/// Physics rate (CALVIN `bullet_time_step`).
pub const PHYSICS_HZ: f32 = 240.0;
/// Control rate (CALVIN `control_freq`).
pub const CONTROL_HZ: f32 = 30.0;
/// Physics substeps per control step (CALVIN `action_repeat`).
pub const SUBSTEPS: usize = 8;

/// Joint ranges in metres (table D, URDF × 0.8).
pub const DOOR_RANGE: (f32, f32) = (0.0, 0.28);
pub const DRAWER_RANGE: (f32, f32) = (0.0, 0.22);
pub const BUTTON_RANGE: (f32, f32) = (0.0, 0.02);
pub const SWITCH_RANGE: (f32, f32) = (0.0, 0.088);

/// The button counts as pressed above the middle of its travel (edge-triggered LED toggle).
pub const BUTTON_TRIGGER: f32 = 0.01;
/// The switch turns the bulb on above the middle of its travel (level-triggered).
pub const SWITCH_TRIGGER: f32 = 0.044;

/// The smallest change in each `scene_obs` dimension that is a real change of the scene: a
/// joint's full travel, a light's 0 → 1, a tenth of a metre of block motion, a half turn of
/// block tilt and a full turn of block yaw. Learned models normalise the scene over at least
/// these ranges, so a dimension that barely varies in the data (block roll and pitch wobble by
/// a few hundredths of a radian) is not stretched to [−1, 1] and does not outweigh a drawer
/// that opens.
pub fn scene_natural_ranges() -> [f32; SCENE_DIM] {
    let mut r = [0.0; SCENE_DIM];
    r[DOOR] = DOOR_RANGE.1 - DOOR_RANGE.0;
    r[DRAWER] = DRAWER_RANGE.1 - DRAWER_RANGE.0;
    r[BUTTON] = BUTTON_RANGE.1 - BUTTON_RANGE.0;
    r[SWITCH] = SWITCH_RANGE.1 - SWITCH_RANGE.0;
    r[BULB] = 1.0;
    r[LED] = 1.0;
    for b in Block::ALL {
        let o = b.obs_offset();
        r[o..o + 3].fill(BLOCK_POSITION_SCALE);
        r[o + 3..o + 5].fill(std::f32::consts::PI);
        r[o + 5] = std::f32::consts::TAU;
    }
    r
}

/// Metres of block motion that [`scene_natural_ranges`] counts as one full range.
pub const BLOCK_POSITION_SCALE: f32 = 0.1;

/// Maximum gripper opening (sum of both fingers).
pub const GRIPPER_MAX_WIDTH: f32 = 0.08;

/// The three blocks of scene D, in `scene_obs` order.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Block {
    Red,
    Blue,
    Pink,
}

impl Block {
    pub const ALL: [Block; 3] = [Block::Red, Block::Blue, Block::Pink];

    /// Position of the block in `scene_obs` order (0 red, 1 blue, 2 pink).
    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            Block::Red => "red",
            Block::Blue => "blue",
            Block::Pink => "pink",
        }
    }

    /// Full side lengths (x, y, z) in metres: scene D has red middle, blue small, pink big.
    pub fn size(self) -> [f32; 3] {
        match self {
            Block::Red => [0.056, 0.04, 0.04],
            Block::Blue => [0.04, 0.04, 0.04],
            Block::Pink => [0.08, 0.04, 0.04],
        }
    }

    /// Display colour (RGB in [0, 1]).
    pub fn color(self) -> [f32; 3] {
        match self {
            Block::Red => [1.0, 0.0, 0.0],
            Block::Blue => [0.0, 0.0, 1.0],
            Block::Pink => [1.0, 0.0, 1.0],
        }
    }

    /// Index of this block's pose in `scene_obs`.
    pub fn obs_offset(self) -> usize {
        BLOCKS + 6 * self.index()
    }
}
