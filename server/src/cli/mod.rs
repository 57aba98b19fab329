//! The `stageact` command line: clap-derive definitions and dispatch.
//!
//! `main.rs` only parses [`Cli`] and calls [`run`]; each subcommand group lives in its own
//! module and returns `anyhow::Result`, reported once by `main` with `{:#}`.

pub mod bridge;
#[cfg(feature = "sim")]
pub mod demos;
#[cfg(feature = "sim")]
pub mod eval;
pub mod model;
#[cfg(feature = "sim")]
pub mod progress;
pub mod runs;
pub mod serve;
#[cfg(feature = "sim")]
pub mod sim;

use clap::{Parser, Subcommand};

/// StageACT Console: supervise a Unitree G1 opening doors with a stage-conditioned ACT policy.
#[derive(Debug, Parser)]
#[command(name = "stageact", version, about, long_about = None)]
pub struct Cli {
    /// How log lines are written to standard error: `text` for a terminal, `json` (one object a
    /// line) for a log collector. Which lines: `RUST_LOG` (default `info` for stageact, `warn`
    /// for the libraries), e.g. `RUST_LOG=stageact_server=debug`.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// `--log-format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line (timestamp, level, target, fields).
    Json,
}

/// Installs the process's log subscriber: `RUST_LOG`'s filter (default: `info` for this crate,
/// `warn` for the rest), to standard error, as text or JSON lines. Call once, from `main`.
pub fn init_logging(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    // wgpu's EGL probe logs a failed DRI2 driver as an error before it falls back to the software
    // renderer that works; that line would only alarm.
    let filter = EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| EnvFilter::new("warn,stageact_server=info,wgpu_hal::gles::egl=off"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    let result = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().with_current_span(false).flatten_event(true).try_init(),
    };
    if let Err(e) = result {
        eprintln!("warning: logging not set up: {e}");
    }
}

/// Top-level subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the console: the control loop, the robot bridge and the web UI/API. With no flags:
    /// the built-in simulator, the bundled model, http://127.0.0.1:8080.
    Serve(Box<serve::ServeArgs>),
    /// Inspect, run or benchmark a StageACT ONNX model.
    #[command(subcommand)]
    Model(model::ModelCommand),
    /// Decode and encode the Unitree messages of the G1 bridge (CDR payloads ⇄ JSON).
    #[command(subcommand)]
    Bridge(bridge::BridgeCommand),
    /// The recorded runs: list, show, the paper's tables, reference trajectories.
    #[command(subcommand)]
    Runs(runs::RunsCommand),
    /// The built-in simulated G1 and door: a real-time Zenoh peer playing the robot, or
    /// headless episodes with the scripted expert (`stageact sim episodes`).
    #[cfg(feature = "sim")]
    Sim(sim::SimArgs),
    /// Evaluate a model headless: N seeded simulator episodes in lockstep through the console's
    /// control loop, with the oracle (or a constant, random or sequence stage source), and the
    /// paper's tables.
    #[cfg(feature = "sim")]
    Eval(Box<eval::EvalArgs>),
    /// Record demonstrations: the scripted expert in seeded simulator episodes through the
    /// console's lockstep control loop, each episode a recorded run with the expert's stage
    /// labels (the training data of `policy/train`).
    #[cfg(feature = "sim")]
    Demos(Box<demos::DemosArgs>),
}

/// Runs the parsed command line.
pub fn run(cli: &Cli) -> anyhow::Result<()> {
    match &cli.command {
        Command::Serve(args) => serve::run(args),
        Command::Model(cmd) => model::run(cmd),
        Command::Bridge(cmd) => bridge::run(cmd),
        Command::Runs(cmd) => runs::run(cmd),
        #[cfg(feature = "sim")]
        Command::Sim(args) => sim::run(args),
        #[cfg(feature = "sim")]
        Command::Eval(args) => eval::run(args),
        #[cfg(feature = "sim")]
        Command::Demos(args) => demos::run(args),
    }
}
