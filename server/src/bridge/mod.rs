//! The G1 bridge at run time: what the control loop sees of the robot ([`Observation`]) and what
//! it can ask of it ([`Command`], engage / release / stop), behind the [`Robot`] trait, and the
//! Zenoh implementation that talks to a real G1 through `zenoh-bridge-dds` (or to the simulator,
//! which speaks the same keys and bytes).
//!
//! | module | owns |
//! | --- | --- |
//! | [`session`] | Zenoh session options (peer/client, endpoints, scouting, config file) and the scoped [`Keys`] |
//! | [`arm`] | the `rt/arm_sdk` stream: weight ramp, velocity-limited stepping toward the target, gains; the Dex-3 command stream |
//! | [`rpc`] | LocoClient `SetVelocity` / `StopMove` requests on `rt/api/sport/request` and response matching by request id |
//! | [`zenoh_robot`] | [`ZenohRobot`]: subscribers → observation snapshot, the 250 Hz publisher thread |
//!
//! Threads: Zenoh delivers samples on its own runtime threads, where they are decoded and copied
//! into the snapshot under a short lock. All publishing happens on one named thread
//! (`g1-bridge`): `rt/arm_sdk` at 250 Hz, the Dex-3 commands at 100 Hz, and one `SetVelocity` per
//! [`Robot::command`] call (the thread is woken at once). So the caller — the 30 Hz control tick —
//! never touches a socket: [`Robot::command`] copies the targets and returns.

use std::time::Duration;

use serde::Serialize;

use crate::robot::ImuState;
use crate::robot::joints::{BODY_JOINTS, HAND_JOINTS};

pub mod arm;
pub mod rpc;
pub mod session;
pub mod zenoh_robot;

pub use arm::{ArmConfig, ArmPhase, HandConfig};
pub use rpc::SportConfig;
pub use session::{Keys, Mode, SessionOptions};
pub use zenoh_robot::{BridgeConfig, ZenohRobot};

/// The latest robot state, copied out of the bridge by [`Robot::observe`]. Arrays are in robot
/// slot order (body 0–28, hand slots 0–6, left hand first).
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Body joint positions, rad (`LowState_.motor_state[i].q`).
    pub body_q: [f32; BODY_JOINTS],
    /// Body joint velocities, rad/s.
    pub body_dq: [f32; BODY_JOINTS],
    /// Estimated body joint torques, N·m (contacts show as spikes).
    pub body_tau: [f32; BODY_JOINTS],
    /// Dex-3 joint positions per hand, rad.
    pub hand_q: [[f32; HAND_JOINTS]; 2],
    /// Dex-3 joint velocities per hand, rad/s.
    pub hand_dq: [[f32; HAND_JOINTS]; 2],
    /// Dex-3 estimated torques per hand, N·m.
    pub hand_tau: [[f32; HAND_JOINTS]; 2],
    /// The pelvis IMU from `rt/lowstate`.
    pub imu: ImuState,
    /// `LowState_.mode_machine` (5 on a 29-DoF G1 and in our simulator; copied into every command).
    pub mode_machine: u8,
    /// `LowState_.mode_pr` (0 = pitch/roll joints, 1 = A/B).
    pub mode_pr: u8,
    /// `LowState_.tick`.
    pub tick: u32,
    /// The raw 40 wireless-remote bytes from `LowState_` (L2/R2/A/B bits for remote-based safety).
    pub wireless_remote: [u8; 40],
    /// Time since the last good `rt/lowstate`; `None` if none has arrived.
    pub lowstate_age: Option<Duration>,
    /// Time since the last good `rt/dex3/{left,right}/state`; `None` if none has arrived.
    pub hand_age: [Option<Duration>; 2],
    /// Where the `rt/arm_sdk` stream stands.
    pub arm_phase: ArmPhase,
    /// The weight currently sent in `motor_cmd[29].q`.
    pub arm_weight: f32,
}

impl Observation {
    /// Copies a `LowState_`'s body joints, IMU, modes, tick and remote bytes in (the ages are the
    /// caller's to set).
    pub fn set_lowstate(&mut self, s: &crate::robot::LowState) {
        for (i, m) in s.motor_state.iter().take(BODY_JOINTS).enumerate() {
            self.body_q[i] = m.q;
            self.body_dq[i] = m.dq;
            self.body_tau[i] = m.tau_est;
        }
        self.imu = s.imu_state;
        self.mode_machine = s.mode_machine;
        self.mode_pr = s.mode_pr;
        self.tick = s.tick;
        self.wireless_remote = s.wireless_remote;
    }
}

impl Default for Observation {
    fn default() -> Self {
        Observation {
            body_q: [0.0; BODY_JOINTS],
            body_dq: [0.0; BODY_JOINTS],
            body_tau: [0.0; BODY_JOINTS],
            hand_q: [[0.0; HAND_JOINTS]; 2],
            hand_dq: [[0.0; HAND_JOINTS]; 2],
            hand_tau: [[0.0; HAND_JOINTS]; 2],
            imu: ImuState::default(),
            mode_machine: 0,
            mode_pr: 0,
            tick: 0,
            wireless_remote: [0; 40],
            lowstate_age: None,
            hand_age: [None; 2],
            arm_phase: ArmPhase::Released,
            arm_weight: 0.0,
        }
    }
}

/// What the control loop wants the robot to do now (after the safety filter). Arm and hand targets
/// are held and streamed at the bridge's own rates until the next command; the velocity is sent
/// once, as one `SetVelocity` whose `duration` lets the robot stop by itself if commands stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Position targets for body slots 0–28, rad; only the slots in [`ArmConfig::joints`] are sent.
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

/// Why the bridge refused a request.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BridgeError {
    /// Zenoh could not open the session or declare a key.
    #[error("zenoh: {what}: {source}")]
    Zenoh {
        /// What was being done, e.g. `opening the session (connect tcp/192.168.123.161:7447)`.
        what: String,
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
    /// A configuration value is unusable.
    #[error("bridge configuration: {0}")]
    Config(String),
    /// Engaging needs the measured pose, and no recent `rt/lowstate` is there.
    #[error("cannot engage the arms: {0}")]
    NotReady(String),
    /// A thread could not be started.
    #[error("starting the {name} thread: {source}")]
    Thread {
        /// The thread's name.
        name: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

/// Counters of one incoming stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StreamStats {
    /// Samples decoded and applied.
    pub received: u64,
    /// Samples that failed to decode (truncated, wrong header, absurd sequence length, …).
    pub decode_errors: u64,
    /// `LowState_` samples dropped because their CRC did not match.
    pub crc_errors: u64,
}

/// What the bridge has done so far; every dropped or refused thing is counted here.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct BridgeStats {
    /// `rt/lowstate`.
    pub lowstate: StreamStats,
    /// `rt/dex3/left/state`, `rt/dex3/right/state`.
    pub hand_state: [StreamStats; 2],
    /// `rt/api/sport/response`.
    pub sport_response: StreamStats,
    /// `rt/arm_sdk` samples published.
    pub arm_sdk_sent: u64,
    /// `rt/dex3/*/cmd` samples published (both hands).
    pub hand_cmd_sent: u64,
    /// `SetVelocity` requests published (StopMove included).
    pub velocity_sent: u64,
    /// `StopMove` requests published.
    pub stop_sent: u64,
    /// Responses with status code 0 for a request we sent.
    pub responses_ok: u64,
    /// Responses with a non-zero status code for a request we sent.
    pub responses_failed: u64,
    /// Responses whose request id we did not send (or had already forgotten).
    pub responses_unmatched: u64,
    /// Requests that got no response within the response timeout.
    pub requests_unanswered: u64,
    /// Zenoh `put` calls that returned an error.
    pub put_errors: u64,
    /// Non-finite values in a command, replaced (targets hold, velocity 0).
    pub non_finite_commands: u64,
    /// [`Robot::command`] calls ignored because the bridge was stopped.
    pub commands_ignored: u64,
    /// Publisher periods missed because the thread woke late (the stream skips, never bursts).
    pub missed_periods: u64,
}

/// The robot as the control loop sees it. Every method returns promptly: no socket I/O happens on
/// the caller's thread. The Zenoh implementation is [`ZenohRobot`]; the simulator's lockstep mode
/// implements it directly.
pub trait Robot: Send + Sync {
    /// Copies the latest state into `out` (ages measured now). Allocation-free.
    fn observe(&self, out: &mut Observation);

    /// Sets new targets and velocity (held until the next call). Ignored — and counted — while the
    /// bridge is stopped (after [`stop`](Self::stop), until [`engage`](Self::engage)).
    fn command(&self, cmd: &Command);

    /// Starts streaming `rt/arm_sdk` from the measured pose and ramps the weight 0 → 1; the hands
    /// start holding their measured pose. Clears a previous stop. Fails without a recent state.
    fn engage(&self) -> Result<(), BridgeError>;

    /// Ramps the weight 1 → 0 (Unitree's controller takes the arms back), then stops streaming.
    fn release(&self);

    /// Stop now: velocity 0 and an explicit `StopMove`, arms and hands hold their measured
    /// position, later [`command`](Self::command)s are ignored until [`engage`](Self::engage).
    fn stop(&self);

    /// The counters.
    fn stats(&self) -> BridgeStats;
}
