//! The robot: a free-floating Panda-like parallel gripper.
//!
//! The hand is a *dynamic* body driven toward a target pose by a force- and torque-bounded PD
//! law each physics substep. A kinematic hand would have infinite mass and push articulated
//! parts through their joint limits (`reference/stack.md` §3.2); bounded forces keep contact
//! physical. The fingers are dynamic bodies on prismatic joints whose position motors close
//! with more force than they open, as CALVIN's gripper does.
//!
//! Frames: the hand body's origin is the tool centre point (TCP). Its local +z is the approach
//! direction (pointing down at CALVIN's neutral orientation) and the fingers separate along
//! local y. Orientation is reported as PyBullet euler angles (R = Rz·Ry·Rx).

use rapier3d::prelude::*;

use crate::layout::GRIPPER_MAX_WIDTH;

/// Controller and body parameters of the gripper. The defaults are what the tests and the
/// scripted skills are tuned for.
#[derive(Clone, Debug)]
pub struct GripperConfig {
    /// Mass of the hand (kg) and its principal inertia (kg·m²).
    pub hand_mass: f32,
    pub hand_inertia: f32,
    pub finger_mass: f32,
    /// Translational PD gains (N/m, N·s/m) and force bound (N).
    pub kp: f32,
    pub kd: f32,
    pub max_force: f32,
    /// Rotational PD gains (N·m/rad, N·m·s/rad) and torque bound (N·m).
    pub kr: f32,
    pub dr: f32,
    pub max_torque: f32,
    /// Finger motor: stiffness (N/m), damping, force when closing and when opening (N).
    /// CALVIN closes with 200 N and opens with 2 N; 40 N holds a 1 kg block with margin and
    /// keeps the solver well conditioned.
    pub finger_stiffness: f32,
    pub finger_damping: f32,
    pub close_force: f32,
    pub open_force: f32,
    /// Friction coefficient of the finger pads (CALVIN 1.0).
    pub finger_friction: f32,
}

impl Default for GripperConfig {
    fn default() -> Self {
        Self {
            hand_mass: 1.0,
            hand_inertia: 0.004,
            finger_mass: 0.05,
            kp: 3000.0,
            kd: 110.0,
            max_force: 60.0,
            kr: 10.0,
            dr: 0.4,
            max_torque: 3.0,
            finger_stiffness: 2000.0,
            finger_damping: 40.0,
            close_force: 40.0,
            open_force: 10.0,
            finger_friction: 1.0,
        }
    }
}

/// Finger pad half extents in the hand frame: 2 cm wide (x), 1.2 cm thick (y), 5 cm long (z).
const FINGER_HALF: [f32; 3] = [0.01, 0.006, 0.025];
/// Finger centre along the approach axis: tips 1 cm beyond the TCP.
const FINGER_Z: f32 = -0.015;
/// Palm half extents and centre along the approach axis (above the fingers).
const PALM_HALF: [f32; 3] = [0.01, 0.055, 0.015];
const PALM_Z: f32 = -0.055;

/// Rapier handles of the gripper's bodies and joints.
#[derive(Clone, Copy, Debug)]
pub struct GripperBodies {
    pub hand: RigidBodyHandle,
    pub fingers: [RigidBodyHandle; 2],
    pub finger_joints: [ImpulseJointHandle; 2],
}

/// Builds the gripper at `pose` with the given opening width and returns its handles.
pub fn build(
    world: &mut PhysicsWorld,
    cfg: &GripperConfig,
    pose: Pose,
    width: f32,
    groups: InteractionGroups,
    tag: u128,
) -> GripperBodies {
    let hand = world.bodies.insert(
        RigidBodyBuilder::dynamic()
            .pose(pose)
            .gravity_scale(0.0)
            .can_sleep(false)
            .additional_mass_properties(MassProperties::new(
                Vector::ZERO,
                cfg.hand_mass,
                Vector::splat(cfg.hand_inertia),
            )),
    );
    world.colliders.insert_with_parent(
        ColliderBuilder::cuboid(PALM_HALF[0], PALM_HALF[1], PALM_HALF[2])
            .translation(Vector::new(0.0, 0.0, PALM_Z))
            .density(0.0)
            .collision_groups(groups)
            .user_data(tag),
        hand,
        &mut world.bodies,
    );
    let half = (width * 0.5).clamp(0.0, GRIPPER_MAX_WIDTH * 0.5);
    let mut fingers = [hand; 2];
    let mut finger_joints = [ImpulseJointHandle::invalid(); 2];
    for (i, side) in [1.0f32, -1.0].into_iter().enumerate() {
        let anchor = Vector::new(0.0, side * FINGER_HALF[1], FINGER_Z);
        let local = Vector::new(0.0, side * (FINGER_HALF[1] + half), FINGER_Z);
        let finger = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(Pose::from_parts(pose.transform_point(local), pose.rotation))
                .gravity_scale(0.0)
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(
                    Vector::ZERO,
                    cfg.finger_mass,
                    Vector::splat(2e-5),
                )),
        );
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(FINGER_HALF[0], FINGER_HALF[1], FINGER_HALF[2])
                .density(0.0)
                .friction(cfg.finger_friction)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .collision_groups(groups)
                .user_data(tag),
            finger,
            &mut world.bodies,
        );
        let joint = PrismaticJointBuilder::new(Vector::new(0.0, side, 0.0))
            .local_anchor1(anchor)
            .local_anchor2(Vector::ZERO)
            .limits([0.0, GRIPPER_MAX_WIDTH * 0.5])
            .motor_model(MotorModel::ForceBased)
            .motor_position(
                GRIPPER_MAX_WIDTH * 0.5,
                cfg.finger_stiffness,
                cfg.finger_damping,
            )
            .motor_max_force(cfg.open_force)
            .contacts_enabled(false);
        finger_joints[i] = world.impulse_joints.insert(hand, finger, joint, true);
        fingers[i] = finger;
    }
    GripperBodies {
        hand,
        fingers,
        finger_joints,
    }
}

impl GripperBodies {
    /// Current tool pose (the hand body's pose).
    pub fn pose(&self, world: &PhysicsWorld) -> Pose {
        *world.bodies[self.hand].position()
    }

    /// Opening width: the sum of both fingers' joint positions (0–0.08 m).
    pub fn width(&self, world: &PhysicsWorld) -> f32 {
        let hand = self.pose(world);
        self.fingers
            .iter()
            .map(|&f| {
                let local = hand.inverse_transform_point(world.bodies[f].translation());
                local.y.abs() - FINGER_HALF[1]
            })
            .sum()
    }

    /// Sets the finger motors toward open (`true`) or closed.
    pub fn command_fingers(&self, world: &mut PhysicsWorld, cfg: &GripperConfig, open: bool) {
        let (target, force) = if open {
            (GRIPPER_MAX_WIDTH * 0.5, cfg.open_force)
        } else {
            (0.0, cfg.close_force)
        };
        for &j in &self.finger_joints {
            if let Some(joint) = world.impulse_joints.get_mut(j, true) {
                if let Some(p) = joint.data.as_prismatic_mut() {
                    p.set_motor_position(target, cfg.finger_stiffness, cfg.finger_damping);
                    p.set_motor_max_force(force);
                }
            }
        }
    }

    /// Applies one substep of the bounded PD law toward `target` moving at `target_vel`
    /// (linear, m/s) and `target_angvel` (rad/s).
    pub fn drive(
        &self,
        world: &mut PhysicsWorld,
        cfg: &GripperConfig,
        target: &Pose,
        target_vel: Vector,
        target_angvel: Vector,
    ) {
        let body = &mut world.bodies[self.hand];
        let pos = body.translation();
        let force = (cfg.kp * (target.translation - pos) + cfg.kd * (target_vel - body.linvel()))
            .clamp_length_max(cfg.max_force);
        let err = target.rotation * body.rotation().inverse();
        let err = if err.w < 0.0 { -err } else { err };
        let rotvec = err.to_scaled_axis();
        let torque = (cfg.kr * rotvec + cfg.dr * (target_angvel - body.angvel()))
            .clamp_length_max(cfg.max_torque);
        body.reset_forces(false);
        body.reset_torques(false);
        body.add_force(force, true);
        body.add_torque(torque, true);
    }
}

/// PyBullet's `getQuaternionFromEuler`: R = Rz(yaw)·Ry(pitch)·Rx(roll).
pub fn quat_from_euler(e: [f32; 3]) -> Rotation {
    Rotation::from_euler(rapier3d::glamx::EulerRot::ZYX, e[2], e[1], e[0])
}

/// PyBullet's `getEulerFromQuaternion`: (roll, pitch, yaw) with R = Rz·Ry·Rx.
pub fn euler_from_quat(q: Rotation) -> [f32; 3] {
    let (yaw, pitch, roll) = q.to_euler(rapier3d::glamx::EulerRot::ZYX);
    [roll, pitch, yaw]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_convention_matches_pybullet() {
        // Neutral CALVIN orientation points the tool's z axis down.
        let q = quat_from_euler([std::f32::consts::PI, 0.0, std::f32::consts::FRAC_PI_2]);
        let z = q * Vector::Z;
        assert!((z - Vector::new(0.0, 0.0, -1.0)).length() < 1e-5, "{z:?}");
        // Fingers (local y) then separate along world x.
        let y = q * Vector::Y;
        assert!((y.abs() - Vector::X).length() < 1e-5, "{y:?}");
        // Rz·Ry·Rx order: a pure pitch then yaw.
        let e = [0.3f32, -0.2, 1.1];
        let back = euler_from_quat(quat_from_euler(e));
        for i in 0..3 {
            assert!((back[i] - e[i]).abs() < 1e-5);
        }
        let manual = Rotation::from_rotation_z(e[2])
            * Rotation::from_rotation_y(e[1])
            * Rotation::from_rotation_x(e[0]);
        assert!(manual.dot(quat_from_euler(e)).abs() > 1.0 - 1e-6);
    }
}
