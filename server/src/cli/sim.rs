//! `stageact sim …`: the built-in simulator, as a real-time Zenoh peer playing the robot
//! (`stageact sim`), or stepped in lockstep for headless episodes (`stageact sim episodes`).

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use serde::Serialize;

use super::bridge::ZenohArgs;
use crate::bridge::Keys;
use crate::sim::{DoorVariant, EpisodeParams, GroundTruth, Sim, SimPeer, run_expert};
use crate::stage::Stage;

/// `stageact sim`.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SimArgs {
    /// Lockstep subcommands; without one, run the simulator as a Zenoh peer.
    #[command(subcommand)]
    pub command: Option<SimCommand>,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Door variant.
    #[arg(long, value_enum, default_value_t = DoorVariant::Latched)]
    pub variant: DoorVariant,
    /// Zenoh options. Without --listen/--connect the simulator listens on tcp/127.0.0.1:7447.
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Stop after this many seconds (default: run until interrupted).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
}

/// Lockstep subcommands.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Run N seeded episodes headless with the scripted expert and print the outcomes.
    Episodes(EpisodesArgs),
}

/// `stageact sim episodes`.
#[derive(Debug, Args)]
pub struct EpisodesArgs {
    /// Number of episodes (seeds S, S+1, …).
    #[arg(long = "n", default_value_t = 10)]
    pub n: u64,
    /// Drive the robot with the scripted expert (the only driver headless episodes have today).
    #[arg(long, default_value_t = true)]
    pub expert: bool,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Door variant.
    #[arg(long, value_enum, default_value_t = DoorVariant::Latched)]
    pub variant: DoorVariant,
    /// Episode time limit, s.
    #[arg(long, default_value_t = 40.0)]
    pub timeout: f32,
    /// Print `{"episodes", "success_rate", "per_stage", "results"}` as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `stageact sim …`.
pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    match &args.command {
        Some(SimCommand::Episodes(e)) => episodes(e),
        None => peer(args),
    }
}

fn peer(args: &SimArgs) -> anyhow::Result<()> {
    let mut opts = args.zenoh.session_options();
    if opts.listen.is_empty() && opts.connect.is_empty() {
        opts.listen.push("tcp/127.0.0.1:7447".into());
    }
    let keys = Keys::new(args.zenoh.scope.as_deref())?;
    let session = opts.open()?;
    let params = EpisodeParams::from_seed(args.seed, args.variant);
    let peer = SimPeer::start(&session, &keys, Sim::new(params))?;
    eprintln!(
        "stageact sim: seed {} ({:?}), zenoh {}, keys {}…; Ctrl-C to stop",
        args.seed,
        args.variant,
        opts.describe(),
        keys.lowstate
    );
    let start = Instant::now();
    let limit = match args.duration {
        Some(s) => {
            Some(Duration::try_from_secs_f64(s).map_err(|_| anyhow::anyhow!("--duration {s}: expected seconds >= 0"))?)
        }
        None => None,
    };
    loop {
        std::thread::sleep(Duration::from_secs(1));
        if let Some(s) = peer.snapshot() {
            eprintln!(
                "t {:6.1} s  oracle {}  door {:+.2} rad  handle {:+.2} rad  latched {}  commands {}  late steps {}",
                s.time,
                s.oracle_stage,
                s.door_angle,
                s.handle_angle,
                s.latched,
                peer.stats().commands.load(std::sync::atomic::Ordering::Relaxed),
                peer.stats().late_steps.load(std::sync::atomic::Ordering::Relaxed),
            );
        }
        if limit.is_some_and(|l| start.elapsed() >= l) {
            break;
        }
    }
    drop(peer);
    zenoh::Wait::wait(session.close()).map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    Ok(())
}

#[derive(Debug, Serialize)]
struct EpisodeResult {
    seed: u64,
    success: bool,
    time_s: Option<f64>,
    failed_stage: Option<Stage>,
    max_door_angle: f32,
    bumps: u32,
}

#[derive(Debug, Serialize)]
struct Summary {
    episodes: u64,
    success_rate: f64,
    per_stage: std::collections::BTreeMap<String, [u64; 2]>,
    results: Vec<EpisodeResult>,
}

fn episodes(args: &EpisodesArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.expert, "--expert is the only driver for headless episodes today");
    anyhow::ensure!(args.n > 0, "--n {}: expected at least one episode", args.n);
    let mut results = Vec::new();
    let mut truths: Vec<GroundTruth> = Vec::new();
    for seed in args.seed..args.seed + args.n {
        let (truth, _) = run_expert(EpisodeParams::from_seed(seed, args.variant), 30.0, args.timeout);
        if !args.json {
            println!(
                "seed {seed:>4}: {}{}",
                if truth.success { "success" } else { "failed" },
                match (truth.success_time, truth.failed_stage) {
                    (Some(t), _) => format!(" in {t:.1} s"),
                    (None, Some(s)) => format!(" at {s}"),
                    _ => String::new(),
                }
            );
        }
        results.push(EpisodeResult {
            seed,
            success: truth.success,
            time_s: truth.success_time,
            failed_stage: truth.failed_stage,
            max_door_angle: truth.max_door_angle,
            bumps: truth.bumps,
        });
        truths.push(truth);
    }
    let n = results.len() as u64;
    let ok = results.iter().filter(|r| r.success).count() as u64;
    // Per stage: [entered, succeeded]; a stage succeeded if the next one (or success) was reached.
    let mut per_stage = std::collections::BTreeMap::new();
    for s in Stage::ALL {
        let entered = truths.iter().filter(|t| t.stage_entered[s.index()].is_some()).count() as u64;
        let passed = truths
            .iter()
            .filter(|t| t.stage_entered[s.index()].is_some())
            .filter(|t| t.success || Stage::ALL.iter().any(|l| *l > s && t.stage_entered[l.index()].is_some()))
            .count() as u64;
        per_stage.insert(s.name().to_owned(), [entered, passed]);
    }
    let summary = Summary { episodes: n, success_rate: ok as f64 / n as f64, per_stage, results };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary).context("printing the summary")?);
    } else {
        println!("{ok}/{n} succeeded ({:.0} %)", summary.success_rate * 100.0);
    }
    Ok(())
}
