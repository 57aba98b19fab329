//! The 30 Hz control loop and the run controller, on their own named `control` thread.
//!
//! | module | owns |
//! | --- | --- |
//! | `tick` | one control tick (`Loop::step`), the real-time loop that calls it, the status refresh |
//! | `commands` | client inputs: the lease rules and every v1 command, answered `Ok` or refused with the reason |
//! | `lifecycle` | the stream watchdogs, the state machine's timed steps, stage changes, finish / abort / fault |
//! | `handle` | [`start`], the [`ControlHandle`] the server holds, [`Input`], [`CommandError`] |
//! | `status` | [`Status`] and its parts, [`Outputs`] (the broadcasts and the 5 Hz snapshot), [`CurrentModel`] |
//! | `lockstep` | [`Lockstep`]: the same loop stepped on a virtual clock (eval, demos, deterministic tests) |
//! | `pacing` | `Pacing`: the three points where real time and lockstep differ (recording, camera frames, waiting for a chunk), and where the loop's time comes from |
//! | this file | the loop's state ([`LoopConfig`], the `Loop` and its run), building it, the simulator hooks |
//! | [`safety`] | the safety filter (limits, step and velocity bounds) and the watchdog timeouts |
//! | [`actions`] | model state/action names ⇄ the bridge's observation and command |
//! | [`event_log`] | every control event as one log line (a task on the runtime, not the control thread) |
//! | [`inference`] | the `inference` thread that runs the policy off the control thread |
//! | [`estimation`] | the `estimator` thread that runs the stage estimator off the control thread, and the torque rows it is fed |
//! | `worker` | `Worker`: a thread that runs one job at a time through one-slot mailboxes (the policy's and the estimator's) |
//! | [`run`] | stage sources: operator, sequence programs, oracle, constant, random, suggest, auto |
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
//!
//! # Timing
//!
//! The thread runs a deadline ticker at the model's rate (30 Hz): a tick that wakes more than a
//! period late skips ahead and is counted as an overrun; lateness and work per tick are measured
//! (work both as wall-clock time and as the thread's own CPU time, so preemption by other threads
//! shows as the difference). Client inputs arrive through a bounded queue; a full queue refuses
//! the input. The inference thread gets an observation only when the scheduler wants a chunk and
//! the worker is free, so a model slower than a tick never stalls the loop; late chunks are aligned
//! by the scheduler ([`stageact_policy::scheduler`]). The safety filter ([`safety`]) applies the G1
//! joint limits, a per-tick step limit and a velocity bound; non-finite values never reach the
//! robot. Telemetry goes out through bounded broadcast channels and a 5 Hz status snapshot.
//!
//! # Runs
//!
//! `idle → arming → running ⇄ paused → finished → releasing → idle`. `start` is refused (with the
//! reason) without fresh robot state and camera; arming ramps the arm_sdk weight and the policy
//! acts once it is at 1. The stage comes from the run's stage source ([`run`]: `operator`,
//! `sequence`, `oracle`, `constant`, `random`, and — with a stage estimator ([`estimation`]) —
//! `suggest` and `auto`). The estimator, when the loop has one, runs in every running tick before
//! the policy's hand-off (so a stage `auto` moves to is that tick's policy input); its latest
//! probabilities and the suggestion go out on every tick. The operator can prompt any stage at any time;
//! every change is an `event` with its tick, source and previous stage. A stage change flushes the
//! scheduler's predictions for the old stage — of a model that takes the stage; a baseline
//! without a stage input keeps them (the prompt relabels the run, nothing it does changes). `mark_outcome` ends a running run with the operator's
//! verdict; `release` (after a run) ramps the weight down and gives the arms back to Unitree's
//! controller. Who may send which command (the control lease) is in `commands`; the messages
//! themselves are in the `http` module (above this one, so not linked from here).
//!
//! # Safety no client can switch off
//!
//! `abort` from any authenticated client (viewers included) stops the robot *from the receiving
//! task*, before the loop's next tick: velocity 0 + StopMove, arms hold their measured position,
//! later commands ignored; the run ends `aborted`. Stale robot state or camera → hold and
//! `faulted`; a non-finite model output → `aborted` by `safety`; the controlling operator's
//! heartbeat lost → `paused` by `watchdog` (resume is explicit). The remote's L2+B stops the robot
//! from the bridge and the run ends `aborted` by `remote` on the next tick. An inference result
//! whose observation is older than the run is dropped (`stale_results_dropped`), so a chunk
//! computed for the previous run never drives this one.

pub mod actions;
mod commands;
pub mod estimation;
pub mod event_log;
mod handle;
pub mod inference;
mod lifecycle;
mod lockstep;
mod pacing;
pub mod run;
pub mod safety;
mod status;
#[cfg(test)]
mod tests;
mod tick;
mod worker;

pub use self::handle::{CommandError, ControlHandle, Input, start};
pub use self::lockstep::{LOCKSTEP_CLIENT, Lockstep, lockstep, lockstep_with_demonstrator};
pub use self::status::{CurrentModel, LoopHealth, Outputs, RunStatus, Status, StreamHealth, status};

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use stageact_policy::{ActionScheduler, Contract, Policy, SchedulerConfig};
use tokio::sync::{broadcast, oneshot};

use self::actions::{ActionMap, hold_measured};
use self::estimation::{Estimation, EstimatorFile};
use self::inference::Inference;
use self::pacing::Pacing;
use self::run::{EstimateMove, StageSource};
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
/// same safety filter and robot interface as the policy's, and each tick records its label. In a
/// loop [`labelling_policy_runs`](Lockstep::labelling_policy_runs) it drives nothing: runs the
/// policy drives record its [`label`](Demonstrator::label) for each tick's state instead of the
/// policy's action (DAgger).
pub trait Demonstrator: Send {
    /// A new episode with `seed` starts (the simulator was just reset).
    fn reset(&mut self, seed: u64);
    /// This tick's demonstration, `dt` seconds after the last.
    fn act(&mut self, dt: f32) -> Demonstration;
    /// What the demonstrator would command now, told that the run is in `stage`, for a run the
    /// policy drives (`stageact eval --expert-labels`, DAgger): the label recorded in place of the
    /// policy's action, `dt` seconds after the last.
    fn label(&mut self, stage: Stage, dt: f32) -> Command;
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
    /// The stage estimator, run beside the policy in every run (its estimates are recorded; the
    /// `suggest` and `auto` sources act on them). None: those sources are refused.
    pub estimator: Option<EstimatorFile>,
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
            estimator: None,
        }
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
    /// Real time or lockstep: where the two differ (`pacing`'s docs).
    pacing: Pacing,
    /// Drives `expert` runs instead of the policy (lockstep only).
    demonstrator: Option<Box<dyn Demonstrator>>,
    /// Runs the policy drives record the demonstrator's label for each tick's state as their
    /// action, not the policy's (DAgger data; lockstep only).
    label_policy_runs: bool,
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
    /// The stage estimator's thread, if the loop has one.
    estimation: Option<Estimation>,
    /// Its latest estimate in this run.
    estimate: Option<[f32; 5]>,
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

type Built = (Loop, SyncSender<Input>, Arc<Outputs>);

fn build(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
    pacing: Pacing,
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
    let estimation = cfg.estimator.as_ref().map(Estimation::start).transpose()?;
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
        estimator: estimation.as_ref().map(|e| e.name().to_owned()),
    });
    let first_run_id = cfg.first_run_id.max(1);
    let l = Loop {
        pacing,
        demonstrator: None,
        label_policy_runs: false,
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
        estimation,
        estimate: None,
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
