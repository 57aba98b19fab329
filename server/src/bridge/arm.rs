//! The command streams that hold the arms and hands between policy ticks, as Unitree's own
//! teleoperation code does: `rt/arm_sdk` at 250 Hz and `rt/dex3/*/cmd` at 100 Hz while the policy
//! runs at 30 Hz (`shared/reference/g1-interface.md` §1.2, §3.3, "Design implications" 1–2).
//!
//! [`ArmStreamer`] is pure state (no I/O, no clock): each [`step`](ArmStreamer::step) moves the
//! commanded position toward the target by at most `max_velocity × dt` per joint, ramps the weight
//! in `motor_cmd[29].q` (0 → 1 on engage, 1 → 0 on release; never stepped) and encodes the
//! `LowCmd_` with its CRC into a buffer it keeps. [`HandStreamer`] does the same for the Dex-3
//! (mode = slot | 0x10, no weight).

use std::time::Duration;

use serde::Serialize;

use crate::robot::joints::{ARM_SDK_HELD, ARM_SDK_JOINTS, BODY, BODY_JOINTS, HAND_JOINTS};
use crate::robot::{ARM_SDK_WEIGHT_SLOT, HandCmd, LOW_CMD_SIZE, LowCmd, Message, MotorCmd};

/// Weights this close to 0 or 1 are sent as exactly 0 or 1.
const WEIGHT_SNAP: f32 = 1e-4;

/// Samples of weight 0 sent at the end of a release (the first included) before the stream
/// stops: the publishers drop rather than queue under congestion, and the robot must not be left
/// at the weight of the last sample that got through.
pub const RELEASE_TAIL: u32 = 5;

/// Settings of the `rt/arm_sdk` stream.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmConfig {
    /// Publish rate, Hz (Unitree's teleop: 250).
    pub rate_hz: f64,
    /// Body slots commanded (default the waist and both arms, [`ARM_SDK_JOINTS`]); every one is
    /// sent with its stiffness, never with zero gains.
    pub joints: Vec<usize>,
    /// Slots of `joints` held at the pose measured on engage, whatever the target says (default
    /// waist roll and pitch, [`ARM_SDK_HELD`]).
    pub held: Vec<usize>,
    /// Per-joint velocity limit of the commanded position, rad/s. Targets further away are
    /// approached at this speed, so a jump in the target never reaches the motors as a jump.
    pub max_velocity: f32,
    /// Weight ramp 0 → 1 when engaging.
    pub ramp_up: Duration,
    /// Weight ramp 1 → 0 when releasing (Unitree's teleop: about 2 s).
    pub ramp_down: Duration,
    /// Stiffness per body slot (N·m/rad).
    pub kp: [f32; BODY_JOINTS],
    /// Damping per body slot (N·m·s/rad).
    pub kd: [f32; BODY_JOINTS],
    /// Gravity feed-forward: each commanded joint's `tau` holds the commanded pose against
    /// gravity (None: `tau` 0, as before it was measured on hardware).
    pub gravity: Option<std::sync::Arc<super::gravity::GravityModel>>,
    /// How much of the model's torque is sent (0–1.5; 1 = all of it).
    pub gravity_scale: f32,
}

impl Default for ArmConfig {
    /// Gains from Unitree's xr_teleoperate G1_29 arm controller (kp 80 / kd 3, wrists 40 / 1.5)
    /// and, for the three waist joints, the SDK's arm_sdk example (60 / 1.5).
    fn default() -> Self {
        let mut kp = [0.0; BODY_JOINTS];
        let mut kd = [0.0; BODY_JOINTS];
        for (i, info) in BODY.iter().enumerate() {
            let (p, d) = if info.name.starts_with("waist") {
                (60.0, 1.5)
            } else if info.name.contains("wrist") {
                (40.0, 1.5)
            } else {
                (80.0, 3.0)
            };
            kp[i] = p;
            kd[i] = d;
        }
        ArmConfig {
            rate_hz: 250.0,
            joints: ARM_SDK_JOINTS.to_vec(),
            held: ARM_SDK_HELD.to_vec(),
            max_velocity: 4.0,
            ramp_up: Duration::from_millis(1000),
            ramp_down: Duration::from_millis(2000),
            kp,
            kd,
            gravity: None,
            gravity_scale: 1.0,
        }
    }
}

/// The checks both command streams share: a usable rate and a positive velocity limit.
fn check_stream(name: &str, rate_hz: f64, max_velocity: f32) -> Result<(), String> {
    if !(rate_hz.is_finite() && (1.0..=1000.0).contains(&rate_hz)) {
        return Err(format!("{name} rate_hz: expected 1–1000 Hz, found {rate_hz}"));
    }
    if !(max_velocity.is_finite() && max_velocity > 0.0) {
        return Err(format!("{name} max_velocity: expected > 0 rad/s, found {max_velocity}"));
    }
    Ok(())
}

impl ArmConfig {
    /// Refuses settings that cannot work, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        check_stream("arm", self.rate_hz, self.max_velocity)?;
        if let Some(&bad) = self.joints.iter().find(|&&j| j >= BODY_JOINTS) {
            return Err(format!("arm joints: slot {bad} is not a body joint (expected 0–28)"));
        }
        if let Some(&bad) = self.held.iter().find(|j| !self.joints.contains(j)) {
            return Err(format!("arm held: slot {bad} is not among the commanded joints {:?}", self.joints));
        }
        // A slot in an arm_sdk command at weight > 0 with zero gains goes limp on the robot.
        if let Some(&bad) = self.joints.iter().find(|&&j| !(self.kp[j] > 0.0 && self.kd[j] > 0.0)) {
            return Err(format!(
                "arm gains of slot {bad} (`{}`): expected kp > 0 and kd > 0, found kp {} kd {}",
                BODY[bad].name, self.kp[bad], self.kd[bad]
            ));
        }
        if !(self.gravity_scale.is_finite() && (0.0..=1.5).contains(&self.gravity_scale)) {
            return Err(format!("arm gravity_scale: expected 0–1.5, found {}", self.gravity_scale));
        }
        if self.ramp_up.is_zero() || self.ramp_down.is_zero() {
            return Err("arm ramp_up / ramp_down: the weight must ramp, expected a duration > 0".into());
        }
        Ok(())
    }

    /// One publish period.
    pub fn period(&self) -> Duration {
        Duration::from_nanos((1e9 / self.rate_hz) as u64)
    }
}

/// Where the `rt/arm_sdk` stream stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ArmPhase {
    /// Not publishing: Unitree's controller owns the arms.
    #[default]
    Released,
    /// Publishing, weight ramping up.
    Engaging,
    /// Publishing at weight 1.
    Engaged,
    /// Publishing, weight ramping down; then [`Released`](Self::Released).
    Releasing,
}

/// The `rt/arm_sdk` stream's state.
#[derive(Debug)]
pub struct ArmStreamer {
    cfg: ArmConfig,
    phase: ArmPhase,
    weight: f32,
    current: [f32; BODY_JOINTS],
    target: [f32; BODY_JOINTS],
    cmd: LowCmd,
    buf: Vec<u8>,
    /// Weight-0 samples sent in this release so far.
    zeros_sent: u32,
    /// The pelvis's orientation (the IMU's quaternion, w x y z), for the gravity feed-forward.
    orientation: [f32; 4],
}

impl ArmStreamer {
    /// A released stream.
    pub fn new(cfg: ArmConfig) -> Self {
        let mut cmd = LowCmd::default();
        for &j in &cfg.joints {
            cmd.motor_cmd[j] = MotorCmd { mode: 1, kp: cfg.kp[j], kd: cfg.kd[j], ..MotorCmd::default() };
        }
        ArmStreamer {
            cfg,
            phase: ArmPhase::Released,
            weight: 0.0,
            current: [0.0; BODY_JOINTS],
            target: [0.0; BODY_JOINTS],
            cmd,
            buf: Vec::with_capacity(LOW_CMD_SIZE),
            zeros_sent: 0,
            orientation: [1.0, 0.0, 0.0, 0.0],
        }
    }

    /// The pelvis's latest orientation (the IMU's quaternion, w x y z): which way gravity pulls
    /// for the feed-forward.
    pub fn set_orientation(&mut self, q: [f32; 4]) {
        self.orientation = q;
    }

    /// The settings.
    pub fn config(&self) -> &ArmConfig {
        &self.cfg
    }

    /// Phase now.
    pub fn phase(&self) -> ArmPhase {
        self.phase
    }

    /// Weight now.
    pub fn weight(&self) -> f32 {
        self.weight
    }

    /// The position last commanded for each body slot.
    pub fn current(&self) -> &[f32; BODY_JOINTS] {
        &self.current
    }

    /// Starts (or resumes) streaming. From released, the commanded pose starts at `measured` so
    /// nothing moves when the weight comes up; while already publishing, the commanded pose is
    /// kept and the weight ramps up from where it is.
    pub fn engage(&mut self, measured: &[f32; BODY_JOINTS]) {
        // A release that has reached weight 0 gave the arms to Unitree's controller: they are at
        // `measured` now, not at the pose last commanded.
        let let_go = self.phase == ArmPhase::Releasing && self.weight <= 0.0;
        if self.phase == ArmPhase::Released || let_go {
            self.current = *measured;
            self.weight = 0.0;
        }
        self.target = self.current;
        self.phase = if self.weight >= 1.0 { ArmPhase::Engaged } else { ArmPhase::Engaging };
    }

    /// Starts the ramp down (no-op when released).
    pub fn release(&mut self) {
        if self.phase != ArmPhase::Released {
            self.phase = ArmPhase::Releasing;
            self.zeros_sent = 0;
        }
    }

    /// Weight 0 at once, then the release's tail of zero-weight samples: for a simulator episode
    /// reset only, where the robot is put back at its start and the arms must not be pulled to
    /// the pose the last run left them in. On a real robot this would drop the arms; use
    /// [`Self::release`].
    pub fn release_now(&mut self) {
        self.release();
        if self.phase == ArmPhase::Releasing {
            self.weight = 0.0;
        }
    }

    /// New targets for the commanded slots but the held ones (non-finite values keep the previous
    /// target; returns how many were refused).
    pub fn set_target(&mut self, q: &[f32; BODY_JOINTS]) -> usize {
        let mut refused = 0;
        for &j in &self.cfg.joints {
            if self.cfg.held.contains(&j) {
                continue;
            }
            if q[j].is_finite() {
                self.target[j] = q[j].clamp(BODY[j].lower, BODY[j].upper);
            } else {
                refused += 1;
            }
        }
        refused
    }

    /// Advances by `dt` and encodes the next `LowCmd_` (with CRC), or `None` when released.
    pub fn step(&mut self, dt: Duration, mode_machine: u8, mode_pr: u8) -> Option<&[u8]> {
        let dt_s = dt.as_secs_f32();
        match self.phase {
            ArmPhase::Released => return None,
            ArmPhase::Engaging => {
                self.weight += dt_s / self.cfg.ramp_up.as_secs_f32();
                // Snap the last step (f32 sums of the increment land a hair off 1).
                if self.weight >= 1.0 - WEIGHT_SNAP {
                    self.weight = 1.0;
                    self.phase = ArmPhase::Engaged;
                }
            }
            ArmPhase::Engaged => {}
            ArmPhase::Releasing => {
                self.weight -= dt_s / self.cfg.ramp_down.as_secs_f32();
                if self.weight <= WEIGHT_SNAP {
                    self.weight = 0.0;
                }
            }
        }
        let max_step = self.cfg.max_velocity * dt_s;
        for &j in &self.cfg.joints {
            let delta = (self.target[j] - self.current[j]).clamp(-max_step, max_step);
            self.current[j] += delta;
            self.cmd.motor_cmd[j].q = self.current[j];
        }
        if let Some(g) = &self.cfg.gravity {
            // At the commanded pose, as Unitree's deployment does; at most half a joint's rated
            // effort, so a wrong model cannot saturate a motor.
            let tau = g.holding_torques(&self.current, &super::gravity::quaternion(self.orientation));
            for &j in &self.cfg.joints {
                let limit = 0.5 * BODY[j].effort;
                let t = tau[j] * self.cfg.gravity_scale;
                self.cmd.motor_cmd[j].tau = if t.is_finite() { t.clamp(-limit, limit) } else { 0.0 };
            }
        }
        self.cmd.mode_machine = mode_machine;
        self.cmd.mode_pr = mode_pr;
        self.cmd.motor_cmd[ARM_SDK_WEIGHT_SLOT].q = self.weight;
        self.buf.clear();
        self.cmd.encode_with_crc(&mut self.buf);
        // The last samples of a release carry weight 0 (RELEASE_TAIL of them); then the stream
        // stops.
        if self.phase == ArmPhase::Releasing && self.weight <= 0.0 {
            self.zeros_sent += 1;
            if self.zeros_sent >= RELEASE_TAIL {
                self.phase = ArmPhase::Released;
            }
        }
        Some(&self.buf)
    }
}

/// Settings of the Dex-3 command streams.
#[derive(Debug, Clone, PartialEq)]
pub struct HandConfig {
    /// Publish rate, Hz (Unitree's teleop: 100).
    pub rate_hz: f64,
    /// Stiffness (xr/il use 1.5).
    pub kp: f32,
    /// Damping (xr/il use 0.2).
    pub kd: f32,
    /// Velocity limit of the commanded position, rad/s.
    pub max_velocity: f32,
}

impl Default for HandConfig {
    fn default() -> Self {
        HandConfig { rate_hz: 100.0, kp: 1.5, kd: 0.2, max_velocity: 6.0 }
    }
}

impl HandConfig {
    /// Refuses settings that cannot work, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        check_stream("hand", self.rate_hz, self.max_velocity)
    }

    /// One publish period.
    pub fn period(&self) -> Duration {
        Duration::from_nanos((1e9 / self.rate_hz) as u64)
    }
}

/// One Dex-3 hand's command stream.
#[derive(Debug)]
pub struct HandStreamer {
    cfg: HandConfig,
    limits: [[f32; 2]; HAND_JOINTS],
    active: bool,
    current: [f32; HAND_JOINTS],
    target: [f32; HAND_JOINTS],
    cmd: HandCmd,
    buf: Vec<u8>,
}

impl HandStreamer {
    /// An inactive stream for the hand with these per-slot limits.
    pub fn new(cfg: HandConfig, limits: [[f32; 2]; HAND_JOINTS]) -> Self {
        let motor_cmd = (0..HAND_JOINTS)
            .map(|slot| MotorCmd { mode: slot as u8 | 0x10, kp: cfg.kp, kd: cfg.kd, ..MotorCmd::default() })
            .collect();
        HandStreamer {
            cfg,
            limits,
            active: false,
            current: [0.0; HAND_JOINTS],
            target: [0.0; HAND_JOINTS],
            cmd: HandCmd { motor_cmd, reserve: [0; 4] },
            buf: Vec::with_capacity(256),
        }
    }

    /// Whether it publishes.
    pub fn active(&self) -> bool {
        self.active
    }

    /// Starts publishing, holding `measured` (kept if already active).
    pub fn engage(&mut self, measured: &[f32; HAND_JOINTS]) {
        if !self.active {
            self.current = *measured;
            self.active = true;
        }
        self.target = self.current;
    }

    /// Stops publishing.
    pub fn release(&mut self) {
        self.active = false;
    }

    /// New targets (non-finite values keep the previous target; returns how many were refused).
    pub fn set_target(&mut self, q: &[f32; HAND_JOINTS]) -> usize {
        let mut refused = 0;
        for (slot, &v) in q.iter().enumerate() {
            if v.is_finite() {
                self.target[slot] = v.clamp(self.limits[slot][0], self.limits[slot][1]);
            } else {
                refused += 1;
            }
        }
        refused
    }

    /// Advances by `dt` and encodes the next `HandCmd_`, or `None` when inactive.
    pub fn step(&mut self, dt: Duration) -> Option<&[u8]> {
        if !self.active {
            return None;
        }
        let max_step = self.cfg.max_velocity * dt.as_secs_f32();
        for (slot, m) in self.cmd.motor_cmd.iter_mut().enumerate() {
            self.current[slot] += (self.target[slot] - self.current[slot]).clamp(-max_step, max_step);
            m.q = self.current[slot];
        }
        self.buf.clear();
        self.cmd.encode(&mut self.buf);
        Some(&self.buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: Duration = Duration::from_millis(4);

    fn decode(b: &[u8]) -> LowCmd {
        LowCmd::decode_checked(b).expect("valid LowCmd_ with CRC")
    }

    /// With a gravity model, every commanded joint's `tau` is the model's holding torque at the
    /// commanded pose (scaled, at most half the rated effort); without one it is 0.
    /// A simulator episode reset while the arms are engaged: the weight is 0 from the next sample,
    /// the stream stops after its tail, and the next engage starts from the new measured pose at
    /// weight 0 (the old commanded pose is gone). The ordinary release still ramps.
    #[test]
    fn release_now_drops_the_weight_and_the_next_engage_starts_from_the_measured_pose() {
        let (old, new) = ([0.5; BODY_JOINTS], [0.0; BODY_JOINTS]);
        let weight = |b: &[u8]| decode(b).motor_cmd[ARM_SDK_WEIGHT_SLOT].q;
        let mut s = ArmStreamer::new(ArmConfig::default());
        s.engage(&old);
        while s.phase() != ArmPhase::Engaged {
            s.step(DT, 5, 0);
        }
        let mut ramp = ArmStreamer::new(ArmConfig::default());
        ramp.engage(&old);
        while ramp.phase() != ArmPhase::Engaged {
            ramp.step(DT, 5, 0);
        }
        ramp.release();
        assert!(weight(ramp.step(DT, 5, 0).unwrap()) > 0.5, "release ramps down");
        s.release_now();
        for _ in 0..RELEASE_TAIL {
            assert_eq!(weight(s.step(DT, 5, 0).expect("the tail is sent")), 0.0);
        }
        assert!(s.step(DT, 5, 0).is_none(), "then the stream stops");
        s.engage(&new);
        let first = decode(s.step(DT, 5, 0).unwrap());
        assert!(first.motor_cmd[ARM_SDK_WEIGHT_SLOT].q < 0.1, "the weight ramps up again from 0");
        let j = s.config().joints[0];
        assert_eq!(first.motor_cmd[j].q, new[j], "from the new measured pose, not the old command");
        // Engaging again while the tail is still going out also starts from the measured pose.
        let mut t = ArmStreamer::new(ArmConfig::default());
        t.engage(&old);
        while t.phase() != ArmPhase::Engaged {
            t.step(DT, 5, 0);
        }
        t.release_now();
        t.step(DT, 5, 0);
        t.engage(&new);
        assert_eq!(decode(t.step(DT, 5, 0).unwrap()).motor_cmd[j].q, new[j]);
    }

    #[test]
    fn the_gravity_feed_forward_goes_out_as_tau() {
        let model = super::super::gravity::GravityModel::from_urdf(super::super::gravity::TEST_ARM_URDF).unwrap();
        let elbow = BODY.iter().position(|b| b.name == "left_elbow").unwrap();
        let shoulder = BODY.iter().position(|b| b.name == "left_shoulder_pitch").unwrap();
        let cfg = ArmConfig { gravity: Some(std::sync::Arc::new(model)), gravity_scale: 0.5, ..ArmConfig::default() };
        let mut s = ArmStreamer::new(cfg);
        s.engage(&[0.0; BODY_JOINTS]);
        let bytes = s.step(Duration::from_millis(4), 5, 0).unwrap().to_vec();
        let cmd = LowCmd::decode_checked(&bytes).unwrap();
        assert!((cmd.motor_cmd[elbow].tau - 0.5 * -1.962).abs() < 1e-4, "{}", cmd.motor_cmd[elbow].tau);
        // The shoulder's −13.7 N·m × 0.5 is within half its rated effort (25 N·m × 0.5).
        assert!((cmd.motor_cmd[shoulder].tau - 0.5 * -13.734).abs() < 1e-3, "{}", cmd.motor_cmd[shoulder].tau);
        let mut plain = ArmStreamer::new(ArmConfig::default());
        plain.engage(&[0.0; BODY_JOINTS]);
        let cmd = LowCmd::decode_checked(plain.step(Duration::from_millis(4), 5, 0).unwrap()).unwrap();
        assert!(cmd.motor_cmd.iter().all(|m| m.tau == 0.0), "no feed-forward without a model");
        assert!(
            ArmConfig { gravity_scale: 2.0, ..ArmConfig::default() }.validate().unwrap_err().contains("gravity_scale")
        );
    }

    #[test]
    fn weight_ramps_up_and_down_and_the_stream_stops() {
        let mut s = ArmStreamer::new(ArmConfig::default());
        assert!(s.step(DT, 5, 0).is_none(), "released: nothing published");
        s.engage(&[0.1; BODY_JOINTS]);
        let mut weights = vec![];
        for _ in 0..300 {
            weights.push(decode(s.step(DT, 5, 0).unwrap()).motor_cmd[29].q);
        }
        assert!(weights.windows(2).all(|w| w[1] >= w[0]), "monotonic up");
        assert!(weights[0] > 0.0 && weights[0] < 0.01, "first step is small: {}", weights[0]);
        // 1 s ramp at 4 ms: 250 steps to reach 1.
        assert!((weights[248] - 0.996).abs() < 1e-3, "{}", weights[248]);
        assert_eq!(weights[249], 1.0);
        assert_eq!(s.phase(), ArmPhase::Engaged);
        s.release();
        let mut n = 0;
        let mut last = 1.0;
        while let Some(b) = s.step(DT, 5, 0) {
            let w = decode(b).motor_cmd[29].q;
            assert!(w <= last);
            last = w;
            n += 1;
            assert!(n < 1000);
        }
        assert_eq!(last, 0.0, "the last sample says weight 0");
        assert_eq!(n, 500 + RELEASE_TAIL as usize - 1, "2 s at 250 Hz, then weight 0 repeated");
        assert_eq!(s.phase(), ArmPhase::Released);
    }

    #[test]
    fn targets_are_approached_under_the_velocity_limit_and_clamped() {
        let cfg = ArmConfig { max_velocity: 2.0, ..ArmConfig::default() };
        let mut s = ArmStreamer::new(cfg);
        s.engage(&[0.0; BODY_JOINTS]);
        let mut q = [0.0; BODY_JOINTS];
        q[18] = 1.0; // left elbow
        q[0] = 1.0; // a leg: not commanded
        q[19] = 100.0; // beyond the wrist-roll limit
        assert_eq!(s.set_target(&q), 0);
        let c = decode(s.step(DT, 5, 0).unwrap());
        assert!((c.motor_cmd[18].q - 0.008).abs() < 1e-6, "2 rad/s x 4 ms: {}", c.motor_cmd[18].q);
        assert_eq!(c.motor_cmd[0].q, 0.0);
        assert_eq!((c.motor_cmd[0].kp, c.motor_cmd[0].mode), (0.0, 0), "legs untouched");
        assert_eq!((c.motor_cmd[18].kp, c.motor_cmd[18].kd, c.motor_cmd[18].mode), (80.0, 3.0, 1));
        assert_eq!(c.motor_cmd[20].kp, 40.0, "wrist gain");
        assert_eq!(c.mode_machine, 5);
        for _ in 0..2000 {
            s.step(DT, 5, 0);
        }
        assert!((s.current()[18] - 1.0).abs() < 1e-6);
        assert!((s.current()[19] - 1.9722).abs() < 1e-5, "clamped to the URDF limit");
        q[18] = f32::NAN;
        assert_eq!(s.set_target(&q), 1);
        s.step(DT, 5, 0);
        assert!((s.current()[18] - 1.0).abs() < 1e-6, "a NaN target holds the previous one");
    }

    #[test]
    fn engaging_starts_from_the_measured_pose() {
        let mut s = ArmStreamer::new(ArmConfig::default());
        let mut measured = [0.0; BODY_JOINTS];
        measured[22] = -0.7;
        s.engage(&measured);
        let c = decode(s.step(DT, 5, 0).unwrap());
        assert_eq!(c.motor_cmd[22].q, -0.7, "no jump");
        // Re-engaging during a release keeps the commanded pose and ramps back up.
        s.release();
        s.step(DT, 5, 0);
        let w = s.weight();
        s.engage(&[0.0; BODY_JOINTS]);
        assert_eq!(s.phase(), ArmPhase::Engaging);
        let c = decode(s.step(DT, 5, 0).unwrap());
        assert_eq!(c.motor_cmd[22].q, -0.7);
        assert!(c.motor_cmd[29].q > w);
    }

    /// Every slot of an arm_sdk command that carries a weight > 0 is either left to Unitree's
    /// controller (not in the joint set: legs) or commanded with stiffness; none goes out limp.
    /// Waist roll and pitch are among them, held at the measured pose whatever the target.
    #[test]
    fn no_slot_goes_out_at_weight_with_zero_gains_and_the_waist_is_held() {
        let mut s = ArmStreamer::new(ArmConfig::default());
        let mut measured = [0.0; BODY_JOINTS];
        measured[13] = 0.05;
        measured[14] = -0.08;
        s.engage(&measured);
        let mut q = measured;
        q[13] = 0.5;
        q[14] = 0.5;
        q[12] = 0.3;
        s.set_target(&q);
        for _ in 0..400 {
            let c = decode(s.step(DT, 5, 0).unwrap());
            if c.motor_cmd[29].q > 0.0 {
                for j in 12..29 {
                    let m = c.motor_cmd[j];
                    assert!(m.mode == 1 && m.kp > 0.0 && m.kd > 0.0, "slot {j} at weight {}: {m:?}", c.motor_cmd[29].q);
                }
                for j in 0..12 {
                    assert_eq!((c.motor_cmd[j].mode, c.motor_cmd[j].kp), (0, 0.0), "leg slot {j}");
                }
            }
        }
        let c = decode(s.step(DT, 5, 0).unwrap());
        assert_eq!((c.motor_cmd[13].kp, c.motor_cmd[13].kd), (60.0, 1.5), "waist roll: the SDK example's gains");
        assert_eq!((c.motor_cmd[13].q, c.motor_cmd[14].q), (0.05, -0.08), "roll and pitch held where measured");
        assert!((c.motor_cmd[12].q - 0.3).abs() < 1e-6, "waist yaw follows its target");
        // A configuration that would send a commanded slot limp is refused, naming it.
        let mut cfg = ArmConfig::default();
        cfg.kp[14] = 0.0;
        let e = cfg.validate().unwrap_err();
        assert!(e.contains("slot 14 (`waist_pitch`)"), "{e}");
        let e = ArmConfig { held: vec![3], ..ArmConfig::default() }.validate().unwrap_err();
        assert!(e.contains("arm held: slot 3"), "{e}");
    }

    #[test]
    fn hand_commands_carry_the_mode_byte_and_limits() {
        let mut h = HandStreamer::new(HandConfig::default(), [[-1.0, 1.0]; HAND_JOINTS]);
        assert!(h.step(Duration::from_millis(10)).is_none());
        h.engage(&[0.2; HAND_JOINTS]);
        h.set_target(&[5.0; HAND_JOINTS]);
        let b = h.step(Duration::from_millis(10)).unwrap().to_vec();
        assert_eq!(b.len(), 220, "HandCmd_ with 7 motors");
        let c = HandCmd::decode(&b).unwrap();
        for (slot, m) in c.motor_cmd.iter().enumerate() {
            assert_eq!(m.mode, slot as u8 | 0x10);
            assert_eq!((m.kp, m.kd), (1.5, 0.2));
            assert!((m.q - 0.26).abs() < 1e-6, "6 rad/s x 10 ms from 0.2: {}", m.q);
        }
        for _ in 0..100 {
            h.step(Duration::from_millis(10));
        }
        let c = HandCmd::decode(h.step(Duration::from_millis(10)).unwrap()).unwrap();
        assert_eq!(c.motor_cmd[0].q, 1.0, "clamped");
    }

    #[test]
    fn config_is_validated() {
        assert!(ArmConfig::default().validate().is_ok());
        let e = ArmConfig { joints: vec![40], ..ArmConfig::default() }.validate().unwrap_err();
        assert!(e.contains("slot 40"), "{e}");
        let e = ArmConfig { max_velocity: 0.0, ..ArmConfig::default() }.validate().unwrap_err();
        assert!(e.contains("max_velocity"), "{e}");
        let e = HandConfig { rate_hz: 0.0, ..HandConfig::default() }.validate().unwrap_err();
        assert!(e.contains("rate_hz"), "{e}");
    }
}
