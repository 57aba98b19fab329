//! What the loop tells the rest of the console: the status snapshot (run, loop health, streams,
//! bridge and recorder) refreshed at 5 Hz, the model it runs, and the [`Outputs`] other threads
//! read (tick and event broadcasts, the snapshot).

use super::*;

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
    /// Simulator only: the ground truth — so far while the run is in progress (refreshed with
    /// the status, 5 Hz), when it finished after that (beside the operator's mark).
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
    /// The stage estimator's last estimate, ms (0: no estimator, or none yet).
    pub estimator_ms: f64,
    /// Estimates that failed (in a run whose stage does not depend on them; a `suggest` or `auto`
    /// run faults instead) or that the follower refused as not probabilities.
    pub estimator_errors: u64,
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
    /// The stage estimator the loop runs beside it (its name), if any: what `suggest` and `auto`
    /// runs need.
    pub estimator: Option<String>,
}

impl Outputs {
    /// The model the loop runs now.
    pub fn model(&self) -> Arc<CurrentModel> {
        Arc::clone(&lock(&self.model))
    }
}

/// A counter helper for tests and the server: the status snapshot now.
pub fn status(outputs: &Outputs) -> Status {
    lock(&outputs.status).clone()
}
