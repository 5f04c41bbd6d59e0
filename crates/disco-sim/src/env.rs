//! The playtable environment: CALVIN's 7-D relative actions in, CALVIN-layout observations out.
//!
//! One `step` is one 30 Hz control step: the action moves the *target* pose (CALVIN's
//! `use_target_pose`), then 8 physics substeps at 240 Hz drive the gripper toward it, then the
//! button and switch logic runs, as CALVIN's `env.step` does.

use rapier3d::prelude::*;

use crate::geometry;
use crate::layout::{
    self, Block, ACTION_DIM, BUTTON_TRIGGER, MAX_REL_ORN, MAX_REL_POS, SCENE_DIM, SUBSTEPS,
    SWITCH_TRIGGER,
};
use crate::robot::{self, GripperConfig};
use crate::scene::Scene;
use crate::state::{Proprio, ResetState, SceneObs, Snapshot};

/// Errors of the simulator's public API.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("action has a non-finite value at index {index} ({value}); actions must be finite numbers in [-1, 1]")]
    NonFiniteAction { index: usize, value: f32 },
}

/// Bounds on the commanded tool position: the target is clamped to stay over the table.
pub const WORKSPACE_MIN: [f32; 3] = [-0.45, -0.45, 0.36];
pub const WORKSPACE_MAX: [f32; 3] = [0.45, 0.15, 0.80];

/// One playtable. Cheap to create; independent instances can be stepped in parallel.
pub struct PlayTable {
    scene: Scene,
    cfg: GripperConfig,
    target_pos: Vector,
    target_euler: [f32; 3],
    /// Last binarised gripper command: +1 open, −1 close.
    gripper_action: f32,
    button_pressed: bool,
    led: bool,
    bulb: bool,
    steps: u64,
}

impl PlayTable {
    /// A playtable in the initial condition `reset`.
    pub fn new(reset: &ResetState) -> Self {
        Self::with_config(reset, GripperConfig::default())
    }

    pub fn with_config(reset: &ResetState, cfg: GripperConfig) -> Self {
        let scene = Scene::build(reset, &cfg);
        let mut env = PlayTable {
            scene,
            cfg,
            target_pos: Vector::ZERO,
            target_euler: [0.0; 3],
            gripper_action: 1.0,
            button_pressed: false,
            led: false,
            bulb: false,
            steps: 0,
        };
        env.apply_reset(reset);
        env
    }

    /// Resets to `reset`, rebuilding the physics world so that nothing of the previous
    /// episode (velocities, contact caches, solver warm starts) carries over.
    pub fn reset(&mut self, reset: &ResetState) {
        self.scene = Scene::build(reset, &self.cfg);
        self.apply_reset(reset);
    }

    fn apply_reset(&mut self, reset: &ResetState) {
        // CALVIN resets the target to the actual tool pose.
        self.target_pos = Vector::from_array(reset.tcp_pos);
        self.target_euler = reset.tcp_euler;
        self.gripper_action = if reset.gripper_open { 1.0 } else { -1.0 };
        self.led = reset.led;
        self.button_pressed = false;
        self.bulb = reset.switch > SWITCH_TRIGGER;
        self.steps = 0;
    }

    /// Applies one relative action `[dx, dy, dz, droll, dpitch, dyaw, gripper]`.
    ///
    /// Values are clipped to [-1, 1] (as CALVIN's normalised action space); the gripper is
    /// binarised (`> 0` opens, otherwise closes). Non-finite values are rejected before the
    /// state changes.
    pub fn step(&mut self, action: &[f32; ACTION_DIM]) -> Result<(), SimError> {
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(SimError::NonFiniteAction { index, value });
        }
        let a = action.map(|x| x.clamp(-1.0, 1.0));
        let prev_pos = self.target_pos;
        let prev_rot = robot::quat_from_euler(self.target_euler);
        let delta = Vector::new(a[0], a[1], a[2]) * MAX_REL_POS;
        self.target_pos = (self.target_pos + delta).clamp(
            Vector::from_array(WORKSPACE_MIN),
            Vector::from_array(WORKSPACE_MAX),
        );
        for i in 0..3 {
            self.target_euler[i] += a[3 + i] * MAX_REL_ORN;
        }
        let open = a[6] > 0.0;
        self.gripper_action = if open { 1.0 } else { -1.0 };
        let g = self.scene.gripper;
        g.command_fingers(&mut self.scene.world, &self.cfg, open);

        // The target moves linearly over the control period; its velocity feeds the PD law.
        let rot = robot::quat_from_euler(self.target_euler);
        let dt_control = 1.0 / layout::CONTROL_HZ;
        let vel = (self.target_pos - prev_pos) / dt_control;
        let rel = rot * prev_rot.inverse();
        let rel = if rel.w < 0.0 { -rel } else { rel };
        let angvel = rel.to_scaled_axis() / dt_control;
        for k in 1..=SUBSTEPS {
            let t = k as f32 / SUBSTEPS as f32;
            let target =
                Pose::from_parts(prev_pos.lerp(self.target_pos, t), prev_rot.slerp(rot, t));
            g.drive(&mut self.scene.world, &self.cfg, &target, vel, angvel);
            self.scene.world.step();
        }
        self.update_lights();
        self.steps += 1;
        Ok(())
    }

    /// CALVIN's `scene.step()`: the button toggles the LED on each press (edge-triggered);
    /// the switch sets the bulb whenever it is past its midpoint (level-triggered).
    fn update_lights(&mut self) {
        let pressed = self.button() > BUTTON_TRIGGER;
        if pressed && !self.button_pressed {
            self.led = !self.led;
        }
        self.button_pressed = pressed;
        self.bulb = self.switch() > SWITCH_TRIGGER;
    }

    pub fn door(&self) -> f32 {
        self.scene.joint_value(&self.scene.door, &geometry::DOOR)
    }
    pub fn drawer(&self) -> f32 {
        self.scene
            .joint_value(&self.scene.drawer, &geometry::DRAWER)
    }
    pub fn button(&self) -> f32 {
        self.scene
            .joint_value(&self.scene.button, &geometry::BUTTON)
    }
    pub fn switch(&self) -> f32 {
        self.scene
            .joint_value(&self.scene.switch, &geometry::SWITCH)
    }

    /// CALVIN `scene_obs`.
    pub fn scene_obs(&self) -> SceneObs {
        let mut s = [0.0f32; SCENE_DIM];
        s[layout::DOOR] = self.door();
        s[layout::DRAWER] = self.drawer();
        s[layout::BUTTON] = self.button();
        s[layout::SWITCH] = self.switch();
        s[layout::BULB] = self.bulb as u8 as f32;
        s[layout::LED] = self.led as u8 as f32;
        for b in Block::ALL {
            let body = &self.scene.world.bodies[self.scene.blocks[b.index()]];
            let o = b.obs_offset();
            s[o..o + 3].copy_from_slice(&body.translation().to_array());
            s[o + 3..o + 6].copy_from_slice(&robot::euler_from_quat(*body.rotation()));
        }
        SceneObs(s)
    }

    /// Proprioception: tool pose, gripper width, last gripper action.
    ///
    /// Deliberate difference from CALVIN: the tool's roll is reported in [0, 2π), not
    /// PyBullet's (−π, π]. The downward-pointing tool sits at roll ≈ π, so PyBullet's range
    /// makes the observation jump between ≈ +π and ≈ −π at the slightest wobble; a policy
    /// trained on play data (98 % of frames on the + side) then sees an unfamiliar input the
    /// moment its roll drifts across π, and wanders off. [0, 2π) is continuous around π.
    pub fn proprio(&self) -> Proprio {
        let g = &self.scene.gripper;
        let pose = g.pose(&self.scene.world);
        let e = robot::euler_from_quat(pose.rotation);
        let roll = e[0].rem_euclid(std::f32::consts::TAU);
        let t = pose.translation;
        Proprio([
            t.x,
            t.y,
            t.z,
            roll,
            e[1],
            e[2],
            g.width(&self.scene.world),
            self.gripper_action,
        ])
    }

    /// Scene state, proprio and block contacts at this instant.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            scene: self.scene_obs(),
            proprio: self.proprio(),
            contacts: Block::ALL.map(|b| self.scene.block_contacts(b)),
        }
    }

    /// The current target tool pose (position, euler) the controller drives toward.
    pub fn target(&self) -> ([f32; 3], [f32; 3]) {
        (self.target_pos.to_array(), self.target_euler)
    }

    /// Control steps since the last reset.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The underlying scene (for rendering and diagnostics).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }
}
