//! The command a control tick gives the robot: body joint targets, Dex-3 hand targets and a base
//! velocity. The console's safety filter bounds it, its G1 bridge streams it as `rt/arm_sdk`
//! `LowCmd_`, `HandCmd_` and a LocoClient `SetVelocity`, and the simulator takes it directly in
//! lockstep — one type both sides use, so neither depends on the other.

use crate::joints::{BODY_JOINTS, HAND_JOINTS};

/// What the control loop wants the robot to do now (after the safety filter). Arm and hand targets
/// are held and streamed at the bridge's own rates until the next command; the velocity is sent
/// once, as one `SetVelocity` whose `duration` lets the robot stop by itself if commands stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Position targets for body slots 0–28, rad; the bridge sends only the slots of its arm
    /// joint set (`ArmConfig::joints` in the server).
    pub body_q: [f32; BODY_JOINTS],
    /// Dex-3 position targets per hand, rad.
    pub hand_q: [[f32; HAND_JOINTS]; 2],
    /// Base velocity `[vx m/s, vy m/s, yaw rate rad/s]` (+x forward, +y left, +yaw counter-clockwise).
    pub velocity: [f32; 3],
}

impl Default for Command {
    fn default() -> Self {
        Command { body_q: [0.0; BODY_JOINTS], hand_q: [[0.0; HAND_JOINTS]; 2], velocity: [0.0; 3] }
    }
}
