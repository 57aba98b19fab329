//! The physical world: floor, wall, door frame, a door on a spring-closed hinge with a latch, a
//! spring-returned lever handle, and the robot's torso, forearms and fists as kinematic colliders,
//! all in rapier3d.
//!
//! Layout (world frame, z up): the wall is the plane x = 0 with a 0.9 m × 2.0 m opening centred on
//! y = 0; the robot starts at x < 0 facing +x. The door is hinged at y = +0.45 (on the robot's
//! left) and swings away from the robot (door angle ≥ 0 about +z). The lever handle sits on the
//! robot's side near the free edge at 1.0 m height and points toward the hinge; pressing its end
//! down turns it (handle angle ≥ 0). The latch: while the door is in the frame (angle below
//! `LATCH_CLEAR`) and the handle is not pressed past the episode's unlatch angle, the hinge is
//! locked; once unlatched it stays free until the door is back in the frame with the handle up,
//! which re-engages it — so releasing the handle before the door has left the frame relatches.
//!
//! The robot's torso and forearms are kinematic: their colliders follow the joint state the robot
//! model computes. The fists, which do the pressing and pushing, are force-limited: each is a
//! dynamic ball pulled towards its kinematic target (the arm's forward kinematics) by a stiff
//! spring whose force saturates at [`FIST_MAX_FORCE`] per axis, as an arm under PD control can
//! only push so hard. Without the limit an infinitely strong kinematic fist drives a latched door
//! through its hinge lock. Forearms do not touch the door or the handle (the hand does the work);
//! robot links do not collide with each other. Contact impulses on the arm colliders are reported
//! per link so the robot model can turn them into `tau_est` spikes.

use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::*;

use super::episode::EpisodeParams;
use super::kinematics::{ArmPose, BasePose, FIST_RADIUS};
use stageact_robot::joints::Side;

/// Door angle below which the latch bolt is still in the strike plate.
pub const LATCH_CLEAR: f32 = 0.03;
/// Door half-width (slab), m; the opening is 0.9 m, leaving a small gap to the frame.
pub const DOOR_HALF_WIDTH: f32 = 0.445;
/// Door half-thickness, m.
pub const DOOR_HALF_THICK: f32 = 0.02;
/// Door half-height, m.
pub const DOOR_HALF_HEIGHT: f32 = 1.0;
/// Hinge position (world).
pub const HINGE: Vec3 = Vec3::new(DOOR_HALF_THICK, 0.45, DOOR_HALF_HEIGHT);
/// The handle pivot in the door's local frame (door centre at the origin, robot side is −x).
pub const HANDLE_PIVOT_LOCAL: Vec3 = Vec3::new(-DOOR_HALF_THICK - 0.05, -0.37, 0.0);
/// Lever length from the pivot toward the hinge, m.
pub const LEVER_LENGTH: f32 = 0.12;
/// Maximum door opening, rad.
pub const DOOR_MAX: f32 = 1.75;
/// Where the handle's return spring would rest if the stop were not there (preload), rad.
pub const HANDLE_PRELOAD: f32 = 0.3;
/// Maximum handle travel, rad.
pub const HANDLE_MAX: f32 = 0.8;
/// The most force a fist exerts along each axis, N (a G1 arm pushes a few tens of newtons).
pub const FIST_MAX_FORCE: f32 = 60.0;
/// Stiffness of the fist's pull towards its target, N/m, and the fist's mass, kg.
const FIST_STIFFNESS: f32 = 3000.0;
const FIST_MASS: f32 = 0.5;

/// Collision groups: the robot's links, the door with its handle, and the wall around the opening
/// (the door's stops are its hinge limits, so door and wall need not touch; letting them would
/// jam the hinge edge against the jamb as it turns).
const ROBOT: Group = Group::GROUP_1;
const DOOR: Group = Group::GROUP_2;
const WALL: Group = Group::GROUP_3;

/// What the world reports after a step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DoorState {
    /// Door angle, rad (0 closed, positive open).
    pub door_angle: f32,
    /// Door angular velocity, rad/s.
    pub door_velocity: f32,
    /// Handle angle, rad (0 up, positive pressed).
    pub handle_angle: f32,
    /// Whether the latch holds the door.
    pub latched: bool,
}

/// Contact force on each robot link this step (world frame, N), for torque estimates.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LinkForces {
    /// Per side: forearm, fist.
    pub arm: [[Vec3; 2]; 2],
    /// Torso.
    pub torso: Vec3,
}

/// The rapier world and the handles into it.
pub struct World {
    physics: PhysicsWorld,
    door: RigidBodyHandle,
    handle: RigidBodyHandle,
    hinge: ImpulseJointHandle,
    torso: RigidBodyHandle,
    torso_collider: ColliderHandle,
    forearm: [RigidBodyHandle; 2],
    fist_target: [RigidBodyHandle; 2],
    fist: [RigidBodyHandle; 2],
    link_colliders: [[ColliderHandle; 2]; 2],
    unlatch_angle: f32,
    latch_enabled: bool,
    latched: bool,
    robot_placed: bool,
    time: f64,
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World").field("time", &self.time).field("door", &self.door_state()).finish_non_exhaustive()
    }
}

fn kinematic(physics: &mut PhysicsWorld, collider: ColliderBuilder) -> (RigidBodyHandle, ColliderHandle) {
    physics.insert(RigidBodyBuilder::kinematic_position_based(), collider.friction(0.8))
}

/// Robot links collide with the world but not with each other.
fn robot_groups() -> InteractionGroups {
    InteractionGroups::new(ROBOT, Group::ALL ^ ROBOT, InteractionTestMode::And)
}

impl World {
    /// Builds the room and door for an episode; the robot's colliders start at `base`.
    pub fn new(params: &EpisodeParams, dt: f32) -> World {
        let mut physics = PhysicsWorld { gravity: Vector::new(0.0, 0.0, -9.81), ..PhysicsWorld::default() };
        physics.integration_parameters.dt = dt;

        // Floor and the wall on both sides of the opening, plus the lintel.
        physics
            .insert_collider(ColliderBuilder::cuboid(10.0, 10.0, 0.05).translation(Vector::new(0.0, 0.0, -0.05)), None);
        let wall = InteractionGroups::new(WALL, Group::ALL ^ DOOR, InteractionTestMode::And);
        for y in [2.95, -2.95] {
            physics.insert_collider(
                ColliderBuilder::cuboid(0.05, 2.5, 1.25).translation(Vector::new(0.05, y, 1.25)).collision_groups(wall),
                None,
            );
        }
        physics.insert_collider(
            ColliderBuilder::cuboid(0.05, 0.45, 0.25).translation(Vector::new(0.05, 0.0, 2.25)).collision_groups(wall),
            None,
        );

        // The door: a 0.9 m × 2 m × 4 cm slab hinged on its +y edge.
        let door_volume = 8.0 * DOOR_HALF_WIDTH * DOOR_HALF_THICK * DOOR_HALF_HEIGHT;
        let (door, _) = physics.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(DOOR_HALF_THICK, 0.0, DOOR_HALF_HEIGHT))
                .angular_damping(0.0)
                .can_sleep(false),
            ColliderBuilder::cuboid(DOOR_HALF_THICK, DOOR_HALF_WIDTH, DOOR_HALF_HEIGHT)
                .density(params.door_mass / door_volume)
                .friction(0.6)
                .collision_groups(InteractionGroups::new(DOOR, Group::ALL ^ WALL, InteractionTestMode::And)),
        );
        let frame = physics.insert_body(RigidBodyBuilder::fixed());
        let hinge_joint = RevoluteJointBuilder::new(Vector::Z)
            .local_anchor1(HINGE)
            .local_anchor2(Vector::new(0.0, 0.45, 0.0))
            .limits([0.0, if params.latch_enabled { 0.0 } else { DOOR_MAX }])
            .motor_model(MotorModel::ForceBased)
            .motor_position(
                -params.door_preload / params.door_stiffness.max(1e-3),
                params.door_stiffness,
                params.door_damping,
            )
            .contacts_enabled(false);
        let hinge = physics.impulse_joints.insert(frame, door, hinge_joint, true);

        // The lever handle: a body at the pivot, its collider reaching toward the hinge.
        let pivot = Vec3::new(DOOR_HALF_THICK, 0.0, DOOR_HALF_HEIGHT) + HANDLE_PIVOT_LOCAL;
        let (handle, _) = physics.insert(
            RigidBodyBuilder::dynamic().translation(pivot).can_sleep(false),
            ColliderBuilder::cuboid(0.015, LEVER_LENGTH / 2.0, 0.012)
                .translation(Vector::new(0.0, LEVER_LENGTH / 2.0, 0.0))
                .mass(0.2)
                .friction(0.9)
                .collision_groups(InteractionGroups::new(DOOR, Group::ALL ^ WALL, InteractionTestMode::And)),
        );
        let handle_joint = RevoluteJointBuilder::new(Vector::X)
            .local_anchor1(HANDLE_PIVOT_LOCAL)
            .local_anchor2(Vector::ZERO)
            .limits([-HANDLE_MAX, 0.0])
            .motor_model(MotorModel::ForceBased)
            // A preloaded return spring: it holds the lever up against its stop.
            .motor_position(HANDLE_PRELOAD, params.handle_stiffness, 0.05)
            .contacts_enabled(false);
        physics.impulse_joints.insert(door, handle, handle_joint, true);

        // The robot: torso + legs as one box, forearms as capsules, fists as force-limited balls.
        let (torso, torso_collider) = kinematic(
            &mut physics,
            ColliderBuilder::cuboid(0.11, 0.17, 0.62)
                .translation(Vector::new(0.0, 0.0, 0.62))
                .collision_groups(robot_groups()),
        );
        let mut forearm = [RigidBodyHandle::invalid(); 2];
        let mut fist_target = [RigidBodyHandle::invalid(); 2];
        let mut fist = [RigidBodyHandle::invalid(); 2];
        let mut link_colliders = [[ColliderHandle::invalid(); 2]; 2];
        for side in Side::BOTH {
            let i = side.index();
            let (f, fc) = kinematic(
                &mut physics,
                ColliderBuilder::capsule_z(0.09, 0.035).collision_groups(InteractionGroups::new(
                    ROBOT,
                    Group::ALL ^ ROBOT ^ DOOR,
                    InteractionTestMode::And,
                )),
            );
            let target = physics.insert_body(RigidBodyBuilder::kinematic_position_based());
            let (h, hc) = physics.insert(
                RigidBodyBuilder::dynamic().gravity_scale(0.0).linear_damping(2.0).can_sleep(false),
                ColliderBuilder::ball(FIST_RADIUS).mass(FIST_MASS).friction(0.8).collision_groups(robot_groups()),
            );
            let damping = 2.0 * (FIST_STIFFNESS * FIST_MASS).sqrt();
            let mut spring = GenericJointBuilder::new(JointAxesMask::ANG_AXES).contacts_enabled(false);
            for axis in [JointAxis::LinX, JointAxis::LinY, JointAxis::LinZ] {
                spring = spring
                    .motor_model(axis, MotorModel::ForceBased)
                    .motor_position(axis, 0.0, FIST_STIFFNESS, damping)
                    .motor_max_force(axis, FIST_MAX_FORCE);
            }
            physics.impulse_joints.insert(target, h, spring, true);
            forearm[i] = f;
            fist_target[i] = target;
            fist[i] = h;
            link_colliders[i] = [fc, hc];
        }
        World {
            physics,
            door,
            handle,
            hinge,
            torso,
            torso_collider,
            forearm,
            fist_target,
            fist,
            link_colliders,
            unlatch_angle: params.unlatch_angle,
            latch_enabled: params.latch_enabled,
            latched: params.latch_enabled,
            robot_placed: false,
            time: 0.0,
        }
    }

    /// Simulated time, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Places the robot's colliders for the next step (kinematic: they move there during it).
    pub fn set_robot(&mut self, base: &BasePose, arms: &[ArmPose; 2]) {
        let bodies = &mut self.physics.bodies;
        let torso_pose = Pose::from_parts(Vec3::new(base.x, base.y, 0.0), Quat::from_rotation_z(base.yaw));
        if let Some(b) = bodies.get_mut(self.torso) {
            b.set_next_kinematic_position(torso_pose);
        }
        for side in Side::BOTH {
            let i = side.index();
            let a = &arms[i];
            let mid = (a.elbow + a.wrist) * 0.5;
            if let Some(b) = bodies.get_mut(self.forearm[i]) {
                b.set_next_kinematic_position(Pose::from_parts(mid, a.forearm_rot));
            }
            if let Some(b) = bodies.get_mut(self.fist_target[i]) {
                b.set_next_kinematic_position(Pose::from_parts(a.fist, Quat::IDENTITY));
            }
            // The first placement puts the dynamic fists on their targets; after that the
            // springs pull them along.
            if !self.robot_placed
                && let Some(b) = bodies.get_mut(self.fist[i])
            {
                b.set_position(Pose::from_parts(a.fist, Quat::IDENTITY), true);
            }
        }
        self.robot_placed = true;
    }

    /// Where the fists are (they stop at what they push against; their targets do not).
    pub fn fist_positions(&self) -> [Vec3; 2] {
        self.fist.map(|h| self.physics.bodies.get(h).map_or(Vec3::ZERO, RigidBody::translation))
    }

    /// Advances one physics step and updates the latch.
    pub fn step(&mut self) {
        self.physics.step();
        self.time += f64::from(self.physics.integration_parameters.dt);
        let s = self.door_state();
        if self.latch_enabled {
            let was = self.latched;
            if self.latched && s.handle_angle >= self.unlatch_angle {
                self.latched = false;
            } else if !self.latched && s.door_angle < LATCH_CLEAR && s.handle_angle < self.unlatch_angle {
                self.latched = true;
            }
            if was != self.latched {
                let max = if self.latched { 0.0 } else { DOOR_MAX };
                if let Some(j) = self.physics.impulse_joints.get_mut(self.hinge, true) {
                    j.data.set_limits(JointAxis::AngX, [0.0, max]);
                }
            }
        }
    }

    /// Door, handle and latch now.
    pub fn door_state(&self) -> DoorState {
        let (door_rot, door_w) =
            self.physics.bodies.get(self.door).map_or((Quat::IDENTITY, 0.0), |b| (*b.rotation(), b.angvel().z));
        let handle_rot = self.physics.bodies.get(self.handle).map_or(Quat::IDENTITY, |b| *b.rotation());
        let rel = door_rot.inverse() * handle_rot;
        DoorState {
            door_angle: 2.0 * door_rot.z.atan2(door_rot.w),
            door_velocity: door_w,
            handle_angle: -2.0 * rel.x.atan2(rel.w),
            latched: self.latched,
        }
    }

    /// The door's and the handle's body poses (position, orientation) in the world, for drawing.
    /// The door body sits at the slab's centre; the handle body at the lever's pivot.
    pub fn door_and_handle_poses(&self) -> [(Vec3, Quat); 2] {
        [self.door, self.handle].map(|h| {
            self.physics.bodies.get(h).map_or((Vec3::ZERO, Quat::IDENTITY), |b| (b.translation(), *b.rotation()))
        })
    }

    /// The handle's lever tip (where a fist presses) in world coordinates.
    pub fn handle_tip(&self) -> Vec3 {
        match self.physics.bodies.get(self.handle) {
            Some(b) => b.position().transform_point(Vec3::new(0.0, LEVER_LENGTH * 0.8, 0.0)),
            None => Vec3::ZERO,
        }
    }

    /// A point on the door's robot-side face, `along` metres from the hinge, at height `z`.
    pub fn door_point(&self, along: f32, z: f32) -> Vec3 {
        match self.physics.bodies.get(self.door) {
            Some(b) => b.position().transform_point(Vec3::new(-DOOR_HALF_THICK, 0.45 - along, z - DOOR_HALF_HEIGHT)),
            None => Vec3::ZERO,
        }
    }

    /// Contact forces on the robot's links during the last step.
    pub fn link_forces(&self) -> LinkForces {
        let dt = self.physics.integration_parameters.dt.max(1e-6);
        let force_on = |c: ColliderHandle| {
            let mut f = Vec3::ZERO;
            for pair in self.physics.narrow_phase.contact_pairs_with(c) {
                let imp = pair.total_impulse();
                f += if pair.collider1 == c { -imp } else { imp };
            }
            f / dt
        };
        let mut out = LinkForces { torso: force_on(self.torso_collider), ..LinkForces::default() };
        for side in Side::BOTH {
            let i = side.index();
            out.arm[i] = [force_on(self.link_colliders[i][0]), force_on(self.link_colliders[i][1])];
        }
        out
    }

    /// How deep the torso at `base` is in the wall or the nearly shut door, m (0: clear). The
    /// torso is a kinematic body, which physics does not stop, so the robot model asks before it
    /// moves: it refuses a step that would go deeper (see [`SimRobot::step`](super::robot::SimRobot::step)).
    pub fn base_penetration(&self, base: &BasePose) -> f32 {
        // The torso's footprint as the axis-aligned box around it (half-depth 0.11, half-width
        // 0.17, turned by the yaw), against the wall on either side of the opening (x 0–0.1,
        // |y| ≥ 0.45) and, while the latch holds it, the door slab in the opening (x 0–0.04). An
        // unlatched door is not in this list: the torso collider pushes it open in the physics,
        // as a robot leaning into a sprung door does. Each overlap's depth is the smaller of its x
        // and y extents (how far the box must move out).
        let (s, c) = (base.yaw.sin().abs(), base.yaw.cos().abs());
        let (hx, hy) = (0.11 * c + 0.17 * s, 0.11 * s + 0.17 * c);
        let overlap =
            |lo: f32, hi: f32, centre: f32, half: f32| ((centre + half).min(hi) - (centre - half).max(lo)).max(0.0);
        let mut depth: f32 = 0.0;
        for (y0, y1) in [(0.45, 5.45), (-5.45, -0.45)] {
            depth = depth.max(overlap(0.0, 0.1, base.x, hx).min(overlap(y0, y1, base.y, hy)));
        }
        if self.door_state().latched {
            let slab = 2.0 * DOOR_HALF_THICK;
            depth = depth.max(overlap(0.0, slab, base.x, hx).min(overlap(-0.45, 0.45, base.y, hy)));
        }
        depth
    }
}
