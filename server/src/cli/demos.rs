//! `stageact demos`: demonstrations for training — the scripted expert driving seeded simulator
//! episodes through the console's lockstep control loop (its commands through the same safety
//! filter and robot interface as a policy's), each episode recorded as an ordinary run (MCAP +
//! summary in the run store, so the runs viewer shows them) with the expert's own stage label
//! on every tick and the live camera path's JPEG frames.
//!
//! An episode ends once the expert has rested in S5 for a second with the door open and the
//! robot through (success), or at the time limit (failed, at the oracle's stage). Failed episodes
//! are recorded too and marked so; the trainer skips them unless asked.

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::Context;
use clap::Args;

use super::progress;
use crate::control::LoopConfig;
use crate::protocol::{Advance, ClientMessage, StageSourceKind};
use crate::record::recorder::{Recorder, RecorderConfig};
use crate::record::store::{ModelInfo, RunStore};
use crate::sim::StageHolds;
use crate::sim::driver::{CameraPath, DriverConfig, EpisodeDriver, Mark, Perturbation, Variation, View};
use crate::sim::{DoorMix, DoorVariant};
use crate::stage::Stage;

/// `stageact demos`.
#[derive(Debug, Args)]
pub struct DemosArgs {
    /// Episodes (seeds S, S+1, …).
    #[arg(long = "n", default_value_t = 50)]
    pub n: u64,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Share of latch-free doors, 0–1 (each seed's door decided by the seed alone; 0 = all
    /// latched, 1 = all latch-free).
    #[arg(long, default_value_t = 0.5)]
    pub variant_mix: f64,
    /// DART-style perturbation scale of what is sent (0 = none; 1 = base velocity σ 0.06 m/s,
    /// 0.04 m/s, 0.12 rad/s and arm joints σ 0.04 rad, held 0.5–1.5 s); the recorded action stays
    /// the expert's own.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f32,
    /// The share of the expert's stage changes (S1 → S2, S1 → S4, S2 → S3, S3 → S4) it holds
    /// back, 0–1: it stays in the stage it is finishing for `--hold-seconds`, doing what that
    /// stage does at its end (looking at the handle, ready above the lever, the lever held down),
    /// as a policy waiting for the operator's next prompt; the label is the held stage.
    #[arg(long, default_value_t = 0.0)]
    pub stage_holds: f32,
    /// How long a held stage lasts, s: MIN,MAX (drawn uniformly per hold).
    #[arg(long, value_name = "MIN,MAX", default_value = "1,4", value_parser = parse_seconds)]
    pub hold_seconds: (f32, f32),
    /// Episode time limit, s (virtual).
    #[arg(long, default_value_t = 40.0)]
    pub timeout: f64,
    /// Episodes in parallel (default: the cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// The data directory the runs go to (`DIR/runs/<id>/`; `serve --data-dir DIR` shows them).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

/// `MIN,MAX` seconds, 0 ≤ MIN ≤ MAX.
fn parse_seconds(s: &str) -> Result<(f32, f32), String> {
    let (lo, hi) = s.split_once(',').ok_or_else(|| format!("expected MIN,MAX seconds, found {s:?}"))?;
    let parse = |v: &str| v.trim().parse::<f32>().map_err(|e| format!("{v:?} is not a number of seconds: {e}"));
    let (lo, hi) = (parse(lo)?, parse(hi)?);
    if !(lo >= 0.0 && hi >= lo && hi.is_finite()) {
        return Err(format!("expected 0 ≤ MIN ≤ MAX, found {lo},{hi}"));
    }
    Ok((lo, hi))
}

/// The expert's stop rule: S5 held for a second with the task done, or the time limit.
fn end_rule(timeout_s: f64) -> impl FnMut(&View<'_>) -> Option<Mark> {
    move |v| {
        if v.truth.success && v.stage == Stage::S5 && v.in_stage_s >= 1.0 {
            Some(Mark { success: true, failed_stage: None, note: "expert finished; ground truth success" })
        } else if v.elapsed_s >= timeout_s {
            let failed_stage = if v.truth.success { None } else { Some(v.oracle) };
            Some(Mark { success: v.truth.success, failed_stage, note: "time limit" })
        } else {
            None
        }
    }
}

/// Runs `stageact demos`.
pub fn run(args: &DemosArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.n > 0, "--n: expected at least one episode");
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.variant_mix),
        "--variant-mix: expected a share between 0 and 1, found {}",
        args.variant_mix
    );
    anyhow::ensure!(args.noise >= 0.0 && args.noise.is_finite(), "--noise: expected ≥ 0, found {}", args.noise);
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.stage_holds),
        "--stage-holds: expected a share between 0 and 1, found {}",
        args.stage_holds
    );
    anyhow::ensure!(args.timeout.is_finite() && args.timeout > 0.0, "--timeout: expected seconds > 0");
    let store = RunStore::open(&args.out).with_context(|| format!("opening --out {}", args.out.display()))?;
    let first_id = store.next_id()?;
    let doors = match args.variant_mix {
        m if m <= 0.0 => DoorMix::Only(DoorVariant::Latched),
        m if m >= 1.0 => DoorMix::Only(DoorVariant::NoLatch),
        m => DoorMix::Mixed { latch_free: m },
    };
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, std::num::NonZero::get))
        .clamp(1, args.n as usize);
    let bar = Mutex::new(progress::Episodes::new("demos", args.n));
    let failures = Mutex::new(Vec::new());
    let first_error = Mutex::new(None::<anyhow::Error>);
    let wall = std::time::Instant::now();
    let virtual_s = Mutex::new(0.0f64);
    std::thread::scope(|scope| {
        let mut handles = Vec::new();
        for j in 0..jobs as u64 {
            // Job j records episodes [a, b) as runs first_id + a …, so ids never collide.
            let (a, b) = (j * args.n / jobs as u64, (j + 1) * args.n / jobs as u64);
            let (store, bar, failures, first_error, virtual_s) = (&store, &bar, &failures, &first_error, &virtual_s);
            handles.push(scope.spawn(move || {
                let r = run_block(args, store, doors, first_id + a, args.seed + a..args.seed + b, |seed, ok, t| {
                    crate::sync::lock(bar).episode(ok);
                    *crate::sync::lock(virtual_s) += t;
                    if !ok {
                        crate::sync::lock(failures).push(seed);
                    }
                });
                if let Err(e) = r {
                    crate::sync::lock(first_error).get_or_insert(e);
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
    let mut failures = failures.into_inner().unwrap_or_default();
    failures.sort_unstable();
    let virtual_s = virtual_s.into_inner().unwrap_or_default();
    println!(
        "{} demonstrations ({}) as runs {}–{} in {}; {} failed{}; {virtual_s:.0} s simulated in {:.0} s",
        args.n,
        doors.describe(),
        first_id,
        first_id + args.n - 1,
        store.dir().display(),
        failures.len(),
        if failures.is_empty() { String::new() } else { format!(" (seeds {failures:?})") },
        wall.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_block(
    args: &DemosArgs,
    store: &RunStore,
    doors: DoorMix,
    first_run_id: u64,
    seeds: std::ops::Range<u64>,
    mut done: impl FnMut(u64, bool, f64),
) -> anyhow::Result<()> {
    if seeds.is_empty() {
        return Ok(());
    }
    // The bundled model gives the contract (state and action names, rate); it does not run.
    let (policy, _, _) = super::serve::load_model(None, stageact_policy::Device::Cpu)?;
    let c = policy.contract().clone();
    let model = ModelInfo {
        path: "expert".into(),
        sha256: String::new(),
        name: "scripted-expert".into(),
        control_hz: c.control_hz,
        chunk_size: c.chunk_size,
        stage_names: c.stage_names.clone(),
        state_names: c.state_names.clone(),
        action_names: c.action_names.clone(),
    };
    let robot = format!(
        "simulator (lockstep), doors {}, expert perturbation {}, {}, camera render → JPEG → decode",
        doors.describe(),
        args.noise,
        describe_holds(args.stage_holds, args.hold_seconds)
    );
    let recorder =
        Recorder::start(RecorderConfig::new(store.clone(), model, robot), None).context("starting the recorder")?;
    let cfg = LoopConfig { recorder: recorder.sender(), first_run_id, ..LoopConfig::for_contract(&c) };
    let mut driver = EpisodeDriver::new(
        policy,
        DriverConfig {
            cfg,
            doors,
            first_seed: seeds.start,
            camera: CameraPath::Jpeg,
            expert: Some(Variation {
                noise: Perturbation { scale: args.noise },
                holds: StageHolds { share: args.stage_holds, seconds: args.hold_seconds },
            }),
            expert_labels: false,
            inject: None,
        },
    )?;
    for seed in seeds {
        let start = ClientMessage::Start {
            stage_source: StageSourceKind::Expert,
            sequence: None,
            stage: Some(Stage::S1),
            advance: Advance::Operator,
            seed: Some(seed),
            episode_seed: None,
            door: None,
        };
        let e = driver.episode(start, end_rule(args.timeout))?;
        anyhow::ensure!(e.seed == seed, "the driver ran seed {} for {seed}", e.seed);
        done(seed, e.run.outcome.as_ref().is_some_and(|o| o.success), e.run.elapsed_s);
    }
    drop(driver);
    // Dropping the recorder drains its queue and closes the last run.
    drop(recorder);
    Ok(())
}

/// The stage holds as the run store's robot line names them.
fn describe_holds(share: f32, (min, max): (f32, f32)) -> String {
    if share > 0.0 { format!("stage holds {share} for {min}–{max} s") } else { "no stage holds".to_owned() }
}

#[cfg(test)]
mod tests {
    use super::{describe_holds, parse_seconds};

    #[test]
    fn the_robot_line_names_holds_only_where_there_are_some() {
        assert_eq!(describe_holds(0.8, (1.0, 4.0)), "stage holds 0.8 for 1–4 s");
        assert_eq!(describe_holds(0.0, (1.0, 4.0)), "no stage holds");
    }

    #[test]
    fn hold_seconds_are_min_comma_max_and_a_bad_range_is_named() {
        assert_eq!(parse_seconds("1,4"), Ok((1.0, 4.0)));
        assert_eq!(parse_seconds(" 0.5 , 0.5"), Ok((0.5, 0.5)));
        assert!(parse_seconds("4").unwrap_err().contains("expected MIN,MAX"));
        assert!(parse_seconds("3,1").unwrap_err().contains("0 ≤ MIN ≤ MAX, found 3,1"));
        assert!(parse_seconds("-1,2").unwrap_err().contains("found -1,2"));
        assert!(parse_seconds("a,2").unwrap_err().contains("\"a\" is not a number"));
    }
}
