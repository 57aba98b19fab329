//! The G1's joints by name: body slots 0–28 of `motor_cmd` / `motor_state` and the seven slots of
//! each Dex-3 hand, with the URDF limits (`shared/reference/g1-interface.md` §3).
//!
//! Names are the URDF joint names without the `_joint` suffix (`left_shoulder_pitch`,
//! `waist_yaw`); hand joints are `left_hand_thumb_0` … `right_hand_middle_1` in raw slot order
//! 0–6 (the Unitree MuJoCo table's names). These are the names a model's `stageact.state_names`
//! and `stageact.action_names` use, so [`lookup`] is how a policy vector finds its robot slot.

// The limits are the URDF's decimals as published; some happen to be close to fractions of π.
#![allow(clippy::approx_constant)]

/// Number of body joints of a 29-DoF G1 (slots 0–28; 29–34 are unused, 29 carries the arm_sdk weight).
pub const BODY_JOINTS: usize = 29;

/// Motors per Dex-3 hand.
pub const HAND_JOINTS: usize = 7;

/// A body joint: its name and URDF position limits (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointInfo {
    /// URDF name without `_joint`.
    pub name: &'static str,
    /// Lower position limit, rad.
    pub lower: f32,
    /// Upper position limit, rad.
    pub upper: f32,
    /// Rated effort, N·m.
    pub effort: f32,
}

const fn j(name: &'static str, lower: f32, upper: f32, effort: f32) -> JointInfo {
    JointInfo { name, lower, upper, effort }
}

/// The 29 body joints in slot order (reference §3.1, limits from `g1_body29_hand14.urdf`).
pub const BODY: [JointInfo; BODY_JOINTS] = [
    j("left_hip_pitch", -2.5307, 2.8798, 88.0),
    j("left_hip_roll", -0.5236, 2.9671, 139.0),
    j("left_hip_yaw", -2.7576, 2.7576, 88.0),
    j("left_knee", -0.0873, 2.8798, 139.0),
    j("left_ankle_pitch", -0.8727, 0.5236, 50.0),
    j("left_ankle_roll", -0.2618, 0.2618, 50.0),
    j("right_hip_pitch", -2.5307, 2.8798, 88.0),
    j("right_hip_roll", -2.9671, 0.5236, 139.0),
    j("right_hip_yaw", -2.7576, 2.7576, 88.0),
    j("right_knee", -0.0873, 2.8798, 139.0),
    j("right_ankle_pitch", -0.8727, 0.5236, 50.0),
    j("right_ankle_roll", -0.2618, 0.2618, 50.0),
    j("waist_yaw", -2.618, 2.618, 88.0),
    j("waist_roll", -0.52, 0.52, 50.0),
    j("waist_pitch", -0.52, 0.52, 50.0),
    j("left_shoulder_pitch", -3.0892, 2.6704, 25.0),
    j("left_shoulder_roll", -1.5882, 2.2515, 25.0),
    j("left_shoulder_yaw", -2.618, 2.618, 25.0),
    j("left_elbow", -1.0472, 2.0944, 25.0),
    j("left_wrist_roll", -1.9722, 1.9722, 25.0),
    j("left_wrist_pitch", -1.6144, 1.6144, 5.0),
    j("left_wrist_yaw", -1.6144, 1.6144, 5.0),
    j("right_shoulder_pitch", -3.0892, 2.6704, 25.0),
    j("right_shoulder_roll", -2.2515, 1.5882, 25.0),
    j("right_shoulder_yaw", -2.618, 2.618, 25.0),
    j("right_elbow", -1.0472, 2.0944, 25.0),
    j("right_wrist_roll", -1.9722, 1.9722, 25.0),
    j("right_wrist_pitch", -1.6144, 1.6144, 5.0),
    j("right_wrist_yaw", -1.6144, 1.6144, 5.0),
];

/// Slot index of the waist yaw joint (the policy's single waist DoF).
pub const WAIST_YAW: usize = 12;
/// Slot index of the waist roll joint.
pub const WAIST_ROLL: usize = 13;
/// Slot index of the waist pitch joint.
pub const WAIST_PITCH: usize = 14;

/// The body slots the console commands through `rt/arm_sdk`: the whole waist (12–14) and both
/// 7-DoF arms (15–28), as Unitree's arm_sdk examples (`g1_arm7_sdk_dds_example`, the Python arm7
/// example) and xr_teleoperate do. A slot left out of an arm_sdk command at weight 1 is sent with
/// kp = kd = 0: on a 29-DoF unit with an unlocked waist the torso would lose roll/pitch stiffness
/// while balancing. On waist-locked units the extra slots are harmless (the joints do not move).
pub const ARM_SDK_JOINTS: [usize; 17] = [12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28];

/// The slots of [`ARM_SDK_JOINTS`] held stiff at the pose measured on engage whatever the policy
/// asks: waist roll and pitch (the policy's single waist DoF is yaw; Unitree's examples hold
/// these two at their measured or zero pose).
pub const ARM_SDK_HELD: [usize; 2] = [WAIST_ROLL, WAIST_PITCH];

/// Which hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    /// Left hand (`rt/dex3/left/*`).
    Left,
    /// Right hand (`rt/dex3/right/*`).
    Right,
}

impl Side {
    /// Both sides, left first (the order of every per-hand array in this crate).
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    /// `left` or `right`, as in the topic names.
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    /// 0 for left, 1 for right.
    pub fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }
}

/// Dex-3 slot names, raw slot order 0–6 (which physical finger sits in 3–6 is unconfirmed on the
/// hardware; what matters is that recording, training and the bridge all use this order).
pub const HAND_SLOT_NAMES: [&str; HAND_JOINTS] =
    ["thumb_0", "thumb_1", "thumb_2", "index_0", "index_1", "middle_0", "middle_1"];

/// Dex-3 URDF limits per slot, `[lower, upper]` rad, left hand (the right hand mirrors it).
const LEFT_HAND_LIMITS: [[f32; 2]; HAND_JOINTS] = [
    [-1.0472, 1.0472],
    [-0.7243, 1.0472],
    [0.0, 1.7453],
    [-1.5708, 0.0],
    [-1.7453, 0.0],
    [-1.5708, 0.0],
    [-1.7453, 0.0],
];
const RIGHT_HAND_LIMITS: [[f32; 2]; HAND_JOINTS] =
    [[-1.0472, 1.0472], [-1.0472, 0.7243], [-1.7453, 0.0], [0.0, 1.5708], [0.0, 1.7453], [0.0, 1.5708], [0.0, 1.7453]];

/// Position limits `[lower, upper]` of hand slot `slot` (panics if `slot >= 7`).
pub fn hand_limits(side: Side, slot: usize) -> [f32; 2] {
    match side {
        Side::Left => LEFT_HAND_LIMITS[slot],
        Side::Right => RIGHT_HAND_LIMITS[slot],
    }
}

/// Where a named joint lives on the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum JointRef {
    /// Body slot 0–28 of `motor_cmd` / `motor_state`.
    Body(usize),
    /// Dex-3 slot 0–6 of one hand.
    Hand(Side, usize),
}

impl JointRef {
    /// Position limits `[lower, upper]`, rad.
    pub fn limits(self) -> [f32; 2] {
        match self {
            JointRef::Body(i) => [BODY[i].lower, BODY[i].upper],
            JointRef::Hand(side, slot) => hand_limits(side, slot),
        }
    }
}

/// Finds a joint by name (`waist_yaw`, `left_elbow`, `right_hand_index_1`; a trailing `_joint`
/// is accepted). Returns `None` for names that are not G1 joints (e.g. `base_vx`).
pub fn lookup(name: &str) -> Option<JointRef> {
    let name = name.strip_suffix("_joint").unwrap_or(name);
    if let Some(i) = BODY.iter().position(|info| info.name == name) {
        return Some(JointRef::Body(i));
    }
    for side in Side::BOTH {
        let Some(rest) = name.strip_prefix(side.name()).and_then(|r| r.strip_prefix("_hand_")) else { continue };
        if let Some(slot) = HAND_SLOT_NAMES.iter().position(|s| *s == rest) {
            return Some(JointRef::Hand(side, slot));
        }
    }
    None
}

/// The full name of a joint (`left_hand_thumb_0` for a hand slot).
pub fn name(joint: JointRef) -> String {
    match joint {
        JointRef::Body(i) => BODY[i].name.to_owned(),
        JointRef::Hand(side, slot) => format!("{}_hand_{}", side.name(), HAND_SLOT_NAMES[slot]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for i in 0..BODY_JOINTS {
            assert_eq!(lookup(&name(JointRef::Body(i))), Some(JointRef::Body(i)));
        }
        for side in Side::BOTH {
            for slot in 0..HAND_JOINTS {
                let r = JointRef::Hand(side, slot);
                assert_eq!(lookup(&name(r)), Some(r));
            }
        }
        assert_eq!(lookup("waist_yaw_joint"), Some(JointRef::Body(WAIST_YAW)));
        assert_eq!(lookup("left_elbow"), Some(JointRef::Body(18)));
        assert_eq!(lookup("right_hand_index_1"), Some(JointRef::Hand(Side::Right, 4)));
        assert_eq!(lookup("base_vx"), None);
        assert_eq!(lookup("left_hand_pinky_0"), None);
    }

    #[test]
    fn limits_are_ordered_and_hands_mirror() {
        for info in BODY {
            assert!(info.lower < info.upper, "{}", info.name);
        }
        for slot in 0..HAND_JOINTS {
            let [l0, l1] = hand_limits(Side::Left, slot);
            let [r0, r1] = hand_limits(Side::Right, slot);
            assert!(l0 < l1 && r0 < r1);
            if slot > 0 {
                assert_eq!((l0, l1), (-r1, -r0), "slot {slot} mirrors");
            }
        }
    }

    #[test]
    fn arm_sdk_joints_are_waist_and_arms() {
        assert_eq!(ARM_SDK_JOINTS.to_vec(), (WAIST_YAW..29).collect::<Vec<_>>());
        assert_eq!(BODY[WAIST_ROLL].name, "waist_roll");
        assert_eq!(BODY[WAIST_PITCH].name, "waist_pitch");
        assert_eq!(BODY[ARM_SDK_JOINTS[3]].name, "left_shoulder_pitch");
        assert_eq!(BODY[ARM_SDK_JOINTS[16]].name, "right_wrist_yaw");
    }
}
