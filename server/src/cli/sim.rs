//! `stageact sim …`: the built-in simulator, as a real-time Zenoh peer playing the robot
//! (`stageact sim`), or stepped in lockstep for headless episodes (`stageact sim episodes`).

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use serde::Serialize;

use super::bridge::ZenohArgs;
use crate::bridge::Keys;
use crate::protocol::Door;
use crate::sim::camera::HeadCamera;
use crate::sim::{DoorVariant, EpisodeParams, Expert, GroundTruth, PeerOptions, Sim, SimPeer, run_observed};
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
    #[arg(long, value_enum, default_value_t = Door::Latched)]
    pub variant: Door,
    /// Zenoh options. Without --listen/--connect the simulator listens on tcp/127.0.0.1:7447.
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Stop after this many seconds (default: run until interrupted).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Do not render or publish the head camera (for machines without a graphics adapter).
    #[arg(long)]
    pub no_camera: bool,
}

/// Lockstep subcommands.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Run N seeded episodes headless with the scripted expert and print the outcomes.
    Episodes(EpisodesArgs),
    /// Measure the lockstep cost of a 30 Hz control tick: physics, rendering, JPEG encoding.
    Bench(BenchArgs),
}

/// `stageact sim bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Control ticks to time (the expert drives; episodes restart when they end).
    #[arg(long, default_value_t = 900)]
    pub ticks: usize,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Time physics only (no renderer needed).
    #[arg(long)]
    pub no_render: bool,
    /// Print the medians as JSON.
    #[arg(long)]
    pub json: bool,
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
    #[arg(long, value_enum, default_value_t = Door::Latched)]
    pub variant: Door,
    /// Episode time limit, s.
    #[arg(long, default_value_t = 40.0)]
    pub timeout: f32,
    /// Print `{"episodes", "success_rate", "per_stage", "results"}` as JSON.
    #[arg(long)]
    pub json: bool,
    /// Render the head camera and save JPEGs as `DIR/seed-NNNN/tick-NNNNN-<stage>.jpg` (e.g. `tick-00030-S2.jpg`).
    #[arg(long, value_name = "DIR")]
    pub save_frames: Option<std::path::PathBuf>,
    /// With --save-frames: keep every Nth control tick (30 = one frame per simulated second).
    #[arg(long, value_name = "N", default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..))]
    pub frame_every: u64,
}

/// Runs `stageact sim …`.
pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    match &args.command {
        Some(SimCommand::Episodes(e)) => episodes(e),
        Some(SimCommand::Bench(b)) => bench(b),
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
    let params = EpisodeParams::from_seed(args.seed, args.variant.into());
    let peer = SimPeer::start(
        &session,
        &keys,
        Sim::new(params),
        PeerOptions { camera: !args.no_camera, ..PeerOptions::default() },
    )
    .context("starting the simulator (--no-camera runs it without the head camera)")?;
    eprintln!(
        "stageact sim: seed {} ({:?}), zenoh {}, keys {}…, camera {}; Ctrl-C to stop",
        args.seed,
        args.variant,
        opts.describe(),
        keys.lowstate,
        if args.no_camera { "off".to_owned() } else { format!("on {}", keys.camera) }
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
            let relaxed = std::sync::atomic::Ordering::Relaxed;
            let camera = peer.camera_stats().map_or(String::new(), |c| {
                format!(
                    "  frames {} (dropped {}, {:.1} ms)",
                    c.frames.load(relaxed),
                    c.dropped.load(relaxed),
                    c.last_frame_us.load(relaxed) as f64 / 1000.0
                )
            });
            eprintln!(
                "t {:6.1} s  oracle {}  door {:+.2} rad  handle {:+.2} rad  latched {}  commands {}  late steps {}{camera}",
                s.time,
                s.oracle_stage,
                s.door_angle,
                s.handle_angle,
                s.latched,
                peer.stats().commands.load(relaxed),
                peer.stats().late_steps.load(relaxed),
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
    let mut camera = match &args.save_frames {
        Some(dir) => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating --save-frames {}", dir.display()))?;
            let camera = HeadCamera::new()?;
            eprintln!("rendering the head camera with {}", camera.adapter());
            Some((camera, dir))
        }
        None => None,
    };
    let mut results = Vec::new();
    let mut truths: Vec<GroundTruth> = Vec::new();
    for seed in args.seed..args.seed + args.n {
        let params = EpisodeParams::from_seed(seed, args.variant.into());
        let mut tick = 0u64;
        let (truth, _) = run_observed(params, Expert::default(), 30.0, args.timeout, |sim, stage| {
            if let Some((camera, dir)) = camera.as_mut()
                && tick.is_multiple_of(args.frame_every)
            {
                let episode_dir = dir.join(format!("seed-{seed:04}"));
                let path = episode_dir.join(format!("tick-{tick:05}-{}.jpg", stage.name()));
                let jpeg = camera.jpeg(sim, &[]).with_context(|| format!("rendering seed {seed} tick {tick}"))?;
                std::fs::create_dir_all(&episode_dir)
                    .and_then(|()| std::fs::write(&path, jpeg))
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            tick += 1;
            anyhow::Ok(())
        })?;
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

#[derive(Debug, Serialize)]
struct BenchReport {
    ticks: usize,
    adapter: Option<String>,
    /// Medians per 30 Hz control tick, ms.
    physics_ms: f64,
    render_ms: Option<f64>,
    jpeg_ms: Option<f64>,
    total_ms: f64,
    /// Simulated time per wall time at the median tick.
    realtime_physics: f64,
    realtime_total: f64,
    jpeg_bytes_median: Option<usize>,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn bench(args: &BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.ticks > 0, "--ticks {}: expected at least one tick", args.ticks);
    const DT: f32 = 1.0 / 30.0;
    let mut renderer = match args.no_render {
        true => None,
        false => Some((crate::sim::render::Renderer::new()?, crate::sim::render::JpegWriter::default())),
    };
    let mut scene = crate::sim::render::Scene::default();
    let mut seed = args.seed;
    let mut sim = Sim::new(EpisodeParams::from_seed(seed, DoorVariant::Latched));
    let mut expert = Expert::default();
    let (mut physics, mut render, mut jpeg, mut total, mut sizes) = (vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..args.ticks {
        if expert.done() || sim.time() > 30.0 {
            seed += 1;
            sim = Sim::new(EpisodeParams::from_seed(seed, DoorVariant::Latched));
            expert = Expert::default();
        }
        let t0 = Instant::now();
        let cmd = expert.act(&sim.privileged(), DT);
        sim.apply_command(&cmd, 0.3);
        sim.advance(DT);
        let t1 = Instant::now();
        physics.push((t1 - t0).as_secs_f64() * 1e3);
        if let Some((r, j)) = renderer.as_mut() {
            sim.scene(&mut scene);
            let rgba = r.render(&scene)?;
            let t2 = Instant::now();
            let bytes = j.encode(&[], rgba)?.len();
            let t3 = Instant::now();
            render.push((t2 - t1).as_secs_f64() * 1e3);
            jpeg.push((t3 - t2).as_secs_f64() * 1e3);
            sizes.push(bytes as f64);
            total.push((t3 - t0).as_secs_f64() * 1e3);
        } else {
            total.push((t1 - t0).as_secs_f64() * 1e3);
        }
    }
    let physics_ms = median(&mut physics);
    let total_ms = median(&mut total);
    let tick_ms = f64::from(DT) * 1e3;
    let rendered = renderer.is_some();
    let report = BenchReport {
        ticks: args.ticks,
        adapter: renderer.as_ref().map(|(r, _)| r.adapter().to_owned()),
        physics_ms,
        render_ms: rendered.then(|| median(&mut render)),
        jpeg_ms: rendered.then(|| median(&mut jpeg)),
        total_ms,
        realtime_physics: tick_ms / physics_ms,
        realtime_total: tick_ms / total_ms,
        jpeg_bytes_median: rendered.then(|| median(&mut sizes) as usize),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report).context("printing the report")?);
    } else {
        let profile = if cfg!(debug_assertions) { "debug build (our code unoptimised)" } else { "release build" };
        println!("{} ticks of 33.3 ms, medians, {profile}:", report.ticks);
        println!("  physics + expert  {:7.3} ms  ({:.1}x real time)", report.physics_ms, report.realtime_physics);
        if let (Some(r), Some(j), Some(a)) = (report.render_ms, report.jpeg_ms, &report.adapter) {
            println!("  render 640x480    {r:7.3} ms  on {a}");
            println!("  JPEG q95          {j:7.3} ms  ({} bytes)", report.jpeg_bytes_median.unwrap_or(0));
            println!("  total             {:7.3} ms  ({:.1}x real time)", report.total_ms, report.realtime_total);
        }
    }
    Ok(())
}
