//! `stageact eval`: seeded simulator episodes with one or more models, headless and in lockstep
//! (faster than real time where the machine allows), through the console's own control loop —
//! the same stage sources, scheduler, safety filter and events as `serve` — and the paper's tables
//! over them. An episode ends when the simulator's ground truth says the door is open and the
//! robot through (success), when the run ends by itself (abort, fault), or at the time limit
//! (failed at the oracle's stage then).
//!
//! A *cell* is one model × stage source × door; each cell runs the same seeds, so rows compare
//! policies on the same episodes. Episodes run in parallel (`--jobs`), and a cluster splits them
//! with `--shard K/N` (each cell's seeds in N contiguous blocks) and `stageact eval merge`. An
//! episode's outcome depends only on its seed and cell, not on the job or shard that ran it.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::Context;
use clap::{Args, Subcommand};
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::progress;
use crate::control::LoopConfig;
use crate::protocol::{Advance, ClientMessage, EventKind, StageSourceKind};
use crate::record::estimation::{EstimationScore, ScoredTick};
use crate::record::metrics::{self, Reference, RunInput, RunMetrics, Sample, TableRow};
use crate::record::store::stage_entries;
use crate::sim::driver::{CameraPath, DriverConfig, Episode, EpisodeDriver, Injection, end_on_success};
use crate::sim::{DoorMix, DoorVariant};
use crate::stage::Stage;

/// `stageact eval`.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvalArgs {
    /// `merge`: combine the outputs of sharded runs; without it, run episodes.
    #[command(subcommand)]
    pub command: Option<EvalCommand>,
    /// The models, comma-separated (default: the bundled one): one table row each.
    #[arg(long = "models", visible_alias = "model", value_name = "FILE,…", value_delimiter = ',')]
    pub models: Vec<PathBuf>,
    /// Where the policies run: `cpu`, `cuda` or `auto` (see `serve --device`); each job loads its
    /// own copy there.
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda|auto")]
    pub device: stageact_policy::Device,
    /// Episodes per cell (seeds S, S+1, …).
    #[arg(long = "n", default_value_t = 10)]
    pub n: u64,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Doors, comma-separated: latched, no-latch, mixed (each seed's door decided by the seed
    /// alone, half of them latch-free).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "latched")]
    pub variant: Vec<Doors>,
    /// Where stages come from, comma-separated: oracle (the paper's "Stage GT"), auto (the stage
    /// estimator followed with hysteresis), auto-door (the estimator along the program of the
    /// episode's door: S1…S5 latched, S1 S4 S5 latch-free), constant, random, sequence;
    /// `ablation` is oracle,auto,constant,random (Table III with the estimated row).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "oracle")]
    pub stage_source: Vec<EvalSource>,
    /// The stage estimator for `auto` cells (default: the bundled one). Given, it also runs beside
    /// every other cell's policy, so that its estimates are scored against the oracle there too.
    #[arg(long, value_name = "FILE")]
    pub estimator: Option<PathBuf>,
    /// For constant: the stage; for the others: the first stage.
    #[arg(long, default_value = "S1")]
    pub stage: String,
    /// For sequence: the stages in order, e.g. "S1 S4 S5" (advanced by the oracle reaching the
    /// next one).
    #[arg(long)]
    pub sequence: Option<String>,
    /// Episode time limit, s (virtual).
    #[arg(long, default_value_t = 40.0)]
    pub timeout: f64,
    /// Episodes in parallel, each with its own simulator, renderer and model (default: the
    /// cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Run only shard K of N (K counts from 0): each cell's seeds are split into N contiguous
    /// blocks. Merge the shards' `--out` files with `stageact eval merge`.
    #[arg(long, value_name = "K/N", value_parser = parse_shard)]
    pub shard: Option<(u64, u64)>,
    /// Inject a disturbance into every episode: `slip` makes the first press fail (the base is
    /// pulled back off the lever with the latch still shut), to measure the retry.
    #[arg(long, value_enum)]
    pub inject: Option<Injection>,
    /// How frames reach the policy: jpeg (render → JPEG → decode, as a live run) or raw.
    #[arg(long, value_enum, default_value_t = CameraPath::Jpeg)]
    pub camera_path: CameraPath,
    /// The mean expert trajectory for E_upper and E_root (`stageact runs reference`); with
    /// `--reference-latch-free`, for the latched doors only.
    #[arg(long, value_name = "FILE")]
    pub reference: Option<PathBuf>,
    /// The mean expert trajectory on latch-free doors (S1→S4→S5), for those episodes.
    #[arg(long, value_name = "FILE")]
    pub reference_latch_free: Option<PathBuf>,
    /// Override the scheduler the model suggests, as JSON: `{"mode":"ensemble","k":0.01}` or
    /// `{"mode":"chunk","n_action_steps":10}` (with `"on_stage_change":"flush"|"keep"`).
    #[arg(long, value_name = "JSON")]
    pub scheduler: Option<String>,
    /// Record every episode as a run in this data directory (`DIR/runs/<id>/`: MCAP + summary,
    /// for the runs viewer or `serve --data-dir DIR`), to look at what a policy saw and did.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// With `--record`: each tick records the scripted expert's command for the state the policy
    /// reached (the expert told the run's stage) as the run's action, in place of the policy's —
    /// DAgger data for `python -m stageact.train --data DIR --include-failed`. What the robot
    /// is sent, and so every outcome and metric, stays the policy's.
    #[arg(long, requires = "record")]
    pub expert_labels: bool,
    /// Write the JSON result here as well.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print JSON instead of the tables.
    #[arg(long)]
    pub json: bool,
}

/// `stageact eval` subcommands.
#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Combine the `--out` files of sharded runs into one result with the tables over all of
    /// them (each cell × seed must appear once).
    Merge(MergeArgs),
}

/// `stageact eval merge`.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The shard outputs.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Write the merged JSON here as well.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print JSON instead of the tables.
    #[arg(long)]
    pub json: bool,
}

/// Stage sources an unattended evaluation can use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum EvalSource {
    /// The simulator's oracle.
    Oracle,
    /// The stage estimator, followed with hysteresis (along `--sequence` when one is given).
    Auto,
    /// The stage estimator followed along the stage program of the episode's door, as an
    /// operator who knows whether the latch is disabled gives it: S1…S5 on a latched door,
    /// S1 S4 S5 on a latch-free one (the estimator decides when, the door decides what).
    AutoDoor,
    /// One stage throughout.
    Constant,
    /// Random stages.
    Random,
    /// A sequence advanced by the oracle.
    Sequence,
    /// Oracle, auto, constant and random (the paper's Table III, with the estimated row).
    Ablation,
}

/// Doors on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Doors {
    /// Spring latch.
    Latched,
    /// No latch.
    NoLatch,
    /// Half and half, by seed.
    Mixed,
}

impl Doors {
    fn mix(self) -> DoorMix {
        match self {
            Doors::Latched => DoorMix::Only(DoorVariant::Latched),
            Doors::NoLatch => DoorMix::Only(DoorVariant::NoLatch),
            Doors::Mixed => DoorMix::Mixed { latch_free: 0.5 },
        }
    }

    fn name(self) -> &'static str {
        match self {
            Doors::Latched => "latched",
            Doors::NoLatch => "no-latch",
            Doors::Mixed => "mixed",
        }
    }
}

fn parse_shard(s: &str) -> Result<(u64, u64), String> {
    let (k, n) = s.split_once('/').ok_or_else(|| format!("{s:?}: expected K/N, e.g. 0/4"))?;
    let k: u64 = k.trim().parse().map_err(|e| format!("{s:?}: K: {e}"))?;
    let n: u64 = n.trim().parse().map_err(|e| format!("{s:?}: N: {e}"))?;
    if n == 0 || k >= n {
        return Err(format!("{s:?}: expected 0 ≤ K < N"));
    }
    Ok((k, n))
}

/// One table row's configuration.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Cell {
    /// The model file (`bundled:…` for the bundled one).
    pub model: String,
    /// The stage source.
    pub source: EvalSource,
    /// The doors.
    pub doors: Doors,
}

/// One episode's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Its cell.
    pub cell: Cell,
    /// The seed.
    pub seed: u64,
    /// The episode's door.
    pub door: DoorVariant,
    /// Success (the ground truth).
    pub success: bool,
    /// The stage it failed in (the oracle's), if it did.
    pub failed_stage: Option<Stage>,
    /// Run time, s (virtual).
    pub time_s: f64,
    /// How the run ended.
    pub end: Option<serde_json::Value>,
    /// An abort or fault, in words.
    pub ended_by: Option<String>,
    /// The simulator's ground truth.
    pub truth: Option<serde_json::Value>,
    /// Stage changes `(t, from, to, source)`, in order.
    pub stage_changes: Vec<(f64, Option<Stage>, Stage, String)>,
    /// The paper's metrics for the run.
    pub metrics: RunMetrics,
    /// Simulated seconds per wall-clock second.
    pub realtime_factor: f64,
    /// When an injected disturbance happened, s since the run started.
    #[serde(default)]
    pub injected_at: Option<f64>,
    /// The stage estimate scored against the oracle, when the estimator ran.
    #[serde(default)]
    pub estimation: Option<EstimationScore>,
}

fn stage_source_start(
    args: &EvalArgs,
    source: EvalSource,
    seed: u64,
    door: DoorVariant,
) -> anyhow::Result<ClientMessage> {
    let stage = Stage::parse(&args.stage).with_context(|| format!("--stage {:?}: expected S1…S5", args.stage))?;
    let sequence = match (&args.sequence, source) {
        (_, EvalSource::AutoDoor) => Some(match door {
            DoorVariant::Latched => Stage::ALL.to_vec(),
            DoorVariant::NoLatch => vec![Stage::S1, Stage::S4, Stage::S5],
        }),
        (Some(s), EvalSource::Sequence | EvalSource::Auto) => Some(
            s.split([' ', ',', '>', '-'])
                .filter(|p| !p.is_empty())
                .map(|p| Stage::parse(p).with_context(|| format!("--sequence: {p:?} is not a stage (S1…S5)")))
                .collect::<anyhow::Result<Vec<_>>>()?,
        ),
        _ => None,
    };
    let stage_source = match source {
        EvalSource::Oracle => StageSourceKind::Oracle,
        EvalSource::Auto | EvalSource::AutoDoor => StageSourceKind::Auto,
        EvalSource::Constant => StageSourceKind::Constant,
        EvalSource::Random => StageSourceKind::Random,
        EvalSource::Sequence => StageSourceKind::Sequence,
        EvalSource::Ablation => anyhow::bail!("ablation is expanded into its sources before episodes run"),
    };
    let first = match (&sequence, source) {
        (Some(s), _) => s.first().copied(),
        _ => Some(stage),
    };
    Ok(ClientMessage::Start {
        stage_source,
        sequence,
        stage: first,
        advance: Advance::Oracle,
        seed: Some(seed),
        episode_seed: None,
        door: None,
    })
}

/// A block of one cell's seeds: what one driver runs.
#[derive(Debug, Clone)]
struct Work {
    cell: usize,
    seeds: std::ops::Range<u64>,
    /// With `--record`: the run id of the block's first episode (ids never collide across blocks).
    first_run_id: u64,
}

/// Splits `range` into `parts` contiguous blocks (some may be empty).
fn blocks(range: std::ops::Range<u64>, parts: u64) -> Vec<std::ops::Range<u64>> {
    let n = range.end - range.start;
    (0..parts).map(|k| range.start + k * n / parts..range.start + (k + 1) * n / parts).collect()
}

/// The references E_upper and E_root are measured against: (latched doors, latch-free doors).
type References = (Option<Reference>, Option<Reference>);

fn result_of(cell: &Cell, e: Episode, references: &References, state_names: &[String]) -> EpisodeResult {
    let since = e.ticks.first().map_or(0.0, |t| t.t);
    let door: DoorVariant = e
        .run
        .truth
        .as_ref()
        .and_then(|t| t.get("variant"))
        .and_then(|v| serde_json::from_value(v.clone()).ok())
        .unwrap_or_default();
    let reference = match door {
        DoorVariant::NoLatch => references.1.as_ref().or(references.0.as_ref()),
        DoorVariant::Latched => references.0.as_ref(),
    };
    let samples: Vec<Sample> = e
        .ticks
        .iter()
        .filter_map(|t| {
            Some(Sample {
                t: t.t - since,
                stage: t.stage?,
                state: reference.map(|_| reference_state(&t.q, state_names)).unwrap_or_default(),
                velocity: t.velocity,
                inference_ms: t.inference_ms,
                lateness_ms: t.lateness_ms,
            })
        })
        .collect();
    let entries = stage_entries(&e.events);
    let success = e.run.outcome.as_ref().is_some_and(|o| o.success);
    let scored: Vec<ScoredTick> = e
        .ticks
        .iter()
        .zip(&e.oracle)
        .map(|(t, &oracle)| ScoredTick { oracle, estimate: t.estimate, followed: t.suggestion })
        .collect();
    let estimation = scored.iter().any(|t| t.estimate.is_some()).then(|| EstimationScore::of_run(&scored));
    let m = metrics::run_metrics(&RunInput {
        samples: &samples,
        stages_entered: &entries,
        success: Some(success),
        duration_s: Some(e.run.elapsed_s),
        frames: 0,
        frames_dropped: 0,
        reference,
    });
    let stage_changes = e
        .events
        .iter()
        .filter(|ev| matches!(ev.kind, EventKind::StageChange))
        .filter_map(|ev| Some((ev.t - since, ev.previous, ev.stage?, ev.source.clone())))
        .collect();
    EpisodeResult {
        cell: cell.clone(),
        seed: e.seed,
        door,
        success,
        failed_stage: e.run.outcome.as_ref().and_then(|o| o.failed_stage),
        time_s: e.run.elapsed_s,
        end: serde_json::to_value(&e.run.end).ok(),
        ended_by: e.ended_by,
        truth: e.run.truth,
        stage_changes,
        metrics: m,
        realtime_factor: e.run.elapsed_s / e.wall.as_secs_f64().max(1e-9),
        injected_at: e.injected_at,
        estimation,
    }
}

/// The reference's state from a tick's body joints: every state name that is a body joint
/// (hand joints are not in the tick; they count as 0 on both sides of the comparison).
fn reference_state(q: &[f32; crate::robot::joints::BODY_JOINTS], names: &[String]) -> Vec<f32> {
    names
        .iter()
        .map(|n| match crate::robot::joints::lookup(n) {
            Some(crate::robot::joints::JointRef::Body(i)) => q[i],
            _ => 0.0,
        })
        .collect()
}

/// Runs `stageact eval`.
pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    if let Some(EvalCommand::Merge(m)) = &args.command {
        return merge(m);
    }
    anyhow::ensure!(args.n > 0, "--n: expected at least one episode");
    anyhow::ensure!(
        args.timeout.is_finite() && args.timeout > 0.0,
        "--timeout: expected a finite number of seconds > 0, found {}",
        args.timeout
    );
    let references: References = (
        args.reference.as_deref().map(Reference::load).transpose()?,
        args.reference_latch_free.as_deref().map(Reference::load).transpose()?,
    );
    let models: Vec<Option<PathBuf>> =
        if args.models.is_empty() { vec![None] } else { args.models.iter().cloned().map(Some).collect() };
    // Load each model once up front: a bad file is reported before any episode runs.
    let mut model_names = Vec::new();
    let mut state_names = Vec::new();
    for m in &models {
        // The contract check only: the episodes' jobs load their own copies on --device.
        let (policy, name, _) = super::serve::load_model(m.as_deref(), stageact_policy::Device::Cpu)?;
        if let Some(why) = crate::camera::simulator_refusal(&policy.contract().image.views) {
            anyhow::bail!("{name}: {why}");
        }
        state_names.push(policy.contract().state_names.clone());
        model_names.push(name);
    }
    let mut sources: Vec<EvalSource> = Vec::new();
    for s in &args.stage_source {
        let expanded = match s {
            EvalSource::Ablation => {
                vec![EvalSource::Oracle, EvalSource::Auto, EvalSource::Constant, EvalSource::Random]
            }
            s => vec![*s],
        };
        for e in expanded {
            if !sources.contains(&e) {
                sources.push(e);
            }
        }
    }
    let mut doors = args.variant.clone();
    doors.dedup();
    let mut cells = Vec::new();
    for (mi, name) in model_names.iter().enumerate() {
        for &source in &sources {
            for &d in &doors {
                cells.push((mi, Cell { model: name.clone(), source, doors: d }));
            }
        }
    }
    let (shard_k, shard_n) = args.shard.unwrap_or((0, 1));
    let all = blocks(args.seed..args.seed + args.n, shard_n).swap_remove(shard_k as usize);
    let jobs =
        args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, std::num::NonZero::get)).max(1);
    // Blocks of a few episodes, so every job has work until the end.
    let per_block = ((all.end - all.start) * cells.len() as u64).div_ceil(jobs as u64 * 3).max(1);
    let store = args
        .record
        .as_deref()
        .map(|d| crate::record::store::RunStore::open(d).with_context(|| format!("--record {}", d.display())))
        .transpose()?;
    let base_id = store.as_ref().map(|s| s.next_id()).transpose()?.unwrap_or(1);
    let mut queue = VecDeque::new();
    let per_cell = all.end - all.start;
    for ci in 0..cells.len() {
        let parts = per_cell.div_ceil(per_block).max(1);
        for seeds in blocks(all.clone(), parts) {
            if !seeds.is_empty() {
                let first_run_id = base_id + ci as u64 * per_cell + (seeds.start - all.start);
                queue.push_back(Work { cell: ci, seeds, first_run_id });
            }
        }
    }
    let total: u64 = queue.iter().map(|w| w.seeds.end - w.seeds.start).sum();
    let queue = Mutex::new(queue);
    let bar = Mutex::new(progress::Episodes::new("eval", total));
    let results = Mutex::new(Vec::<EpisodeResult>::new());
    let wall = std::time::Instant::now();
    let first_error = Mutex::new(None::<anyhow::Error>);
    std::thread::scope(|scope| {
        let mut handles = Vec::new();
        for _ in 0..jobs.min(total as usize).max(1) {
            handles.push(scope.spawn(|| {
                loop {
                    if crate::sync::lock(&first_error).is_some() {
                        return;
                    }
                    let Some(work) = crate::sync::lock(&queue).pop_front() else { return };
                    let (mi, cell) = &cells[work.cell];
                    let r = run_block(
                        args,
                        &models[*mi],
                        cell,
                        &work,
                        store.as_ref(),
                        &references,
                        &state_names[*mi],
                        |r| {
                            crate::sync::lock(&bar).episode(r.success);
                            crate::sync::lock(&results).push(r);
                        },
                    );
                    if let Err(e) = r {
                        crate::sync::lock(&first_error).get_or_insert(e);
                        return;
                    }
                }
            }));
        }
        // Each job thread rendered through EGL: wait until it has exited (crate::sync::join_all).
        crate::sync::join_all(handles);
    });
    crate::sync::lock(&bar).finish();
    if let Some(e) = first_error.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner) {
        return Err(e);
    }
    let mut results = results.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner);
    results.sort_by(|a, b| (&a.cell, a.seed).cmp(&(&b.cell, b.seed)));
    let cell_order: Vec<Cell> = cells.into_iter().map(|(_, c)| c).collect();
    let mut out = report(&cell_order, &results);
    out["wall_s"] = json!(wall.elapsed().as_secs_f64());
    out["jobs"] = json!(jobs);
    out["shard"] = json!(args.shard.map(|(k, n)| format!("{k}/{n}")));
    out["seeds"] = json!([all.start, all.end]);
    out["camera_path"] = json!(format!("{:?}", args.camera_path).to_lowercase());
    out["timeout_s"] = json!(args.timeout);
    emit(&out, args.out.as_deref(), args.json)
}

/// Runs one block of a cell's seeds on this thread with its own driver.
#[allow(clippy::too_many_arguments)]
fn run_block(
    args: &EvalArgs,
    model: &Option<PathBuf>,
    cell: &Cell,
    work: &Work,
    store: Option<&crate::record::store::RunStore>,
    references: &References,
    state_names: &[String],
    mut done: impl FnMut(EpisodeResult),
) -> anyhow::Result<()> {
    let seeds = work.seeds.clone();
    let (policy, model_path, sha256) = super::serve::load_model(model.as_deref(), args.device)?;
    let mut cfg = LoopConfig::for_contract(policy.contract());
    if args.estimator.is_some() || matches!(cell.source, EvalSource::Auto | EvalSource::AutoDoor) {
        cfg.estimator = Some(super::serve::load_estimator(args.estimator.as_deref())?);
    }
    if let Some(json) = &args.scheduler {
        cfg.scheduler = serde_json::from_str(json)
            .with_context(|| format!("--scheduler {json}: expected {{\"mode\":\"ensemble\",\"k\":…}} or {{\"mode\":\"chunk\",\"n_action_steps\":…}}"))?;
    }
    let recorder = match store {
        Some(store) => {
            let c = policy.contract();
            let info = crate::record::store::ModelInfo {
                name: label(cell, std::slice::from_ref(cell)),
                path: model_path,
                sha256,
                control_hz: c.control_hz,
                chunk_size: c.chunk_size,
                stage_names: c.stage_names.clone(),
                state_names: c.state_names.clone(),
                action_names: c.action_names.clone(),
            };
            let mut robot =
                format!("simulator (lockstep eval), doors {}, stage source {:?}", cell.doors.name(), cell.source);
            if args.expert_labels {
                robot.push_str(", actions recorded: the expert's labels for the policy's states (DAgger)");
            }
            let rec = crate::record::recorder::Recorder::start(
                crate::record::recorder::RecorderConfig::new(store.clone(), info, robot),
                None,
            )
            .context("starting the recorder")?;
            cfg.recorder = rec.sender();
            cfg.first_run_id = work.first_run_id;
            Some(rec)
        }
        None => None,
    };
    let mut driver = EpisodeDriver::new(
        policy,
        DriverConfig {
            cfg,
            doors: cell.doors.mix(),
            first_seed: seeds.start,
            camera: args.camera_path,
            expert: None,
            expert_labels: args.expert_labels,
            inject: args.inject,
        },
    )?;
    for seed in seeds {
        let start = stage_source_start(args, cell.source, seed, cell.doors.mix().variant(seed))?;
        let e = driver.episode(start, end_on_success(args.timeout))?;
        anyhow::ensure!(e.seed == seed, "the driver ran seed {} for {seed}", e.seed);
        done(result_of(cell, e, references, state_names));
    }
    drop(driver);
    drop(recorder);
    Ok(())
}

fn label(cell: &Cell, cells: &[Cell]) -> String {
    let name = std::path::Path::new(&cell.model)
        .file_stem()
        .map_or(cell.model.clone(), |s| s.to_string_lossy().trim_start_matches("bundled:").to_owned());
    let mut l = name;
    if cells.iter().any(|c| c.source != cell.source) {
        l.push_str(&format!(" · {:?}", cell.source).to_lowercase());
    }
    if cells.iter().any(|c| c.doors != cell.doors) {
        l.push_str(" · ");
        l.push_str(cell.doors.name());
    }
    l
}

/// The JSON report over `results`, rows in `cells` order.
fn report(cells: &[Cell], results: &[EpisodeResult]) -> serde_json::Value {
    let per_cell: Vec<Vec<&RunMetrics>> =
        cells.iter().map(|c| results.iter().filter(|r| &r.cell == c).map(|r| &r.metrics).collect()).collect();
    let labels: Vec<String> = cells.iter().map(|c| label(c, cells)).collect();
    let rows: Vec<TableRow<'_>> =
        labels.iter().zip(&per_cell).map(|(l, m)| TableRow { label: l, metrics: m }).collect();
    let one = metrics::table_one(&rows);
    let two = metrics::table_two(&rows);
    let successes = results.iter().filter(|r| r.success).count();
    let n = results.len();
    let mut per_stage = serde_json::Map::new();
    for (i, s) in Stage::ALL.iter().enumerate() {
        let (mut ok, mut att) = (0, 0);
        for r in &two.rows {
            ok += r.stages[i].succeeded;
            att += r.stages[i].attempts;
        }
        per_stage.insert(s.name().to_owned(), json!({"succeeded": ok, "attempts": att}));
    }
    let virtual_s: f64 = results.iter().map(|r| r.time_s).sum();
    let cells_json: Vec<_> = cells
        .iter()
        .zip(&labels)
        .map(|(c, l)| {
            let rs: Vec<_> = results.iter().filter(|r| &r.cell == c).collect();
            let fallbacks = rs.iter().filter(|r| has_fallback(r)).count();
            let fallback_ok = rs.iter().filter(|r| has_fallback(r) && r.success).count();
            let injected = rs.iter().filter(|r| r.injected_at.is_some()).count();
            let injected_ok = rs.iter().filter(|r| r.injected_at.is_some() && r.success).count();
            let mut estimation = None::<EstimationScore>;
            for r in rs.iter().filter_map(|r| r.estimation.as_ref()) {
                estimation.get_or_insert_with(EstimationScore::default).add(r);
            }
            json!({"label": l, "model": c.model, "stage_source": c.source, "doors": c.doors, "episodes": rs.len(),
                   "successes": rs.iter().filter(|r| r.success).count(),
                   "fallbacks": {"episodes": fallbacks, "succeeded": fallback_ok},
                   "injected": {"episodes": injected, "succeeded": injected_ok},
                   "estimation": estimation.map(|s| s.summary(rs.len()))})
        })
        .collect();
    json!({
        "episodes": n,
        "success_rate": if n > 0 { successes as f64 / n as f64 } else { 0.0 },
        "per_stage": per_stage,
        "cells": cells_json,
        "results": results,
        "virtual_s": virtual_s,
        "table_one": one,
        "table_two": two,
        "table_one_markdown": one.markdown(),
        "table_two_markdown": two.markdown(),
    })
}

/// Whether the oracle sent the run back to S2 after a press or a push had started (its own
/// fall-back: the fist slipped off the lever, or the door latched again).
fn has_fallback(r: &EpisodeResult) -> bool {
    r.stage_changes
        .iter()
        .any(|(_, from, to, src)| src == "oracle" && *to == Stage::S2 && matches!(from, Some(Stage::S3 | Stage::S4)))
}

fn emit(out: &serde_json::Value, file: Option<&std::path::Path>, as_json: bool) -> anyhow::Result<()> {
    if let Some(p) = file {
        std::fs::write(p, serde_json::to_vec_pretty(out)?).with_context(|| format!("writing {}", p.display()))?;
    }
    if as_json {
        println!("{out}");
    } else {
        let n = out["episodes"].as_u64().unwrap_or(0);
        let rows = out["cells"].as_array().map_or(0, Vec::len);
        let wall = out["wall_s"].as_f64();
        let virt = out["virtual_s"].as_f64().unwrap_or(0.0);
        println!(
            "{n} episodes in {rows} cell(s); {virt:.0} s simulated{}",
            wall.map_or(String::new(), |w| format!(" in {w:.0} s ({:.1}× real time)", virt / w.max(1e-9)))
        );
        for c in out["cells"].as_array().into_iter().flatten() {
            let inj = &c["injected"];
            if inj["episodes"].as_u64().unwrap_or(0) > 0 {
                println!(
                    "{}: a press failed by injection in {} episode(s); {} of them succeeded after all",
                    c["label"].as_str().unwrap_or(""),
                    inj["episodes"],
                    inj["succeeded"]
                );
            }
            let est = &c["estimation"];
            if let Some(acc) = est["accuracy"].as_f64() {
                let pct =
                    |v: &serde_json::Value| v.as_f64().map_or("–".to_owned(), |x| format!("{:.1} %", 100.0 * x));
                let per: Vec<String> =
                    Stage::ALL.iter().map(|s| format!("{} {}", s.name(), pct(&est["per_stage"][s.name()]))).collect();
                println!(
                    "{}: the stage estimate agreed with the oracle on {:.1} % of {} ticks ({})",
                    c["label"].as_str().unwrap_or(""),
                    100.0 * acc,
                    est["ticks"],
                    per.join(", ")
                );
                if est["transitions"].as_u64().unwrap_or(0) > 0 {
                    println!(
                        "{}: followed, it made {} of the oracle's {} transitions (median delay {} ticks) and {} wrong \
                         moves: {} overrides needed ({:.2} per episode)",
                        c["label"].as_str().unwrap_or(""),
                        est["transitions_made"],
                        est["transitions"],
                        est["median_delay_ticks"],
                        est["wrong_moves"],
                        est["overrides_needed"],
                        est["overrides_per_episode"].as_f64().unwrap_or(0.0)
                    );
                }
            }
            let fb = &c["fallbacks"];
            if fb["episodes"].as_u64().unwrap_or(0) > 0 {
                println!(
                    "{}: the oracle sent {} episode(s) back to S2; {} of them succeeded",
                    c["label"].as_str().unwrap_or(""),
                    fb["episodes"],
                    fb["succeeded"]
                );
            }
        }
        println!(
            "\n{}\n{}",
            out["table_one_markdown"].as_str().unwrap_or(""),
            out["table_two_markdown"].as_str().unwrap_or("")
        );
    }
    Ok(())
}

/// `stageact eval merge`.
fn merge(args: &MergeArgs) -> anyhow::Result<()> {
    let mut cells: Vec<Cell> = Vec::new();
    let mut results: Vec<EpisodeResult> = Vec::new();
    let mut seen = BTreeMap::new();
    let (mut wall, mut shards) = (0.0f64, Vec::new());
    for f in &args.files {
        let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not JSON (an eval --out file?)", f.display()))?;
        let rs: Vec<EpisodeResult> = serde_json::from_value(v["results"].clone()).with_context(|| {
            format!("{}: field `results`: expected the episodes of `stageact eval --out`", f.display())
        })?;
        for c in v["cells"].as_array().into_iter().flatten() {
            let cell = Cell {
                model: c["model"].as_str().unwrap_or_default().to_owned(),
                source: serde_json::from_value(c["stage_source"].clone())
                    .with_context(|| format!("{}: a cell's `stage_source`", f.display()))?,
                doors: serde_json::from_value(c["doors"].clone())
                    .with_context(|| format!("{}: a cell's `doors`", f.display()))?,
            };
            if !cells.contains(&cell) {
                cells.push(cell);
            }
        }
        for r in rs {
            if let Some(prev) = seen.insert((r.cell.clone(), r.seed), f.display().to_string()) {
                anyhow::bail!(
                    "{}: seed {} of {} is also in {prev}: each episode must come from one shard",
                    f.display(),
                    r.seed,
                    r.cell.model
                );
            }
            results.push(r);
        }
        wall = wall.max(v["wall_s"].as_f64().unwrap_or(0.0));
        shards.push(json!({"file": f.display().to_string(), "shard": v["shard"], "seeds": v["seeds"]}));
    }
    results.sort_by(|a, b| (&a.cell, a.seed).cmp(&(&b.cell, b.seed)));
    let mut out = report(&cells, &results);
    out["merged"] = json!(shards);
    out["wall_s"] = json!(wall);
    emit(&out, args.out.as_deref(), args.json)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_seeds_into_contiguous_blocks_that_cover_them_once() {
        let b = blocks(10..20, 3);
        assert_eq!(b, vec![10..13, 13..16, 16..20]);
        assert_eq!(blocks(0..2, 4).iter().map(|r| r.end - r.start).sum::<u64>(), 2);
        assert_eq!(parse_shard("1/4"), Ok((1, 4)));
        assert!(parse_shard("4/4").unwrap_err().contains("0 ≤ K < N"));
        assert!(parse_shard("x").unwrap_err().contains("K/N"));
    }
}
