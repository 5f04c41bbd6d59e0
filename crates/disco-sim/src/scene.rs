//! The playtable's rapier world: table D, its articulated parts, the blocks and the gripper.
//!
//! Articulated parts are dynamic bodies on prismatic impulse joints. They carry no gravity:
//! CALVIN's joint motors hold them in place, and we model the motors directly — door, drawer
//! and switch have a zero-velocity motor with a 4 N force bound (friction-like, so they stay
//! where they are pushed), the button a 4 N position motor toward 0 (a spring return).

use rapier3d::prelude::*;

use crate::geometry::{self, BoxSpec, JointSpec};
use crate::layout::Block;
use crate::robot::{self, GripperBodies, GripperConfig};
use crate::state::{Contacts, ResetState};

/// What a collider is, stored in its `user_data` so contacts and rendering can classify it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Part {
    Floor = 0,
    Table,
    Plank,
    Led,
    Bulb,
    Door,
    DoorHandle,
    Drawer,
    DrawerHandle,
    Button,
    Switch,
    Robot,
    RedBlock,
    BlueBlock,
    PinkBlock,
}

impl Part {
    const ALL: [Part; 15] = [
        Part::Floor,
        Part::Table,
        Part::Plank,
        Part::Led,
        Part::Bulb,
        Part::Door,
        Part::DoorHandle,
        Part::Drawer,
        Part::DrawerHandle,
        Part::Button,
        Part::Switch,
        Part::Robot,
        Part::RedBlock,
        Part::BlueBlock,
        Part::PinkBlock,
    ];

    pub fn from_user_data(data: u128) -> Part {
        Part::ALL[(data as usize).min(Part::ALL.len() - 1)]
    }

    pub fn block(b: Block) -> Part {
        match b {
            Block::Red => Part::RedBlock,
            Block::Blue => Part::BlueBlock,
            Block::Pink => Part::PinkBlock,
        }
    }

    /// The contact flag this part sets on a block touching it.
    pub fn contact_flag(self) -> u16 {
        match self {
            Part::Floor => Contacts::FLOOR,
            Part::Table | Part::Led | Part::Bulb => Contacts::TABLE,
            Part::Plank => Contacts::PLANK,
            Part::Door | Part::DoorHandle => Contacts::DOOR,
            Part::Drawer | Part::DrawerHandle => Contacts::DRAWER,
            Part::Button | Part::Switch => Contacts::CONTROL,
            Part::Robot => Contacts::ROBOT,
            Part::RedBlock | Part::BlueBlock | Part::PinkBlock => Contacts::BLOCK,
        }
    }
}

/// Collision groups: the table and the articulated parts do not collide with each other (the
/// joints define their motion); everything collides with blocks and the robot.
const G_TABLE: Group = Group::GROUP_1;
const G_PART: Group = Group::GROUP_2;
const G_BLOCK: Group = Group::GROUP_3;
const G_ROBOT: Group = Group::GROUP_4;

fn groups(member: Group) -> InteractionGroups {
    let filter = match member {
        m if m == G_TABLE || m == G_PART => G_BLOCK | G_ROBOT,
        m if m == G_ROBOT => G_TABLE | G_PART | G_BLOCK,
        _ => G_TABLE | G_PART | G_BLOCK | G_ROBOT,
    };
    InteractionGroups::new(member, filter, InteractionTestMode::And)
}

/// Lateral friction of the table (PyBullet's default) and of the blocks (CALVIN's URDF).
/// Bullet multiplies the two bodies' coefficients; so do we.
const TABLE_FRICTION: f32 = 0.5;
const BLOCK_FRICTION: f32 = 0.7;
/// Two shapes closer than this (metres) are in contact, as PyBullet's contact points.
const CONTACT_DISTANCE: f32 = 0.002;
/// Motor force bound of CALVIN's joint "motors" (N).
const JOINT_MOTOR_FORCE: f32 = 4.0;

fn v(a: [f32; 3]) -> Vector {
    Vector::new(a[0], a[1], a[2])
}

/// Handles of one articulated part.
#[derive(Clone, Copy, Debug)]
pub struct Articulated {
    pub body: RigidBodyHandle,
    pub joint: ImpulseJointHandle,
}

/// The rapier world and the handles the environment reads and drives.
pub struct Scene {
    pub world: PhysicsWorld,
    pub door: Articulated,
    pub drawer: Articulated,
    pub button: Articulated,
    pub switch: Articulated,
    /// Red, blue, pink.
    pub blocks: [RigidBodyHandle; 3],
    pub block_colliders: [ColliderHandle; 3],
    pub gripper: GripperBodies,
}

fn table_box(world: &mut PhysicsWorld, parent: RigidBodyHandle, b: &BoxSpec, part: Part) {
    world.colliders.insert_with_parent(
        ColliderBuilder::cuboid(b.half[0], b.half[1], b.half[2])
            .translation(v(b.centre))
            .friction(TABLE_FRICTION)
            .friction_combine_rule(CoefficientCombineRule::Multiply)
            .collision_groups(groups(G_TABLE))
            .user_data(part as u128),
        parent,
        &mut world.bodies,
    );
}

fn articulated(
    world: &mut PhysicsWorld,
    table: RigidBodyHandle,
    spec: &JointSpec,
    q: f32,
    rotation: Rotation,
    colliders: &[ColliderBuilder],
    spring: bool,
) -> Articulated {
    let body = world.bodies.insert(
        RigidBodyBuilder::dynamic()
            .pose(Pose::from_parts(
                v(geometry::joint_position(spec, q)),
                rotation,
            ))
            .gravity_scale(0.0),
    );
    let density_mass = spec.mass / colliders.len() as f32;
    for c in colliders {
        world.colliders.insert_with_parent(
            c.clone()
                .mass(density_mass)
                .friction(TABLE_FRICTION)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .collision_groups(groups(G_PART)),
            body,
            &mut world.bodies,
        );
    }
    // Joint frames: on the table, at the part's q = 0 origin with x along the world axis; on
    // the part, at its own origin with the same frame expressed in its (possibly tilted) body
    // frame, so the joint holds the part's initial orientation.
    let mut builder = PrismaticJointBuilder::new(v(spec.axis))
        .limits([spec.range.0, spec.range.1])
        .motor_model(MotorModel::ForceBased)
        .motor_max_force(JOINT_MOTOR_FORCE)
        .contacts_enabled(false);
    builder = if spring {
        builder.motor_position(spec.range.0, 2000.0, 20.0)
    } else {
        builder.motor_velocity(0.0, 1.0e4)
    };
    let mut joint: GenericJoint = builder.build().into();
    let basis = GenericJoint::complete_ang_frame(v(spec.axis));
    joint.set_local_frame1(Pose::from_parts(v(spec.origin), basis));
    joint.set_local_frame2(Pose::from_parts(Vector::ZERO, rotation.inverse() * basis));
    let joint = world.impulse_joints.insert(table, body, joint, true);
    Articulated { body, joint }
}

impl Scene {
    /// Builds a fresh world in the initial condition `reset`. Rebuilding (rather than moving
    /// bodies back) is what makes a reset bitwise reproducible: no solver cache survives it.
    pub fn build(reset: &ResetState, gripper_cfg: &GripperConfig) -> Scene {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.8);
        world.integration_parameters.dt = 1.0 / crate::layout::PHYSICS_HZ;
        // rapier 0.36 recycles contacts that moved < 5 cm by default, letting slow contacts
        // pass through each other (reference/stack.md §3.3).
        world.integration_parameters.contact_recycling = false;
        world.integration_parameters.num_solver_iterations = 4;

        let table = world.bodies.insert(RigidBodyBuilder::fixed());
        table_box(&mut world, table, &geometry::FLOOR, Part::Floor);
        for b in geometry::TABLE_BOXES {
            table_box(&mut world, table, b, Part::Table);
        }
        table_box(&mut world, table, &geometry::PLANK, Part::Plank);
        table_box(&mut world, table, &geometry::LED_BOX, Part::Led);
        world.colliders.insert_with_parent(
            ColliderBuilder::cylinder(geometry::BULB_HALF_HEIGHT, geometry::BULB_RADIUS)
                .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
                .translation(v(geometry::BULB_CENTRE))
                .collision_groups(groups(G_TABLE))
                .user_data(Part::Bulb as u128),
            table,
            &mut world.bodies,
        );

        let tilt = Rotation::from_rotation_x(geometry::DOOR_TILT);
        let h = geometry::DOOR_PANEL_HALF;
        let hh = geometry::DOOR_HANDLE_HALF;
        let door = articulated(
            &mut world,
            table,
            &geometry::DOOR,
            reset.door,
            tilt,
            &[
                ColliderBuilder::cuboid(h[0], h[1], h[2]).user_data(Part::Door as u128),
                ColliderBuilder::cuboid(hh[0], hh[1], hh[2])
                    .translation(Vector::new(0.0, 0.0, geometry::DOOR_HANDLE_OFFSET))
                    .user_data(Part::DoorHandle as u128),
            ],
            false,
        );
        let drawer_box = |b: &BoxSpec, part: Part| {
            ColliderBuilder::cuboid(b.half[0], b.half[1], b.half[2])
                .translation(v(b.centre))
                .user_data(part as u128)
        };
        let drawer_parts: Vec<ColliderBuilder> = geometry::DRAWER_PARTS
            .iter()
            .map(|b| drawer_box(b, Part::Drawer))
            .chain(
                geometry::DRAWER_HANDLE
                    .iter()
                    .map(|b| drawer_box(b, Part::DrawerHandle)),
            )
            .collect();
        let drawer = articulated(
            &mut world,
            table,
            &geometry::DRAWER,
            reset.drawer,
            Rotation::IDENTITY,
            &drawer_parts,
            false,
        );
        let button = articulated(
            &mut world,
            table,
            &geometry::BUTTON,
            0.0,
            Rotation::IDENTITY,
            &[
                ColliderBuilder::cylinder(geometry::BUTTON_HALF_HEIGHT, geometry::BUTTON_RADIUS)
                    .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
                    .user_data(Part::Button as u128),
            ],
            true,
        );
        let s = geometry::SWITCH_HALF;
        let switch = articulated(
            &mut world,
            table,
            &geometry::SWITCH,
            reset.switch,
            Rotation::IDENTITY,
            &[ColliderBuilder::cuboid(s[0], s[1], s[2]).user_data(Part::Switch as u128)],
            false,
        );

        let mut blocks = [table; 3];
        let mut block_colliders = [ColliderHandle::invalid(); 3];
        for b in Block::ALL {
            let pose = reset.blocks[b.index()];
            let size = b.size();
            let body = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(Pose::from_parts(
                        v(pose.pos),
                        Rotation::from_rotation_z(pose.yaw),
                    ))
                    // CALVIN's block URDFs: 1 kg with inertia diag(1, 1, 1) (unrealistic, faithful).
                    .additional_mass_properties(MassProperties::new(
                        Vector::ZERO,
                        1.0,
                        Vector::ONE,
                    )),
            );
            block_colliders[b.index()] = world.colliders.insert_with_parent(
                ColliderBuilder::cuboid(size[0] * 0.5, size[1] * 0.5, size[2] * 0.5)
                    .density(0.0)
                    .friction(BLOCK_FRICTION)
                    .friction_combine_rule(CoefficientCombineRule::Multiply)
                    .collision_groups(groups(G_BLOCK))
                    .user_data(Part::block(b) as u128),
                body,
                &mut world.bodies,
            );
            blocks[b.index()] = body;
        }

        let tcp = Pose::from_parts(v(reset.tcp_pos), robot::quat_from_euler(reset.tcp_euler));
        let width = if reset.gripper_open {
            crate::layout::GRIPPER_MAX_WIDTH
        } else {
            0.0
        };
        let gripper = robot::build(
            &mut world,
            gripper_cfg,
            tcp,
            width,
            groups(G_ROBOT),
            Part::Robot as u128,
        );
        gripper.command_fingers(&mut world, gripper_cfg, reset.gripper_open);

        // One 1/240 s physics step computes the contacts of the initial condition, which task
        // predicates compare against. (`detect_collisions` alone leaves rapier 0.36's
        // freshly inserted bodies in a state the next `step` resolves violently.)
        world.step();
        Scene {
            world,
            door,
            drawer,
            button,
            switch,
            blocks,
            block_colliders,
            gripper,
        }
    }

    /// Joint value of an articulated part: its displacement from the q = 0 origin along the
    /// joint axis.
    pub fn joint_value(&self, part: &Articulated, spec: &JointSpec) -> f32 {
        let p = self.world.bodies[part.body].translation();
        (p - v(spec.origin)).dot(v(spec.axis))
    }

    /// Contacts of a block with everything else, from the narrow phase.
    pub fn block_contacts(&self, b: Block) -> Contacts {
        let me = self.block_colliders[b.index()];
        let mut flags = 0u16;
        for pair in self.world.narrow_phase.contact_pairs_with(me) {
            // Solver contacts include speculative ones; count only points that touch.
            let touching = pair
                .manifolds()
                .iter()
                .any(|m| m.points.iter().any(|p| p.dist <= CONTACT_DISTANCE));
            if !touching {
                continue;
            }
            let other = if pair.collider1 == me {
                pair.collider2
            } else {
                pair.collider1
            };
            if let Some(c) = self.world.colliders.get(other) {
                flags |= Part::from_user_data(c.user_data).contact_flag();
            }
        }
        Contacts(flags)
    }
}
