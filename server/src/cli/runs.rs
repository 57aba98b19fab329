//! `stageact runs`: the recorded runs from the command line — list with filters, show one, print
//! the paper's Tables I/II as Markdown, build a reference trajectory from demonstration runs,
//! export runs as a LeRobot dataset, and import a recording made elsewhere.
//! The commands, and what a run holds, are documented in [`crate::record`].
//!
//! `export --format lerobot` writes through LeRobot's own dataset API, so it runs the training
//! pipeline's Python (`policy/train/stageact/lerobot_io.py`) in an environment with the pinned
//! `lerobot` (`policy/train/requirements-lerobot.txt`): `$STAGEACT_LEROBOT_PYTHON`, else
//! `target/lerobotenv/bin/python` in the source tree. Nothing else in the console needs Python.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};

use crate::http::runs::{select, tables};
use crate::record::metrics::Reference;
use crate::record::store::{RunFilter, RunStore, parse_id};

/// Where the runs are and which ones.
#[derive(Debug, Args)]
pub struct Selection {
    /// The data directory (default: $STAGEACT_DATA_DIR, else ./stageact-data).
    #[arg(long, value_name = "DIR", global = true)]
    pub data_dir: Option<PathBuf>,
    /// Only runs whose model path, name or hash prefix contains this.
    #[arg(long)]
    pub model: Option<String>,
    /// Only runs with this result: success, failed, aborted, faulted, interrupted, unmarked.
    #[arg(long)]
    pub outcome: Option<String>,
    /// Only runs started on or after this date (RFC 3339 prefix, e.g. 2026-12-13).
    #[arg(long)]
    pub since: Option<String>,
    /// Only runs started before this date.
    #[arg(long)]
    pub until: Option<String>,
    /// Only runs with this tag.
    #[arg(long)]
    pub tag: Option<String>,
}

impl Selection {
    fn filter(&self) -> RunFilter {
        RunFilter {
            model: self.model.clone(),
            outcome: self.outcome.clone(),
            since: self.since.clone(),
            until: self.until.clone(),
            tag: self.tag.clone(),
        }
    }

    fn store(&self) -> anyhow::Result<RunStore> {
        let dir = super::serve::data_dir(self.data_dir.as_deref());
        anyhow::ensure!(dir.join("runs").is_dir(), "no runs under {} (give --data-dir)", dir.display());
        RunStore::open(&dir).with_context(|| format!("opening {}", dir.display()))
    }
}

/// `stageact runs …`.
#[derive(Debug, Subcommand)]
pub enum RunsCommand {
    /// List runs, newest first.
    List {
        /// Which runs.
        #[command(flatten)]
        sel: Selection,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Show one run's summary (JSON).
    Show {
        /// The run id.
        id: String,
        /// Which data directory.
        #[command(flatten)]
        sel: Selection,
    },
    /// Print the paper's Tables I and II (Markdown) over the selected runs.
    Table {
        /// Comma-separated run ids (default: every run the filters pass).
        #[arg(long)]
        runs: Option<String>,
        /// Rows: model (default), stage_source, all.
        #[arg(long, default_value = "model")]
        group: String,
        /// Which runs.
        #[command(flatten)]
        sel: Selection,
        /// Print JSON instead of Markdown.
        #[arg(long)]
        json: bool,
    },
    /// Build a reference trajectory (the time-normalised mean of demonstration runs) for the
    /// E_upper/E_root metrics; give it to `serve --reference`.
    Reference {
        /// The demonstration runs, comma-separated ids.
        #[arg(long)]
        runs: String,
        /// Samples over normalised time.
        #[arg(long, default_value_t = 200)]
        samples: usize,
        /// Where to write the JSON.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Which data directory.
        #[command(flatten)]
        sel: Selection,
    },
    /// Write the selected runs as one LeRobot dataset (an episode per run, 30 fps): the camera,
    /// the 29-value state and 32-value action with the contract's names, the stage as a one-hot
    /// `observation.stage` and as `stage_index` (the operator's annotation where a run has one),
    /// success on the last frame and each run's outcome in `meta/stageact_runs.jsonl`. Runs still
    /// recording are skipped.
    Export {
        /// The dataset format (lerobot).
        #[arg(long, value_parser = ["lerobot"])]
        format: String,
        /// The dataset's root directory (must not exist).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Comma-separated run ids (default: every run the filters pass).
        #[arg(long)]
        runs: Option<String>,
        /// The dataset's repo id.
        #[arg(long, default_value = "stageact/door")]
        repo_id: String,
        /// The task text of every frame.
        #[arg(long, default_value = "open the door")]
        task: String,
        /// PNG images instead of one video per camera.
        #[arg(long)]
        images: bool,
        /// Each frame's stage: the run's annotation where it has one, else as recorded (auto);
        /// recorded; or annotated (a run without an annotation is an error).
        #[arg(long, default_value = "auto", value_parser = ["auto", "recorded", "annotated"])]
        stages: String,
        /// Also write the stage one-hot as `observation.environment_state`, the input LeRobot's ACT
        /// takes an extra token from: `lerobot-train --policy.type=act` then trains a
        /// stage-conditioned ACT on the dataset.
        #[arg(long)]
        stage_as_environment_state: bool,
        /// Which runs.
        #[command(flatten)]
        sel: Selection,
    },
    /// Bring recordings made elsewhere into the run store as new runs, so the run viewer shows
    /// them and they can be annotated and exported. A file needs the console's channels (at
    /// least `/policy/action` with actions and `/camera/head`; see the recording's topics in the
    /// README) and a footer; it is copied unchanged.
    ImportMcap {
        /// The MCAP files.
        #[arg(required = true, value_name = "FILE")]
        files: Vec<PathBuf>,
        /// Tags for the new runs (besides `imported`); repeatable.
        #[arg(long)]
        tag: Vec<String>,
        /// The data directory (default: $STAGEACT_DATA_DIR, else ./stageact-data).
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
    },
    /// Benchmark the recorder: the control thread's cost per tick (building and queueing a
    /// record) with camera frames arriving at 30 fps, and sustained write throughput with ticks
    /// and frames as fast as they can be queued. Writes into a temporary directory.
    Bench(BenchArgs),
}

/// `stageact runs bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Ticks in the paced phase (one every millisecond).
    #[arg(long, default_value_t = 5000)]
    pub ticks: usize,
    /// Seconds of the flood phase.
    #[arg(long, default_value_t = 3.0)]
    pub flood_seconds: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs a `runs` subcommand.
pub fn run(cmd: &RunsCommand) -> anyhow::Result<()> {
    match cmd {
        RunsCommand::Bench(args) => bench(args),
        RunsCommand::List { sel, json } => {
            let store = sel.store()?;
            let (runs, problems) = store.list(&sel.filter())?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&runs)?);
            } else {
                println!("| id | started | model | source | result | time (s) | stages | status |");
                println!("| ---: | --- | --- | --- | --- | ---: | --- | --- |");
                for s in &runs {
                    let stages = s.metrics.as_ref().map_or(String::new(), |m| {
                        crate::stage::Stage::ALL
                            .iter()
                            .zip(m.stages.iter())
                            .filter(|(_, r)| r.entered)
                            .map(|(st, r)| format!("{}{}", st.name(), if r.succeeded { "✓" } else { "✗" }))
                            .collect::<Vec<_>>()
                            .join(" ")
                    });
                    println!(
                        "| {} | {} | {} | {:?} | {} | {} | {} | {:?} |",
                        s.id,
                        s.started_at,
                        s.model.name,
                        s.stage_source,
                        s.outcome_word(),
                        s.duration_s.map_or("—".into(), |d| format!("{d:.1}")),
                        stages,
                        s.status
                    );
                }
            }
            for p in problems {
                eprintln!("warning: {p}");
            }
            Ok(())
        }
        RunsCommand::Show { id, sel } => {
            let store = sel.store()?;
            let s = store.summary(parse_id(id)?)?;
            println!("{}", serde_json::to_string_pretty(&s)?);
            Ok(())
        }
        RunsCommand::Table { runs, group, sel, json } => {
            let store = sel.store()?;
            let selected = select(&store, runs.as_deref(), &sel.filter()).map_err(|e| anyhow::anyhow!("{e}"))?;
            anyhow::ensure!(!selected.is_empty(), "no runs selected");
            let t = tables(&selected, group).map_err(anyhow::Error::msg)?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&t)?);
            } else {
                println!("{}", t["markdown"].as_str().unwrap_or_default());
            }
            Ok(())
        }
        RunsCommand::Export {
            format: _,
            out,
            runs,
            repo_id,
            task,
            images,
            stages,
            stage_as_environment_state,
            sel,
        } => {
            let store = sel.store()?;
            let selected = select(&store, runs.as_deref(), &sel.filter()).map_err(|e| anyhow::anyhow!("{e}"))?;
            let (ready, busy): (Vec<_>, Vec<_>) =
                selected.into_iter().partition(|s| s.status != crate::record::store::RecordingStatus::Recording);
            for s in &busy {
                eprintln!("skipped run {}: still being recorded", s.id);
            }
            anyhow::ensure!(!ready.is_empty(), "no runs selected");
            anyhow::ensure!(!out.exists(), "{}: exists (the export writes a new dataset)", out.display());
            let mut ids: Vec<u64> = ready.iter().map(|s| s.id).collect();
            ids.sort_unstable();
            let (python, train_dir) = lerobot_python()?;
            let mut cmd = std::process::Command::new(&python);
            cmd.current_dir(&train_dir)
                .args(["-m", "stageact.lerobot_io", "export", "--out"])
                .arg(std::path::absolute(out)?);
            for id in &ids {
                cmd.arg("--run").arg(std::path::absolute(store.run_dir(*id))?);
            }
            cmd.args(["--repo-id", repo_id, "--task", task, "--stages", stages]);
            if *images {
                cmd.arg("--images");
            }
            if *stage_as_environment_state {
                cmd.arg("--stage-as-environment-state");
            }
            eprintln!("exporting {} runs to {} with {}", ids.len(), out.display(), python.display());
            let status = cmd.status().with_context(|| format!("running {}", python.display()))?;
            anyhow::ensure!(
                status.success(),
                "the LeRobot export failed ({status}); nothing was kept at {}",
                out.display()
            );
            Ok(())
        }
        RunsCommand::ImportMcap { files, tag, data_dir } => {
            let dir = super::serve::data_dir(data_dir.as_deref());
            let store = RunStore::open(&dir).with_context(|| format!("opening {}", dir.display()))?;
            for f in files {
                let s = store.import_mcap(f, tag)?;
                println!(
                    "run {}: {} ({:.1} s, {} ticks with actions, {} frames)",
                    s.id,
                    f.display(),
                    s.duration_s.unwrap_or(0.0),
                    s.recording.messages.get(crate::record::schema::topic::ACTION).copied().unwrap_or(0),
                    s.recording.messages.get(crate::record::schema::topic::CAMERA).copied().unwrap_or(0),
                );
            }
            Ok(())
        }
        RunsCommand::Reference { runs, samples, out, sel } => {
            let store = sel.store()?;
            let mut datas = Vec::new();
            let mut names = None;
            for id in runs.split(',') {
                let id = parse_id(id.trim())?;
                let s = store.summary(id)?;
                if let Some(n) = &names
                    && n != &s.model.state_names
                {
                    anyhow::bail!("run {id}: its model's state names differ from the first run's");
                }
                names.get_or_insert(s.model.state_names.clone());
                datas.push(store.data(id)?);
            }
            let demos: Vec<&[crate::record::metrics::Sample]> = datas.iter().map(|d| d.samples()).collect();
            let r = Reference::mean_of(&demos, names.unwrap_or_default(), *samples)?;
            r.save(out)?;
            println!("wrote {} ({} demonstrations, {} samples)", out.display(), r.demonstrations, r.samples);
            Ok(())
        }
    }
}

/// The Python with LeRobot for the export, and the training pipeline's directory it runs in.
fn lerobot_python() -> anyhow::Result<(PathBuf, PathBuf)> {
    let root = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    let train = std::env::var_os("STAGEACT_TRAIN_DIR").map_or_else(|| root.join("policy/train"), PathBuf::from);
    anyhow::ensure!(
        train.join("stageact/lerobot_io.py").is_file(),
        "{}: no stageact/lerobot_io.py (set STAGEACT_TRAIN_DIR to the source tree's policy/train)",
        train.display()
    );
    let python = match std::env::var_os("STAGEACT_LEROBOT_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => {
            let venv = root.join("target/lerobotenv/bin/python");
            anyhow::ensure!(
                venv.is_file(),
                "the LeRobot export needs Python with lerobot: python3 -m venv target/lerobotenv && \
                 target/lerobotenv/bin/pip install -r policy/train/requirements-lerobot.txt (in {}), or set \
                 STAGEACT_LEROBOT_PYTHON",
                root.display()
            );
            venv
        }
    };
    Ok((python, train))
}

/// A textured 640×480 JPEG (noise compresses badly: a worst case for the writer).
fn bench_jpeg() -> anyhow::Result<Vec<u8>> {
    let img = image::RgbImage::from_fn(640, 480, |x, y| {
        let v = (x.wrapping_mul(2_654_435_761) ^ y.wrapping_mul(40_503)) >> 7;
        image::Rgb([v as u8, (v >> 8) as u8, ((x + y) & 0xff) as u8])
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&img)?;
    Ok(out)
}

fn bench(args: &BenchArgs) -> anyhow::Result<()> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::time::{Duration, Instant};

    use zenoh::Wait as _;

    use crate::bridge::SessionOptions;
    use crate::camera::{Camera, CameraLayout, CameraSpec};
    use crate::control::{MAX_ACTION, Tick};
    use crate::protocol::{RunState, StageSourceKind};
    use crate::record::recorder::{Record, Recorder, RecorderConfig, RunStart, TickRecord};
    use crate::record::store::ModelInfo;
    use crate::robot::joints::{BODY_JOINTS, HAND_JOINTS};

    let dir = std::env::temp_dir().join(format!("stageact-runs-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let store = RunStore::open(&dir)?;
    let names = |p: &str, n: usize| (0..n).map(|i| format!("{p}{i}")).collect::<Vec<_>>();
    let model = ModelInfo {
        path: "bench".into(),
        sha256: "0".repeat(64),
        name: "bench".into(),
        control_hz: 30.0,
        chunk_size: 100,
        stage_names: names("S", 5),
        state_names: names("state_", 29),
        action_names: names("action_", 32),
    };
    // A camera over Zenoh on loopback, as `serve` has it.
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let robot = SessionOptions::listen_on(&endpoint).open()?;
    let console = SessionOptions::connect_to(&endpoint).open()?;
    let camera = Camera::start(&CameraSpec::Zenoh("bench/camera".into()), CameraLayout::default(), Some(&console))?;
    let jpeg = bench_jpeg()?;
    let fps = Arc::new(AtomicU64::new(30));
    let done = Arc::new(AtomicBool::new(false));
    let publisher = {
        let (fps, done, jpeg) = (Arc::clone(&fps), Arc::clone(&done), jpeg.clone());
        let publisher = robot.declare_publisher("bench/camera").wait().map_err(|e| anyhow::anyhow!("{e}"))?;
        std::thread::Builder::new().name("bench-camera".into()).spawn(move || {
            let mut id = 0u32;
            while !done.load(Ordering::Relaxed) {
                id += 1;
                // The image server's 12-byte header: capture time (f64 LE), frame id (u32 LE).
                let mut msg = crate::record::store::unix_now().to_le_bytes().to_vec();
                msg.extend_from_slice(&id.to_le_bytes());
                msg.extend_from_slice(&jpeg);
                let _ = publisher.put(msg).wait();
                std::thread::sleep(Duration::from_micros(1_000_000 / fps.load(Ordering::Relaxed).max(1)));
            }
        })?
    };
    let recorder =
        Recorder::start(RecorderConfig::new(store.clone(), model, "bench".into()), Some(Arc::clone(camera.feed())))?;
    let tx = recorder.sender().context("the recorder's sender")?;
    let epoch = Instant::now();
    let epoch_unix = crate::record::store::unix_now();
    let start = |id| {
        Record::Start(Box::new(RunStart {
            id,
            stage_source: StageSourceKind::Operator,
            sequence: None,
            episode_seed: None,
            epoch,
            epoch_unix,
            t: epoch.elapsed().as_secs_f64(),
            model: None,
        }))
    };
    let record = |run: u64, n: u64| {
        let tick = Tick {
            tick: n,
            t: epoch.elapsed().as_secs_f64(),
            run: Some(run),
            state: RunState::Running,
            stage: Some(crate::stage::Stage::S2),
            q: [0.1; BODY_JOINTS],
            action: [0.2; MAX_ACTION],
            action_len: 32,
            frame: None,
            velocity: [0.1, 0.0, 0.05],
            inference_ms: 9.0,
            lateness_ms: 0.2,
            estimate: None,
            suggestion: None,
        };
        let mut state = [0.0f32; MAX_ACTION];
        state[..29].fill(0.3);
        Record::Tick(TickRecord {
            tick,
            state,
            state_len: 29,
            dq: [0.0; BODY_JOINTS],
            tau: [0.0; BODY_JOINTS],
            hand_q: [[0.0; HAND_JOINTS]; 2],
            oracle: None,
        })
    };
    let dropped = || tx.status().map_or(0, |s| s.dropped);

    // Paced: one tick per millisecond, frames at 30 fps; the cost the control thread pays.
    std::thread::sleep(Duration::from_millis(300));
    tx.send(start(1));
    let mut cost_ns = Vec::with_capacity(args.ticks);
    let d0 = dropped();
    for n in 0..args.ticks as u64 {
        let t = Instant::now();
        tx.send(record(1, n));
        cost_ns.push(t.elapsed().as_nanos() as f64);
        std::thread::sleep(Duration::from_millis(1));
    }
    let paced_dropped = dropped() - d0;
    tx.send(Record::Finish {
        end: crate::protocol::RunEnd::Aborted { reason: "bench".into() },
        outcome: None,
        truth: None,
    });

    // Flood: ticks as fast as the queue takes them, frames as fast as the camera decodes.
    fps.store(1000, Ordering::Relaxed);
    tx.send(start(2));
    let d1 = dropped();
    let t0 = Instant::now();
    let mut sent = 0u64;
    while t0.elapsed().as_secs_f64() < args.flood_seconds {
        tx.send(record(2, sent));
        sent += 1;
        if sent.is_multiple_of(64) {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    let flood_dropped = dropped() - d1;
    tx.send(Record::Finish {
        end: crate::protocol::RunEnd::Aborted { reason: "bench".into() },
        outcome: None,
        truth: None,
    });
    let flood_s = t0.elapsed().as_secs_f64();
    done.store(true, Ordering::Relaxed);
    drop(tx);
    drop(recorder); // drains the queue and closes the run
    let wall = t0.elapsed().as_secs_f64();
    let _ = publisher.join();
    let s2 = store.summary(2)?;
    let bytes = s2.recording.bytes as f64;
    let frames = s2.recording.messages.get(crate::record::schema::topic::CAMERA).copied().unwrap_or(0);
    let ticks_written = s2.recording.messages.get(crate::record::schema::topic::TIMING).copied().unwrap_or(0);
    let cost_us = crate::record::metrics::Percentiles::of(cost_ns.iter().map(|ns| ns / 1e3));
    let out = serde_json::json!({
        "paced": {"ticks": args.ticks, "send_us_p50": cost_us.p50, "send_us_p99": cost_us.p99, "send_us_max": cost_us.max, "dropped": paced_dropped},
        "flood": {"seconds": flood_s, "wall_s": wall, "ticks_sent": sent, "ticks_written": ticks_written, "dropped": flood_dropped,
                   "frames_written": frames, "frame_bytes": jpeg.len(), "bytes": bytes, "mb_per_s": bytes / wall / 1e6,
                   "ticks_per_s": ticks_written as f64 / wall, "frames_per_s": frames as f64 / wall},
    });
    let _ = std::fs::remove_dir_all(&dir);
    if args.json {
        println!("{out}");
    } else {
        let p = &out["paced"];
        let f = &out["flood"];
        println!("recorder bench ({} paced ticks, {:.1} s flood)", args.ticks, flood_s);
        println!(
            "  control-thread cost per tick (build + try_send): p50 {:.2} us, p99 {:.2} us, max {:.1} us; dropped {}",
            p["send_us_p50"].as_f64().unwrap_or(0.0),
            p["send_us_p99"].as_f64().unwrap_or(0.0),
            p["send_us_max"].as_f64().unwrap_or(0.0),
            p["dropped"]
        );
        println!(
            "  sustained: {:.0} ticks/s + {:.0} frames/s ({} B JPEG) = {:.1} MB/s to disk; {} of {} ticks dropped at the queue",
            f["ticks_per_s"].as_f64().unwrap_or(0.0),
            f["frames_per_s"].as_f64().unwrap_or(0.0),
            jpeg.len(),
            f["mb_per_s"].as_f64().unwrap_or(0.0),
            f["dropped"],
            sent
        );
    }
    Ok(())
}
