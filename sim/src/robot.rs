//! The simulated G1's actuation and sensing: what the robot does with `rt/arm_sdk`, the Dex-3
//! commands and `SetVelocity`, and the `LowState_` / `HandState_` it reports.
//!
//! - Arms and waist: the effective target is `w · commanded + (1 − w) · default pose`, with `w`
//!   the arm_sdk weight (`motor_cmd[29].q`, clamped to [0, 1]) — weight 0 means Unitree's
//!   controller holds the arms at its default pose. Joints track the target with first-order
//!   dynamics (time constant 60 ms) under a rate limit (4 rad/s), inside the G1 limits.
//! - Hands: 7 joints each, first-order tracking of the Dex-3 targets (state only, no collision).
//! - Base: the commanded velocity (bounded to ±0.6 m/s, ±0.4 m/s, ±1 rad/s) is followed with a
//!   250 ms lag and integrated; a `SetVelocity` holds for its `duration`, then the base stops by
//!   itself (the robot-side dead-man). The wall and the latched door stop the base (counted bumps): a
//!   step that would take the torso deeper into either is refused; an unlatched door is pushed open
//!   by the torso collider in the physics.
//! - `tau_est`: the tracking torque plus the torque that contact forces on the forearm and fist
//!   exert about each arm joint, so pressing the handle or pushing the door shows as torque.

use rapier3d::glamx::Vec3;

use super::kinematics::{self, ArmPose, BasePose, arm_base};
use super::world::LinkForces;
use stageact_robot::joints::{ARM_SDK_JOINTS, BODY, BODY_JOINTS, HAND_JOINTS, Side, hand_limits};
use stageact_robot::{ARM_SDK_WEIGHT_SLOT, HandCmd, HandState, LowCmd, LowState, MotorState};

const JOINT_TAU: f32 = 0.06;
const JOINT_RATE: f32 = 4.0;
const HAND_TAU: f32 = 0.08;
const BASE_LAG: f32 = 0.25;
/// Velocity bounds the simulated locomotion accepts: vx, vy (m/s), yaw rate (rad/s).
pub const VELOCITY_LIMITS: [f32; 3] = [0.6, 0.4, 1.0];

/// The robot's state.
#[derive(Debug, Clone)]
pub struct SimRobot {
    /// Base pose in the world.
    pub base: BasePose,
    /// Base velocity actually achieved (base frame: vx, vy, yaw rate).
    pub base_velocity: [f32; 3],
    velocity_cmd: [f32; 3],
    velocity_until: f64,
    /// An external push on the base (robot frame, m/s) until a time: a shove or a slip.
    shove: ([f32; 2], f64),
    /// Body joint positions.
    pub q: [f32; BODY_JOINTS],
    /// Body joint velocities.
    pub dq: [f32; BODY_JOINTS],
    /// Estimated torques.
    pub tau: [f32; BODY_JOINTS],
    commanded: [f32; BODY_JOINTS],
    /// The arm_sdk weight last received.
    pub weight: f32,
    /// Hand joint positions.
    pub hand_q: [[f32; HAND_JOINTS]; 2],
    hand_dq: [[f32; HAND_JOINTS]; 2],
    hand_target: [[f32; HAND_JOINTS]; 2],
    default: [f32; BODY_JOINTS],
    tick: u32,
}

impl SimRobot {
    /// Standing at `start`, arms in the default pose, hands open.
    pub fn new(start: BasePose) -> SimRobot {
        let default = kinematics::default_pose();
        SimRobot {
            base: start,
            base_velocity: [0.0; 3],
            velocity_cmd: [0.0; 3],
            velocity_until: 0.0,
            shove: ([0.0; 2], 0.0),
            q: default,
            dq: [0.0; BODY_JOINTS],
            tau: [0.0; BODY_JOINTS],
            commanded: default,
            weight: 0.0,
            hand_q: [[0.0; HAND_JOINTS]; 2],
            hand_dq: [[0.0; HAND_JOINTS]; 2],
            hand_target: [[0.0; HAND_JOINTS]; 2],
            default,
            tick: 0,
        }
    }

    /// An `rt/arm_sdk` command: the weight and the targets of the slots it commands (kp > 0).
    pub fn apply_arm_sdk(&mut self, cmd: &LowCmd) {
        let w = cmd.motor_cmd[ARM_SDK_WEIGHT_SLOT].q;
        self.weight = if w.is_finite() { w.clamp(0.0, 1.0) } else { 0.0 };
        for &j in &ARM_SDK_JOINTS {
            let m = cmd.motor_cmd[j];
            if m.kp > 0.0 && m.q.is_finite() {
                self.commanded[j] = m.q.clamp(BODY[j].lower, BODY[j].upper);
            }
        }
    }

    /// A Dex-3 command for one hand.
    pub fn apply_hand_cmd(&mut self, side: Side, cmd: &HandCmd) {
        for (slot, m) in cmd.motor_cmd.iter().take(HAND_JOINTS).enumerate() {
            if m.q.is_finite() {
                let [lo, hi] = hand_limits(side, slot);
                self.hand_target[side.index()][slot] = m.q.clamp(lo, hi);
            }
        }
    }

    /// A `SetVelocity`: held until `now + duration`.
    pub fn apply_velocity(&mut self, v: [f32; 3], duration: f32, now: f64) {
        for i in 0..3 {
            self.velocity_cmd[i] =
                if v[i].is_finite() { v[i].clamp(-VELOCITY_LIMITS[i], VELOCITY_LIMITS[i]) } else { 0.0 };
        }
        self.velocity_until = now + f64::from(duration.clamp(0.0, 864_000.0));
    }

    /// Pushes the base with `v` (robot frame, m/s) on top of what it walks for `duration` s: a
    /// shove, or feet slipping (evaluation injects it to make a press fail).
    pub fn shove(&mut self, v: [f32; 2], duration: f32, now: f64) {
        self.shove = (v, now + f64::from(duration.max(0.0)));
    }

    /// The velocity being followed now (zero once the last command's duration has passed).
    pub fn velocity_command(&self, now: f64) -> [f32; 3] {
        if now < self.velocity_until { self.velocity_cmd } else { [0.0; 3] }
    }

    /// World poses of both arms.
    pub fn arm_poses(&self) -> [ArmPose; 2] {
        Side::BOTH.map(|s| kinematics::arm_pose(&self.base, &self.q, s))
    }

    /// Advances joints and base by `dt`. `penetration` says how deep a base pose is in the wall
    /// or the closed door (0: clear); returns whether the base bumped.
    pub fn step(&mut self, dt: f32, now: f64, penetration: impl Fn(&BasePose) -> f32) -> bool {
        #[allow(clippy::needless_range_loop)] // j indexes five parallel arrays and the joint table
        for j in 0..BODY_JOINTS {
            let target = if ARM_SDK_JOINTS.contains(&j) {
                self.weight * self.commanded[j] + (1.0 - self.weight) * self.default[j]
            } else {
                self.default[j]
            };
            let v = ((target - self.q[j]) / JOINT_TAU).clamp(-JOINT_RATE, JOINT_RATE);
            let next = (self.q[j] + v * dt).clamp(BODY[j].lower, BODY[j].upper);
            self.dq[j] = (next - self.q[j]) / dt;
            self.q[j] = next;
            self.tau[j] = (80.0 * (target - self.q[j]) - 3.0 * self.dq[j]).clamp(-BODY[j].effort, BODY[j].effort);
        }
        for h in 0..2 {
            for s in 0..HAND_JOINTS {
                let v = (self.hand_target[h][s] - self.hand_q[h][s]) / HAND_TAU;
                self.hand_dq[h][s] = v;
                self.hand_q[h][s] += v * dt;
            }
        }
        let cmd = self.velocity_command(now);
        let a = (dt / BASE_LAG).min(1.0);
        for (v, c) in self.base_velocity.iter_mut().zip(cmd) {
            *v += (c - *v) * a;
        }
        let [mut vx, mut vy, w] = self.base_velocity;
        if now < self.shove.1 {
            vx += self.shove.0[0];
            vy += self.shove.0[1];
        }
        let (s, c) = self.base.yaw.sin_cos();
        let next = BasePose {
            x: self.base.x + (c * vx - s * vy) * dt,
            y: self.base.y + (s * vx + c * vy) * dt,
            yaw: self.base.yaw + w * dt,
        };
        // Walking into the wall or the shut door: the body stops in the direction that would take
        // it in and keeps the rest of the step (collide and slide). A walking controller asked
        // for a diagonal step while its torso leans on a wall walks sideways along the wall; the
        // wall stops only the part of the motion into it. Refusing the whole step instead trapped
        // even the scripted expert: under DART perturbation 12 of 34 latched doors ended with the
        // torso against the wall beside the opening, the expert asking for vy ≈ +0.3 m/s towards
        // the opening for 30 s and the robot not moving (2026-12-17).
        //
        // A step is refused when it goes deeper, not merely when it ends inside: asking only
        // whether the pose before was clear let a robot that had turned a corner of its torso
        // into the wall walk on through it and through the latched door (seen in evaluation:
        // "through" with the door never opened, 2026-12-17).
        const EPS: f32 = 1e-6;
        let before = penetration(&self.base);
        if penetration(&next) > before + EPS {
            let (kept, blocked) = self.slide(next, |p| penetration(p) <= before + EPS);
            self.base = kept;
            // The velocity into the obstacle is lost; the velocity along it is kept.
            let [bvx, bvy, _] = self.base_velocity;
            let (wx, wy) = (c * bvx - s * bvy, s * bvx + c * bvy);
            let (wx, wy) = (if blocked[0] { 0.0 } else { wx }, if blocked[1] { 0.0 } else { wy });
            self.base_velocity[0] = c * wx + s * wy;
            self.base_velocity[1] = -s * wx + c * wy;
            return true;
        }
        self.base = next;
        false
    }

    /// The part of a refused step from the current pose to `next` that `allowed` accepts, and
    /// which world axes of its motion were blocked ([x, y]). The obstacles are boxes whose faces lie
    /// along the world axes (the wall's face, normal x; the opening's edges, normal y), so the
    /// part along a face is the step's world-y or world-x part; of those allowed, the one that
    /// moves further is kept, with the turn where the turn is allowed too; failing both, the
    /// turn alone, else nothing.
    fn slide(&self, next: BasePose, allowed: impl Fn(&BasePose) -> bool) -> (BasePose, [bool; 2]) {
        let here = self.base;
        let (dx, dy) = ((next.x - here.x).abs(), (next.y - here.y).abs());
        let along_y = BasePose { x: here.x, ..next };
        let along_x = BasePose { y: here.y, ..next };
        let mut parts = [(along_y, dy, [true, false]), (along_x, dx, [false, true])];
        if dx > dy {
            parts.swap(0, 1);
        }
        for (pose, moved, blocked) in parts {
            if moved <= 0.0 {
                continue;
            }
            if allowed(&pose) {
                return (pose, blocked);
            }
            let straight = BasePose { yaw: here.yaw, ..pose };
            if allowed(&straight) {
                return (straight, blocked);
            }
        }
        let turned = BasePose { yaw: next.yaw, ..here };
        (if allowed(&turned) { turned } else { here }, [true, true])
    }

    /// Adds the torque that contact forces exert about each arm joint (motor torque resisting).
    pub fn add_contact_torques(&mut self, forces: &LinkForces) {
        let arms = self.arm_poses();
        for side in Side::BOTH {
            let i = side.index();
            let a = &arms[i];
            let b = arm_base(side);
            let links: [(Vec3, Vec3, usize); 2] = [
                ((a.elbow + a.wrist) * 0.5, forces.arm[i][0], 4), // forearm: shoulder ×3 + elbow
                (a.fist, forces.arm[i][1], 7),                    // fist: all seven
            ];
            for (p, f, upto) in links {
                if f.length_squared() == 0.0 {
                    continue;
                }
                for (k, (o, axis)) in a.joints.iter().enumerate().take(upto) {
                    let j = b + k;
                    self.tau[j] = (self.tau[j] - axis.dot((p - *o).cross(f))).clamp(-BODY[j].effort, BODY[j].effort);
                }
            }
        }
    }

    /// The `LowState_` the robot publishes (CRC not yet filled), `mode_machine` 5 like a 29-DoF G1.
    pub fn fill_lowstate(&mut self, s: &mut LowState) {
        self.tick = self.tick.wrapping_add(1);
        s.mode_machine = 5;
        s.mode_pr = 0;
        s.tick = self.tick;
        for j in 0..BODY_JOINTS {
            s.motor_state[j] =
                MotorState { q: self.q[j], dq: self.dq[j], tau_est: self.tau[j], mode: 1, ..s.motor_state[j] };
        }
        let half = self.base.yaw * 0.5;
        s.imu_state.quaternion = [half.cos(), 0.0, 0.0, half.sin()];
        s.imu_state.gyroscope = [0.0, 0.0, self.base_velocity[2]];
        s.imu_state.accelerometer = [0.0, 0.0, 9.81];
        s.imu_state.rpy = [0.0, 0.0, self.base.yaw];
    }

    /// The `HandState_` of one hand.
    pub fn hand_state(&self, side: Side) -> HandState {
        let h = side.index();
        HandState {
            motor_state: (0..HAND_JOINTS)
                .map(|s| MotorState {
                    q: self.hand_q[h][s],
                    dq: self.hand_dq[h][s],
                    mode: s as u8 | 0x10,
                    ..MotorState::default()
                })
                .collect(),
            ..HandState::default()
        }
    }
}
