//! The G1 bridge at run time: what the control loop sees of the robot ([`Observation`]) and what
//! it can ask of it ([`Command`], engage / release / stop), behind the [`Robot`] trait, and the
//! Zenoh implementation that talks to a real G1 through `zenoh-bridge-dds` (or to the simulator,
//! which speaks the same keys and bytes).
//!
//! | module | owns |
//! | --- | --- |
//! | [`session`] | Zenoh session options (peer/client, endpoints, scouting, config file) and the scoped [`Keys`] |
//! | [`arm`] | the `rt/arm_sdk` stream: weight ramp, velocity-limited stepping toward the target, gains; the Dex-3 command stream |
//! | [`settings`] | the config file's `[bridge]` table: gains per group or joint, joint set, ramps, rates, dead-man time, CRC check |
//! | [`gravity`] | the gravity feed-forward: a URDF's links and joints, the torques that hold a pose (RNE at rest) |
//! | [`rpc`] | LocoClient `SetVelocity` / `StopMove` requests on `rt/api/sport/request` and response matching by request id |
//! | [`zenoh_robot`] | [`ZenohRobot`]: subscribers → observation snapshot, the 250 Hz publisher thread |
//!
//! Threads: Zenoh delivers samples on its own runtime threads, where they are decoded and copied
//! into the snapshot under a short lock. All publishing happens on one named thread
//! (`g1-bridge`): `rt/arm_sdk` at 250 Hz, the Dex-3 commands at 100 Hz, and one `SetVelocity` per
//! [`Robot::command`] call (the thread is woken at once). So the caller — the 30 Hz control tick —
//! never touches a socket: [`Robot::command`] copies the targets and returns.
//!
//! # The robot interface
//!
//! [`Robot`]: [`observe`](Robot::observe) (latest snapshot: body q/dq/tau_est in slot order 0–28,
//! Dex-3 q/dq/tau per hand, pelvis IMU, `mode_machine`, `mode_pr`, `tick`, the 40 wireless-remote
//! bytes, the age of each stream, the arm stream's phase and weight), [`command`](Robot::command)
//! (arm + waist targets, hand targets, base velocity), [`engage`](Robot::engage),
//! [`release`](Robot::release), [`stop`](Robot::stop), [`stats`](Robot::stats) — and
//! [`ZenohRobot`], its implementation over Zenoh. The simulator implements the same trait (in
//! lockstep) or answers on the same keys (as a peer). The message formats are those of the
//! [`stageact_robot`](crate::robot) crate.
//!
//! # Keys
//!
//! | key (behind the optional scope) | direction | what the bridge does |
//! | --- | --- | --- |
//! | `rt/lowstate` | in | decodes `LowState_`, checks its CRC (a bad frame is dropped and counted), copies it into the snapshot |
//! | `rt/dex3/{left,right}/state` | in | decodes `HandState_` (fewer than 7 motors is counted as an error) |
//! | `rt/api/sport/response` | in | matches `Response_` to our requests by `identity.id`; counts ok / failed / unmatched / unanswered |
//! | `rt/arm_sdk` | out | `LowCmd_` + CRC at **250 Hz** while engaged: the whole waist (12–14) and both arms (15–28), kp/kd 80/3 (wrists 40/1.5, waist 60/1.5), `mode` 1 — as Unitree's arm_sdk examples and xr_teleoperate command them (a slot left out at weight 1 would go out with kp = kd = 0, and an unlocked waist would go limp in roll and pitch); waist roll and pitch are held at the pose measured on engage (the policy drives waist yaw only), and a configuration with zero gains on a commanded slot is refused; leg slots zero; `mode_machine` and `mode_pr` copied from the latest state; the commanded position steps toward the target at ≤ 4 rad/s; the **weight** in `motor_cmd[29].q` ramps 0 → 1 over 1 s on `engage` and 1 → 0 over 2 s on `release`, then the stream stops |
//! | `rt/dex3/{left,right}/cmd` | out | `HandCmd_` (7 motors, `mode` = slot \| 0x10, kp 1.5, kd 0.2) at **100 Hz** while engaged, for each hand whose state has been seen |
//! | `rt/api/sport/request` | out | one `SetVelocity` (api 7105, `{"velocity":[vx,vy,ω],"duration":0.3}`) per `command`, sent at once; `stop` sends `StopMove` (velocity 0) |
//! | `rt/lowcmd` | — | **never published**: it would fight Unitree's locomotion controller |
//!
//! The console also reads `rt/sportmodestate` (the locomotion FSM it checks before a start) and
//! the wireless remote's bytes in `rt/lowstate` (L2+B stops the robot from the state callback;
//! [`remote`] reads the buttons); the README's "Connecting a real G1" says how both are used on
//! hardware.
//!
//! # Timing and safety
//!
//! The `duration` of every `SetVelocity` is a robot-side dead-man: if the console stops sending,
//! the robot stops walking 0.3 s later. [`Robot::engage`] starts from the **measured** pose
//! (refused, with the reason, if no `rt/lowstate` is younger than 250 ms), so nothing jumps when
//! the weight comes up. [`Robot::stop`] holds the measured pose and latches: later commands are
//! ignored (and counted) until the next `engage`. The caller only copies its targets under a short
//! lock; the `g1-bridge` thread is woken at once by `command` and `stop`. Rates, gains, ramps, the
//! velocity limit, the joint set and the dead-man time are all [`BridgeConfig`] fields (set from
//! the config file's `[bridge]` table, [`settings`]), since several of them are unconfirmed on the
//! hardware (`shared/reference/g1-interface.md`, "Open questions").
//!
//! # The Zenoh session
//!
//! A **peer** by default (`--mode client` goes through a router), `--connect`/`--listen`
//! endpoints, multicast scouting **off** (it would find every robot on the LAN;
//! `--multicast-scouting` turns it on), an optional `--zenoh-config FILE` (JSON5) that the flags
//! are applied on top of, and `--scope P` for a bridge started with a scope (`P/rt/lowstate`).
//! Publishers and subscribers are declared once; command publishers use Zenoh's express,
//! drop-on-congestion QoS so a slow link loses old commands rather than queueing them. The camera
//! is not the bridge's: see [`crate::camera`].

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::robot::ImuState;
use crate::robot::joints::{BODY_JOINTS, HAND_JOINTS};

pub mod arm;
pub mod gravity;
pub mod rpc;
pub mod session;
pub mod settings;
pub mod zenoh_robot;

pub use arm::{ArmConfig, ArmPhase, HandConfig};
pub use rpc::SportConfig;
pub use session::{Keys, Mode, SessionOptions};
pub use settings::BridgeSettings;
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
    /// How many times the bridge has stopped the robot for the remote's stop chord
    /// ([`remote_stop_chord`]: L2+B; a count, so that a press shorter than a control tick is not
    /// missed).
    pub remote_stops: u64,
    /// The locomotion FSM from the latest `rt/sportmodestate` (`fsm_id`, `fsm_mode`); `None`
    /// before the first.
    pub fsm: Option<(u32, u32)>,
    /// Time since the last `rt/sportmodestate` (about 10 Hz while locomotion runs; the robot stops
    /// publishing it when locomotion is released).
    pub sport_state_age: Option<Duration>,
    /// SetVelocity requests the robot answered with a non-zero status, so far (a count).
    pub velocity_refusals: u64,
    /// The status code of the last refused SetVelocity.
    pub velocity_refused: Option<i32>,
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

/// The locomotion FSM ids in which Unitree accepts arm commands alongside walking: 500 (the
/// walking controller, "Start"), 501 and 801 — the states sdk2's `g1_arm_action_example.cpp`
/// checks before arm actions (`shared/reference/g1-interface.md`, LocoClient).
pub const WALKING_FSM_IDS: [u32; 3] = [500, 501, 801];

/// Why the locomotion state rules out driving the robot (`None`: it is walking with arm control),
/// with `max_age` the oldest `rt/sportmodestate` still trusted.
pub fn locomotion_refusal(obs: &Observation, max_age: Duration) -> Option<String> {
    match (obs.fsm, obs.sport_state_age) {
        (Some((id, mode)), Some(age)) if age <= max_age => (!WALKING_FSM_IDS.contains(&id)).then(|| {
            format!(
                "the robot's locomotion FSM is {id} (mode {mode}), not one that walks with arm control \
                 ({WALKING_FSM_IDS:?}): stand it up in locomotion mode with the remote first"
            )
        }),
        (Some(_), Some(age)) => Some(format!(
            "rt/sportmodestate is {:.0} ms old (limit {:.0} ms): locomotion may have been released",
            age.as_secs_f64() * 1e3,
            max_age.as_secs_f64() * 1e3
        )),
        _ => Some(
            "no rt/sportmodestate received: the robot's locomotion state is unknown (is locomotion running, and \
             rt/sportmodestate on zenoh-bridge-dds's allow-list?)"
                .into(),
        ),
    }
}

/// The button bits of `LowState_.wireless_remote` (bytes 2–3, a little-endian u16; bit order
/// from sdk2's `gamepad.hpp`: R1, L1, start, select, R2, L2, F1, F2, A, B, X, Y, up, right, down,
/// left).
pub mod remote {
    /// L2.
    pub const L2: u16 = 1 << 5;
    /// B.
    pub const B: u16 = 1 << 9;
    /// The buttons held in a `wireless_remote` block.
    pub fn buttons(remote: &[u8; 40]) -> u16 {
        u16::from_le_bytes([remote[2], remote[3]])
    }
}

/// Whether the Unitree remote's stop chord is held: **L2+B**, both together. A deliberate
/// two-button chord that no part of a door-opening run uses; L2+B is also the chord Unitree's G1
/// operating guide gives for damping mode (as we read it; not confirmed on hardware), so the
/// operator's reflex stops the console's run too. The bridge acts on it in its state callback —
/// stop walking, hold the arms — and the control loop aborts the run on its next tick, without a
/// browser.
pub fn remote_stop_chord(remote: &[u8; 40]) -> bool {
    let b = remote::buttons(remote);
    b & (remote::L2 | remote::B) == remote::L2 | remote::B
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
            remote_stops: 0,
            fsm: None,
            sport_state_age: None,
            velocity_refusals: 0,
            velocity_refused: None,
            lowstate_age: None,
            hand_age: [None; 2],
            arm_phase: ArmPhase::Released,
            arm_weight: 0.0,
        }
    }
}

pub use crate::robot::command::Command;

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
    /// Times the remote's stop chord (L2+B) was pressed and the bridge stopped the robot.
    pub remote_stops: u64,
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
    /// Copies the latest state into `out`, its ages measured at `now` — the caller's clock (the
    /// control loop's tick time: the wall clock in real time, the virtual one in lockstep), so that
    /// nothing the loop decides on reads a clock of its own. Allocation-free.
    fn observe(&self, now: Instant, out: &mut Observation);

    /// Sets new targets and velocity (held until the next call). Ignored — and counted — while the
    /// bridge is stopped (after [`stop`](Self::stop), until [`engage`](Self::engage)).
    fn command(&self, cmd: &Command);

    /// Starts streaming `rt/arm_sdk` from the measured pose and ramps the weight 0 → 1; the hands
    /// start holding their measured pose. Clears a previous stop. Fails without a recent state.
    fn engage(&self) -> Result<(), BridgeError>;

    /// Ramps the weight 1 → 0 (Unitree's controller takes the arms back), then stops streaming.
    fn release(&self);

    /// For a simulator episode reset only: the arm weight goes to 0 at once (no ramp) and the
    /// stream stops, so the arms of the robot put back at its start are not pulled to the pose the
    /// last run commanded; the next [`engage`](Self::engage) starts from the measured pose. Never
    /// for a real robot, whose arms would drop. The default does nothing (a robot whose engage
    /// always starts from the measured pose needs nothing).
    fn release_now(&self) {}

    /// Stop now: velocity 0 and an explicit `StopMove`, arms and hands hold their measured
    /// position, later [`command`](Self::command)s are ignored until [`engage`](Self::engage).
    fn stop(&self);

    /// The counters.
    fn stats(&self) -> BridgeStats;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_fresh_walking_fsm_lets_a_run_start() {
        let fresh = Duration::from_millis(100);
        let limit = Duration::from_secs(1);
        let obs = |fsm, age| Observation { fsm, sport_state_age: age, ..Observation::default() };
        for id in WALKING_FSM_IDS {
            assert_eq!(locomotion_refusal(&obs(Some((id, 0)), Some(fresh)), limit), None, "fsm {id}");
        }
        let damp = locomotion_refusal(&obs(Some((1, 0)), Some(fresh)), limit).unwrap();
        assert!(damp.contains("FSM is 1"), "{damp}");
        let old = locomotion_refusal(&obs(Some((500, 0)), Some(Duration::from_secs(3))), limit).unwrap();
        assert!(old.contains("3000 ms old"), "{old}");
        let none = locomotion_refusal(&obs(None, None), limit).unwrap();
        assert!(none.contains("no rt/sportmodestate"), "{none}");
    }

    #[test]
    fn the_stop_chord_is_l2_and_b_together() {
        let mut r = [0u8; 40];
        r[2] = 0x20; // L2
        assert!(!remote_stop_chord(&r), "L2 alone");
        r[3] = 0x02; // B
        assert!(remote_stop_chord(&r));
        r[2] = 0x00;
        assert!(!remote_stop_chord(&r), "B alone");
    }
}
