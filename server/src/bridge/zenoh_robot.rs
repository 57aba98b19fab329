//! [`ZenohRobot`]: the [`Robot`] that talks to a G1 through `zenoh-bridge-dds` (or to the
//! simulator, which answers on the same keys with the same bytes).
//!
//! Incoming: subscriber callbacks (on Zenoh's threads) decode `rt/lowstate` (CRC checked, bad
//! frames dropped and counted), `rt/dex3/*/state` and `rt/api/sport/response`, and copy what they
//! carry into the shared snapshot under a short lock. Outgoing: the `g1-bridge` thread publishes
//! `rt/arm_sdk` (250 Hz), `rt/dex3/*/cmd` (100 Hz) while engaged, and a `SetVelocity` per
//! [`Robot::command`] — woken at once by it — or a `StopMove` on [`Robot::stop`]. It never
//! publishes `rt/lowcmd`.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use super::arm::{ArmConfig, ArmPhase, ArmStreamer, HandConfig, HandStreamer};
use super::rpc::{ResponseMatch, SportClient, SportConfig};
use super::session::Keys;
use super::{BridgeError, BridgeStats, Command, Observation, Robot, StreamStats, remote_stop_chord};
use crate::robot::joints::{BODY_JOINTS, HAND_JOINTS, Side, hand_limits};
use crate::robot::{DecodeError, HandState, LowState, Message, Response, SportModeState};
use crate::sync::lock;

/// Everything the bridge can be told.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeConfig {
    /// The `rt/arm_sdk` stream.
    pub arm: ArmConfig,
    /// The Dex-3 streams.
    pub hand: HandConfig,
    /// The velocity channel.
    pub sport: SportConfig,
    /// Check the CRC of every `LowState_` and drop the ones that fail (as the SDK does).
    pub check_lowstate_crc: bool,
    /// [`Robot::engage`] refuses if the last `rt/lowstate` is older than this.
    pub engage_max_state_age: Duration,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        BridgeConfig {
            arm: ArmConfig::default(),
            hand: HandConfig::default(),
            sport: SportConfig::default(),
            check_lowstate_crc: true,
            engage_max_state_age: Duration::from_millis(250),
        }
    }
}

impl BridgeConfig {
    /// Refuses settings that cannot work, naming the field.
    pub fn validate(&self) -> Result<(), BridgeError> {
        self.arm.validate().and(self.hand.validate()).and(self.sport.validate()).map_err(BridgeError::Config)
    }
}

/// Robot → console: the latest decoded state, with receive times.
#[derive(Debug, Default)]
struct StateSlot {
    obs: Observation,
    lowstate_at: Option<Instant>,
    hand_at: [Option<Instant>; 2],
    sport_state_at: Option<Instant>,
}

/// Console → bridge thread.
#[derive(Debug, Default)]
struct ControlSlot {
    cmd: Command,
    generation: u64,
    engage: Option<Pose>,
    release: bool,
    /// [`Robot::release_now`]: weight 0 at once.
    release_now: bool,
    stop: Option<Pose>,
    stopped: bool,
}

#[derive(Debug, Clone, Copy)]
struct Pose {
    body: [f32; BODY_JOINTS],
    hands: [Option<[f32; HAND_JOINTS]>; 2],
}

#[derive(Debug, Default)]
struct StreamCounters {
    received: AtomicU64,
    decode_errors: AtomicU64,
    crc_errors: AtomicU64,
}

impl StreamCounters {
    fn snapshot(&self) -> StreamStats {
        StreamStats {
            received: self.received.load(Ordering::Relaxed),
            decode_errors: self.decode_errors.load(Ordering::Relaxed),
            crc_errors: self.crc_errors.load(Ordering::Relaxed),
        }
    }

    fn count_error(&self, e: &DecodeError) {
        match e {
            DecodeError::Crc { .. } => &self.crc_errors,
            _ => &self.decode_errors,
        }
        .fetch_add(1, Ordering::Relaxed);
    }
}

#[derive(Debug, Default)]
struct Counters {
    lowstate: StreamCounters,
    hand_state: [StreamCounters; 2],
    sport_response: StreamCounters,
    sport_state: StreamCounters,
    arm_sdk_sent: AtomicU64,
    hand_cmd_sent: AtomicU64,
    velocity_sent: AtomicU64,
    stop_sent: AtomicU64,
    remote_stops: AtomicU64,
    responses_ok: AtomicU64,
    responses_failed: AtomicU64,
    responses_unmatched: AtomicU64,
    requests_unanswered: AtomicU64,
    put_errors: AtomicU64,
    non_finite_commands: AtomicU64,
    missed_periods: AtomicU64,
    commands_ignored: AtomicU64,
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

struct Shared {
    cfg: BridgeConfig,
    keys: Keys,
    state: Mutex<StateSlot>,
    control: Mutex<ControlSlot>,
    sport: Mutex<SportClient>,
    counters: Counters,
    shutdown: AtomicBool,
    thread: OnceLock<Thread>,
}

impl Shared {
    fn wake(&self) {
        if let Some(t) = self.thread.get() {
            t.unpark();
        }
    }

    fn on_lowstate(&self, payload: &[u8]) {
        let decoded =
            if self.cfg.check_lowstate_crc { LowState::decode_checked(payload) } else { LowState::decode(payload) };
        let s = match decoded {
            Ok(s) => s,
            Err(e) => return self.counters.lowstate.count_error(&e),
        };
        let now = Instant::now();
        let mut slot = lock(&self.state);
        let was_held = remote_stop_chord(&slot.obs.wireless_remote);
        slot.obs.set_lowstate(&s);
        slot.lowstate_at = Some(now);
        let pressed = remote_stop_chord(&s.wireless_remote) && !was_held;
        drop(slot);
        bump(&self.counters.lowstate.received);
        if pressed {
            // The remote's stop chord: stop walking and hold the arms here, at once, from the state
            // callback (the control loop aborts the run on its next tick).
            self.stop_holding_measured();
            bump(&self.counters.remote_stops);
        }
    }

    /// [`Robot::release`] (`now`: [`Robot::release_now`]) for the bridge thread's next iteration;
    /// a pending engage is dropped.
    fn ask_release(&self, now: bool) {
        let mut c = lock(&self.control);
        if now {
            c.release_now = true;
        } else {
            c.release = true;
        }
        c.engage = None;
        drop(c);
        self.wake();
    }

    /// [`Robot::stop`]: hold where the robot is now, even if the state is old (holding an old
    /// measured pose is still better than holding a target the policy produced), zero velocity,
    /// and ignore commands until the next engage.
    fn stop_holding_measured(&self) {
        let pose = {
            let slot = lock(&self.state);
            Pose { body: slot.obs.body_q, hands: [0, 1].map(|h| slot.hand_at[h].map(|_| slot.obs.hand_q[h])) }
        };
        let mut c = lock(&self.control);
        c.stop = Some(pose);
        c.stopped = true;
        drop(c);
        self.wake();
    }

    fn on_sport_state(&self, payload: &[u8]) {
        let s = match SportModeState::decode(payload) {
            Ok(s) => s,
            Err(e) => return self.counters.sport_state.count_error(&e),
        };
        let mut slot = lock(&self.state);
        slot.obs.fsm = Some((s.fsm_id, s.fsm_mode));
        slot.sport_state_at = Some(Instant::now());
        drop(slot);
        bump(&self.counters.sport_state.received);
    }

    fn on_hand_state(&self, side: Side, payload: &[u8]) {
        let counters = &self.counters.hand_state[side.index()];
        let s = match HandState::decode(payload) {
            Ok(s) if s.motor_state.len() >= HAND_JOINTS => s,
            Ok(_) => return bump(&counters.decode_errors),
            Err(e) => return counters.count_error(&e),
        };
        let now = Instant::now();
        let h = side.index();
        let mut slot = lock(&self.state);
        for (i, m) in s.motor_state.iter().take(HAND_JOINTS).enumerate() {
            slot.obs.hand_q[h][i] = m.q;
            slot.obs.hand_dq[h][i] = m.dq;
            slot.obs.hand_tau[h][i] = m.tau_est;
        }
        slot.hand_at[h] = Some(now);
        drop(slot);
        bump(&counters.received);
    }

    fn on_sport_response(&self, payload: &[u8]) {
        let r = match Response::decode(payload) {
            Ok(r) => r,
            Err(e) => return self.counters.sport_response.count_error(&e),
        };
        bump(&self.counters.sport_response.received);
        let c = &self.counters;
        match lock(&self.sport).on_response(&r, Instant::now()) {
            ResponseMatch::Ours { code: 0, .. } => bump(&c.responses_ok),
            ResponseMatch::Ours { code, .. } => {
                lock(&self.state).obs.velocity_refused = Some(code);
                bump(&c.responses_failed);
            }
            ResponseMatch::Unmatched => bump(&c.responses_unmatched),
        }
    }

    fn measured_pose(&self, max_age: Duration) -> Result<Pose, String> {
        let slot = lock(&self.state);
        let now = Instant::now();
        match slot.lowstate_at {
            None => return Err(format!("no {} received yet", self.keys.lowstate)),
            Some(at) if now.saturating_duration_since(at) > max_age => {
                return Err(format!(
                    "the last {} is {} ms old (limit {} ms)",
                    self.keys.lowstate,
                    now.saturating_duration_since(at).as_millis(),
                    max_age.as_millis()
                ));
            }
            Some(_) => {}
        }
        let fresh = |at: Option<Instant>| at.is_some_and(|at| now.saturating_duration_since(at) <= max_age);
        Ok(Pose { body: slot.obs.body_q, hands: [0, 1].map(|h| fresh(slot.hand_at[h]).then_some(slot.obs.hand_q[h])) })
    }

    fn stats(&self) -> BridgeStats {
        let c = &self.counters;
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        BridgeStats {
            lowstate: c.lowstate.snapshot(),
            hand_state: [c.hand_state[0].snapshot(), c.hand_state[1].snapshot()],
            sport_response: c.sport_response.snapshot(),
            arm_sdk_sent: l(&c.arm_sdk_sent),
            hand_cmd_sent: l(&c.hand_cmd_sent),
            velocity_sent: l(&c.velocity_sent),
            stop_sent: l(&c.stop_sent),
            remote_stops: l(&c.remote_stops),
            responses_ok: l(&c.responses_ok),
            responses_failed: l(&c.responses_failed),
            responses_unmatched: l(&c.responses_unmatched),
            requests_unanswered: l(&c.requests_unanswered),
            put_errors: l(&c.put_errors),
            non_finite_commands: l(&c.non_finite_commands),
            missed_periods: l(&c.missed_periods),
            commands_ignored: l(&c.commands_ignored),
        }
    }
}

/// The Zenoh G1 bridge. Dropping it stops the publisher thread (after which Unitree's controller
/// keeps holding the arms: call [`Robot::release`] first for a smooth hand-back) and undeclares
/// its keys.
pub struct ZenohRobot {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    _subscribers: Vec<Subscriber<()>>,
}

impl std::fmt::Debug for ZenohRobot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohRobot").field("keys", &self.shared.keys).finish_non_exhaustive()
    }
}

/// What a subscriber does with a payload.
type SampleHandler = Box<dyn Fn(&Shared, &[u8]) + Send + Sync>;

struct Publishers {
    arm_sdk: Publisher<'static>,
    hand_cmd: [Publisher<'static>; 2],
    sport_request: Publisher<'static>,
}

impl ZenohRobot {
    /// Declares the keys on `session` and starts the publisher thread.
    pub fn start(session: &Session, keys: &Keys, cfg: BridgeConfig) -> Result<Self, BridgeError> {
        cfg.validate()?;
        let zerr = |what: String| move |source| BridgeError::Zenoh { what, source };
        // The 250 Hz / 100 Hz streams may drop a sample under congestion (the next one follows
        // within milliseconds); a sport request — a velocity change or the StopMove of an abort —
        // must not be dropped silently, so it blocks the publisher thread (never the control
        // thread) until the transport takes it, at the highest priority.
        let publisher = |key: &str, cc: CongestionControl, priority: Priority| {
            session
                .declare_publisher(key.to_owned())
                .congestion_control(cc)
                .priority(priority)
                .express(true)
                .wait()
                .map_err(zerr(format!("declaring the publisher {key}")))
        };
        let stream = |key: &str| publisher(key, CongestionControl::Drop, Priority::InteractiveHigh);
        let pubs = Publishers {
            arm_sdk: stream(&keys.arm_sdk)?,
            hand_cmd: [stream(&keys.hand_cmd[0])?, stream(&keys.hand_cmd[1])?],
            sport_request: publisher(&keys.sport_request, CongestionControl::Block, Priority::RealTime)?,
        };
        let shared = Arc::new(Shared {
            sport: Mutex::new(SportClient::new(cfg.sport.clone())),
            cfg,
            keys: keys.clone(),
            state: Mutex::new(StateSlot::default()),
            control: Mutex::new(ControlSlot::default()),
            counters: Counters::default(),
            shutdown: AtomicBool::new(false),
            thread: OnceLock::new(),
        });

        let mut subscribers = Vec::new();
        let mut subscribe = |key: &str, f: SampleHandler| {
            let sh = Arc::clone(&shared);
            let sub = session
                .declare_subscriber(key.to_owned())
                .callback(move |sample: Sample| f(&sh, &sample.payload().to_bytes()))
                .wait()
                .map_err(zerr(format!("declaring the subscriber {key}")))?;
            subscribers.push(sub);
            Ok::<_, BridgeError>(())
        };
        subscribe(&keys.lowstate, Box::new(Shared::on_lowstate))?;
        subscribe(&keys.hand_state[0], Box::new(|s, p| s.on_hand_state(Side::Left, p)))?;
        subscribe(&keys.hand_state[1], Box::new(|s, p| s.on_hand_state(Side::Right, p)))?;
        subscribe(&keys.sport_response, Box::new(Shared::on_sport_response))?;
        subscribe(&keys.sport_state, Box::new(Shared::on_sport_state))?;

        let sh = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("g1-bridge".into())
            .spawn(move || publisher_loop(&sh, &pubs))
            .map_err(|source| BridgeError::Thread { name: "g1-bridge", source })?;
        let _ = shared.thread.set(thread.thread().clone());
        Ok(ZenohRobot { shared, thread: Some(thread), _subscribers: subscribers })
    }

    /// The keys in use.
    pub fn keys(&self) -> &Keys {
        &self.shared.keys
    }
}

impl Drop for ZenohRobot {
    /// Never leaves `rt/arm_sdk` at a weight above 0: while the arms are engaged, stops (walking
    /// 0, pose held) and ramps the weight to 0 before the stream ends — bounded by the ramp time
    /// plus 0.5 s. (Without this, a dropped console would leave Unitree's controller blending in
    /// the last arm_sdk command at weight 1 until its own timeout.)
    fn drop(&mut self) {
        if lock(&self.shared.state).obs.arm_phase != ArmPhase::Released {
            self.stop();
            self.release();
            let deadline = Instant::now() + self.shared.cfg.arm.ramp_down + Duration::from_millis(500);
            while Instant::now() < deadline && lock(&self.shared.state).obs.arm_phase != ArmPhase::Released {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        self.shared.shutdown.store(true, Ordering::Release);
        self.shared.wake();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Robot for ZenohRobot {
    fn observe(&self, now: Instant, out: &mut Observation) {
        let slot = lock(&self.shared.state);
        out.clone_from(&slot.obs);
        out.lowstate_age = slot.lowstate_at.map(|at| now.saturating_duration_since(at));
        out.remote_stops = self.shared.counters.remote_stops.load(Ordering::Relaxed);
        out.sport_state_age = slot.sport_state_at.map(|at| now.saturating_duration_since(at));
        out.velocity_refusals = self.shared.counters.responses_failed.load(Ordering::Relaxed);
        out.hand_age = slot.hand_at.map(|at| at.map(|at| now.saturating_duration_since(at)));
    }

    fn command(&self, cmd: &Command) {
        let mut c = lock(&self.shared.control);
        if c.stopped {
            bump(&self.shared.counters.commands_ignored);
            return;
        }
        c.cmd = *cmd;
        c.generation += 1;
        drop(c);
        self.shared.wake();
    }

    fn engage(&self) -> Result<(), BridgeError> {
        let pose = self.shared.measured_pose(self.shared.cfg.engage_max_state_age).map_err(BridgeError::NotReady)?;
        let mut c = lock(&self.shared.control);
        c.engage = Some(pose);
        c.release = false;
        c.stopped = false;
        drop(c);
        self.shared.wake();
        Ok(())
    }

    fn release(&self) {
        self.shared.ask_release(false);
    }

    fn release_now(&self) {
        self.shared.ask_release(true);
    }

    fn stop(&self) {
        self.shared.stop_holding_measured();
    }

    fn stats(&self) -> BridgeStats {
        self.shared.stats()
    }
}

/// A deadline for a periodic stream: fires at most once per period, skips (and counts) periods
/// it woke too late for instead of bursting.
struct Ticker {
    period: Duration,
    next: Instant,
}

impl Ticker {
    fn new(period: Duration, now: Instant) -> Self {
        Ticker { period, next: now }
    }

    fn due(&mut self, now: Instant, missed: &AtomicU64) -> bool {
        if now < self.next {
            return false;
        }
        self.next += self.period;
        if self.next <= now {
            let behind = (now - self.next).as_nanos() / self.period.as_nanos().max(1) + 1;
            missed.fetch_add(behind as u64, Ordering::Relaxed);
            self.next = now + self.period;
        }
        true
    }
}

fn publisher_loop(sh: &Shared, pubs: &Publishers) {
    let c = &sh.counters;
    let put = |p: &Publisher<'static>, bytes: &[u8], sent: &AtomicU64| {
        if p.put(bytes).wait().is_ok() {
            bump(sent);
        } else {
            bump(&c.put_errors);
        }
    };
    let mut arm = ArmStreamer::new(sh.cfg.arm.clone());
    let mut hands =
        Side::BOTH.map(|s| HandStreamer::new(sh.cfg.hand.clone(), std::array::from_fn(|slot| hand_limits(s, slot))));
    let start = Instant::now();
    let mut arm_tick = Ticker::new(sh.cfg.arm.period(), start);
    let mut hand_tick = Ticker::new(sh.cfg.hand.period(), start);
    let mut generation = 0;
    while !sh.shutdown.load(Ordering::Acquire) {
        let (engage, release, stop, cmd) = {
            let mut ctl = lock(&sh.control);
            let cmd = (ctl.generation != generation).then_some(ctl.cmd);
            generation = ctl.generation;
            if std::mem::take(&mut ctl.release_now) {
                arm.release_now();
                hands.iter_mut().for_each(|h| h.release());
            }
            (ctl.engage.take(), std::mem::take(&mut ctl.release), ctl.stop.take(), cmd)
        };
        let now = Instant::now();
        if let Some(pose) = stop {
            // Hold the measured pose and stop walking, before anything else this iteration.
            arm.set_target(&pose.body);
            for (h, hand) in hands.iter_mut().enumerate() {
                if let Some(q) = pose.hands[h] {
                    hand.set_target(&q);
                }
            }
            let mut sport = lock(&sh.sport);
            let (bytes, _) = sport.set_velocity([0.0; 3], now);
            put(&pubs.sport_request, bytes, &c.velocity_sent);
            bump(&c.stop_sent);
        }
        if let Some(pose) = engage {
            arm.engage(&pose.body);
            for (h, hand) in hands.iter_mut().enumerate() {
                if let Some(q) = pose.hands[h] {
                    hand.engage(&q);
                }
            }
        }
        if release {
            arm.release();
        }
        if let Some(cmd) = cmd.filter(|_| stop.is_none()) {
            let mut refused = arm.set_target(&cmd.body_q);
            for (h, hand) in hands.iter_mut().enumerate() {
                refused += hand.set_target(&cmd.hand_q[h]);
            }
            if refused > 0 || cmd.velocity.iter().any(|v| !v.is_finite()) {
                bump(&c.non_finite_commands);
            }
            let mut sport = lock(&sh.sport);
            let (bytes, _) = sport.set_velocity(cmd.velocity, now);
            put(&pubs.sport_request, bytes, &c.velocity_sent);
        }
        if arm_tick.due(now, &c.missed_periods) {
            let (mode_machine, mode_pr, orientation) = {
                let s = lock(&sh.state);
                (s.obs.mode_machine, s.obs.mode_pr, s.obs.imu.quaternion)
            };
            arm.set_orientation(orientation);
            if let Some(bytes) = arm.step(arm_tick.period, mode_machine, mode_pr) {
                put(&pubs.arm_sdk, bytes, &c.arm_sdk_sent);
            }
            if arm.phase() == ArmPhase::Released {
                hands.iter_mut().for_each(HandStreamer::release);
            }
            let mut s = lock(&sh.state);
            s.obs.arm_phase = arm.phase();
            s.obs.arm_weight = arm.weight();
        }
        if hand_tick.due(now, &c.missed_periods) {
            for (h, hand) in hands.iter_mut().enumerate() {
                if let Some(bytes) = hand.step(hand_tick.period) {
                    put(&pubs.hand_cmd[h], bytes, &c.hand_cmd_sent);
                }
            }
            let expired = lock(&sh.sport).expire(now);
            c.requests_unanswered.fetch_add(expired, Ordering::Relaxed);
        }
        let next = arm_tick.next.min(hand_tick.next);
        let now = Instant::now();
        if next > now {
            std::thread::park_timeout(next - now);
        }
    }
}
