//! `stageact model …`: inspect, run and benchmark a StageACT ONNX model.
//!
//! Run with `cargo run -- model inspect policy/models/fixtures/stageact_tiny.onnx`.
//!
//! ```sh
//! stageact model inspect MODEL [--json] [--sidecar FILE | --no-sidecar]
//! stageact model run MODEL --image FILE.png --qpos '[29 numbers]' [--stage S3|3] [--bgr] [--threads N]
//! stageact model bench MODEL [--runs N] [--threads 1,2] [--frame 480x640] [--no-rewrites]
//!                      [--infer-only] [--gap-ms MS] [--json]
//! ```
//!
//! `model inspect` prints the contract (and a trained model's `stageact.training`). `model run`
//! prints `{"actions": [[32 floats] × chunk]}`. `model bench` reports load time, and the median and
//! p99 of pre-processing, inference and both, per thread count; each run pre-processes then
//! infers, as the console's inference thread does, or with `--infer-only` the inferences run back
//! to back (the network alone). `--gap-ms 30` idles before each run as a 30 Hz loop leaves the
//! machine between inferences (caches and idle pool threads go cold: the first run after an idle
//! period is slower). `--no-rewrites` turns the load-time convolution rewrites off
//! ([`stageact_policy::tune`]). Every failure exits non-zero with a one-line reason. The contract
//! the commands check is documented in [`stageact_policy::contract`].
//!
//! To compare with onnxruntime on the same file, `policy/train/bench_onnxruntime.py MODEL --tract
//! target/release/stageact --rounds 40 --runs 50 --threads 1,2 [--gap-ms 30]` alternates short
//! rounds of onnxruntime (in its own process) and `stageact model bench --infer-only`, so a noisy
//! machine's drift hits both alike, and reports the median per-round ratio.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use stageact_policy::{ColorOrder, Contract, Frame, ModelFile, Observation, Policy, Sidecar};

/// Model subcommands.
#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Print a model's contract (names, shapes, stats, chunk, stages) and whether it validates.
    Inspect(InspectArgs),
    /// Run a model once on an image and a joint state; print the raw action chunk as JSON.
    Run(RunArgs),
    /// Measure load time and inference latency (median, p99) at 1 and 2 threads.
    Bench(BenchArgs),
}

/// Which sidecar to apply.
#[derive(Debug, Args)]
pub struct SidecarArgs {
    /// Sidecar JSON overriding the ONNX metadata (default: `<model>.json` when it exists).
    #[arg(long, value_name = "FILE", conflicts_with = "no_sidecar")]
    pub sidecar: Option<PathBuf>,
    /// Ignore any sidecar; use the ONNX metadata alone.
    #[arg(long)]
    pub no_sidecar: bool,
}

impl From<&SidecarArgs> for Sidecar {
    fn from(a: &SidecarArgs) -> Self {
        match (&a.sidecar, a.no_sidecar) {
            (Some(p), _) => Sidecar::Path(p.clone()),
            (None, true) => Sidecar::Ignore,
            (None, false) => Sidecar::Auto,
        }
    }
}

/// `model inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// The ONNX model file.
    pub model: PathBuf,
    #[command(flatten)]
    pub sidecar: SidecarArgs,
    /// Print the contract as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `model run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The ONNX model file.
    pub model: PathBuf,
    /// Image file (PNG or JPEG), any size: it is resized to the model's input with its filter.
    #[arg(long, value_name = "FILE")]
    pub image: PathBuf,
    /// Joint state as a JSON array of `state_dim` numbers (raw, rad), e.g. `[0.1, …]`.
    #[arg(long, value_name = "JSON_ARRAY")]
    pub qpos: String,
    /// Stage to give: a stage name (`S3`) or its 1-based number (`3`). Default: the first stage.
    #[arg(long, value_name = "N")]
    pub stage: Option<String>,
    /// The image file's channels are in BGR order (as OpenCV writes them).
    #[arg(long)]
    pub bgr: bool,
    /// Kernel threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Where the graph runs: `cpu`, `cuda` or `auto` (a GPU not usable falls back to the CPU, said
    /// on standard error).
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda|auto")]
    pub device: stageact_policy::Device,
    #[command(flatten)]
    pub sidecar: SidecarArgs,
}

/// `model bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// The ONNX model file.
    pub model: PathBuf,
    /// Timed inferences per thread count (after 5 warm-up runs).
    #[arg(long, default_value_t = 100)]
    pub runs: usize,
    /// Thread counts to measure, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Frame size fed to the model, HxW (the robot's camera is 480x640; it is resized).
    #[arg(long, default_value = "480x640", value_name = "HxW")]
    pub frame: String,
    /// Load without the kernel choices of `stageact_policy::tune` (to measure what they save).
    #[arg(long)]
    pub no_rewrites: bool,
    /// Where the graph runs: `cpu`, `cuda` or `auto`. The results say where it ran; a GPU asked
    /// for and not usable falls back to the CPU, said on standard error.
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda|auto")]
    pub device: stageact_policy::Device,
    /// Time the network alone, back to back: pre-process the frame once per run in a loop of its
    /// own first, then run inference `--runs` times in a row (how onnxruntime's side of
    /// `policy/train/bench_onnxruntime.py` is timed). Without it each run pre-processes, then
    /// infers, as the console's inference thread does.
    #[arg(long)]
    pub infer_only: bool,
    /// Idle this many milliseconds before each timed run, as a 30 Hz control loop leaves the
    /// machine between two inferences (caches and idle pool workers go cold).
    #[arg(long, default_value_t = 0.0, value_name = "MS")]
    pub gap_ms: f64,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub sidecar: SidecarArgs,
}

/// Runs a model subcommand.
pub fn run(cmd: &ModelCommand) -> anyhow::Result<()> {
    match cmd {
        ModelCommand::Inspect(a) => inspect(a),
        ModelCommand::Run(a) => run_once(a),
        ModelCommand::Bench(a) => bench(a),
    }
}

fn inspect(a: &InspectArgs) -> anyhow::Result<()> {
    let file = ModelFile::open(&a.model, &Sidecar::from(&a.sidecar))?;
    let summary = describe(&file);
    let started = Instant::now();
    let policy = Policy::from_file(file, &stageact_policy::LoadOptions::default())?;
    let prepare_ms = started.elapsed().as_secs_f64() * 1e3;
    if a.json {
        let doc = serde_json::json!({
            "model": a.model,
            "valid": true,
            "prepare_ms": prepare_ms,
            "contract": policy.contract(),
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{summary}");
        println!(
            "valid: yes (contract matches the graph; tract typed, optimised and planned it in {prepare_ms:.0} ms)"
        );
    }
    Ok(())
}

/// The human-readable contract summary.
fn describe(file: &ModelFile) -> String {
    use std::fmt::Write;
    let c: &Contract = &file.contract;
    let mut s = String::new();
    let _ = writeln!(s, "model:      {}", file.path.display());
    if let Some(sc) = &file.sidecar {
        let _ = writeln!(s, "sidecar:    {}", sc.display());
    }
    let _ = writeln!(s, "producer:   {} (opset {})", file.producer, file.opset.map_or("?".into(), |o| o.to_string()));
    if let Some(src) = &c.source {
        let _ = writeln!(s, "source:     {src}");
    }
    let _ = writeln!(s, "inputs:");
    for (name, shape) in c.input_shapes() {
        let _ = writeln!(s, "  {name:<6} f32 {}", stageact_policy::contract::fmt_shape(&shape));
    }
    let _ = writeln!(s, "output:     actions f32 {}", stageact_policy::contract::fmt_shape(&c.output_shape()));
    let _ = writeln!(
        s,
        "chunk:      {} actions × {} dims at {} Hz ({:.2} s)",
        c.chunk_size,
        c.action_dim,
        c.control_hz,
        c.chunk_size as f64 / c.control_hz
    );
    if c.history > 1 {
        let _ = writeln!(s, "history:    {} observations, oldest first", c.history);
    }
    let stages = if c.num_stages == 0 { "none (non-stage baseline)".to_owned() } else { c.stage_names.join(" ") };
    let _ = writeln!(s, "stages:     {stages}");
    let img = &c.image;
    let _ = writeln!(
        s,
        "image:      {}×{} {:?} NCHW, scale {:.6}, mean {:?}, std {:?}, resize {:?}",
        img.height, img.width, img.color, img.scale, img.mean, img.std, img.resize
    );
    let _ = writeln!(s, "norm qpos:  {}", c.norm_qpos.summary());
    let _ = writeln!(s, "norm stage: {}", c.norm_stage.summary());
    let _ = writeln!(s, "norm action: {}", c.norm_action.summary());
    let _ = writeln!(s, "state ({}):  {}", c.state_dim, c.state_names.join(", "));
    let _ = writeln!(s, "action ({}): {}", c.action_dim, c.action_names.join(", "));
    if let Some(sched) = &c.scheduler {
        let _ = writeln!(s, "scheduler:  {sched}");
    }
    s
}

/// Loads an image file as packed RGB bytes.
fn load_image(path: &Path) -> anyhow::Result<(Vec<u8>, usize, usize)> {
    let img = image::open(path).with_context(|| format!("failed to read image {}", path.display()))?.to_rgb8();
    let (w, h) = img.dimensions();
    Ok((img.into_raw(), w as usize, h as usize))
}

/// Resolves `S3` or `3` to a stage index.
fn stage_index(c: &Contract, given: Option<&str>) -> anyhow::Result<usize> {
    let Some(given) = given else { return Ok(0) };
    if c.num_stages == 0 {
        bail!("--stage {given}: this model has no stage input (num_stages 0)");
    }
    if let Some(i) = c.stage_index(given) {
        return Ok(i);
    }
    match given.parse::<usize>() {
        Ok(n) if (1..=c.num_stages).contains(&n) => Ok(n - 1),
        _ => bail!(
            "--stage {given}: expected a stage name ({}) or a number 1..={}",
            c.stage_names.join(", "),
            c.num_stages
        ),
    }
}

/// Says on standard error where `--device cuda|auto` fell back to the CPU, and why.
fn say_fallback(policy: &Policy) {
    let p = policy.placement();
    if let Some(why) = &p.fallback {
        eprintln!("--device {}: running on the CPU: {why}", p.requested);
    }
}

fn run_once(a: &RunArgs) -> anyhow::Result<()> {
    let mut policy = Policy::load(
        &a.model,
        &stageact_policy::LoadOptions {
            threads: a.threads,
            sidecar: Sidecar::from(&a.sidecar),
            device: a.device,
            ..Default::default()
        },
    )?;
    say_fallback(&policy);
    let c = policy.contract().clone();
    let qpos: Vec<f32> = serde_json::from_str(&a.qpos)
        .with_context(|| format!("--qpos: expected a JSON array of {} numbers", c.state_dim))?;
    let (pixels, width, height) = load_image(&a.image)?;
    // For a non-stage model the vector is empty and stage_index only refuses a given --stage.
    let mut stage = vec![0.0; c.num_stages];
    c.one_hot(stage_index(&c, a.stage.as_deref())?, &mut stage);
    let order = if a.bgr { ColorOrder::Bgr } else { ColorOrder::Rgb };
    let frame = Frame { data: &pixels, width, height, order };
    let chunk = policy.run(&Observation { frame, qpos: &qpos, stage: &stage })?;
    let rows: Vec<&[f32]> = chunk.chunks_exact(c.action_dim).collect();
    println!("{}", serde_json::to_string(&serde_json::json!({ "actions": rows }))?);
    Ok(())
}

fn parse_hw(s: &str) -> anyhow::Result<(usize, usize)> {
    let parsed = s.split_once(['x', 'X']).and_then(|(h, w)| Some((h.parse().ok()?, w.parse().ok()?)));
    match parsed {
        Some((h, w)) if h > 0 && w > 0 => Ok((h, w)),
        _ => bail!("--frame {s}: expected HxW, e.g. 480x640"),
    }
}

/// Median and p99 (nearest rank) of durations, in milliseconds.
fn percentiles(samples: &mut [Duration]) -> (f64, f64, f64) {
    samples.sort_unstable();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let n = samples.len();
    let rank = |p: f64| samples[((p * n as f64).ceil() as usize).clamp(1, n) - 1];
    (ms(rank(0.5)), ms(rank(0.99)), ms(samples[0]))
}

fn bench(a: &BenchArgs) -> anyhow::Result<()> {
    if a.runs == 0 {
        bail!("--runs 0: expected at least 1");
    }
    let gap = Duration::try_from_secs_f64(a.gap_ms / 1e3)
        .ok()
        .filter(|_| a.gap_ms <= 10_000.0)
        .with_context(|| format!("--gap-ms {}: expected 0 to 10000", a.gap_ms))?;
    let idle = || {
        if !gap.is_zero() {
            std::thread::sleep(gap);
        }
    };
    let (h, w) = parse_hw(&a.frame)?;
    let contract = ModelFile::open(&a.model, &Sidecar::from(&a.sidecar))?.contract;
    let mut results = Vec::new();
    // A deterministic textured frame, so the run is not a constant-input special case.
    let pixels: Vec<u8> = (0..h * w * 3).map(|i| ((i * 2_654_435_761usize) >> 13) as u8).collect();
    let qpos: Vec<f32> = (0..contract.state_dim).map(|i| (i as f32 * 0.37).sin() * 0.5).collect();
    let mut stage = vec![0.0; contract.num_stages];
    contract.one_hot(0, &mut stage);
    for &threads in &a.threads {
        let t0 = Instant::now();
        let options = stageact_policy::LoadOptions {
            threads,
            sidecar: Sidecar::from(&a.sidecar),
            rewrites: !a.no_rewrites,
            device: a.device,
        };
        let mut policy = Policy::load(&a.model, &options)?;
        say_fallback(&policy);
        let this_load = t0.elapsed().as_secs_f64() * 1e3;
        let obs = Observation { frame: Frame::rgb(&pixels, w, h), qpos: &qpos, stage: &stage };
        let mut pre = Vec::with_capacity(a.runs);
        let mut infer = Vec::with_capacity(a.runs);
        // Timed where the console's inference thread runs: on the policy's kernel pool.
        let home = policy.home();
        home.run(|| -> Result<(), stageact_policy::PolicyError> {
            for _ in 0..5 {
                policy.run(&obs)?;
            }
            if a.infer_only {
                for _ in 0..a.runs {
                    idle();
                    let t = Instant::now();
                    policy.prepare(&obs)?;
                    pre.push(t.elapsed());
                }
                for _ in 0..a.runs {
                    idle();
                    let t = Instant::now();
                    policy.infer()?;
                    infer.push(t.elapsed());
                }
            } else {
                for _ in 0..a.runs {
                    idle();
                    let t = Instant::now();
                    policy.prepare(&obs)?;
                    let p = t.elapsed();
                    policy.infer()?;
                    pre.push(p);
                    infer.push(t.elapsed() - p);
                }
            }
            Ok(())
        })?;
        // Per run, pre-processing + inference (with --infer-only, of the i-th of each loop).
        let mut total: Vec<Duration> = pre.iter().zip(&infer).map(|(p, i)| *p + *i).collect();
        let (median, p99, min) = percentiles(&mut total);
        let (pre_median, pre_p99, _) = percentiles(&mut pre);
        let (infer_median, infer_p99, infer_min) = percentiles(&mut infer);
        results.push(serde_json::json!({
            "threads": threads,
            "device": policy.placement().runs_on,
            "rewrites": !a.no_rewrites,
            "infer_only": a.infer_only,
            "gap_ms": a.gap_ms,
            "load_ms": this_load,
            "runs": a.runs,
            "median_ms": median,
            "p99_ms": p99,
            "min_ms": min,
            "infer_median_ms": infer_median,
            "infer_p99_ms": infer_p99,
            "infer_min_ms": infer_min,
            "preprocess_median_ms": pre_median,
            "preprocess_p99_ms": pre_p99,
        }));
    }
    if a.json {
        let doc = serde_json::json!({ "model": a.model, "frame": [h, w], "results": results });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "model {} · frame {h}×{w} → {}×{} · {} runs each · on {}",
            a.model.display(),
            contract.image.height,
            contract.image.width,
            a.runs,
            results.first().and_then(|r| r["device"].as_str()).unwrap_or("cpu")
        );
        println!(
            "{:>7}  {:>8}  {:>22}  {:>22}  {:>23}",
            "threads", "load ms", "total median / p99 ms", "infer median / p99 ms", "preproc median / p99 ms"
        );
        let f = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        for r in &results {
            println!(
                "{:>7}  {:>8.1}  {:>22}  {:>22}  {:>23}",
                r["threads"],
                f(r, "load_ms"),
                format!("{:.3} / {:.3}", f(r, "median_ms"), f(r, "p99_ms")),
                format!("{:.3} / {:.3}", f(r, "infer_median_ms"), f(r, "infer_p99_ms")),
                format!("{:.3} / {:.3}", f(r, "preprocess_median_ms"), f(r, "preprocess_p99_ms")),
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let mut v: Vec<Duration> = (1..=100).rev().map(Duration::from_millis).collect();
        let (median, p99, min) = percentiles(&mut v);
        assert_eq!((median, p99, min), (50.0, 99.0, 1.0));
    }

    #[test]
    fn frame_sizes_parse() {
        assert_eq!(parse_hw("480x640").unwrap(), (480, 640));
        assert!(parse_hw("480").is_err());
        assert!(parse_hw("0x5").is_err());
    }
}
