//! Table D as boxes: every number a collider or joint is built from, in one place.
//!
//! Values come from `reference/calvin.md` (URDF × 0.8). CALVIN's collision meshes are convex
//! decompositions; we approximate each part with cuboids (and a cylinder for the button and
//! bulb). Where we simplify, the comment says how.

/// A fixed cuboid: centre and half extents (world frame, metres).
pub struct BoxSpec {
    pub centre: [f32; 3],
    pub half: [f32; 3],
}

const fn bx(min: [f32; 3], max: [f32; 3]) -> BoxSpec {
    BoxSpec {
        centre: [
            (min[0] + max[0]) * 0.5,
            (min[1] + max[1]) * 0.5,
            (min[2] + max[2]) * 0.5,
        ],
        half: [
            (max[0] - min[0]) * 0.5,
            (max[1] - min[1]) * 0.5,
            (max[2] - min[2]) * 0.5,
        ],
    }
}

/// Height of the desk top and of the cabinet shelf (plank) surface.
pub const DESK_TOP_Z: f32 = 0.44;
/// Height of the cabinet top, where the LED and the bulb sit.
pub const CABINET_TOP_Z: f32 = 0.648;

/// The table's base link: desk body below the drawer, the drawer cavity's walls, the desk top,
/// the cabinet walls and roof, the switch housing and the button pedestal.
pub const TABLE_BOXES: &[BoxSpec] = &[
    // desk body under the drawer cavity
    bx([-0.44, -0.18, 0.0], [0.44, 0.18, 0.31]),
    // drawer cavity: solid left part, right wall, back wall
    bx([-0.44, -0.18, 0.31], [-0.05, 0.18, 0.42]),
    bx([0.41, -0.18, 0.31], [0.44, 0.18, 0.42]),
    bx([-0.05, 0.16, 0.31], [0.41, 0.18, 0.42]),
    // desk top slab over the drawer
    bx([-0.44, -0.18, 0.42], [0.44, 0.02, DESK_TOP_Z]),
    // cabinet: left wall, back wall, roof
    bx([-0.44, 0.02, DESK_TOP_Z], [-0.42, 0.18, CABINET_TOP_Z]),
    bx([-0.44, 0.16, DESK_TOP_Z], [0.44, 0.18, CABINET_TOP_Z]),
    bx([-0.44, 0.02, 0.628], [0.20, 0.18, CABINET_TOP_Z]),
    // switch housing, set back from the lever's rail (CALVIN's is an inclined face) and open
    // above it, so the gripper can press the raised lever down from above
    bx([0.20, 0.10, DESK_TOP_Z], [0.44, 0.18, CABINET_TOP_Z]),
    // button pedestal: 0.08 × 0.08, top at 0.46
    bx([-0.16, -0.16, DESK_TOP_Z], [-0.08, -0.08, 0.46]),
];

/// The cabinet shelf behind the sliding door (CALVIN `plank_link`).
pub const PLANK: BoxSpec = bx([-0.42, 0.02, 0.42], [0.20, 0.16, DESK_TOP_Z]);

/// The floor's top is z = 0.
pub const FLOOR: BoxSpec = bx([-3.0, -3.0, -0.1], [3.0, 3.0, 0.0]);

/// LED (fixed, coloured by state) on the cabinet roof.
pub const LED_BOX: BoxSpec = bx(
    [-0.20, 0.152, CABINET_TOP_Z],
    [-0.04, 0.168, CABINET_TOP_Z + 0.04],
);
/// Lightbulb: cylinder radius and half height, centre.
pub const BULB_RADIUS: f32 = 0.028;
pub const BULB_HALF_HEIGHT: f32 = 0.025;
pub const BULB_CENTRE: [f32; 3] = [0.30, 0.132, CABINET_TOP_Z + 0.025];

/// A prismatic part: body origin at q = 0 and the world axis along which +q moves it.
pub struct JointSpec {
    pub origin: [f32; 3],
    pub axis: [f32; 3],
    pub range: (f32, f32),
    pub mass: f32,
}

/// Sliding door: +q moves it left (−x). Its origin is the panel centre at q = 0.
pub const DOOR: JointSpec = JointSpec {
    origin: [0.04, 0.075, 0.535],
    axis: [-1.0, 0.0, 0.0],
    range: crate::layout::DOOR_RANGE,
    mass: 1.543,
};
/// Door panel half extents in its own frame (x along the table, y up the 60° incline, z normal).
pub const DOOR_PANEL_HALF: [f32; 3] = [0.14, 0.11, 0.01];
/// The panel leans back: its local y axis is rotated 60° about world x to (0, 0.5, 0.866).
pub const DOOR_TILT: f32 = std::f32::consts::FRAC_PI_3;
/// Handle: a bar 0.024 wide and 0.144 long along the incline, protruding 0.06 from the panel.
pub const DOOR_HANDLE_HALF: [f32; 3] = [0.012, 0.072, 0.03];
/// Handle centre offset from the panel centre along the panel normal.
pub const DOOR_HANDLE_OFFSET: f32 = 0.04;

/// Drawer: opens toward the robot (−y). Origin is the tray's centre at q = 0.
pub const DRAWER: JointSpec = JointSpec {
    origin: [0.18, -0.02, 0.37],
    axis: [0.0, -1.0, 0.0],
    range: crate::layout::DRAWER_RANGE,
    mass: 4.231,
};
/// Drawer tray walls relative to the drawer origin: floor, front, back, left, right. CALVIN's
/// handle is a horizontal bar; ours (below) is a T the fingers close around at the neutral yaw.
pub const DRAWER_PARTS: &[BoxSpec] = &[
    bx([-0.22, -0.16, -0.05], [0.22, 0.16, -0.03]),
    bx([-0.22, -0.16, -0.05], [0.22, -0.14, 0.04]),
    bx([-0.22, 0.14, -0.05], [0.22, 0.16, 0.04]),
    bx([-0.22, -0.16, -0.05], [-0.20, 0.16, 0.04]),
    bx([0.20, -0.16, -0.05], [0.22, 0.16, 0.04]),
];
/// The drawer's handle: a T — a thin stem the fingers close around and a crossbar in front
/// of them, so a pull is carried by contact normals rather than by finger friction alone.
pub const DRAWER_HANDLE: &[BoxSpec] = &[
    bx([-0.006, -0.21, -0.025], [0.006, -0.16, 0.015]),
    bx([-0.03, -0.225, -0.025], [0.03, -0.21, 0.015]),
];

/// Button: pressed downward. Origin is the cap's centre at q = 0 (cap on the 0.46 pedestal).
pub const BUTTON: JointSpec = JointSpec {
    origin: [-0.12, -0.12, 0.472],
    axis: [0.0, 0.0, -1.0],
    range: crate::layout::BUTTON_RANGE,
    mass: 0.154,
};
pub const BUTTON_RADIUS: f32 = 0.032;
pub const BUTTON_HALF_HEIGHT: f32 = 0.012;

/// Switch: a lever sliding up and back at 60° along (0, 0.5, 0.866).
pub const SWITCH: JointSpec = JointSpec {
    origin: [0.30, 0.045, 0.50],
    axis: [0.0, 0.5, 0.866_025_4],
    range: crate::layout::SWITCH_RANGE,
    mass: 0.239,
};
/// Lever half extents (world-aligned).
pub const SWITCH_HALF: [f32; 3] = [0.03, 0.02, 0.015];

/// Position of a prismatic part's origin at joint value `q`.
pub fn joint_position(j: &JointSpec, q: f32) -> [f32; 3] {
    [
        j.origin[0] + j.axis[0] * q,
        j.origin[1] + j.axis[1] * q,
        j.origin[2] + j.axis[2] * q,
    ]
}
