//! `stageact bridge …`: look at and make the Unitree messages the G1 bridge sends and receives.
//!
//! A payload file holds one sample as it travels on DDS or Zenoh: the 4-byte encapsulation header
//! and the CDR. `decode` prints it as JSON with the IDL's field names; `encode` reads that JSON
//! back, so a message can be edited by hand:
//!
//! ```sh
//! cargo run -- bridge decode --type LowState_ robot/tests/vectors/lowstate.cdr > state.json
//! cargo run -- bridge encode --type LowCmd_ cmd.json -o cmd.cdr
//! ```
//!
//! `echo` joins the Zenoh network and prints what flows on the G1 keys, like `ros2 topic echo`:
//! a table of rates and ages once a second, or one JSON line per decoded sample with `--json`.
//!
//! ```sh
//! stageact bridge decode --type LowState_ FILE.cdr          # JSON with the IDL's field names
//! stageact bridge encode --type LowCmd_ FILE.json -o OUT.cdr  # the same JSON back to CDR, CRC filled
//! stageact bridge echo --connect tcp/HOST:7447 [--json] [--count N] [--duration S] [--key TOPIC] [--scope P] \
//!     [--camera zmq://HOST:5555|zenoh:KEY [--head-columns N] [--eye left|right|both]]
//! ```
//!
//! `decode` refuses a bad CRC unless `--ignore-crc`; `encode` computes the `LowCmd_` / `LowState_`
//! CRC unless `--keep-crc`, and writes to standard output without `-o`. Error offsets count from
//! the start of the payload (header included), so they match a hex dump of the file. JSON has no
//! NaN, so a frame holding NaN does not round-trip through the CLI (it prints `null`, which
//! `encode` refuses). With `--camera`, `echo` also shows what the policy will see of the camera's
//! frame, through the console's own decoder, once a second (README, "Connecting a real G1", step
//! 3). The formats themselves are documented in the [`stageact_robot`](crate::robot) crate.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use zenoh::Wait;
use zenoh::sample::Sample;

use crate::bridge::{Keys, Mode, SessionOptions};
use crate::camera::{Camera, CameraLayout, CameraSpec, Eye};
use crate::robot::{AnyMessage, MessageType};
use crate::sync::lock;

/// Bridge subcommands.
#[derive(Debug, Subcommand)]
pub enum BridgeCommand {
    /// Decode a CDR payload file (header + CDR, as on the wire) and print it as JSON.
    Decode(DecodeArgs),
    /// Encode a message given as JSON (as `decode` prints it) into a CDR payload file.
    Encode(EncodeArgs),
    /// Join the Zenoh network and print the G1 streams: rates, ages and errors once a second, or
    /// every decoded sample as JSON. The first thing to run against a new robot.
    Echo(EchoArgs),
}

/// How to reach the robot's Zenoh network (shared by every command that talks to a robot).
#[derive(Debug, Clone, Args)]
pub struct ZenohArgs {
    /// Zenoh endpoint to connect to, e.g. tcp/192.168.123.161:7447 (where zenoh-bridge-dds
    /// listens). Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh mode: peer (talk to the endpoints directly) or client (through a router).
    #[arg(long, value_enum, default_value_t = Mode::Peer)]
    pub mode: Mode,
    /// Key prefix: the `scope` zenoh-bridge-dds was started with (e.g. robot1 → robot1/rt/lowstate).
    #[arg(long, value_name = "PREFIX")]
    pub scope: Option<String>,
    /// A Zenoh JSON5 config file to start from (the flags above are applied on top).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Turn multicast scouting on (off by default: it would find every robot on the LAN).
    #[arg(long)]
    pub multicast_scouting: bool,
}

impl ZenohArgs {
    /// The session options these flags describe.
    pub fn session_options(&self) -> SessionOptions {
        SessionOptions {
            mode: self.mode,
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            multicast_scouting: self.multicast_scouting,
            config_file: self.zenoh_config.clone(),
        }
    }
}

/// `bridge echo`.
#[derive(Debug, Args)]
pub struct EchoArgs {
    /// Where the robot is.
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Print every decoded sample as one JSON line: {"key", "type", "t", "bytes", "message"}.
    #[arg(long)]
    pub json: bool,
    /// Stop after this many samples (all keys together).
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Only these topics (as on the robot, e.g. rt/lowstate). Repeatable. Default: every G1 key
    /// the console reads or writes, plus rt/lowcmd.
    #[arg(long = "key", value_name = "TOPIC")]
    pub keys: Vec<String>,
    /// Also watch a camera, as `serve --camera` takes it (`zmq://HOST:PORT` for Unitree's image
    /// server, `zenoh:KEY`), through the console's own decoder: the frame's size and which
    /// columns the policy would get with --head-columns and --eye.
    #[arg(long, value_name = "SPEC")]
    pub camera: Option<CameraSpec>,
    /// With --camera: the columns, from the left, that are the head camera (as for `serve`).
    #[arg(long, value_name = "N", requires = "camera")]
    pub head_columns: Option<usize>,
    /// With --camera: which eye of a binocular head the policy gets (as for `serve`).
    #[arg(long, value_enum, default_value_t = Eye::Left)]
    pub eye: Eye,
}

/// `bridge decode`.
#[derive(Debug, Args)]
pub struct DecodeArgs {
    /// Message type: LowState_, LowCmd_, MotorState_, MotorCmd_, IMUState_, HandState_, HandCmd_,
    /// PressSensorState_, SportModeState_, Request_, Response_ (the trailing `_` is optional).
    #[arg(long = "type", value_name = "T")]
    pub ty: MessageType,
    /// The payload file.
    pub file: PathBuf,
    /// Print a LowState_ / LowCmd_ whose CRC does not match instead of refusing it.
    #[arg(long)]
    pub ignore_crc: bool,
}

/// `bridge encode`.
#[derive(Debug, Args)]
pub struct EncodeArgs {
    /// Message type (as for `decode`).
    #[arg(long = "type", value_name = "T")]
    pub ty: MessageType,
    /// The JSON file.
    pub file: PathBuf,
    /// Where to write the payload (default: standard output).
    #[arg(short, long, value_name = "OUT")]
    pub output: Option<PathBuf>,
    /// Write the JSON's `crc` as given instead of computing it (LowState_ / LowCmd_).
    #[arg(long)]
    pub keep_crc: bool,
}

/// Runs a bridge subcommand.
pub fn run(cmd: &BridgeCommand) -> anyhow::Result<()> {
    match cmd {
        BridgeCommand::Decode(args) => decode(args),
        BridgeCommand::Encode(args) => encode(args),
        BridgeCommand::Echo(args) => echo(args),
    }
}

fn decode(args: &DecodeArgs) -> anyhow::Result<()> {
    let bytes = read(&args.file)?;
    let msg = AnyMessage::decode(args.ty, &bytes, !args.ignore_crc)
        .with_context(|| format!("failed to decode {}", args.file.display()))?;
    let mut json = serde_json::to_string_pretty(&msg).context("failed to print the message as JSON")?;
    json.push('\n');
    std::io::stdout().lock().write_all(json.as_bytes()).context("failed to write to standard output")
}

fn encode(args: &EncodeArgs) -> anyhow::Result<()> {
    let bytes = read(&args.file)?;
    let text = std::str::from_utf8(&bytes)
        .with_context(|| format!("failed to read UTF-8 JSON from {}", args.file.display()))?;
    let msg = AnyMessage::from_json(args.ty, text)
        .with_context(|| format!("failed to parse a {} from {}", args.ty, args.file.display()))?;
    let mut out = Vec::new();
    msg.encode(&mut out, !args.keep_crc);
    match &args.output {
        Some(path) => std::fs::write(path, &out).with_context(|| format!("failed to write {}", path.display())),
        None => std::io::stdout().lock().write_all(&out).context("failed to write to standard output"),
    }
}

fn read(path: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("failed to read {}", path.display()))
}

#[derive(Debug, Default)]
struct EchoStream {
    received: u64,
    errors: u64,
    last: Option<Instant>,
    last_summary: String,
    last_error: Option<String>,
    at_last_report: u64,
}

/// The G1 keys (topic, unscoped) and what they carry.
fn echo_topics() -> Vec<(&'static str, MessageType)> {
    use MessageType as T;
    vec![
        ("rt/lowstate", T::LowState),
        ("rt/dex3/left/state", T::HandState),
        ("rt/dex3/right/state", T::HandState),
        ("rt/sportmodestate", T::SportModeState),
        ("rt/api/sport/response", T::Response),
        ("rt/arm_sdk", T::LowCmd),
        ("rt/dex3/left/cmd", T::HandCmd),
        ("rt/dex3/right/cmd", T::HandCmd),
        ("rt/api/sport/request", T::Request),
        ("rt/lowcmd", T::LowCmd),
    ]
}

/// A one-line summary of a message for the table.
fn summarise(msg: &AnyMessage) -> String {
    match msg {
        AnyMessage::LowState(s) => {
            format!("tick {} mode_machine {} q[15] {:+.3}", s.tick, s.mode_machine, s.motor_state[15].q)
        }
        AnyMessage::LowCmd(c) => {
            format!("weight {:.3} mode_machine {} q[15] {:+.3}", c.motor_cmd[29].q, c.mode_machine, c.motor_cmd[15].q)
        }
        AnyMessage::HandState(h) => {
            format!("{} motors q[0] {:+.3}", h.motor_state.len(), h.motor_state.first().map_or(0.0, |m| m.q))
        }
        AnyMessage::HandCmd(h) => {
            format!("{} motors q[0] {:+.3}", h.motor_cmd.len(), h.motor_cmd.first().map_or(0.0, |m| m.q))
        }
        AnyMessage::Request(r) => {
            format!("id {} api {} {}", r.header.identity.id, r.header.identity.api_id, r.parameter)
        }
        AnyMessage::Response(r) => {
            format!("id {} api {} code {}", r.header.identity.id, r.header.identity.api_id, r.header.status.code)
        }
        AnyMessage::SportModeState(s) => format!("fsm_id {} fsm_mode {}", s.fsm_id, s.fsm_mode),
        other => format!("{:?}", other.message_type()),
    }
}

fn echo(args: &EchoArgs) -> anyhow::Result<()> {
    let keys = Keys::new(args.zenoh.scope.as_deref())?;
    let prefix = keys.lowstate.strip_suffix("rt/lowstate").unwrap_or_default().to_owned();
    let topics: Vec<(String, MessageType)> = echo_topics()
        .into_iter()
        .filter(|(t, _)| args.keys.is_empty() || args.keys.iter().any(|k| k.trim_matches('/') == *t))
        .map(|(t, k)| (t.to_owned(), k))
        .collect();
    for k in &args.keys {
        if !topics.iter().any(|(t, _)| t == k.trim_matches('/')) {
            anyhow::bail!(
                "--key {k}: not a G1 topic the console knows; expected one of {}",
                echo_topics().iter().map(|(t, _)| *t).collect::<Vec<_>>().join(", ")
            );
        }
    }
    let opts = args.zenoh.session_options();
    let session = opts.open()?;
    eprintln!(
        "stageact bridge echo: zenoh {}; watching {} keys{}",
        opts.describe(),
        topics.len(),
        if prefix.is_empty() { String::new() } else { format!(" under {prefix}") }
    );

    let layout = CameraLayout { head_columns: args.head_columns, eye: args.eye };
    let camera = match &args.camera {
        Some(spec) => {
            let spec = scoped(spec, &prefix);
            Some((Camera::start(&spec, layout, Some(&session))?, spec))
        }
        None => None,
    };

    let start = Instant::now();
    let total = Arc::new(AtomicU64::new(0));
    let streams: Arc<Mutex<Vec<EchoStream>>> =
        Arc::new(Mutex::new(topics.iter().map(|_| EchoStream::default()).collect()));
    let mut subscribers = Vec::new();
    for (i, (topic, kind)) in topics.iter().cloned().enumerate() {
        let key = format!("{prefix}{topic}");
        let (streams, total, json) = (Arc::clone(&streams), Arc::clone(&total), args.json);
        let key_for_cb = key.clone();
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |sample: Sample| {
                let bytes = sample.payload().to_bytes();
                let decoded = AnyMessage::decode(kind, &bytes, true).map_err(|e| e.to_string());
                let summary = decoded.as_ref().map(summarise).unwrap_or_default();
                if json {
                    let line = serde_json::json!({
                        "key": key_for_cb,
                        "type": kind.name(),
                        "t": start.elapsed().as_secs_f64(),
                        "bytes": bytes.len(),
                        "message": decoded.as_ref().ok(),
                        "error": decoded.as_ref().err(),
                    });
                    let mut out = std::io::stdout().lock();
                    let _ = writeln!(out, "{line}");
                }
                let mut s = lock(&streams);
                let st = &mut s[i];
                st.last = Some(Instant::now());
                match decoded {
                    Ok(_) => {
                        st.received += 1;
                        st.last_summary = summary;
                    }
                    Err(e) => {
                        st.errors += 1;
                        st.last_error = Some(e);
                    }
                }
                total.fetch_add(1, Ordering::Relaxed);
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring the subscriber {key}: {e}"))?;
        subscribers.push(sub);
    }

    let deadline = match args.duration {
        None => None,
        Some(s) => Some(
            start
                + Duration::try_from_secs_f64(s)
                    .map_err(|_| anyhow::anyhow!("--duration {s}: expected a number of seconds >= 0"))?,
        ),
    };
    let mut last_report = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(50));
        let now = Instant::now();
        let done = args.count.is_some_and(|n| total.load(Ordering::Relaxed) >= n) || deadline.is_some_and(|d| now >= d);
        if !args.json && (now - last_report >= Duration::from_secs(1) || done) {
            let interval = (now - last_report).as_secs_f64();
            last_report = now;
            let mut s = lock(&streams);
            let mut out = String::new();
            out += &format!(
                "-- {:.1} s\n{:<28} {:<16} {:>9} {:>9} {:>8} {:>6}  last\n",
                start.elapsed().as_secs_f64(),
                "key",
                "type",
                "rate Hz",
                "age ms",
                "n",
                "err"
            );
            for ((topic, kind), st) in topics.iter().zip(s.iter_mut()) {
                let rate = (st.received - st.at_last_report) as f64 / interval;
                st.at_last_report = st.received;
                let age = st.last.map_or("-".to_owned(), |t| format!("{:.0}", (now - t).as_secs_f64() * 1e3));
                out += &format!(
                    "{:<28} {:<16} {:>9.1} {:>9} {:>8} {:>6}  {}\n",
                    format!("{prefix}{topic}"),
                    kind.name(),
                    rate,
                    age,
                    st.received,
                    st.errors,
                    st.last_summary
                );
                if let Some(e) = &st.last_error {
                    out += &format!("{:<28} last error: {e}\n", "");
                }
            }
            if let Some((cam, spec)) = &camera {
                out += &camera_report(cam, spec, layout);
            }
            let _ = std::io::stdout().lock().write_all(out.as_bytes());
        }
        if done {
            break;
        }
    }
    drop(subscribers);
    drop(camera);
    session.close().wait().map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    Ok(())
}

/// A Zenoh camera key under the bridge's scope, as the subscriber sees it.
fn scoped(spec: &CameraSpec, prefix: &str) -> CameraSpec {
    match spec {
        CameraSpec::Zenoh(key) if !prefix.is_empty() && !key.starts_with(prefix) => {
            CameraSpec::Zenoh(format!("{prefix}{key}"))
        }
        other => other.clone(),
    }
}

/// The camera's lines of the echo table: counters, the frame's size and what the policy gets.
fn camera_report(cam: &Camera, spec: &CameraSpec, layout: CameraLayout) -> String {
    let feed = cam.feed();
    let st = feed.stats();
    let age = feed.age().map_or("-".to_owned(), |a| format!("{:.0}", a.as_secs_f64() * 1e3));
    let mut out = format!(
        "camera {spec}: {} received, {} decoded, {} errors, age {age} ms\n",
        st.received, st.decoded, st.decode_errors
    );
    if let Some(f) = feed.latest() {
        let (w, h) = f.source_size;
        match layout.crop(w, h) {
            Ok(c) => out += &format!("  {}\n", c.describe(w, h, layout.eye)),
            Err(e) => out += &format!("  {e}\n"),
        }
    }
    if let Some(e) = feed.last_error() {
        out += &format!("  last error: {e}\n");
    }
    out
}
