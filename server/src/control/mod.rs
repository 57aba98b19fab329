//! The 30 Hz control loop and the run controller, on their own named `control` thread.
//!
//! | module | owns |
//! | --- | --- |
//! | [`safety`] | the safety filter (limits, step and velocity bounds) and the watchdog timeouts |
//! | [`actions`] | model state/action names ⇄ the bridge's observation and command |
//! | [`event_log`] | every control event as one log line (a task on the runtime, not the control thread) |
//! | [`inference`] | the `inference` thread that runs the policy off the control thread |
//! | [`run`] | stage sources: operator, sequence programs, oracle, constant, random |
//!
//! Each tick: drain client inputs (bounded, non-blocking), observe the robot and the camera, run
//! the watchdogs, step the run state machine (idle → arming → running ⇄ paused → finished →
//! releasing → idle), hand a new observation to the inference thread when the scheduler wants a
//! chunk and the worker is free, take this tick's action from the scheduler, pass it through the
//! safety filter and command the bridge; then publish telemetry into bounded broadcast channels
//! (a slow consumer loses messages, counted on its side) and, at 5 Hz, the status snapshot.
//! Nothing here waits on a socket, a browser or the disk. Abort does not even wait for the tick:
//! [`ControlHandle::abort`] stops the robot from the caller's thread (non-blocking) and the loop
//! ends the run on its next tick.

pub mod actions;
pub mod event_log;
pub mod inference;
pub mod run;
pub mod safety;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use stageact_policy::{ActionScheduler, Contract, Policy, SchedulerConfig};
use tokio::sync::{broadcast, oneshot};

use self::actions::{ActionMap, hold_measured};
use self::inference::Inference;
use self::run::StageSource;
use self::safety::{SafetyConfig, SafetyFilter};
use crate::bridge::{ArmPhase, BridgeStats, Command, Observation, Robot};
use crate::camera::CameraFeed;
use crate::protocol::{ClientMessage, Event, EventKind, RunEnd, RunState, StageSourceKind};
pub use crate::protocol::{MAX_ACTION, Outcome, Tick};
use crate::record::recorder::{Record, RecorderStatus, RecorderTx, RunStart, TickRecord};
use crate::stage::Stage;
use crate::sync::lock;

/// Client identity, assigned by the server.
pub type ClientId = u64;

/// What only the simulator can offer the loop: the stage oracle, the ground truth, and a fresh
/// episode per run.
pub trait SimHooks: Send {
    /// The stage a human would prompt now (None until known).
    fn oracle(&self) -> Option<Stage>;
    /// The episode's ground truth so far, as JSON.
    fn truth(&self) -> Option<serde_json::Value>;
    /// Starts a new episode with `seed` and, if given, this door instead of the simulator's own
    /// choice (applied by the simulator at its next step).
    fn reset(&self, seed: u64, door: Option<crate::protocol::Door>);
    /// The seed of the loop's first episode; its k-th run gets seed + k − 1.
    fn base_seed(&self) -> u64;
}

/// Boxed [`SimHooks`].
pub type BoxedSimHooks = Box<dyn SimHooks>;

/// Actions from a demonstrator instead of the policy: the simulator's scripted expert, which
/// drives runs whose stage source is `expert` (`stageact demos`). Its commands go through the
/// same safety filter and robot interface as the policy's, and each tick records its label.
pub trait Demonstrator: Send {
    /// A new episode with `seed` starts (the simulator was just reset).
    fn reset(&mut self, seed: u64);
    /// This tick's demonstration, `dt` seconds after the last.
    fn act(&mut self, dt: f32) -> Demonstration;
}

/// One tick of a demonstration.
#[derive(Debug, Clone, Copy)]
pub struct Demonstration {
    /// The demonstrator's own stage label.
    pub stage: Stage,
    /// What the demonstrator wants: the action recorded for training.
    pub label: Command,
    /// What is sent to the robot: the label, plus any perturbation the demonstrator injects to
    /// make its data cover recovery (DART-style), before the safety filter.
    pub applied: Command,
}

/// How long after asking the simulator for a new episode the loop engages (the state stream is
/// 200 Hz, so the measured pose is the new episode's by then).
const RESET_SETTLE: Duration = Duration::from_millis(60);

/// What the loop needs to know at start.
#[derive(Debug, Clone)]
pub struct LoopConfig {
    /// Control rate, Hz (the model's).
    pub hz: f64,
    /// Limits and watchdogs.
    pub safety: SafetyConfig,
    /// How chunks become actions.
    pub scheduler: SchedulerConfig,
    /// Input queue capacity.
    pub queue: usize,
    /// Where runs are recorded (None: not recorded).
    pub recorder: Option<RecorderTx>,
    /// The first run's id (the recorder continues after the runs on disk).
    pub first_run_id: u64,
    /// The model's name as the server lists it (default: its file's stem).
    pub model_name: Option<String>,
}

impl LoopConfig {
    /// Defaults for a model's contract: its rate, and the scheduler it suggests
    /// (`stageact.scheduler`) if it suggests one that parses, else ACT's temporal ensembling.
    pub fn for_contract(c: &Contract) -> LoopConfig {
        LoopConfig {
            hz: c.control_hz,
            safety: SafetyConfig::default(),
            scheduler: c
                .scheduler
                .as_ref()
                .and_then(|v| serde_json::from_value::<SchedulerConfig>(v.clone()).ok())
                .unwrap_or_default(),
            queue: 256,
            recorder: None,
            first_run_id: 1,
            model_name: None,
        }
    }
}

/// One client input for the loop.
#[derive(Debug)]
pub enum Input {
    /// A protocol message.
    Message {
        /// Who sent it.
        client: ClientId,
        /// Their display name.
        name: String,
        /// The message.
        msg: ClientMessage,
        /// Where to say whether it was accepted.
        reply: Option<oneshot::Sender<Result<(), String>>>,
    },
    /// A client went away (its lease, if any, is released).
    Disconnected(ClientId),
    /// `select_model` with the model already loaded (loading takes longer than a tick, so the
    /// server does it first): swapped in if `client` holds the lease and no run is in progress.
    SwapModel {
        /// Who asked.
        client: ClientId,
        /// Their display name.
        name: String,
        /// The model, loaded.
        model: Box<crate::catalog::Loaded>,
        /// Where to say whether it was swapped in.
        reply: Option<oneshot::Sender<Result<(), String>>>,
    },
}

/// The model the loop runs now, as the server describes it (`hello`, `/api/model`).
#[derive(Debug, Clone)]
pub struct CurrentModel {
    /// Its catalogue name.
    pub name: String,
    /// Where it came from (`bundled:…` or a path).
    pub path: String,
    /// Its contract.
    pub contract: Contract,
    /// Counts the switches (0: the model the console started with).
    pub version: u64,
}

/// The run part of the status.
#[derive(Debug, Clone, Serialize)]
pub struct RunStatus {
    /// Run id.
    pub id: u64,
    /// State.
    pub state: RunState,
    /// Stage.
    pub stage: Stage,
    /// Seconds since start (until it finished, for a finished run).
    pub elapsed_s: f64,
    /// The stage source.
    pub stage_source: StageSourceKind,
    /// How it ended, once it has.
    pub end: Option<RunEnd>,
    /// The operator's mark, if given.
    pub outcome: Option<Outcome>,
    /// Simulator only: the episode seed.
    pub episode_seed: Option<u64>,
    /// Simulator only: the ground truth when the run finished (beside the operator's mark).
    pub truth: Option<serde_json::Value>,
}

impl Outcome {
    /// The mark in words for the `outcome` event: `success`, `failed at S3`, `failed`, then
    /// `: note` when there is one.
    pub fn detail(&self) -> String {
        let verdict = match (self.success, self.failed_stage) {
            (true, _) => "success".to_owned(),
            (false, Some(s)) => format!("failed at {s}"),
            (false, None) => "failed".to_owned(),
        };
        if self.note.is_empty() { verdict } else { format!("{verdict}: {}", self.note) }
    }
}

/// Loop health.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct LoopHealth {
    /// Control rate, Hz.
    pub hz: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks skipped because the loop woke more than a period late.
    pub overruns: u64,
    /// Largest lateness seen, ms.
    pub max_lateness_ms: f64,
    /// Work per tick (everything but waiting), last and max, ms.
    pub tick_ms: f64,
    /// The largest tick work so far, ms.
    pub max_tick_ms: f64,
    /// Median and 99th percentile of tick work over the last 1024 ticks, ms.
    pub tick_p50_ms: f64,
    /// See `tick_p50_ms`.
    pub tick_p99_ms: f64,
    /// The same over the control thread's own CPU time per tick: the console's work without the
    /// time other threads held the core (wall-clock work minus preemption), ms.
    pub tick_cpu_p50_ms: f64,
    /// See `tick_cpu_p50_ms`.
    pub tick_cpu_p99_ms: f64,
    /// Last inference, ms.
    pub inference_ms: f64,
    /// Ticks with no action from the scheduler while running.
    pub starved: u64,
    /// Chunks refused (stale or computed for another stage).
    pub chunks_refused: u64,
    /// Inference results dropped because their observation was of an earlier run (in flight when
    /// it ended).
    pub stale_results_dropped: u64,
    /// Inputs refused because the queue was full.
    pub inputs_dropped: u64,
}

/// Stream ages.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StreamHealth {
    /// `rt/lowstate` age, ms (None: never received).
    pub lowstate_age_ms: Option<f64>,
    /// Camera frame age, ms.
    pub camera_age_ms: Option<f64>,
    /// The latest camera frame's head image, width and height (what the policy gets: one eye, or
    /// the whole binocular head for a model that cuts both eyes itself).
    pub camera_size: Option<[usize; 2]>,
    /// The whole received frame, width and height (wider when wrist cameras are appended).
    pub camera_source_size: Option<[usize; 2]>,
    /// arm_sdk phase.
    pub arm_phase: ArmPhase,
    /// arm_sdk weight.
    pub arm_weight: f32,
    /// The locomotion FSM from `rt/sportmodestate`: id and mode (None: none received).
    pub fsm_id: Option<u32>,
    /// The FSM's mode.
    pub fsm_mode: Option<u32>,
    /// `rt/sportmodestate` age, ms.
    pub sport_state_age_ms: Option<f64>,
    /// Why the locomotion state rules out a run (None: walking with arm control).
    pub locomotion_refusal: Option<String>,
}

/// What `status` carries (the server adds `you` and `viewers`).
#[derive(Debug, Clone, Serialize)]
pub struct Status {
    /// The current or last run.
    pub run: Option<RunStatus>,
    /// Who holds the control lease: (client id, name).
    pub holder: Option<(ClientId, String)>,
    /// The loop.
    pub control_loop: LoopHealth,
    /// The streams.
    pub streams: StreamHealth,
    /// The bridge's counters.
    pub bridge: BridgeStats,
    /// The recorder (None: runs are not recorded).
    pub recorder: Option<RecorderStatus>,
}

/// Why a client message did not take effect: the one error of the command path, for the
/// WebSocket's `error` replies and REST's status codes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    /// The loop's bounded input queue is full (a burst beyond what the loop drains per tick).
    #[error("the control loop's input queue is full; try again")]
    QueueFull,
    /// The loop has stopped (the console is shutting down).
    #[error("the control loop has stopped")]
    Stopped,
    /// The loop did not answer in time.
    #[error("the control loop did not answer within 1 s")]
    Timeout,
    /// The loop refused the message, with its reason (not the holder, no fresh state, …).
    #[error("{0}")]
    Refused(String),
}

impl CommandError {
    /// The HTTP status a REST caller gets: 503 (queue full, loop stopped: try again later), 504
    /// (no answer in time), 409 (refused, with the reason).
    pub fn http_status(&self) -> u16 {
        match self {
            CommandError::QueueFull | CommandError::Stopped => 503,
            CommandError::Timeout => 504,
            CommandError::Refused(_) => 409,
        }
    }
}

/// The loop's outputs other threads read.
#[derive(Debug)]
pub struct Outputs {
    /// Tick telemetry (30 Hz).
    pub ticks: broadcast::Sender<Tick>,
    /// Events.
    pub events: broadcast::Sender<Event>,
    /// The status snapshot (refreshed at 5 Hz).
    pub status: Mutex<Status>,
    /// Inputs dropped because the queue was full.
    pub inputs_dropped: AtomicU64,
    /// When the server started (the `t` origin).
    pub epoch: Instant,
    /// The same moment on the wall clock, seconds since the Unix epoch.
    pub epoch_unix: f64,
    /// The model the loop runs (replaced on `select_model`).
    pub model: Mutex<Arc<CurrentModel>>,
}

impl Outputs {
    /// The model the loop runs now.
    pub fn model(&self) -> Arc<CurrentModel> {
        Arc::clone(&lock(&self.model))
    }
}

/// The handle the server holds.
pub struct ControlHandle {
    tx: SyncSender<Input>,
    robot: Arc<dyn Robot>,
    outputs: Arc<Outputs>,
    stop: Arc<AtomicBool>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

impl std::fmt::Debug for ControlHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlHandle").finish_non_exhaustive()
    }
}

impl ControlHandle {
    /// Hands an input to the loop without waiting; a full queue refuses it (counted).
    pub fn send(&self, input: Input) -> Result<(), CommandError> {
        match self.tx.try_send(input) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.outputs.inputs_dropped.fetch_add(1, Ordering::Relaxed);
                Err(CommandError::QueueFull)
            }
            Err(TrySendError::Disconnected(_)) => Err(CommandError::Stopped),
        }
    }

    /// Abort from any client: stops the robot at once from this thread (non-blocking: velocity 0 +
    /// StopMove, arms hold their measured position), then lets the loop end the run.
    pub fn abort(&self, client: ClientId, name: &str) -> Result<(), CommandError> {
        self.robot.stop();
        self.send(Input::Message { client, name: name.to_owned(), msg: ClientMessage::Abort, reply: None })
    }

    /// The outputs.
    pub fn outputs(&self) -> &Arc<Outputs> {
        &self.outputs
    }
}

impl ControlHandle {
    /// Stops the loop and waits for it: a run in progress ends as aborted by `shutdown`, its end
    /// handed to the recorder; the robot is stopped. Idempotent; dropping the handle does it too.
    pub fn shutdown(&self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = lock(&self.thread).take() {
            let _ = t.join();
        }
        self.robot.stop();
    }
}

impl Drop for ControlHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

struct ActiveRun {
    id: u64,
    state: RunState,
    stage: Stage,
    source: StageSource,
    started: Instant,
    /// The tick it started on: an inference of an earlier observation belongs to an earlier run.
    first_tick: u64,
    /// When it finished (its clock stops there).
    ended: Option<Instant>,
    end: Option<RunEnd>,
    outcome: Option<Outcome>,
    arming_since: Instant,
    needs_reset: bool,
    /// Simulator: engage once the new episode's state has arrived.
    engage_pending: bool,
    episode_seed: Option<u64>,
    truth: Option<serde_json::Value>,
}

struct Loop {
    /// Driven by [`Lockstep`]: wait for a requested chunk instead of acting without it, and hand
    /// every record to the recorder (waiting for room, never dropping: nothing is late on a virtual
    /// clock), camera frames included.
    lockstep: bool,
    /// Drives `expert` runs instead of the policy (lockstep only).
    demonstrator: Option<Box<dyn Demonstrator>>,
    /// The last camera frame handed to the recorder (lockstep).
    recorded_frame: Option<u64>,
    cfg: LoopConfig,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
    outputs: Arc<Outputs>,
    rx: Receiver<Input>,
    contract: Contract,
    map: ActionMap,
    inference: Inference,
    scheduler: ActionScheduler,
    safety: SafetyFilter,
    obs: Observation,
    qpos: Vec<f32>,
    stage_vec: Vec<f32>,
    run: Option<ActiveRun>,
    next_run_id: u64,
    holder: Option<(ClientId, String)>,
    heartbeat: Instant,
    /// The bridge's remote-stop count last seen ([`Observation::remote_stops`]).
    remote_stops_seen: u64,
    /// The bridge's count of refused SetVelocity requests last seen.
    velocity_refusals_seen: u64,
    tick: u64,
    health: LoopHealth,
    last_velocity: [f32; 3],
    /// Tick work of the last `WORK_WINDOW` ticks, ms (a ring), and a scratch copy for percentiles.
    work: Box<[f64; WORK_WINDOW]>,
    work_sorted: Box<[f64; WORK_WINDOW]>,
    /// The same for the thread's CPU time per tick.
    work_cpu: Box<[f64; WORK_WINDOW]>,
    /// Run starts, ends and marks the recorder's full queue refused, retried in order each tick
    /// (empty, and never allocating, unless the queue was full).
    pending: std::collections::VecDeque<Record>,
    /// After a `select_model`: what the recorder writes about the model (until then, the one in
    /// its configuration).
    model_info: Option<crate::record::store::ModelInfo>,
}

/// The oldest `rt/sportmodestate` (published at about 10 Hz) a run starts or goes on with.
const LOCOMOTION_STATE_TIMEOUT: Duration = Duration::from_secs(1);

/// Ticks the work percentiles cover.
const WORK_WINDOW: usize = 1024;

/// Starts the control loop on its `control` thread.
pub fn start(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
) -> Result<ControlHandle, String> {
    let (mut l, tx, outputs) = build(cfg, policy, Arc::clone(&robot), camera, sim, false)?;
    let stop = Arc::new(AtomicBool::new(false));
    let thread = {
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("control".into())
            .spawn(move || l.run_realtime(&stop))
            .map_err(|e| format!("starting the control thread: {e}"))?
    };
    Ok(ControlHandle { tx, robot, outputs, stop, thread: Mutex::new(Some(thread)) })
}

/// The control loop driven tick by tick on the caller's thread, on a virtual clock: each
/// [`step`](Lockstep::step) is one control period later, and a chunk the scheduler asks for is
/// computed before the tick goes on (so the run does not depend on how fast the machine is).
/// For `stageact eval` and tests; the loop's logic — stage sources, scheduler, safety filter,
/// watchdogs, events — is the same code the real-time thread runs. There is no operator, so the
/// heartbeat watchdog is kept satisfied.
pub struct Lockstep {
    l: Loop,
    now: Instant,
    period: Duration,
}

impl std::fmt::Debug for Lockstep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lockstep").field("tick", &self.l.tick).finish_non_exhaustive()
    }
}

/// The client id lockstep messages come from.
pub const LOCKSTEP_CLIENT: ClientId = u64::MAX;

/// Builds a [`Lockstep`] loop.
pub fn lockstep(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
) -> Result<Lockstep, String> {
    let period = Duration::try_from_secs_f64(1.0 / cfg.hz).map_err(|e| format!("control rate: {e}"))?;
    let (mut l, _tx, outputs) = build(cfg, policy, robot, camera, sim, true)?;
    l.holder = Some((LOCKSTEP_CLIENT, "eval".into()));
    Ok(Lockstep { l, now: outputs.epoch, period })
}

/// [`lockstep`] with a demonstrator for runs whose stage source is `expert`.
pub fn lockstep_with_demonstrator(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
    demonstrator: Box<dyn Demonstrator>,
) -> Result<Lockstep, String> {
    let mut l = lockstep(cfg, policy, robot, camera, sim)?;
    l.l.demonstrator = Some(demonstrator);
    Ok(l)
}

impl Lockstep {
    /// One control tick, one period after the last.
    pub fn step(&mut self) {
        self.now += self.period;
        self.l.heartbeat = self.now;
        self.l.step(self.now, 0.0);
    }

    /// A client message from the driver (which holds the lease).
    pub fn message(&mut self, msg: ClientMessage) -> Result<(), String> {
        let now = self.now;
        self.l.message(now, LOCKSTEP_CLIENT, "eval", msg)
    }

    /// The status now.
    pub fn status(&mut self) -> Status {
        let camera_age = self.l.camera_age(self.now);
        self.l.publish_status(self.now, camera_age);
        status(&self.l.outputs)
    }

    /// The outputs (subscribe to ticks and events before stepping).
    pub fn outputs(&self) -> &Arc<Outputs> {
        &self.l.outputs
    }

    /// Virtual seconds since the loop's epoch.
    pub fn time(&self) -> f64 {
        self.l.t(self.now)
    }

    /// The virtual clock's present, as the instant the loop stamps this tick with (a frame
    /// published for the next tick is received at this time).
    pub fn now(&self) -> Instant {
        self.now
    }
}

type Built = (Loop, SyncSender<Input>, Arc<Outputs>);

fn build(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
    lockstep: bool,
) -> Result<Built, String> {
    cfg.safety.validate()?;
    if !(cfg.hz > 0.0 && cfg.hz <= 1000.0) {
        return Err(format!("control rate: expected 0 < Hz ≤ 1000, found {}", cfg.hz));
    }
    let contract = policy.contract().clone();
    if contract.action_dim > MAX_ACTION {
        return Err(format!("model action_dim {}: at most {MAX_ACTION} supported", contract.action_dim));
    }
    let map = ActionMap::new(&contract).map_err(|e| format!("model {}: {e}", policy.path().display()))?;
    let scheduler =
        ActionScheduler::new(cfg.scheduler, contract.chunk_size, contract.action_dim).map_err(|e| e.to_string())?;
    let current = CurrentModel {
        name: cfg.model_name.clone().unwrap_or_else(|| {
            policy
                .path()
                .file_stem()
                .map_or_else(String::new, |s| s.to_string_lossy().trim_start_matches("bundled:").to_owned())
        }),
        path: policy.path().display().to_string(),
        contract: contract.clone(),
        version: 0,
    };
    let inference = Inference::start(policy).map_err(|e| format!("starting the inference thread: {e}"))?;
    let (tx, rx) = std::sync::mpsc::sync_channel(cfg.queue);
    let outputs = Arc::new(Outputs {
        ticks: broadcast::channel(64).0,
        events: broadcast::channel(256).0,
        status: Mutex::new(Status {
            run: None,
            holder: None,
            control_loop: LoopHealth { hz: cfg.hz, ..LoopHealth::default() },
            streams: StreamHealth::default(),
            bridge: robot.stats(),
            recorder: None,
        }),
        inputs_dropped: AtomicU64::new(0),
        epoch: Instant::now(),
        epoch_unix: crate::record::store::unix_now(),
        model: Mutex::new(Arc::new(current)),
    });
    let first_run_id = cfg.first_run_id.max(1);
    let l = Loop {
        lockstep,
        demonstrator: None,
        recorded_frame: None,
        safety: SafetyFilter::new(cfg.safety, Command::default()),
        health: LoopHealth { hz: cfg.hz, ..LoopHealth::default() },
        cfg,
        robot,
        camera,
        sim,
        outputs: Arc::clone(&outputs),
        rx,
        qpos: vec![0.0; contract.state_dim],
        stage_vec: vec![0.0; contract.num_stages],
        contract,
        map,
        inference,
        scheduler,
        obs: Observation::default(),
        run: None,
        next_run_id: first_run_id,
        holder: None,
        heartbeat: Instant::now(),
        remote_stops_seen: 0,
        velocity_refusals_seen: 0,
        tick: 0,
        last_velocity: [0.0; 3],
        work: Box::new([0.0; WORK_WINDOW]),
        work_sorted: Box::new([0.0; WORK_WINDOW]),
        work_cpu: Box::new([0.0; WORK_WINDOW]),
        pending: std::collections::VecDeque::new(),
        model_info: None,
    };
    Ok((l, tx, outputs))
}

/// Median and 99th percentile of `values` (not empty), sorted in the preallocated `scratch`.
fn p50_p99(values: &[f64], scratch: &mut [f64]) -> (f64, f64) {
    let n = values.len();
    scratch.copy_from_slice(values);
    scratch.sort_unstable_by(f64::total_cmp);
    (scratch[n / 2], scratch[(n * 99 / 100).min(n - 1)])
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl Loop {
    fn run_realtime(&mut self, stop: &AtomicBool) {
        // `start` checked 0 < hz ≤ 1000.
        let period = Duration::try_from_secs_f64(1.0 / self.cfg.hz).unwrap_or(Duration::from_millis(33));
        let mut next = Instant::now();
        while !stop.load(Ordering::Acquire) {
            let now = Instant::now();
            if now < next {
                std::thread::sleep(next - now);
            }
            let woke = Instant::now();
            let lateness = woke.saturating_duration_since(next);
            if lateness > period {
                // Too late for this slot: skip to the next one instead of bursting.
                let missed = (lateness.as_secs_f64() / period.as_secs_f64()) as u64;
                self.health.overruns += missed;
                next += period * missed as u32;
            }
            self.health.max_lateness_ms = self.health.max_lateness_ms.max(ms(lateness));
            let cpu = cpu_time::ThreadTime::try_now().ok();
            self.step(woke, ms(lateness.min(period)));
            let work = woke.elapsed();
            if let Some(cpu) = cpu.and_then(|c| c.try_elapsed().ok()) {
                self.work_cpu[(self.tick as usize) % WORK_WINDOW] = ms(cpu);
            }
            self.health.tick_ms = ms(work);
            self.health.max_tick_ms = self.health.max_tick_ms.max(ms(work));
            self.work[(self.tick as usize) % WORK_WINDOW] = ms(work);
            next += period;
        }
        // The console is shutting down (a signal, or the handle dropped): a run in progress ends
        // as aborted by `shutdown` — the robot stopped, its end recorded — so that its recording
        // is finished as complete rather than left for crash recovery.
        if self.run.as_ref().is_some_and(|r| r.state.in_progress()) {
            self.abort(Instant::now(), "shutdown", "the console is shutting down".into());
            let until = Instant::now() + Duration::from_millis(500);
            while !self.pending.is_empty() && Instant::now() < until {
                self.retry_control();
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }

    /// The camera frame's age at `now`: on the wall clock in real time; in lockstep on the
    /// virtual clock, against which lockstep frames are stamped (the wall clock says nothing there:
    /// a slow machine would fault every episode).
    fn camera_age(&self, now: Instant) -> Option<Duration> {
        let camera = self.camera.as_ref()?;
        if self.lockstep { camera.latest().map(|f| now.saturating_duration_since(f.received)) } else { camera.age() }
    }

    /// The last inference's duration in ticks (at least 1): how far ahead to ask for a chunk.
    fn latency_ticks(&self) -> usize {
        (self.health.inference_ms * self.cfg.hz / 1000.0).ceil().max(1.0) as usize
    }

    fn t(&self, now: Instant) -> f64 {
        now.saturating_duration_since(self.outputs.epoch).as_secs_f64()
    }

    fn event(&self, now: Instant, kind: EventKind, previous: Option<Stage>, source: &str, detail: String) {
        let e = Event {
            kind,
            t: self.t(now),
            tick: self.tick,
            run: self.run.as_ref().map(|r| r.id),
            stage: self.run.as_ref().map(|r| r.stage),
            previous,
            source: source.to_owned(),
            detail,
        };
        if e.run.is_some() {
            self.record(Record::Event(e.clone()));
        }
        let _ = self.outputs.events.send(e);
    }

    /// Hands a record to the recorder: without waiting in real time (a full queue drops it,
    /// counted), waiting for room in lockstep.
    fn record(&self, r: Record) {
        if let Some(rec) = &self.cfg.recorder {
            if self.lockstep { rec.send_wait(r) } else { rec.send(r) }
        }
    }

    /// One control tick at `now`.
    fn step(&mut self, now: Instant, lateness_ms: f64) {
        self.tick += 1;
        self.health.ticks += 1;
        for _ in 0..64 {
            match self.rx.try_recv() {
                Ok(input) => self.input(now, input),
                Err(_) => break,
            }
        }
        self.robot.observe(&mut self.obs);
        let frame = self.camera.as_ref().and_then(|c| c.latest());
        let camera_age = self.camera_age(now);
        self.watchdogs(now, camera_age);
        self.advance_state(now);

        // In lockstep the recorder has no camera of its own: every new frame goes through its
        // queue, so a run's recording holds each frame a tick saw.
        if self.lockstep
            && let Some(f) = &frame
            && self.run.as_ref().is_some_and(|r| r.state.in_progress())
            && self.recorded_frame != Some(f.frame_id)
        {
            self.recorded_frame = Some(f.frame_id);
            self.record(Record::Frame(Arc::clone(f)));
        }

        let mut action_len = 0;
        let mut action = [0.0f32; MAX_ACTION];
        let demonstrating = self.demonstrator.is_some()
            && self
                .run
                .as_ref()
                .is_some_and(|r| r.state == RunState::Running && r.source.kind() == StageSourceKind::Expert);
        if demonstrating && let Some(d) = self.demonstrator.as_mut() {
            let demo = d.act((1.0 / self.cfg.hz) as f32);
            if self.run.as_ref().is_some_and(|r| r.stage != demo.stage) {
                self.change_stage(now, demo.stage, "expert");
            }
            action_len = self.contract.action_dim;
            self.map.fill_action(&demo.label, &mut action[..action_len]);
            let mut cmd = demo.applied;
            match self.safety.apply(&mut cmd) {
                Ok(_) => {
                    self.robot.command(&cmd);
                    self.last_velocity = cmd.velocity;
                }
                Err(e) => self.abort(now, "safety", format!("the demonstrator's action: {e}")),
            }
        } else if let Some(run) = &self.run
            && run.state == RunState::Running
        {
            self.take_inference(now);
            // (Not after the result just taken ended the run: its request would be the next
            // run's first result.)
            if let Some(f) = &frame
                && self.run.as_ref().is_some_and(|r| r.state == RunState::Running)
                && !self.inference.busy()
                && self.scheduler.wants_chunk(self.tick, self.latency_ticks())
            {
                self.map.fill_state(&self.obs, &mut self.qpos);
                let reset = self.run.as_mut().is_some_and(|r| std::mem::take(&mut r.needs_reset));
                let ticket = self.scheduler.ticket(self.tick);
                self.inference.submit(Some(ticket), self.tick, f, &self.qpos, &self.stage_vec, reset);
                if self.lockstep {
                    self.inference.wait(Duration::from_secs(60));
                    self.take_inference(now);
                }
            }
            match self.scheduler.next(self.tick) {
                Some(a) => {
                    action_len = a.len();
                    action[..action_len].copy_from_slice(a);
                    let mut cmd = self.safety.hold();
                    self.map.apply(a, &mut cmd);
                    match self.safety.apply(&mut cmd) {
                        Ok(_) => {
                            self.robot.command(&cmd);
                            self.last_velocity = cmd.velocity;
                        }
                        Err(e) => self.abort(now, "safety", format!("the policy's action: {e}")),
                    }
                }
                None => {
                    self.health.starved += 1;
                    let hold = self.safety.hold();
                    self.robot.command(&hold);
                    self.last_velocity = hold.velocity;
                }
            }
        } else if let Some(run) = &self.run
            && matches!(run.state, RunState::Paused | RunState::Arming)
        {
            let hold = self.safety.hold();
            self.robot.command(&hold);
            self.last_velocity = [0.0; 3];
            // Results arriving while paused are stale by resume; drain them.
            let _ = self.inference.poll();
        } else {
            self.last_velocity = [0.0; 3];
        }

        self.retry_control();
        let active = self.run.as_ref().filter(|r| r.state != RunState::Idle);
        let tick = Tick {
            tick: self.tick,
            t: self.t(now),
            run: active.map(|r| r.id),
            state: active.map_or(RunState::Idle, |r| r.state),
            stage: active.map(|r| r.stage),
            q: self.obs.body_q,
            action,
            action_len,
            frame: frame.as_ref().map(|f| f.frame_id),
            velocity: self.last_velocity,
            inference_ms: self.health.inference_ms,
            lateness_ms,
        };
        if self.cfg.recorder.is_some() {
            if active.is_some_and(|r| r.state.in_progress()) {
                self.map.fill_state(&self.obs, &mut self.qpos);
                let mut state = [0.0f32; MAX_ACTION];
                let n = self.qpos.len().min(MAX_ACTION);
                state[..n].copy_from_slice(&self.qpos[..n]);
                self.record(Record::Tick(TickRecord {
                    tick,
                    state,
                    state_len: n,
                    dq: self.obs.body_dq,
                    tau: self.obs.body_tau,
                    hand_q: self.obs.hand_q,
                }));
            }
            if let Some(fault) = self.cfg.recorder.as_ref().and_then(RecorderTx::take_fault) {
                self.event(now, EventKind::RecordingFault, None, "recorder", fault);
            }
        }
        let _ = self.outputs.ticks.send(tick);
        if self.tick.is_multiple_of((self.cfg.hz / 5.0).round().max(1.0) as u64) {
            self.publish_status(now, camera_age);
        }
    }

    fn publish_status(&mut self, now: Instant, camera_age: Option<Duration>) {
        let n = (self.tick as usize).min(WORK_WINDOW);
        if n > 0 {
            (self.health.tick_p50_ms, self.health.tick_p99_ms) = p50_p99(&self.work[..n], &mut self.work_sorted[..n]);
            (self.health.tick_cpu_p50_ms, self.health.tick_cpu_p99_ms) =
                p50_p99(&self.work_cpu[..n], &mut self.work_sorted[..n]);
        }
        let stats = self.scheduler.stats();
        self.health.chunks_refused = stats.chunks_stale + stats.chunks_other_stage;
        self.health.inputs_dropped = self.outputs.inputs_dropped.load(Ordering::Relaxed);
        let run = self.run.as_ref().map(|r| RunStatus {
            id: r.id,
            state: r.state,
            stage: r.stage,
            elapsed_s: r.ended.unwrap_or(now).saturating_duration_since(r.started).as_secs_f64(),
            stage_source: r.source.kind(),
            end: r.end.clone(),
            outcome: r.outcome.clone(),
            episode_seed: r.episode_seed,
            truth: r.truth.clone(),
        });
        let frame = self.camera.as_ref().and_then(|c| c.latest());
        let streams = StreamHealth {
            lowstate_age_ms: self.obs.lowstate_age.map(ms),
            camera_age_ms: camera_age.map(ms),
            camera_size: frame.as_ref().map(|f| [f.width, f.height]),
            camera_source_size: frame.as_ref().map(|f| [f.source_size.0, f.source_size.1]),
            arm_phase: self.obs.arm_phase,
            arm_weight: self.obs.arm_weight,
            fsm_id: self.obs.fsm.map(|f| f.0),
            fsm_mode: self.obs.fsm.map(|f| f.1),
            sport_state_age_ms: self.obs.sport_state_age.map(ms),
            locomotion_refusal: crate::bridge::locomotion_refusal(&self.obs, LOCOMOTION_STATE_TIMEOUT),
        };
        // Never wait for a reader: skip this refresh if the snapshot is being copied.
        if let Ok(mut s) = self.outputs.status.try_lock() {
            s.run = run;
            s.holder.clone_from(&self.holder);
            s.control_loop = self.health;
            s.streams = streams;
            s.bridge = self.robot.stats();
            if let Some(r) = self.cfg.recorder.as_ref().and_then(RecorderTx::status) {
                s.recorder = Some(r);
            }
        }
    }

    fn take_inference(&mut self, now: Instant) {
        let Some(o) = self.inference.poll() else { return };
        self.health.inference_ms = ms(o.elapsed);
        // A result of an earlier run's observation (in flight when it ended) says nothing about
        // this one: neither its chunk nor its error is this run's.
        if self.run.as_ref().is_some_and(|r| o.tick < r.first_tick) {
            self.health.stale_results_dropped += 1;
            return;
        }
        match &o.error {
            Some((msg, true)) => {
                let msg = msg.clone();
                self.abort(now, "safety", format!("the model's output: {msg}"));
            }
            Some((msg, false)) => {
                let msg = msg.clone();
                self.fault(now, format!("inference failed: {msg}"));
            }
            None => {
                // Refused chunks are counted by the scheduler (`chunks_refused` in the status).
                if let Some(ticket) = o.ticket {
                    let result = match self.scheduler.insert(&o.chunk, ticket, self.tick) {
                        stageact_policy::Inserted::Accepted { .. } => "used",
                        stageact_policy::Inserted::Stale => "stale",
                        stageact_policy::Inserted::OtherStage => "other_stage",
                    };
                    if self.cfg.recorder.is_some() {
                        let inference_ms = ms(o.elapsed);
                        let t = self.t(now);
                        self.record(Record::Chunk {
                            tick: self.tick,
                            t,
                            obs_tick: ticket.obs_tick,
                            inference_ms,
                            result,
                        });
                    }
                }
            }
        }
    }

    /// Why the robot state or the camera is too old to act on, if one is: what the watchdogs
    /// fault a run for and what `start` refuses for.
    fn stale_stream(&self, camera_age: Option<Duration>) -> Option<String> {
        let s = self.cfg.safety;
        match self.obs.lowstate_age {
            None => return Some("no robot state".into()),
            Some(a) if a > s.state_timeout => {
                return Some(format!("robot state is {:.0} ms old (limit {:.0} ms)", ms(a), ms(s.state_timeout)));
            }
            _ => {}
        }
        if let Some(why) = crate::bridge::locomotion_refusal(&self.obs, LOCOMOTION_STATE_TIMEOUT) {
            return Some(why);
        }
        let camera = self.camera.as_ref()?;
        match camera_age {
            None => Some(format!("no camera frame ({})", camera.name())),
            Some(a) if a > s.camera_timeout => Some(format!(
                "camera frame is {:.0} ms old (limit {:.0} ms, {})",
                ms(a),
                ms(s.camera_timeout),
                camera.name()
            )),
            _ => None,
        }
    }

    /// Why the camera's frames cannot feed this model, if they cannot: a model that takes the
    /// eyes of a binocular head (`stageact.image.views`) needs frames wider than 2:1.
    fn camera_mismatch(&self) -> Option<String> {
        let views = &self.contract.image.views;
        if !views.iter().any(|v| v.is_eye()) {
            return None;
        }
        let frame = self.camera.as_ref()?.latest()?;
        (frame.width <= 2 * frame.height).then(|| {
            format!(
                "the model takes the eyes of a binocular head camera (stageact.image.views {:?}), but the camera's head \
                 image is {}x{} (of a {}x{} frame), not wider than 2:1: check --camera and --head-columns",
                views.iter().map(|v| v.name()).collect::<Vec<_>>(),
                frame.width,
                frame.height,
                frame.source_size.0,
                frame.source_size.1
            )
        })
    }

    fn watchdogs(&mut self, now: Instant, camera_age: Option<Duration>) {
        let remote_stop = self.obs.remote_stops != self.remote_stops_seen;
        self.remote_stops_seen = self.obs.remote_stops;
        let velocity_refused = self.obs.velocity_refusals != self.velocity_refusals_seen;
        self.velocity_refusals_seen = self.obs.velocity_refusals;
        let Some(state) = self.run.as_ref().map(|r| r.state) else { return };
        if !state.in_progress() {
            return;
        }
        if remote_stop {
            // The bridge has already stopped the robot from its state callback.
            return self.abort(now, "remote", "L2+B pressed on the Unitree remote".into());
        }
        if velocity_refused {
            let code = self.obs.velocity_refused.map_or("?".to_owned(), |c| c.to_string());
            return self.fault(
                now,
                format!("the robot refused a SetVelocity (status {code}): the locomotion controller is not following"),
            );
        }
        if let Some(reason) = self.stale_stream(camera_age) {
            return self.fault(now, reason);
        }
        let s = self.cfg.safety;
        if state == RunState::Running && now.saturating_duration_since(self.heartbeat) > s.heartbeat_timeout {
            let who = self.holder.as_ref().map_or("nobody holds control".to_owned(), |h| format!("{} ({})", h.1, h.0));
            if let Some(r) = self.run.as_mut() {
                r.state = RunState::Paused;
            }
            self.event(now, EventKind::Pause, None, "watchdog", format!("operator heartbeat lost: {who}"));
        }
    }

    fn advance_state(&mut self, now: Instant) {
        let oracle = self.sim.as_ref().and_then(|o| o.oracle());
        let Some(run) = self.run.as_mut() else { return };
        match run.state {
            RunState::Arming
                if run.engage_pending && now.saturating_duration_since(run.arming_since) >= RESET_SETTLE =>
            {
                run.engage_pending = false;
                match self.robot.engage() {
                    Ok(()) => {
                        let hold = hold_measured(&self.obs);
                        self.safety.reset(hold);
                    }
                    Err(e) => self.fault(now, format!("engaging after the episode reset: {e}")),
                }
            }
            // Still waiting for the new episode's state.
            RunState::Arming if run.engage_pending => {}
            RunState::Arming => {
                if self.obs.arm_phase == ArmPhase::Engaged {
                    run.state = RunState::Running;
                    let stage = run.stage;
                    self.scheduler.reset();
                    self.set_stage_vec(stage);
                } else if now.saturating_duration_since(run.arming_since) > self.cfg.safety.arming_timeout {
                    self.fault(now, format!("arming: weight not at 1 after {:?}", self.cfg.safety.arming_timeout));
                }
            }
            RunState::Running => {
                let current = run.stage;
                if let Some((stage, source)) = run.source.on_tick(self.tick, current, oracle) {
                    self.change_stage(now, stage, source);
                }
            }
            RunState::Releasing if self.obs.arm_phase == ArmPhase::Released => {
                run.state = RunState::Idle;
                self.event(now, EventKind::Released, None, "bridge", "arms back with Unitree's controller".into());
            }
            _ => {}
        }
    }

    /// Hands a run start, end or mark to the recorder; kept and retried if its queue is full.
    fn send_control(&mut self, r: Record) {
        let Some(rec) = &self.cfg.recorder else { return };
        if self.lockstep {
            return rec.send_wait(r);
        }
        if !self.pending.is_empty() {
            self.pending.push_back(r);
        } else if let Some(r) = rec.try_send(r) {
            self.pending.push_back(r);
        }
    }

    fn retry_control(&mut self) {
        let Some(rec) = &self.cfg.recorder else { return };
        while let Some(r) = self.pending.pop_front() {
            if let Some(r) = rec.try_send(r) {
                self.pending.push_front(r);
                break;
            }
        }
    }

    fn set_stage_vec(&mut self, stage: Stage) {
        let i = self.contract.stage_names.iter().position(|n| n == stage.name()).unwrap_or(stage.index());
        if self.contract.num_stages > 0 {
            self.contract.one_hot(i.min(self.contract.num_stages - 1), &mut self.stage_vec);
        }
    }

    fn change_stage(&mut self, now: Instant, stage: Stage, source: &str) {
        let Some(run) = self.run.as_mut() else { return };
        let previous = run.stage;
        if previous == stage {
            return;
        }
        run.stage = stage;
        self.scheduler.stage_changed();
        self.set_stage_vec(stage);
        self.event(now, EventKind::StageChange, Some(previous), source, String::new());
    }

    fn finish(&mut self, now: Instant, end: RunEnd, kind: EventKind, source: &str, detail: String) {
        let Some(run) = self.run.as_mut() else { return };
        if !run.state.in_progress() {
            return;
        }
        self.robot.stop();
        run.state = RunState::Finished;
        run.ended = Some(now);
        run.end = Some(end);
        run.truth = self.sim.as_ref().and_then(|o| o.truth());
        let record = self.cfg.recorder.as_ref().map(|_| Record::Finish {
            end: run.end.clone().unwrap_or(RunEnd::Aborted { reason: String::new() }),
            outcome: run.outcome.clone(),
            truth: run.truth.clone(),
        });
        self.event(now, kind, None, source, detail.clone());
        self.event(now, EventKind::RunFinished, None, source, detail);
        if let Some(r) = record {
            self.send_control(r);
        }
    }

    fn abort(&mut self, now: Instant, source: &str, reason: String) {
        self.finish(now, RunEnd::Aborted { reason: reason.clone() }, EventKind::Abort, source, reason);
    }

    fn fault(&mut self, now: Instant, reason: String) {
        self.finish(now, RunEnd::Faulted { reason: reason.clone() }, EventKind::Fault, "watchdog", reason);
    }

    fn input(&mut self, now: Instant, input: Input) {
        match input {
            Input::Disconnected(client) => {
                if self.holder.as_ref().is_some_and(|h| h.0 == client) {
                    let name = self.holder.take().map(|h| h.1).unwrap_or_default();
                    self.event(
                        now,
                        EventKind::Control,
                        None,
                        "server",
                        format!("{name} disconnected; control released"),
                    );
                }
            }
            Input::Message { client, name, msg, reply } => {
                let result = self.message(now, client, &name, msg);
                if let Some(reply) = reply {
                    let _ = reply.send(result);
                }
            }
            Input::SwapModel { client, name, model, reply } => {
                let result = self.swap_model(now, client, &name, *model);
                if let Some(reply) = reply {
                    let _ = reply.send(result);
                }
            }
        }
    }

    /// Switches to `model` (already loaded) if `client` holds the lease, no run is in progress and
    /// the model fits this loop (its rate, its action layout, the simulator's camera). The old
    /// inference thread is stopped and a new one started; the buffers sized by the contract are
    /// made again (once, here, never in a tick).
    fn swap_model(
        &mut self,
        now: Instant,
        client: ClientId,
        who: &str,
        model: crate::catalog::Loaded,
    ) -> Result<(), String> {
        let holds = self.holder.as_ref().is_some_and(|h| h.0 == client);
        if !holds {
            return Err(match &self.holder {
                Some((_, h)) => format!("select_model: {h} holds control; send take_control first"),
                None => "select_model: acquire control first (acquire_control)".into(),
            });
        }
        if let Some(r) = self.run.as_ref().filter(|r| r.state.in_progress()) {
            return Err(format!("select_model: run {} is {:?}; switch models when it has finished", r.id, r.state));
        }
        let crate::catalog::Loaded { name, policy, info } = model;
        let contract = policy.contract().clone();
        if (contract.control_hz - self.cfg.hz).abs() > 1e-6 {
            return Err(format!(
                "select_model {name}: trained at {} Hz, and this loop runs at {} Hz",
                contract.control_hz, self.cfg.hz
            ));
        }
        if contract.action_dim > MAX_ACTION {
            return Err(format!(
                "select_model {name}: action_dim {}: at most {MAX_ACTION} supported",
                contract.action_dim
            ));
        }
        if self.sim.is_some()
            && let Some(why) = crate::camera::simulator_refusal(&contract.image.views)
        {
            return Err(format!("select_model {name}: {why}"));
        }
        let map = ActionMap::new(&contract).map_err(|e| format!("select_model {name}: {e}"))?;
        let scheduler = ActionScheduler::new(
            LoopConfig::for_contract(&contract).scheduler,
            contract.chunk_size,
            contract.action_dim,
        )
        .map_err(|e| format!("select_model {name}: {e}"))?;
        let path = policy.path().display().to_string();
        let inference = Inference::start(policy).map_err(|e| format!("select_model {name}: {e}"))?;
        // The old thread finishes what it is computing (if anything) and stops.
        self.inference = inference;
        self.map = map;
        self.scheduler = scheduler;
        self.qpos = vec![0.0; contract.state_dim];
        self.stage_vec = vec![0.0; contract.num_stages];
        let version = self.outputs.model().version + 1;
        *lock(&self.outputs.model) =
            Arc::new(CurrentModel { name: name.clone(), path, contract: contract.clone(), version });
        self.contract = contract;
        self.model_info = Some(info);
        let stages = if self.contract.num_stages > 0 {
            format!("takes the stage ({} stages)", self.contract.num_stages)
        } else {
            "a baseline without a stage input".to_owned()
        };
        self.event(now, EventKind::ModelChanged, None, &format!("operator:{who}"), format!("model {name}: {stages}"));
        Ok(())
    }

    fn message(&mut self, now: Instant, client: ClientId, name: &str, msg: ClientMessage) -> Result<(), String> {
        let holds = self.holder.as_ref().is_some_and(|h| h.0 == client);
        if msg.needs_lease() && !holds {
            return Err(match &self.holder {
                Some((_, who)) => format!("{}: {who} holds control; send take_control first", msg.kind()),
                None => format!("{}: acquire control first (acquire_control)", msg.kind()),
            });
        }
        let by = format!("operator:{name}");
        match msg {
            ClientMessage::AcquireControl => match &self.holder {
                Some((id, _)) if *id == client => Ok(()),
                Some((_, who)) => Err(format!("acquire_control: {who} holds control; take_control takes it")),
                None => {
                    self.holder = Some((client, name.to_owned()));
                    self.heartbeat = now;
                    self.event(now, EventKind::Control, None, &by, format!("{name} acquired control"));
                    Ok(())
                }
            },
            ClientMessage::TakeControl => {
                let from = self.holder.replace((client, name.to_owned())).map(|h| h.1);
                self.heartbeat = now;
                let detail = match from {
                    Some(f) if f != name => format!("{name} took control from {f}"),
                    _ => format!("{name} took control"),
                };
                self.event(now, EventKind::Control, None, &by, detail);
                Ok(())
            }
            ClientMessage::ReleaseControl => {
                if holds {
                    self.holder = None;
                    self.event(now, EventKind::Control, None, &by, format!("{name} released control"));
                }
                Ok(())
            }
            ClientMessage::Heartbeat => {
                if holds {
                    self.heartbeat = now;
                }
                Ok(())
            }
            ClientMessage::Abort => {
                self.robot.stop();
                match &self.run {
                    Some(r) if r.state.in_progress() => {
                        self.abort(now, &by, format!("aborted by {name}"));
                    }
                    _ => {}
                }
                Ok(())
            }
            ClientMessage::Start { stage_source, sequence, stage, advance, seed, episode_seed, door } => {
                let recorded_sequence = sequence.clone();
                if let Some(r) = &self.run
                    && !matches!(r.state, RunState::Idle | RunState::Finished)
                {
                    return Err(format!("start: a run is {:?}; abort or finish it first", r.state));
                }
                let source = StageSource::new(stage_source, sequence, stage, advance, seed, self.sim.is_some())
                    .map_err(|e| format!("start: {e}"))?;
                if self.sim.is_none() && (episode_seed.is_some() || door.is_some()) {
                    return Err("start: episode_seed and door choose a simulated episode; this console drives a \
                                robot, whose door is the one in front of it"
                        .into());
                }
                if stage_source == StageSourceKind::Expert && self.demonstrator.is_none() {
                    return Err(
                        "start: stage_source expert: this console has no demonstrator (stageact demos has)".into()
                    );
                }
                // Refuse rather than start and fault at once.
                if let Some(reason) = self.stale_stream(self.camera_age(now)) {
                    return Err(format!("start: {reason}; is the robot connected?"));
                }
                if let Some(reason) = self.camera_mismatch() {
                    return Err(format!("start: {reason}"));
                }
                let id = self.next_run_id;
                // In the simulator every run is a fresh episode (the k-th run of this loop gets seed
                // base + k − 1); it engages once the new state is in.
                let episode_seed = self
                    .sim
                    .as_ref()
                    .map(|o| episode_seed.unwrap_or_else(|| o.base_seed() + (id - self.cfg.first_run_id.max(1))));
                if let (Some(sim), Some(seed)) = (&self.sim, episode_seed) {
                    sim.reset(seed, door);
                    if let Some(d) = self.demonstrator.as_mut() {
                        d.reset(seed);
                    }
                }
                // The new episode's oracle is not known yet: an oracle run starts in `stage` (S1).
                let first = source.initial(stage, None);
                if episode_seed.is_none() {
                    self.robot.engage().map_err(|e| format!("start: {e}"))?;
                    let hold = hold_measured(&self.obs);
                    self.safety.reset(hold);
                }
                self.scheduler.reset();
                self.heartbeat = now;
                self.next_run_id += 1;
                self.run = Some(ActiveRun {
                    id,
                    state: RunState::Arming,
                    stage: first,
                    source,
                    started: now,
                    first_tick: self.tick,
                    ended: None,
                    end: None,
                    outcome: None,
                    arming_since: now,
                    needs_reset: true,
                    engage_pending: episode_seed.is_some(),
                    episode_seed,
                    truth: None,
                });
                self.set_stage_vec(first);
                let detail = match episode_seed {
                    Some(seed) if door.is_some() => {
                        format!("stage source {stage_source:?}, simulator episode seed {seed}, door {door:?}")
                    }
                    Some(seed) => format!("stage source {stage_source:?}, simulator episode seed {seed}"),
                    None => format!("stage source {stage_source:?}"),
                };
                if self.cfg.recorder.is_some() {
                    let t = self.t(now);
                    self.send_control(Record::Start(Box::new(RunStart {
                        id,
                        stage_source,
                        sequence: recorded_sequence,
                        episode_seed,
                        epoch: self.outputs.epoch,
                        epoch_unix: self.outputs.epoch_unix,
                        t,
                        model: self.model_info.clone(),
                    })));
                }
                self.event(now, EventKind::RunStarted, None, &by, detail);
                Ok(())
            }
            ClientMessage::PromptStage { stage } => {
                let run = self.active("prompt_stage")?;
                run.source.prompted(stage);
                self.change_stage(now, stage, &by);
                Ok(())
            }
            ClientMessage::NextStage => {
                let run = self.active("next_stage")?;
                let current = run.stage;
                let next =
                    run.source.next(current).ok_or_else(|| format!("next_stage: {current} is the last stage"))?;
                self.change_stage(now, next, &by);
                Ok(())
            }
            ClientMessage::Pause => {
                let run = self.active("pause")?;
                if run.state == RunState::Running {
                    run.state = RunState::Paused;
                    self.event(now, EventKind::Pause, None, &by, String::new());
                }
                Ok(())
            }
            ClientMessage::Resume => {
                let run = self.active("resume")?;
                if run.state == RunState::Paused {
                    run.state = RunState::Running;
                    self.heartbeat = now;
                    // Predictions made before the pause are for ticks that have passed.
                    self.scheduler.reset();
                    self.event(now, EventKind::Resume, None, &by, String::new());
                }
                Ok(())
            }
            ClientMessage::MarkOutcome { success, failed_stage, note } => {
                let Some(run) = self.run.as_mut() else { return Err("mark_outcome: no run to mark".into()) };
                if run.state == RunState::Idle {
                    return Err("mark_outcome: no run to mark".into());
                }
                let outcome = Outcome { success, failed_stage, note, by: name.to_owned() };
                let detail = outcome.detail();
                run.outcome = Some(outcome);
                if run.state.in_progress() {
                    self.finish(now, RunEnd::Marked { success, failed_stage }, EventKind::Outcome, &by, detail);
                } else {
                    run.truth = self.sim.as_ref().and_then(|o| o.truth()).or(run.truth.take());
                    let mark = run.outcome.clone().map(|outcome| Record::Outcome {
                        id: run.id,
                        outcome,
                        truth: run.truth.clone(),
                    });
                    if let Some(r) = mark.filter(|_| self.cfg.recorder.is_some()) {
                        self.send_control(r);
                    }
                    self.event(now, EventKind::Outcome, None, &by, detail);
                }
                Ok(())
            }
            // The server asks first whether a switch is allowed now (the lease was checked
            // above), then loads the model and hands it over as `Input::SwapModel`.
            ClientMessage::SelectModel { .. } => match self.run.as_ref().filter(|r| r.state.in_progress()) {
                Some(r) => {
                    Err(format!("select_model: run {} is {:?}; switch models when it has finished", r.id, r.state))
                }
                None => Ok(()),
            },
            ClientMessage::Release => {
                let Some(run) = self.run.as_mut() else { return Err("release: no run".into()) };
                if run.state != RunState::Finished {
                    return Err(format!("release: the run is {:?}; it must be finished", run.state));
                }
                run.state = RunState::Releasing;
                self.robot.release();
                Ok(())
            }
        }
    }

    fn active(&mut self, what: &str) -> Result<&mut ActiveRun, String> {
        match self.run.as_mut() {
            Some(r) if r.state.in_progress() => Ok(r),
            Some(r) => Err(format!("{what}: the run is {:?}", r.state)),
            None => Err(format!("{what}: no run; start one first")),
        }
    }
}

/// A counter helper for tests and the server: the status snapshot now.
pub fn status(outputs: &Outputs) -> Status {
    lock(&outputs.status).clone()
}
