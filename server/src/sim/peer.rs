//! The simulator as a Zenoh peer in real time: it plays the robot side of `zenoh-bridge-dds`.
//!
//! Publishes `rt/lowstate` (`LowState_` with CRC, `mode_machine` 5) every physics step (200 Hz;
//! the real robot sends about 500 Hz), `rt/dex3/{left,right}/state` at 100 Hz and an hg
//! `rt/sportmodestate` at 10 Hz; consumes `rt/arm_sdk` (CRC checked; weight 0 = Unitree's
//! controller holds the default pose), `rt/dex3/*/cmd` and `rt/api/sport/request` (SetVelocity is
//! applied and answered on `rt/api/sport/response` with the request's identity and code 0; other
//! api ids are answered with code 3104, "not supported here"). Incoming samples are queued by the
//! Zenoh callbacks and applied by the `sim` thread at the start of the next step, so physics runs
//! on one thread. With the camera on, the head view goes out at 30 Hz on the camera key as JPEG
//! with the image server's 12-byte header, rendered on a `sim-camera` thread
//! ([`super::camera`]).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use super::camera::{CameraPublisher, CameraPublisherStats};
use super::render::RenderError;
use super::{PHYSICS_DT, PHYSICS_PERIOD, Sim};
use crate::bridge::rpc::{API_SET_VELOCITY, parse_set_velocity};
use crate::bridge::{BridgeError, Keys};
use crate::robot::joints::Side;
use crate::robot::{
    HandCmd, LowCmd, LowState, Message, Request, Response, ResponseHeader, ResponseStatus, SportModeState,
};
use crate::stage::Stage;
use crate::sync::lock;

/// A pending episode reset: the seed, and the door when the run asked for one.
type ResetRequest = Arc<Mutex<Option<(u64, Option<super::DoorVariant>)>>>;

/// Status code for an API the simulator does not implement.
pub const CODE_UNSUPPORTED: i32 = 3104;

/// How often the simulated locomotion service publishes `rt/sportmodestate` (wall time; the
/// robot's is about 10 Hz).
const SPORT_STATE_PERIOD: Duration = Duration::from_millis(100);

#[derive(Debug, Default)]
struct Inbox {
    arm: Option<LowCmd>,
    hands: [Option<HandCmd>; 2],
    velocity: Option<([f32; 3], f32)>,
}

/// Counters of the peer.
#[derive(Debug, Default)]
pub struct PeerStats {
    /// Commands applied (arm_sdk, hands, velocity).
    pub commands: AtomicU64,
    /// Incoming samples refused (bad CDR or CRC, bad JSON).
    pub rejected: AtomicU64,
    /// Physics steps run.
    pub steps: AtomicU64,
    /// Steps that started late by more than one period.
    pub late_steps: AtomicU64,
}

/// A snapshot of what the simulator knows that the robot would not tell (for the console's
/// ground-truth recording and the oracle stage source).
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimSnapshot {
    /// Simulated time, s.
    pub time: f64,
    /// The oracle's stage.
    pub oracle_stage: Stage,
    /// Door state.
    pub door_angle: f32,
    /// Handle angle.
    pub handle_angle: f32,
    /// Latched?
    pub latched: bool,
    /// Ground truth so far.
    pub truth: super::GroundTruth,
}

/// How the peer runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerOptions {
    /// Render and publish the head camera.
    pub camera: bool,
    /// The locomotion FSM id published on `rt/sportmodestate` (500, the walking controller; tests
    /// set another to see the console refuse to drive a robot that is not walking).
    pub fsm_id: u32,
}

impl Default for PeerOptions {
    fn default() -> PeerOptions {
        PeerOptions { camera: true, fsm_id: 500 }
    }
}

/// Why the peer did not start.
#[derive(Debug, thiserror::Error)]
pub enum PeerError {
    /// Zenoh declarations or the thread.
    #[error(transparent)]
    Bridge(#[from] BridgeError),
    /// The camera's renderer.
    #[error("the simulated head camera: {0}")]
    Camera(#[from] RenderError),
}

/// A running simulator peer. Dropping it stops the `sim` thread.
pub struct SimPeer {
    stop: Arc<AtomicBool>,
    link_down: Arc<AtomicBool>,
    reset: ResetRequest,
    variant: super::DoorVariant,
    base_seed: u64,
    thread: Option<JoinHandle<()>>,
    stats: Arc<PeerStats>,
    camera_stats: Option<Arc<CameraPublisherStats>>,
    snapshot: Arc<Mutex<Option<SimSnapshot>>>,
    _subs: Vec<Subscriber<()>>,
}

impl std::fmt::Debug for SimPeer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimPeer").field("stats", &self.stats).finish_non_exhaustive()
    }
}

impl SimPeer {
    /// Starts the simulator on `session` under `keys`, in real time.
    pub fn start(session: &Session, keys: &Keys, sim: Sim, options: PeerOptions) -> Result<SimPeer, PeerError> {
        let zerr = |what: String| move |source| BridgeError::Zenoh { what, source };
        let inbox = Arc::new(Mutex::new(Inbox::default()));
        let stats = Arc::new(PeerStats::default());
        let pub_ =
            |key: &str| session.declare_publisher(key.to_owned()).wait().map_err(zerr(format!("declaring {key}")));
        let low_pub = pub_(&keys.lowstate)?;
        let hand_pubs = [pub_(&keys.hand_state[0])?, pub_(&keys.hand_state[1])?];
        let sport_state_pub = pub_(&keys.sport_state)?;
        let response_pub = pub_(&keys.sport_response)?;
        let mut camera = match options.camera {
            true => Some(CameraPublisher::start(pub_(&keys.camera)?, Duration::from_secs(20))?),
            false => None,
        };
        let camera_stats = camera.as_ref().map(CameraPublisher::stats);
        let fsm_id = options.fsm_id;

        let mut subs = Vec::new();
        {
            let (inbox, stats) = (Arc::clone(&inbox), Arc::clone(&stats));
            subs.push(
                session
                    .declare_subscriber(keys.arm_sdk.clone())
                    .callback(move |s: Sample| match LowCmd::decode_checked(&s.payload().to_bytes()) {
                        Ok(cmd) => lock(&inbox).arm = Some(cmd),
                        Err(_) => {
                            stats.rejected.fetch_add(1, Ordering::Relaxed);
                        }
                    })
                    .wait()
                    .map_err(zerr(format!("declaring {}", keys.arm_sdk)))?,
            );
        }
        for side in Side::BOTH {
            let (inbox, stats) = (Arc::clone(&inbox), Arc::clone(&stats));
            subs.push(
                session
                    .declare_subscriber(keys.hand_cmd[side.index()].clone())
                    .callback(move |s: Sample| match HandCmd::decode(&s.payload().to_bytes()) {
                        Ok(cmd) => lock(&inbox).hands[side.index()] = Some(cmd),
                        Err(_) => {
                            stats.rejected.fetch_add(1, Ordering::Relaxed);
                        }
                    })
                    .wait()
                    .map_err(zerr(format!("declaring {}", keys.hand_cmd[side.index()])))?,
            );
        }
        {
            let (inbox, stats) = (Arc::clone(&inbox), Arc::clone(&stats));
            subs.push(
                session
                    .declare_subscriber(keys.sport_request.clone())
                    .callback(move |s: Sample| {
                        let Ok(req) = Request::decode(&s.payload().to_bytes()) else {
                            stats.rejected.fetch_add(1, Ordering::Relaxed);
                            return;
                        };
                        let code = if req.header.identity.api_id == API_SET_VELOCITY {
                            match parse_set_velocity(&req.parameter) {
                                Ok(v) => {
                                    lock(&inbox).velocity = Some(v);
                                    0
                                }
                                Err(_) => {
                                    stats.rejected.fetch_add(1, Ordering::Relaxed);
                                    CODE_UNSUPPORTED
                                }
                            }
                        } else {
                            CODE_UNSUPPORTED
                        };
                        let resp = Response {
                            header: ResponseHeader { identity: req.header.identity, status: ResponseStatus { code } },
                            ..Response::default()
                        };
                        let _ = response_pub.put(resp.to_bytes()).wait();
                    })
                    .wait()
                    .map_err(zerr(format!("declaring {}", keys.sport_request)))?,
            );
        }

        let stop = Arc::new(AtomicBool::new(false));
        let link_down = Arc::new(AtomicBool::new(false));
        let reset: ResetRequest = Arc::new(Mutex::new(None));
        let (variant, base_seed) = (sim.params().variant, sim.params().seed);
        let snapshot = Arc::new(Mutex::new(None));
        let thread = {
            let (stop, stats, snapshot) = (Arc::clone(&stop), Arc::clone(&stats), Arc::clone(&snapshot));
            let link_down = Arc::clone(&link_down);
            let reset = Arc::clone(&reset);
            std::thread::Builder::new()
                .name("sim".into())
                .spawn(move || {
                    let mut sim = sim;
                    let mut state = LowState::default();
                    let mut buf = Vec::with_capacity(2092);
                    let period = PHYSICS_PERIOD;
                    let mut next = Instant::now();
                    let mut step: u64 = 0;
                    let mut next_sport_state = Instant::now();
                    while !stop.load(Ordering::Acquire) {
                        if let Some((seed, door)) = lock(&reset).take() {
                            sim = Sim::new(super::EpisodeParams::from_seed(seed, door.unwrap_or(variant)));
                            *lock(&snapshot) = None;
                        }
                        let inbox = std::mem::take(&mut *lock(&inbox));
                        if let Some(cmd) = inbox.arm {
                            sim.apply_arm_sdk(&cmd);
                            stats.commands.fetch_add(1, Ordering::Relaxed);
                        }
                        for side in Side::BOTH {
                            if let Some(cmd) = &inbox.hands[side.index()] {
                                sim.apply_hand_cmd(side, cmd);
                            }
                        }
                        if let Some((v, d)) = inbox.velocity {
                            sim.apply_velocity(v, d);
                            stats.commands.fetch_add(1, Ordering::Relaxed);
                        }
                        sim.advance(PHYSICS_DT);
                        step += 1;
                        stats.steps.fetch_add(1, Ordering::Relaxed);
                        let down = link_down.load(Ordering::Relaxed);
                        if let Some(c) = camera.as_mut().filter(|_| !down) {
                            c.offer(&sim);
                        }
                        sim.lowstate(&mut state);
                        buf.clear();
                        state.encode(&mut buf);
                        if !down {
                            let _ = low_pub.put(buf.as_slice()).wait();
                        }
                        if step.is_multiple_of(2) && !down {
                            for side in Side::BOTH {
                                let _ = hand_pubs[side.index()].put(sim.hand_state(side).to_bytes()).wait();
                            }
                        }
                        // rt/sportmodestate comes from the robot's locomotion service, a process of
                        // its own at about 10 Hz of wall time whatever the physics does: paced by the
                        // clock, not by steps, so a simulator running behind real time on loaded
                        // cores (late_steps counts that) does not look like released locomotion.
                        let now = Instant::now();
                        if now >= next_sport_state && !down {
                            let s = SportModeState { fsm_id, ..SportModeState::default() };
                            let _ = sport_state_pub.put(s.to_bytes()).wait();
                            next_sport_state = now + SPORT_STATE_PERIOD;
                        }
                        if step.is_multiple_of(20) {
                            let door = sim.door();
                            *lock(&snapshot) = Some(SimSnapshot {
                                time: sim.time(),
                                oracle_stage: sim.oracle_stage(),
                                door_angle: door.door_angle,
                                handle_angle: door.handle_angle,
                                latched: door.latched,
                                truth: sim.truth().clone(),
                            });
                        }
                        next += period;
                        let now = Instant::now();
                        if next > now {
                            std::thread::sleep(next - now);
                        } else if now - next > period {
                            stats.late_steps.fetch_add(1, Ordering::Relaxed);
                            next = now;
                        }
                    }
                })
                .map_err(|source| BridgeError::Thread { name: "sim", source })?
        };
        Ok(SimPeer {
            stop,
            link_down,
            reset,
            variant,
            base_seed,
            thread: Some(thread),
            stats,
            camera_stats,
            snapshot,
            _subs: subs,
        })
    }

    /// The hooks the console's control loop uses: oracle, ground truth, a fresh episode per run.
    pub fn hooks(&self) -> PeerHooks {
        PeerHooks { snapshot: Arc::clone(&self.snapshot), reset: Arc::clone(&self.reset), base_seed: self.base_seed }
    }

    /// The door variant episodes use.
    pub fn variant(&self) -> super::DoorVariant {
        self.variant
    }

    /// Simulates a lost link: while `down`, nothing is published (physics keeps running and
    /// commands are still applied). For testing the console's watchdogs.
    pub fn set_link_down(&self, down: bool) {
        self.link_down.store(down, Ordering::Relaxed);
    }

    /// The counters.
    pub fn stats(&self) -> &PeerStats {
        &self.stats
    }

    /// The camera's counters, when the camera is on.
    pub fn camera_stats(&self) -> Option<&CameraPublisherStats> {
        self.camera_stats.as_deref()
    }

    /// The latest ground-truth snapshot (10 Hz).
    pub fn snapshot(&self) -> Option<SimSnapshot> {
        lock(&self.snapshot).clone()
    }
}

/// [`crate::control::SimHooks`] for a running peer.
#[derive(Debug, Clone)]
pub struct PeerHooks {
    snapshot: Arc<Mutex<Option<SimSnapshot>>>,
    reset: ResetRequest,
    base_seed: u64,
}

impl crate::control::SimHooks for PeerHooks {
    fn oracle(&self) -> Option<Stage> {
        lock(&self.snapshot).as_ref().map(|s| s.oracle_stage)
    }

    fn truth(&self) -> Option<serde_json::Value> {
        lock(&self.snapshot).as_ref().and_then(|s| serde_json::to_value(&s.truth).ok())
    }

    fn reset(&self, seed: u64, door: Option<crate::protocol::Door>) {
        *lock(&self.reset) = Some((seed, door.map(super::DoorVariant::from)));
    }

    fn base_seed(&self) -> u64 {
        self.base_seed
    }
}

impl Drop for SimPeer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
