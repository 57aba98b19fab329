//! Privileged helpers: the stage oracle (what a human supervisor would prompt, from the true
//! state) and the scripted expert that performs S1→S5 with privileged state and labels its own
//! stages — the demonstrations the policy trains on.

use rapier3d::glamx::Vec3;

use super::kinematics::{self, BasePose};
use super::world::DoorState;
use crate::bridge::Command;
use crate::robot::joints::{BODY_JOINTS, Side};
use crate::stage::Stage;

/// Half the camera's horizontal field of view used for "the handle is in view", rad.
pub const VIEW_HALF_FOV: f32 = 0.55;

/// What the helpers can see: the true state.
#[derive(Debug, Clone, Copy)]
pub struct Privileged {
    /// Robot base.
    pub base: BasePose,
    /// Body joints.
    pub q: [f32; BODY_JOINTS],
    /// Door, handle and latch.
    pub door: DoorState,
    /// The handle's lever tip (world).
    pub handle_tip: Vec3,
    /// A push point on the door's robot-side face (world).
    pub push_point: Vec3,
    /// The door's outward normal on the robot side (world).
    pub door_normal: Vec3,
    /// Whether the latch exists in this episode.
    pub latch_enabled: bool,
}

impl Privileged {
    /// Whether the handle is inside the head camera's view.
    pub fn handle_in_view(&self) -> bool {
        let (az, el, d) = kinematics::view_angles(&self.base, &self.q, self.handle_tip);
        az.abs() < VIEW_HALF_FOV && el.abs() < 0.4 && d < 4.0
    }

    /// Left fist distance to the handle tip.
    pub fn fist_to_handle(&self) -> f32 {
        (kinematics::arm_pose(&self.base, &self.q, Side::Left).fist - self.handle_tip).length()
    }
}

/// The stage a human would give now, with hysteresis through `previous`.
pub fn oracle(p: &Privileged, previous: Stage) -> Stage {
    if p.base.x > 0.25 {
        return Stage::S5;
    }
    let open = p.door.door_angle > 0.08 || !p.door.latched || !p.latch_enabled;
    if open && (previous >= Stage::S3 || !p.latch_enabled) {
        // Out of sequence on a latch-free door: search, then push.
        if !p.latch_enabled && previous == Stage::S1 && !p.handle_in_view() && p.door.door_angle < 0.08 {
            return Stage::S1;
        }
        return Stage::S4;
    }
    if previous == Stage::S3 && p.fist_to_handle() < 0.12 {
        return Stage::S3;
    }
    if !p.handle_in_view() && previous <= Stage::S1 {
        return Stage::S1;
    }
    if p.fist_to_handle() < 0.05 {
        return Stage::S3;
    }
    if previous == Stage::S1 && !p.handle_in_view() {
        return Stage::S1;
    }
    Stage::S2
}

/// The scripted expert.
#[derive(Debug, Clone)]
pub struct Expert {
    stage: Stage,
    press_depth: f32,
    settle: f32,
    skip_press: bool,
    /// S4: the right fist has reached the pre-push point in front of the door.
    push_ready: bool,
}

impl Default for Expert {
    fn default() -> Self {
        Expert { stage: Stage::S1, press_depth: 0.0, settle: 0.0, skip_press: false, push_ready: false }
    }
}

fn clamp(v: f32, m: f32) -> f32 {
    v.clamp(-m, m)
}

fn wrap(a: f32) -> f32 {
    (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}

impl Expert {
    /// An expert that goes from S2 straight to S4 without pressing the handle (for tests: on a
    /// latched door it must fail).
    pub fn skipping_the_press() -> Self {
        Expert { skip_press: true, ..Expert::default() }
    }

    /// The stage the expert is in (its own label).
    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// Whether it has finished (S5 and settled).
    pub fn done(&self) -> bool {
        self.stage == Stage::S5 && self.settle > 1.0
    }

    /// The next command, `dt` after the previous one.
    pub fn act(&mut self, p: &Privileged, dt: f32) -> Command {
        let mut q = kinematics::default_pose();
        q[12] = 0.0;
        let mut v = [0.0f32; 3];
        let base = p.base;
        // Where to stand to press the handle with the left fist: shoulder above-behind the tip.
        let stand = Vec3::new(p.handle_tip.x - 0.34, p.handle_tip.y - 0.17, 0.0);
        let to_stand = base.inverse_transform(stand);
        let face_door = clamp(-1.5 * wrap(base.yaw), 0.6);
        match self.stage {
            Stage::S1 => {
                let (az, _, _) = kinematics::view_angles(&base, &p.q, p.handle_tip);
                v[2] = clamp(2.0 * az, 0.6);
                if az.abs() < 0.2 {
                    self.stage = if p.latch_enabled { Stage::S2 } else { Stage::S4 };
                }
            }
            Stage::S2 => {
                v = [clamp(1.2 * to_stand.x, 0.35), clamp(1.2 * to_stand.y, 0.3), face_door];
                let above = p.handle_tip + Vec3::new(-0.02, 0.0, 0.07);
                // (The press-skipping expert keeps its left arm down: lowering it from above the
                // lever later would sweep the lever down and press it after all.)
                if to_stand.truncate().length() < 0.4 && !self.skip_press {
                    kinematics::reach(&base, &mut q, Side::Left, above, 40);
                }
                let fist = kinematics::arm_pose(&base, &q, Side::Left).fist;
                let arm_ready = self.skip_press || (fist - above).length() < 0.03;
                if to_stand.truncate().length() < 0.04 && arm_ready && wrap(base.yaw).abs() < 0.05 {
                    self.stage = if self.skip_press { Stage::S4 } else { Stage::S3 };
                    self.press_depth = 0.07;
                }
            }
            Stage::S3 => {
                v = [clamp(1.2 * to_stand.x, 0.1), clamp(1.2 * to_stand.y, 0.1), face_door];
                self.press_depth = (self.press_depth - 0.08 * dt).max(-0.06);
                let target = p.handle_tip + Vec3::new(-0.02, 0.0, self.press_depth.max(-0.06));
                kinematics::reach(&base, &mut q, Side::Left, target, 40);
                if !p.door.latched && p.door.handle_angle > 0.0 {
                    self.stage = Stage::S4;
                    self.settle = 0.0;
                }
            }
            Stage::S4 => {
                self.settle += dt;
                // Keep the handle down until the door has left the frame.
                if p.latch_enabled && !self.skip_press && p.door.door_angle < 0.15 {
                    let target = p.handle_tip + Vec3::new(-0.02, 0.0, -0.06);
                    kinematics::reach(&base, &mut q, Side::Left, target, 40);
                }
                // Bring the right fist up in front of the door first, then push: rising straight to
                // the push point would catch the lever from below.
                let pre_push = p.push_point + p.door_normal * 0.12;
                let push = if self.push_ready { p.push_point + p.door_normal * -0.06 } else { pre_push };
                kinematics::reach(&base, &mut q, Side::Right, push, 40);
                let fist = kinematics::arm_pose(&base, &p.q, Side::Right).fist;
                self.push_ready |= (fist - pre_push).length() < 0.04;
                let walk = if p.door.door_angle > 0.12 { 0.3 } else { 0.05 };
                v = [walk, clamp(-base.y, 0.3), face_door];
                if base.x > 0.5 {
                    self.stage = Stage::S5;
                    self.settle = 0.0;
                }
            }
            Stage::S5 => {
                self.settle += dt;
            }
        }
        Command { body_q: q, hand_q: [[0.0; 7]; 2], velocity: v }
    }
}
