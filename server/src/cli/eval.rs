//! `stageact eval`: N seeded simulator episodes with a model, headless and in lockstep (faster
//! than real time where the machine allows), through the console's own control loop — the same
//! stage sources, scheduler, safety filter and events as `serve` — and the paper's tables over
//! them. An episode ends when the simulator's ground truth says the door is open and the robot
//! through (success), when the run ends by itself (abort, fault), or at the time limit (failed at
//! the oracle's stage then).

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use serde_json::json;

use stageact_policy::ColorOrder;

use crate::camera::{CameraFeed, CameraFrame};
use crate::control::{self, LoopConfig};
use crate::protocol::{Advance, ClientMessage, EventKind, RunState, StageSourceKind};
use crate::record::metrics::{self, RunInput, RunMetrics, Sample, TableRow};
use crate::record::store::stage_entries;
use crate::sim::lockstep::{LockstepHooks, LockstepRobot};
use crate::sim::{DoorVariant, EpisodeParams, HeadCamera, Sim};
use crate::stage::Stage;
use crate::sync::lock;

/// `stageact eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The StageACT ONNX model (default: the bundled one).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Episodes (seeds S, S+1, …).
    #[arg(long = "n", default_value_t = 10)]
    pub n: u64,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Door variant.
    #[arg(long, value_enum, default_value_t = DoorVariant::Latched)]
    pub variant: DoorVariant,
    /// Where stages come from: oracle (the paper's "Stage GT"), constant, random, sequence.
    #[arg(long, value_enum, default_value_t = EvalSource::Oracle)]
    pub stage_source: EvalSource,
    /// For constant: the stage; for the others: the first stage.
    #[arg(long, default_value = "S1")]
    pub stage: String,
    /// For sequence: the stages in order, e.g. "S1 S4 S5" (advanced by the oracle).
    #[arg(long)]
    pub sequence: Option<String>,
    /// Episode time limit, s (virtual).
    #[arg(long, default_value_t = 40.0)]
    pub timeout: f64,
    /// Write the JSON result here as well.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print JSON instead of the tables.
    #[arg(long)]
    pub json: bool,
}

/// Stage sources an unattended evaluation can use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalSource {
    /// The simulator's oracle.
    Oracle,
    /// One stage throughout.
    Constant,
    /// Random stages.
    Random,
    /// A sequence advanced by the oracle.
    Sequence,
}

fn start_message(args: &EvalArgs, episode: u64) -> anyhow::Result<ClientMessage> {
    let stage = Stage::parse(&args.stage).with_context(|| format!("--stage {:?}: expected S1…S5", args.stage))?;
    let sequence = match &args.sequence {
        Some(s) => Some(
            s.split([' ', ',', '>'])
                .filter(|p| !p.is_empty())
                .map(|p| Stage::parse(p).with_context(|| format!("--sequence: {p:?} is not a stage (S1…S5)")))
                .collect::<anyhow::Result<Vec<_>>>()?,
        ),
        None => None,
    };
    let stage_source = match args.stage_source {
        EvalSource::Oracle => StageSourceKind::Oracle,
        EvalSource::Constant => StageSourceKind::Constant,
        EvalSource::Random => StageSourceKind::Random,
        EvalSource::Sequence => StageSourceKind::Sequence,
    };
    Ok(ClientMessage::Start {
        stage_source,
        sequence,
        stage: Some(stage),
        advance: Advance::Oracle,
        seed: Some(args.seed + episode),
    })
}

/// Runs `stageact eval`.
pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.n > 0, "--n: expected at least one episode");
    anyhow::ensure!(
        args.timeout.is_finite() && args.timeout > 0.0,
        "--timeout: expected a finite number of seconds > 0, found {}",
        args.timeout
    );
    let (policy, model_name, _) = super::serve::load_model(args.model.as_deref())?;
    let contract = policy.contract().clone();
    let sim = Arc::new(Mutex::new(Sim::new(EpisodeParams::from_seed(args.seed, args.variant))));
    let robot = Arc::new(LockstepRobot::new(Arc::clone(&sim)));
    let hooks = LockstepHooks::new(Arc::clone(&sim), args.variant, args.seed);
    let feed = CameraFeed::local("simulator head camera (lockstep)");
    let mut camera = HeadCamera::new().context("opening the renderer for the head camera")?;
    let cfg = LoopConfig::for_contract(&contract);
    let hz = cfg.hz;
    let dt = Duration::try_from_secs_f64(1.0 / hz).context("the model's control rate")?;
    let mut lockstep = control::lockstep(cfg, policy, robot.clone(), Some(Arc::clone(&feed)), Some(Box::new(hooks)))
        .map_err(anyhow::Error::msg)?;
    let mut ticks = lockstep.outputs().ticks.subscribe();
    let mut events = lockstep.outputs().events.subscribe();

    let mut frame_id = 0u64;
    let mut publish = |sim: &Sim, t: f64| -> anyhow::Result<()> {
        let rgba = camera.render(sim)?;
        let mut rgb = Vec::with_capacity(rgba.len() / 4 * 3);
        for px in rgba.chunks_exact(4) {
            rgb.extend_from_slice(&px[..3]);
        }
        frame_id += 1;
        feed.publish(Arc::new(CameraFrame {
            frame_id,
            capture_time: Some(t),
            received: Instant::now(),
            decode_time: Duration::ZERO,
            width: 640,
            height: 480,
            rgb,
            color: ColorOrder::Rgb,
            jpeg: bytes::Bytes::new(),
            source_size: (640, 480),
        }));
        Ok(())
    };

    let mut results = Vec::new();
    let mut all_metrics: Vec<RunMetrics> = Vec::new();
    let wall = Instant::now();
    let mut virtual_s = 0.0;
    // One tick so the loop has observed the robot and the camera before the first start.
    publish(&lock(&sim), lockstep.time())?;
    lockstep.step();
    for episode in 0..args.n {
        let seed = args.seed + episode;
        publish(&lock(&sim), lockstep.time())?;
        lockstep.message(start_message(args, episode)?).map_err(|e| anyhow::anyhow!("episode {seed}: {e}"))?;
        let (mut samples, mut run_events) = (Vec::<Sample>::new(), Vec::new());
        let mut running_since = None;
        let mut ended = None;
        let episode_wall = Instant::now();
        loop {
            robot.advance(dt);
            publish(&lock(&sim), lockstep.time())?;
            lockstep.step();
            while let Ok(e) = events.try_recv() {
                if matches!(e.kind, EventKind::Abort | EventKind::Fault) {
                    ended = Some(format!("{:?}: {}", e.kind, e.detail));
                }
                run_events.push(e);
            }
            while let Ok(t) = ticks.try_recv() {
                if t.state == RunState::Running
                    && let Some(stage) = t.stage
                {
                    let since = *running_since.get_or_insert(t.t);
                    samples.push(Sample {
                        t: t.t - since,
                        stage,
                        state: Vec::new(),
                        velocity: t.velocity,
                        inference_ms: t.inference_ms,
                        lateness_ms: t.lateness_ms,
                    });
                }
            }
            let s = lockstep.status();
            let run = s.run.as_ref();
            if run.is_some_and(|r| r.state == RunState::Finished) {
                break;
            }
            // The ground truth's success ends the episode; so does the time limit, failed at the
            // oracle's stage.
            let (succeeded, oracle) = {
                let sim = lock(&sim);
                (sim.truth().success, sim.oracle_stage())
            };
            let mark = if succeeded {
                Some((true, None, "ground truth"))
            } else if run.map_or(0.0, |r| r.elapsed_s) >= args.timeout {
                Some((false, Some(oracle), "time limit"))
            } else {
                None
            };
            if let Some((success, failed_stage, note)) = mark {
                lockstep
                    .message(ClientMessage::MarkOutcome { success, failed_stage, note: note.into() })
                    .map_err(|e| anyhow::anyhow!("episode {seed}: {e}"))?;
            }
        }
        let entries = stage_entries(&run_events);
        let s = lockstep.status();
        let run = s.run.context("the run vanished")?;
        let success = run.outcome.as_ref().map(|o| o.success).unwrap_or(false);
        let duration = run.elapsed_s;
        virtual_s += duration;
        let m = metrics::run_metrics(&RunInput {
            samples: &samples,
            stages_entered: &entries,
            success: Some(success),
            duration_s: Some(duration),
            frames: 0,
            frames_dropped: 0,
            reference: None,
        });
        let failed_stage = run.outcome.as_ref().and_then(|o| o.failed_stage);
        results.push(json!({
            "seed": seed,
            "success": success,
            "failed_stage": failed_stage,
            "time_s": duration,
            "end": run.end,
            "ended_by": ended,
            "truth": run.truth,
            "stages": m.stages,
            "inference_ms": m.inference_ms,
            "ticks": m.ticks,
            "realtime_factor": duration / episode_wall.elapsed().as_secs_f64().max(1e-9),
        }));
        all_metrics.push(m);
        // Back to idle for the next episode (a new start resets the simulator).
        let _ = lockstep.message(ClientMessage::Release);
        for _ in 0..3 {
            robot.advance(dt);
            lockstep.step();
        }
        while events.try_recv().is_ok() {}
        while ticks.try_recv().is_ok() {}
    }

    let refs: Vec<&RunMetrics> = all_metrics.iter().collect();
    let label =
        std::path::Path::new(&model_name).file_stem().map_or(model_name.clone(), |s| s.to_string_lossy().into_owned());
    let rows = [TableRow { label: label.trim_start_matches("bundled:"), metrics: &refs }];
    let one = metrics::table_one(&rows);
    let two = metrics::table_two(&rows);
    let successes = all_metrics.iter().filter(|m| m.success == Some(true)).count();
    let per_stage: serde_json::Map<String, serde_json::Value> = Stage::ALL
        .iter()
        .zip(two.rows[0].stages.iter())
        .map(|(s, c)| (s.name().to_owned(), json!({"succeeded": c.succeeded, "attempts": c.attempts})))
        .collect();
    let out = json!({
        "episodes": args.n,
        "success_rate": successes as f64 / args.n as f64,
        "per_stage": per_stage,
        "results": results,
        "model": model_name,
        "stage_source": format!("{:?}", args.stage_source).to_lowercase(),
        "variant": format!("{:?}", args.variant),
        "virtual_s": virtual_s,
        "wall_s": wall.elapsed().as_secs_f64(),
        "table_one": one,
        "table_two": two,
    });
    if let Some(p) = &args.out {
        std::fs::write(p, serde_json::to_vec_pretty(&out)?).with_context(|| format!("writing {}", p.display()))?;
    }
    if args.json {
        println!("{out}");
    } else {
        println!(
            "{} episodes, {:?} seeds from {}, stage source {:?}: {successes} succeeded; {:.0} s simulated in {:.0} s",
            args.n,
            args.variant,
            args.seed,
            args.stage_source,
            virtual_s,
            wall.elapsed().as_secs_f64()
        );
        println!("\n{}\n{}", one.markdown(), two.markdown());
    }
    Ok(())
}
