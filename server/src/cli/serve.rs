//! `stageact serve`: the console. With no arguments it is the embedded default: the built-in
//! simulator runs as a Zenoh peer on loopback, the G1 bridge connects to it through Zenoh (the code
//! path a real robot uses), the camera comes from the simulator's Zenoh key, the bundled model
//! runs, and the console listens on `127.0.0.1:8080` with a fresh access token.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, ValueEnum};
use stageact_policy::{Device, LoadOptions, ModelFile, Policy, Sidecar};

use super::bridge::ZenohArgs;
#[cfg(feature = "sim")]
use crate::bridge::SessionOptions;
use crate::bridge::{BridgeConfig, Keys, Robot, ZenohRobot};
use crate::camera::{Camera, CameraLayout, CameraSpec};
use crate::control::estimation::EstimatorFile;
use crate::control::safety::{Profile, SafetyConfig};
use crate::control::{self, BoxedSimHooks, LoopConfig};
use crate::http::{self, AppState, ServerStats, auth};
use crate::record::metrics::Reference;
use crate::record::recorder::{Recorder, RecorderConfig};
use crate::record::store::RunStore;

/// The bundled model, compiled into the binary so `stageact serve` works from anywhere: the
/// StageACT trained on the simulator's expert (`policy/models/stageact_door.onnx`). The
/// simulator's default; a real robot gets its own `--model` (this one has only seen the
/// simulator's door).
pub const BUNDLED_MODEL: &[u8] = crate::catalog::STAGEACT_DOOR;
/// The name it goes by.
pub const BUNDLED_MODEL_NAME: &str = "bundled:stageact_door.onnx";

/// Which robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RobotKind {
    /// The built-in simulated G1 and door, over Zenoh on loopback.
    #[cfg(feature = "sim")]
    Sim,
    /// A G1 through zenoh-bridge-dds (give --connect and --camera).
    Zenoh,
}

impl Default for RobotKind {
    fn default() -> RobotKind {
        #[cfg(feature = "sim")]
        return RobotKind::Sim;
        #[cfg(not(feature = "sim"))]
        return RobotKind::Zenoh;
    }
}

/// The simulator's options for `serve`.
#[cfg(feature = "sim")]
#[derive(Debug, Args)]
pub struct SimServeArgs {
    /// Simulator episode seed (run n gets seed + n − 1).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Simulator door variant.
    #[arg(long, value_enum, default_value_t = crate::protocol::Door::Latched)]
    pub variant: crate::protocol::Door,
    /// Tests only: the locomotion FSM id the simulator reports (default 500, walking).
    #[arg(long, default_value_t = 500, hide = true)]
    pub sim_fsm: u32,
}

/// `stageact serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// The robot: the built-in simulator (default) or a real G1 over Zenoh.
    #[arg(long, value_enum, default_value_t = RobotKind::default())]
    pub robot: RobotKind,
    /// Zenoh options for the robot (with --robot zenoh: where zenoh-bridge-dds listens).
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Camera: zmq://HOST:5555 (Unitree's image server) or zenoh:KEY. Default with the simulator:
    /// its head camera.
    #[arg(long, value_name = "SPEC")]
    pub camera: Option<CameraSpec>,
    /// Which eye to keep from a binocular head camera (default: left; a model that takes both
    /// eyes, `stageact.image.views` ["head_left", "head_right"], gets the whole head image).
    #[arg(long, value_enum)]
    pub eye: Option<crate::camera::Eye>,
    /// Columns of the camera frame, from the left, that are the head camera — when the image
    /// server appends wrist cameras (Unitree's binocular head + two wrists: 1280 of 2560). Without
    /// it, a frame wider than a binocular head is refused.
    #[arg(long, value_name = "N")]
    pub head_columns: Option<usize>,
    /// The StageACT ONNX model to start with (default: the shipped stageact_door).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Where the policy runs: `cpu`, `cuda` (tract's CUDA runtime; a build with `--features cuda`)
    /// or `auto` (the GPU where one is usable). A GPU asked for and not usable falls back to the
    /// CPU with a warning that says why.
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda|auto")]
    pub device: Device,
    /// Threads each inference uses on the CPU (tract's kernel pool). 1 leaves the other cores to
    /// the control loop, the camera and the browser streams; from 2 the inference thread lives
    /// on the pool, so a run starts at once and splits with the others.
    #[arg(long, default_value_t = 1, value_name = "N", value_parser = clap::value_parser!(u16).range(1..=64))]
    pub threads: u16,
    /// The stage estimator run beside the policy (its estimates are recorded with every run; the
    /// `suggest` and `auto` stage sources follow them). Default: the shipped one with the
    /// simulator, none with a robot (it has only seen the simulator's door).
    #[arg(long, value_name = "FILE", conflicts_with = "no_estimator")]
    pub estimator: Option<PathBuf>,
    /// Run without a stage estimator (`suggest` and `auto` are then refused).
    #[arg(long)]
    pub no_estimator: bool,
    /// More models the operator may switch to from the page while no run is in progress (every
    /// `*.onnx` file here), besides the shipped stageact_door and act_door.
    #[arg(long, value_name = "DIR")]
    pub model_dir: Option<PathBuf>,
    /// Address for the web console. A non-loopback address requires --token.
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// Access token (default: $STAGEACT_TOKEN, else generated and printed).
    #[arg(long)]
    pub token: Option<String>,
    /// A host name the console also answers to, besides its bound address and `localhost` (a
    /// DNS name of the lab PC, a reverse proxy's name); repeatable. Requests naming any other
    /// host are refused (DNS rebinding).
    #[arg(long, value_name = "NAME")]
    pub allowed_host: Vec<String>,
    /// Serve HTTPS with this PEM certificate chain (with --tls-key): for a non-loopback bind.
    #[arg(long, value_name = "PEM", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The PEM private key for --tls-cert.
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Safety limits: `first-run` for the first sessions on a robot (0.3 m/s, 0.3 rad/s, joint
    /// targets at most 0.02 rad per tick); with a `[safety]` table, the lower of each motion limit.
    #[arg(long, value_enum, default_value_t = Profile::Standard)]
    pub profile: Profile,
    /// A TOML file with a `[safety]` table (max_step, max_linear, max_yaw_rate, state_timeout,
    /// camera_timeout, heartbeat_timeout, arming_timeout in ms).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Where runs are recorded: `DIR/runs/<id>/run.mcap` and `summary.json` (default:
    /// $STAGEACT_DATA_DIR, else ./stageact-data).
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// A reference trajectory (JSON, `stageact runs reference`) for the E_upper/E_root metrics.
    #[arg(long, value_name = "FILE")]
    pub reference: Option<PathBuf>,
    /// Tests only: make every recording fail after this many bytes (an injected disk-full).
    #[arg(long, value_name = "BYTES", hide = true)]
    pub inject_record_failure: Option<u64>,
    /// The simulator's options.
    #[cfg(feature = "sim")]
    #[command(flatten)]
    pub sim: SimServeArgs,
    /// Exit after this many seconds (demos, tests).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
}

/// The `[safety]` table and friends.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    #[serde(default)]
    safety: Option<SafetyConfig>,
    #[serde(default)]
    bridge: Option<crate::bridge::BridgeSettings>,
    #[serde(default)]
    recording: Option<RecordingConfig>,
}

/// The `[recording]` table.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct RecordingConfig {
    /// Same as --data-dir.
    data_dir: Option<PathBuf>,
    /// Same as --reference.
    reference: Option<PathBuf>,
}

/// The data directory `serve` and `runs` use: the flag, else `$STAGEACT_DATA_DIR`, else
/// `./stageact-data`.
pub fn data_dir(flag: Option<&std::path::Path>) -> PathBuf {
    flag.map(std::path::Path::to_path_buf)
        .or_else(|| std::env::var_os("STAGEACT_DATA_DIR").filter(|v| !v.is_empty()).map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("stageact-data"))
}

/// The `--model` file (read once: parsed and hashed from the same bytes), or the bundled model:
/// (policy, where it came from, SHA-256 of its bytes).
pub fn load_model(model: Option<&std::path::Path>, device: Device) -> anyhow::Result<(Policy, String, String)> {
    let options = LoadOptions { device, ..LoadOptions::default() };
    match model {
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading --model {}", p.display()))?;
            let policy = Policy::from_file(ModelFile::from_bytes(&bytes, p, &options.sidecar)?, &options)?;
            crate::catalog::say_placement(&p.display().to_string(), &policy);
            Ok((policy, p.display().to_string(), sha256_hex(&bytes)))
        }
        None => {
            let file =
                ModelFile::from_bytes(BUNDLED_MODEL, std::path::Path::new(BUNDLED_MODEL_NAME), &Sidecar::Ignore)?;
            let policy = Policy::from_file(file, &options)?;
            crate::catalog::say_placement(BUNDLED_MODEL_NAME, &policy);
            Ok((policy, BUNDLED_MODEL_NAME.to_owned(), sha256_hex(BUNDLED_MODEL)))
        }
    }
}

/// The `--estimator` file, or the shipped stage estimator.
pub fn load_estimator(path: Option<&std::path::Path>) -> anyhow::Result<EstimatorFile> {
    Ok(match path {
        Some(p) => EstimatorFile {
            name: p.display().to_string(),
            bytes: std::fs::read(p).with_context(|| format!("reading --estimator {}", p.display()))?.into(),
        },
        None => {
            EstimatorFile { name: "bundled:stage_estimator.onnx".into(), bytes: crate::catalog::STAGE_ESTIMATOR.into() }
        }
    })
}

pub use crate::catalog::sha256_hex;

fn load_config(path: &std::path::Path) -> anyhow::Result<FileConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading --config {}", path.display()))?;
    toml::from_str(&text).map_err(|e| anyhow::anyhow!("--config {}: {e}", path.display()))
}

/// A running console: simulator (if any), bridge, camera, control loop and web server.
pub struct Console {
    runtime: Option<tokio::runtime::Runtime>,
    server: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    addr: SocketAddr,
    token: String,
    tls: bool,
    safety: SafetyConfig,
    state: Arc<AppState>,
    camera: Option<Camera>,
    robot: Option<Arc<dyn Robot>>,
    #[cfg(feature = "sim")]
    sim: Option<crate::sim::SimPeer>,
    sim_endpoint: Option<String>,
    recorder: Option<Recorder>,
    event_log: Option<control::event_log::EventLog>,
    store: RunStore,
    recovered: Vec<String>,
    _sessions: Vec<zenoh::Session>,
}

impl std::fmt::Debug for Console {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Console").field("addr", &self.addr).finish_non_exhaustive()
    }
}

impl Console {
    /// Starts everything `args` describe and binds the web server.
    pub fn start(args: &ServeArgs) -> anyhow::Result<Console> {
        let file = match &args.config {
            Some(p) => load_config(p)?,
            None => FileConfig::default(),
        };
        let safety = file.safety.unwrap_or_default();
        safety.validate().map_err(|e| anyhow::anyhow!("--config: {e}"))?;
        let safety = safety.with_profile(args.profile);
        let bridge_config = file
            .bridge
            .as_ref()
            .map_or_else(|| Ok(BridgeConfig::default()), |b| b.apply(BridgeConfig::default()))
            .map_err(|e| anyhow::anyhow!("--config: {e}"))?;
        let given = args.token.clone().or_else(|| std::env::var("STAGEACT_TOKEN").ok().filter(|t| !t.is_empty()));
        if !args.bind.ip().is_loopback() && given.is_none() {
            anyhow::bail!("--bind {}: a non-loopback address needs --token (or STAGEACT_TOKEN)", args.bind);
        }
        // Bad certificate files are refused before anything runs.
        let tls = match (&args.tls_cert, &args.tls_key) {
            (Some(cert), Some(key)) => {
                let files = http::tls::TlsFiles { cert: cert.clone(), key: key.clone() };
                files.server_config().map_err(anyhow::Error::msg)?;
                Some(files)
            }
            _ => None,
        };
        let token = match &given {
            Some(t) if t.len() < 16 => anyhow::bail!("--token: expected at least 16 characters, found {}", t.len()),
            Some(t) => t.clone(),
            None => auth::generate_token().map_err(anyhow::Error::msg)?,
        };

        let catalog = crate::catalog::Catalog::new(args.model.as_deref(), args.model_dir.as_deref())?
            .on(args.device)
            .with_threads(usize::from(args.threads));
        let first = match &args.model {
            Some(m) => catalog.entries().iter().find(|e| e.path == m.display().to_string()).map(|e| e.name.clone()),
            None => None,
        };
        let crate::catalog::Loaded { policy, info: model_info, name: model_name } = catalog
            .load(first.as_deref().unwrap_or(crate::catalog::SHIPPED[0].0))
            .with_context(|| match &args.model {
                Some(m) => format!("--model {}", m.display()),
                None => "the shipped model".to_owned(),
            })?;
        #[cfg(feature = "sim")]
        let model_path = model_info.path.clone();
        let contract = policy.contract().clone();

        // Recording: open the store first, so runs a crash left behind are recovered before any
        // new run can start.
        let rec_file = file.recording.unwrap_or_default();
        let dir = data_dir(args.data_dir.as_deref().or(rec_file.data_dir.as_deref()));
        let store = RunStore::open(&dir).with_context(|| format!("opening the data directory {}", dir.display()))?;
        let recovered = store.recover_unfinished()?;
        let reference = match args.reference.as_ref().or(rec_file.reference.as_ref()) {
            Some(p) => Some(Arc::new(Reference::load(p)?)),
            None => None,
        };
        if let Some(r) = &reference
            && r.state_names != contract.state_names
        {
            anyhow::bail!(
                "--reference: its state_names ({} names) differ from the model's ({} names); record it with this model",
                r.state_names.len(),
                contract.state_names.len()
            );
        }

        let keys = Keys::new(args.zenoh.scope.as_deref())?;
        let mut sessions = Vec::new();
        #[cfg(feature = "sim")]
        let mut sim = None;
        #[cfg_attr(not(feature = "sim"), allow(unused_mut))]
        let mut sim_endpoint = None;
        let (opts, camera_spec, robot_desc) = match args.robot {
            #[cfg(feature = "sim")]
            RobotKind::Sim => {
                if let Some(why) =
                    crate::camera::simulator_refusal(&contract.image.views).filter(|_| args.camera.is_none())
                {
                    anyhow::bail!("{model_path}: {why}");
                }
                // The simulator is "the robot" on its own session; the console connects to it.
                let port = std::net::TcpListener::bind("127.0.0.1:0")
                    .and_then(|l| l.local_addr())
                    .context("finding a free loopback port for the simulator")?
                    .port();
                let endpoint = format!("tcp/127.0.0.1:{port}");
                let session = SessionOptions::listen_on(&endpoint).open()?;
                let params = crate::sim::EpisodeParams::from_seed(args.sim.seed, args.sim.variant.into());
                let peer = crate::sim::SimPeer::start(
                    &session,
                    &keys,
                    crate::sim::Sim::new(params),
                    crate::sim::PeerOptions { camera: args.camera.is_none(), fsm_id: args.sim.sim_fsm },
                )
                .context("starting the built-in simulator")?;
                sessions.push(session);
                sim = Some(peer);
                sim_endpoint = Some(endpoint.clone());
                let camera = args.camera.clone().unwrap_or(CameraSpec::Zenoh(keys.camera.clone()));
                let desc = format!("simulator (seed {}, {:?}) on {endpoint}", args.sim.seed, args.sim.variant);
                (SessionOptions::connect_to(&endpoint), camera, desc)
            }
            RobotKind::Zenoh => {
                let opts = args.zenoh.session_options();
                anyhow::ensure!(
                    !opts.connect.is_empty() || !opts.listen.is_empty() || opts.config_file.is_some(),
                    "--robot zenoh: give --connect tcp/ROBOT:7447 (where zenoh-bridge-dds listens)"
                );
                let camera =
                    args.camera.clone().context("--robot zenoh: give --camera zmq://ROBOT:5555 or zenoh:KEY")?;
                let desc = format!("G1 over zenoh ({})", opts.describe());
                (opts, camera, desc)
            }
        };
        let session = opts.open()?;
        let robot: Arc<dyn Robot> = Arc::new(ZenohRobot::start(&session, &keys, bridge_config)?);
        let eye = crate::camera::eye_for_model(&contract.image.views, args.eye).map_err(anyhow::Error::msg)?;
        let camera =
            Camera::start(&camera_spec, CameraLayout { eye, head_columns: args.head_columns }, Some(&session))?;
        sessions.push(session);
        #[cfg(feature = "sim")]
        let hooks: Option<BoxedSimHooks> =
            sim.as_ref().map(|p: &crate::sim::SimPeer| Box::new(p.hooks()) as BoxedSimHooks);
        #[cfg(not(feature = "sim"))]
        let hooks: Option<BoxedSimHooks> = None;

        let mut rec_cfg = RecorderConfig::new(store.clone(), model_info, format!("{robot_desc}; camera {camera_spec}"));
        rec_cfg.reference = reference;
        rec_cfg.fail_after_bytes = args.inject_record_failure;
        let recorder = Recorder::start(rec_cfg, Some(Arc::clone(camera.feed()))).context("starting the recorder")?;
        #[cfg(feature = "sim")]
        let simulated = matches!(args.robot, RobotKind::Sim);
        #[cfg(not(feature = "sim"))]
        let simulated = false;
        let estimator = match (&args.estimator, args.no_estimator) {
            (_, true) => None,
            (Some(p), false) => Some(load_estimator(Some(p))?),
            (None, false) if simulated => Some(load_estimator(None)?),
            (None, false) => None,
        };
        let cfg = LoopConfig {
            safety,
            recorder: recorder.sender(),
            first_run_id: store.next_id()?,
            model_name: Some(model_name),
            estimator,
            ..LoopConfig::for_contract(&contract)
        };
        let handle = control::start(cfg, policy, Arc::clone(&robot), Some(Arc::clone(camera.feed())), hooks)
            .map_err(anyhow::Error::msg)?;

        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("http")
            .enable_all()
            .build()
            .context("starting the async runtime")?;
        let feed = Arc::clone(camera.feed());
        let listener = runtime
            .block_on(tokio::net::TcpListener::bind(args.bind))
            .with_context(|| format!("binding the web console to {}", args.bind))?;
        let addr = listener.local_addr()?;
        let state = Arc::new(AppState {
            control: handle,
            catalog: Arc::new(catalog),
            model_loading: std::sync::atomic::AtomicBool::new(false),
            token: token.clone(),
            camera: runtime.block_on(async { http::forward_camera(feed) }),
            stats: ServerStats::default(),
            next_client: AtomicU64::new(1),
            robot: format!("{robot_desc}; camera {camera_spec}"),
            simulator: sim_endpoint.is_some(),
            runs: store.clone(),
            hosts: http::guard::HostPolicy::new(addr.ip(), &args.allowed_host),
            tls: tls.is_some(),
        });
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let event_log = control::event_log::EventLog::start(state.control.outputs().events.subscribe())
            .context("starting the event-log thread")?;
        let server = runtime.spawn({
            let state = Arc::clone(&state);
            async move {
                http::serve_on(state, listener, tls, async move {
                    let _ = rx.await;
                })
                .await
                .context("serving the web console")
            }
        });
        Ok(Console {
            runtime: Some(runtime),
            server: Some(server),
            shutdown: Some(tx),
            addr,
            token,
            tls: state.tls,
            safety,
            state,
            camera: Some(camera),
            robot: Some(robot),
            #[cfg(feature = "sim")]
            sim,
            sim_endpoint,
            recorder: Some(recorder),
            event_log: Some(event_log),
            store,
            recovered,
            _sessions: sessions,
        })
    }

    /// The run store.
    pub fn runs(&self) -> &RunStore {
        &self.store
    }

    /// What crash recovery did at start, one line per run.
    pub fn recovered(&self) -> &[String] {
        &self.recovered
    }

    /// Where the web server listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The console's address as a URL base: `http://ADDR` or, with --tls-cert, `https://ADDR`.
    pub fn url(&self) -> String {
        format!("{}://{}", if self.tls { "https" } else { "http" }, self.addr)
    }

    /// The access token.
    pub fn token(&self) -> &str {
        &self.token
    }

    /// The server's shared state (counters, the control handle).
    pub fn state(&self) -> &Arc<AppState> {
        &self.state
    }

    /// The built-in simulator, when it is the robot.
    #[cfg(feature = "sim")]
    pub fn sim(&self) -> Option<&crate::sim::SimPeer> {
        self.sim.as_ref()
    }

    /// Waits until the robot state and the camera are arriving (what `start` needs), up to
    /// `timeout`; says which stream is missing otherwise.
    pub fn wait_ready(&self, timeout: Duration) -> anyhow::Result<()> {
        let end = std::time::Instant::now() + timeout;
        loop {
            let s = control::status(self.state.control.outputs());
            let fresh = |age: Option<f64>, limit: Duration| age.is_some_and(|a| a <= limit.as_secs_f64() * 1e3);
            let state_ok = fresh(s.streams.lowstate_age_ms, self.safety.state_timeout);
            let camera_ok = fresh(s.streams.camera_age_ms, self.safety.camera_timeout);
            if state_ok && camera_ok {
                return Ok(());
            }
            if std::time::Instant::now() > end {
                anyhow::bail!(
                    "not ready after {timeout:?}: robot state {}, camera {}",
                    if state_ok { "ok" } else { "missing" },
                    if camera_ok { "ok" } else { "missing" }
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The Zenoh endpoint the built-in simulator listens on (for tools that watch the robot side).
    pub fn sim_endpoint(&self) -> Option<&str> {
        self.sim_endpoint.as_deref()
    }

    /// Blocks until SIGINT (Ctrl-C), SIGTERM or SIGHUP arrives or `duration` has passed. After a
    /// signal, a second one during the shutdown that follows (dropping the console) exits at once.
    pub fn wait(&self, duration: Option<Duration>) {
        let Some(rt) = &self.runtime else { return };
        let signal = rt.block_on(async move {
            match duration {
                Some(d) => tokio::select! {
                    _ = tokio::time::sleep(d) => None,
                    s = shutdown_signal() => Some(s),
                },
                None => Some(shutdown_signal().await),
            }
        });
        if let Some(name) = signal {
            eprintln!(
                "{name}: shutting down (the run ends, the robot stops, the arms ramp to weight 0, the recording is finished)"
            );
            let second = std::thread::Builder::new().name("second-signal".into()).spawn(|| {
                let rt = tokio::runtime::Builder::new_current_thread().enable_all().build();
                if let Ok(rt) = rt {
                    let again = rt.block_on(shutdown_signal());
                    eprintln!("{again} during shutdown: exiting at once");
                    std::process::exit(130);
                }
            });
            if let Err(e) = second {
                eprintln!("a second signal will not cut the shutdown short: {e}");
            }
        }
    }
}

/// The first of SIGINT, SIGTERM and SIGHUP (Ctrl-C only where there are no Unix signals): what
/// `systemctl stop`, `docker stop`, Kubernetes and a closed terminal send. Returns its name.
pub async fn shutdown_signal() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match (signal(SignalKind::terminate()), signal(SignalKind::hangup())) {
            (Ok(mut term), Ok(mut hup)) => tokio::select! {
                _ = tokio::signal::ctrl_c() => "SIGINT",
                _ = term.recv() => "SIGTERM",
                _ = hup.recv() => "SIGHUP",
            },
            _ => {
                let _ = tokio::signal::ctrl_c().await;
                "SIGINT"
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "Ctrl-C"
    }
}

impl Drop for Console {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let (Some(rt), Some(server)) = (&self.runtime, self.server.take()) {
            let _ = rt.block_on(async { tokio::time::timeout(Duration::from_secs(2), server).await });
        }
        drop(self.runtime.take());
        // The loop ends a run in progress (aborted, reason shutdown) and hands its end to the
        // recorder, which must still be there to write it.
        self.state.control.shutdown();
        // After the loop (its sender) is gone: the recorder finishes an open run and exits, and
        // the event log writes the shutdown's events.
        drop(self.recorder.take());
        drop(self.event_log.take());
        drop(self.camera.take());
        if let Some(r) = self.robot.take() {
            r.stop();
        }
        #[cfg(feature = "sim")]
        drop(self.sim.take());
    }
}

/// Runs `stageact serve`.
pub fn run(args: &ServeArgs) -> anyhow::Result<()> {
    let console = Console::start(args)?;
    let addr = console.addr();
    println!("StageACT console: {}/?token={}", console.url(), console.token());
    if !addr.ip().is_loopback() && args.tls_cert.is_none() {
        eprintln!(
            "warning: serving plain HTTP on {addr}, a non-loopback address: the token, the camera and every command \
             cross the network unencrypted. Use --tls-cert/--tls-key, or a TLS reverse proxy (docs/security.md)."
        );
    }
    println!("  robot:  {}", console.state().robot);
    println!("  model:  {}", console.state().control.outputs().model().path);
    if let Some(e) = &console.state().control.outputs().estimator {
        println!("  stage estimator: {e}");
    }
    println!("  runs:   {}", console.runs().dir().display());
    for line in console.recovered() {
        println!("  recovered {line}");
    }
    println!("  Ctrl-C stops (the robot is stopped and held first).");
    let duration = match args.duration {
        Some(s) => {
            Some(Duration::try_from_secs_f64(s).map_err(|_| anyhow::anyhow!("--duration {s}: expected seconds ≥ 0"))?)
        }
        None => None,
    };
    console.wait(duration);
    drop(console);
    Ok(())
}
