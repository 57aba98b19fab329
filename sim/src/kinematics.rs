//! The simulated G1's upper-body geometry: forward kinematics of the waist and the two 7-DoF
//! arms, the head camera pose, and a small damped-least-squares IK the scripted expert uses to
//! put a fist where it wants it.
//!
//! Frames: world and base are z-up; the base frame has x forward, y left, origin on the floor
//! under the pelvis. Link lengths are G1-like (shoulders 0.15 m off the centre line at 1.05 m,
//! upper arm 0.20 m, forearm 0.18 m, fist centre 0.07 m past the wrist), not the exact URDF.
//! Joint conventions, zero = arms hanging straight down: shoulder pitch about y (negative lifts
//! the arm forward), shoulder roll about x (positive tilts the arm to +y: lifts the left arm sideways,
//! brings the right one inward, as the G1's mirrored limits imply), shoulder yaw about the upper arm, elbow about y (positive bends the forearm forward and
//! up), wrist roll / pitch / yaw. Slots are the G1's (waist yaw 12, left arm 15–21, right 22–28).

use rapier3d::glamx::{Quat, Vec3};

use stageact_robot::joints::{BODY, BODY_JOINTS, Side, WAIST_YAW};

/// Height of the waist-yaw joint above the floor.
pub const WAIST_HEIGHT: f32 = 0.78;
/// Shoulder joint position in the (waist-rotated) torso frame, left side; y is mirrored.
pub const SHOULDER: Vec3 = Vec3::new(0.0, 0.15, 1.05);
/// Shoulder → elbow.
pub const UPPER_ARM: f32 = 0.20;
/// Elbow → wrist.
pub const FOREARM: f32 = 0.18;
/// Wrist → fist centre.
pub const HAND: f32 = 0.07;
/// Fist collision radius.
pub const FIST_RADIUS: f32 = 0.045;
/// Head camera position in the torso frame.
pub const HEAD_CAMERA: Vec3 = Vec3::new(0.08, 0.0, 1.28);
/// Head camera downward tilt, rad (the G1's head RealSense looks slightly down).
pub const HEAD_PITCH: f32 = 0.30;

/// First arm slot of a side (15 left, 22 right).
pub fn arm_base(side: Side) -> usize {
    match side {
        Side::Left => 15,
        Side::Right => 22,
    }
}

/// A planar base pose: x, y (m) and yaw (rad) in the world.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct BasePose {
    /// m.
    pub x: f32,
    /// m.
    pub y: f32,
    /// rad, counter-clockwise.
    pub yaw: f32,
}

impl BasePose {
    /// Base → world.
    pub fn transform(&self, p: Vec3) -> Vec3 {
        Quat::from_rotation_z(self.yaw) * p + Vec3::new(self.x, self.y, 0.0)
    }

    /// World → base.
    pub fn inverse_transform(&self, p: Vec3) -> Vec3 {
        Quat::from_rotation_z(-self.yaw) * (p - Vec3::new(self.x, self.y, 0.0))
    }
}

/// Every point of one arm in world coordinates, and the joint frames for torque estimates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmPose {
    /// Shoulder joint centre.
    pub shoulder: Vec3,
    /// Elbow.
    pub elbow: Vec3,
    /// Wrist.
    pub wrist: Vec3,
    /// Fist centre.
    pub fist: Vec3,
    /// Forearm orientation (elbow frame) in the world.
    pub forearm_rot: Quat,
    /// Upper-arm orientation in the world.
    pub upper_rot: Quat,
    /// Each of the 7 joints: (position, world axis).
    pub joints: [(Vec3, Vec3); 7],
}

/// Forward kinematics of one arm for the body joint vector `q` (slot order).
pub fn arm_pose(base: &BasePose, q: &[f32; BODY_JOINTS], side: Side) -> ArmPose {
    let s = if side == Side::Left { 1.0 } else { -1.0 };
    let b = arm_base(side);
    let torso = Quat::from_rotation_z(base.yaw + q[WAIST_YAW]);
    let origin = Vec3::new(base.x, base.y, 0.0);
    let shoulder = origin + torso * Vec3::new(SHOULDER.x, s * SHOULDER.y, SHOULDER.z);
    // Shoulder pitch (y), roll (x, mirrored), yaw (z along the hanging arm).
    let r_pitch = torso * Quat::from_rotation_y(q[b]);
    let r_roll = r_pitch * Quat::from_rotation_x(q[b + 1]);
    let r_yaw = r_roll * Quat::from_rotation_z(s * q[b + 2]);
    let elbow = shoulder + r_yaw * Vec3::new(0.0, 0.0, -UPPER_ARM);
    let r_elbow = r_yaw * Quat::from_rotation_y(-q[b + 3]);
    let r_wroll = r_elbow * Quat::from_rotation_z(s * q[b + 4]);
    let wrist = elbow + r_elbow * Vec3::new(0.0, 0.0, -FOREARM);
    let r_wpitch = r_wroll * Quat::from_rotation_y(-q[b + 5]);
    let r_wyaw = r_wpitch * Quat::from_rotation_x(s * q[b + 6]);
    let fist = wrist + r_wyaw * Vec3::new(0.0, 0.0, -HAND);
    let joints = [
        (shoulder, torso * Vec3::Y),
        (shoulder, r_pitch * Vec3::X),
        (shoulder, r_roll * Vec3::Z * s),
        (elbow, r_yaw * -Vec3::Y),
        (elbow, r_elbow * Vec3::Z * s),
        (wrist, r_wroll * -Vec3::Y),
        (wrist, r_wpitch * Vec3::X * s),
    ];
    ArmPose { shoulder, elbow, wrist, fist, forearm_rot: r_elbow, upper_rot: r_yaw, joints }
}

/// The head camera's world position and orientation (looking along its local +x, z up).
pub fn head_camera(base: &BasePose, q: &[f32; BODY_JOINTS]) -> (Vec3, Quat) {
    let yaw = Quat::from_rotation_z(base.yaw + q[WAIST_YAW]);
    let pos = Vec3::new(base.x, base.y, 0.0) + yaw * HEAD_CAMERA;
    (pos, yaw * Quat::from_rotation_y(HEAD_PITCH))
}

/// Azimuth and elevation (rad) of a world point seen from the head camera, and its distance.
pub fn view_angles(base: &BasePose, q: &[f32; BODY_JOINTS], p: Vec3) -> (f32, f32, f32) {
    let (pos, rot) = head_camera(base, q);
    let v = rot.inverse() * (p - pos);
    (v.y.atan2(v.x), v.z.atan2(v.x.hypot(v.y)), v.length())
}

/// Moves the shoulder pitch/roll/yaw and elbow of one arm so the fist approaches `target`
/// (world), keeping the wrist joints; `iters` damped least-squares steps with a numerical
/// Jacobian, results clamped to the joint limits. Returns the remaining distance.
pub fn reach(base: &BasePose, q: &mut [f32; BODY_JOINTS], side: Side, target: Vec3, iters: usize) -> f32 {
    let b = arm_base(side);
    // An out-of-reach target is pulled in to the reachable ball around the shoulder: chasing it
    // as it is drives the solution from joint limit to joint limit as the target moves a little,
    // where the arm should stretch towards it steadily.
    let shoulder = arm_pose(base, q, side).shoulder;
    let reach_max = 0.95 * (UPPER_ARM + FOREARM + HAND);
    let to = target - shoulder;
    let target = if to.length() > reach_max { shoulder + to * (reach_max / to.length()) } else { target };
    let eps = 1e-3;
    let lambda = 0.05f32;
    for _ in 0..iters {
        let fist = arm_pose(base, q, side).fist;
        let err = target - fist;
        if err.length() < 1e-3 {
            break;
        }
        // J: 3x4, columns d fist / d q_j.
        let mut jac = [Vec3::ZERO; 4];
        for (k, col) in jac.iter_mut().enumerate() {
            let mut qp = *q;
            qp[b + k] += eps;
            *col = (arm_pose(base, &qp, side).fist - fist) / eps;
        }
        // dq = J^T (J J^T + λ² I)^-1 err
        let mut jjt = [[0.0f32; 3]; 3];
        for col in &jac {
            let c = col.to_array();
            for r in 0..3 {
                for s in 0..3 {
                    jjt[r][s] += c[r] * c[s];
                }
            }
        }
        for (r, row) in jjt.iter_mut().enumerate() {
            row[r] += lambda * lambda;
        }
        let m = rapier3d::glamx::Mat3::from_cols_array_2d(&jjt).transpose();
        let y = m.inverse() * err;
        for (k, col) in jac.iter().enumerate() {
            let j = b + k;
            q[j] = (q[j] + col.dot(y)).clamp(BODY[j].lower, BODY[j].upper);
        }
    }
    (target - arm_pose(base, q, side).fist).length()
}

/// The pose Unitree's controller holds the arms in when the arm_sdk weight is 0 (and the
/// simulator's reset pose): arms down, elbows slightly bent.
pub fn default_pose() -> [f32; BODY_JOINTS] {
    let mut q = [0.0; BODY_JOINTS];
    for side in Side::BOTH {
        q[arm_base(side) + 3] = 0.3;
    }
    q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hanging_arms_and_mirroring() {
        let base = BasePose::default();
        let q = [0.0; BODY_JOINTS];
        let l = arm_pose(&base, &q, Side::Left);
        let r = arm_pose(&base, &q, Side::Right);
        assert!((l.fist - Vec3::new(0.0, 0.15, 1.05 - 0.45)).length() < 1e-5, "{:?}", l.fist);
        assert!((r.fist.y + l.fist.y).abs() < 1e-6 && (r.fist.z - l.fist.z).abs() < 1e-6);
        // Negative shoulder pitch lifts the arm forward; positive elbow bends it forward.
        let mut q2 = q;
        q2[15] = -std::f32::consts::FRAC_PI_2;
        assert!(arm_pose(&base, &q2, Side::Left).fist.x > 0.4);
        let mut q3 = q;
        q3[18] = std::f32::consts::FRAC_PI_2;
        let p = arm_pose(&base, &q3, Side::Left);
        assert!(p.fist.x > 0.2 && (p.fist.z - p.elbow.z).abs() < 1e-4);
        // Positive roll lifts the left arm sideways (+y) and the right arm to -y.
        let mut q4 = q;
        q4[16] = 1.0;
        q4[23] = -1.0;
        assert!(arm_pose(&base, &q4, Side::Left).fist.y > 0.4);
        assert!(arm_pose(&base, &q4, Side::Right).fist.y < -0.4);
    }

    #[test]
    fn base_and_waist_move_everything() {
        let base = BasePose { x: 1.0, y: 2.0, yaw: std::f32::consts::FRAC_PI_2 };
        let q = [0.0; BODY_JOINTS];
        let l = arm_pose(&base, &q, Side::Left);
        assert!((l.shoulder - Vec3::new(1.0 - 0.15, 2.0, 1.05)).length() < 1e-5, "{:?}", l.shoulder);
        let p = base.transform(Vec3::new(0.3, 0.1, 0.5));
        assert!((base.inverse_transform(p) - Vec3::new(0.3, 0.1, 0.5)).length() < 1e-5);
        let (az, el, _) = view_angles(&BasePose::default(), &q, Vec3::new(0.08 + 2.0, 0.0, 1.28 - 2.0 * 0.3f32.tan()));
        assert!(az.abs() < 1e-5 && el.abs() < 1e-3, "{az} {el}");
        let (az, _, _) = view_angles(&BasePose::default(), &q, Vec3::new(1.0, 1.0, 1.0));
        assert!(az > 0.7, "a point to the left has positive azimuth");
    }

    #[test]
    fn reach_converges_inside_the_workspace() {
        let base = BasePose::default();
        let mut q = default_pose();
        let target = Vec3::new(0.35, 0.1, 1.0);
        let d = reach(&base, &mut q, Side::Left, target, 60);
        assert!(d < 0.01, "left fist {d} m from the target");
        let mut q = default_pose();
        let d = reach(&base, &mut q, Side::Right, Vec3::new(0.4, -0.2, 1.1), 60);
        assert!(d < 0.01, "right fist {d} m from the target");
        assert!(q.iter().zip(BODY).all(|(v, j)| *v >= j.lower && *v <= j.upper));
    }
}
