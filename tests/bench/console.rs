//! `console-bench`: the console's budgets (DESIGN §11) measured on the embedded default — the
//! simulator over Zenoh, the bundled model, N WebSocket viewers reading everything, one operator
//! running an oracle run — then abort latency on the wire.
//!
//! ```sh
//! cargo run -p stageact-tests --bin console-bench -- [--viewers 50] [--seconds 300] [--aborts 20]
//! cargo run -p stageact-tests --bin console-bench -- --chatty SECONDS [--addr HOST:PORT --token T] [--check]
//! cargo run -p stageact-tests --bin console-bench -- --soak MINUTES [--child] [--viewers 20] [--run-seconds 20] [--warmup-runs 1] [--prompt-ticks 2] [--fd-slack 0] [--check]
//! ```
//!
//! `--chatty`: one run with only the chatty operator (below), against this build's console or,
//! with `--addr`/`--token`, a `stageact serve` of another build; each prompt's latency as sent
//! (`--check`: p99 within `--prompt-ticks`, default 2).
//!
//! `--soak`: runs back to back for MINUTES (operator-prompted, aborted after `--run-seconds`),
//! with the viewers connected throughout and a chatty operator (a heartbeat for every message it
//! receives, a prompt each second). Reports resident memory and open file descriptors after the
//! first run (`--warmup-runs N`: after the N-th) and at the end — with `--child`, of a `stageact
//! serve` child (the build beside this binary) measured alone and stopped with SIGTERM at the end,
//! which must exit 0; without, of this process, viewers included — overruns, prompt →
//! tick-with-that-stage latency (p50 / p99 / max, in ticks), and whether every recorded run reads
//! back (through our reader, and through the Python `mcap` reader `tests/tools/read_mcap.py` where
//! `STAGEACT_PYTHON` names a Python with it). `--check` exits 1 when memory grew more than 5 %
//! after the warm-up, descriptors grew (the fewest over the last third of the runs above the most
//! over the first third, plus `--fd-slack`, default 0: a leak grows, a socket open at some samples
//! and not others does not), a run does not read back, or
//! a prompt took more than 2 ticks at p99 (`--prompt-ticks`) (overruns are reported; a debug build
//! on two cores has some).
//!
//! Reports: control ticks run vs expected and overruns (missed ticks), per-tick console work p50 /
//! p99 / max (everything but the model's own run), ticks each viewer missed, camera latency from
//! the simulator's capture time to a viewer (p50 / p99), abort → zero velocity on
//! `rt/api/sport/request` (median / max). `--check` exits 1 when a budget of DESIGN §11 is missed
//! (they are release-build budgets: per-tick work p99 ≤ 0.5 ms of CPU time, no overruns or ticks
//! missed by viewers, every abort at zero velocity within 34 ms, camera p99 ≤ 100 ms, inference
//! ≤ 10 ms).

#![allow(clippy::unwrap_used)] // A benchmark driver: a panic is its failure report.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde_json::json;
use stageact_tests::console::{self, http, ws};

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

#[derive(Default)]
struct ViewerReport {
    ticks: u64,
    missed: u64,
    frames: u64,
    camera_ms: Vec<f64>,
}

fn flag(name: &str) -> bool {
    std::env::args().any(|a| a == name)
}

/// (resident memory in KiB, open file descriptors) of process `pid`.
fn process_usage(pid: u32) -> (u64, usize) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0);
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, Iterator::count);
    (rss, fds)
}

/// Viewers of the console at `addr` that read everything until `stop`; each returns what it saw.
fn spawn_viewers(
    addr: &str,
    token: &str,
    n: usize,
    stop: &Arc<AtomicBool>,
) -> Vec<std::thread::JoinHandle<ViewerReport>> {
    let mut threads = Vec::new();
    for i in 0..n {
        let mut v = console::ws_at(addr, token, &format!("viewer-{i}"));
        let stop = Arc::clone(stop);
        threads.push(
            std::thread::Builder::new()
                .name(format!("viewer-{i}"))
                .spawn(move || {
                    let mut r = ViewerReport::default();
                    let mut last_tick = None;
                    let mut seen_frames = 0;
                    while !stop.load(Ordering::Relaxed) {
                        if let Some(m) = v.next(Duration::from_millis(50))
                            && m["type"] == "tick"
                        {
                            let t = m["tick"].as_u64().unwrap();
                            if let Some(l) = last_tick {
                                r.missed += t.saturating_sub(l + 1);
                            }
                            last_tick = Some(t);
                            r.ticks += 1;
                        }
                        for f in &v.frames[seen_frames..] {
                            let captured = f64::from_le_bytes(f[8..16].try_into().unwrap());
                            let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_secs_f64();
                            r.camera_ms.push((now - captured) * 1e3);
                            r.frames += 1;
                        }
                        seen_frames = v.frames.len();
                        if v.frames.len() > 64 {
                            v.frames.clear();
                            seen_frames = 0;
                        }
                        if r.camera_ms.len() > 100_000 {
                            r.camera_ms.drain(..50_000);
                        }
                    }
                    r
                })
                .unwrap(),
        );
    }
    threads
}

/// What a chatty operator saw.
#[derive(Default)]
struct Chat {
    /// Per prompt: seconds into the run when it was sent, ticks until a tick showed its stage.
    prompts: Vec<(f64, f64)>,
    /// Messages received (text), heartbeats sent.
    received: u64,
    heartbeats: u64,
    /// Error replies.
    refused: u64,
}

/// The chatty operator of issue 15 for `length` of a running run: a heartbeat for every (text)
/// message received — about 35/s, inside the 50/s limit — and a stage prompt each second (the next
/// once the last showed in a tick); `last_tick` is the run's current tick.
fn chatty(op: &mut console::Ws, mut last_tick: u64, length: Duration) -> Chat {
    let stages = ["S2", "S3", "S4", "S5", "S1"];
    let mut chat = Chat::default();
    let (start, mut next_prompt, mut k) = (Instant::now(), Instant::now() + Duration::from_secs(1), 0usize);
    let mut pending: Option<(&str, u64, f64)> = None;
    while start.elapsed() < length {
        // The operator's client keeps the frames it receives; this one does not need them
        // (kept, they grew the process by ~0.6 MiB/s — the harness, not the console).
        op.frames.clear();
        let Some(m) = op.next(Duration::from_millis(20)) else { continue };
        chat.received += 1;
        op.send(&json!({"type": "heartbeat"}));
        chat.heartbeats += 1;
        match m["type"].as_str() {
            Some("tick") => {
                last_tick = m["tick"].as_u64().unwrap_or(last_tick);
                if let Some((stage, sent, at)) = pending
                    && m["stage"] == stage
                {
                    chat.prompts.push((at, (last_tick - sent) as f64));
                    pending = None;
                }
            }
            Some("error") => chat.refused += 1,
            _ => {}
        }
        if Instant::now() >= next_prompt && pending.is_none() {
            let stage = stages[k % stages.len()];
            k += 1;
            op.send(&json!({"type": "prompt_stage", "stage": stage}));
            pending = Some((stage, last_tick, start.elapsed().as_secs_f64()));
            next_prompt = Instant::now() + Duration::from_secs(1);
        }
    }
    chat
}

/// `--chatty SECONDS [--addr HOST:PORT --token T]`: one operator-prompted run with the chatty
/// operator, against the in-process console or a `stageact serve` of any build (to measure a
/// build before and after a change); prints each prompt's latency as it went.
fn chatty_run(seconds: u64) -> bool {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let local;
    let mut op = match (value("--addr"), value("--token")) {
        (Some(addr), Some(token)) => {
            eprintln!("chatty: the console at {addr}");
            console::ws_at(&addr, &token, "chatty")
        }
        _ => {
            local = console::start(&[]);
            eprintln!("chatty: an in-process console on {}", local.addr());
            ws(&local, "chatty")
        }
    };
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "operator"}));
    let t = op.until("running", Duration::from_secs(30), |v| v["type"] == "tick" && v["state"] == "running");
    let chat = chatty(&mut op, t["tick"].as_u64().unwrap(), Duration::from_secs(seconds));
    op.send(&json!({"type": "abort"}));
    let mut lat: Vec<f64> = chat.prompts.iter().map(|p| p.1).collect();
    println!(
        "chatty operator, {seconds} s: {:.1} messages/s received, {:.1} heartbeats/s sent, {} prompts, {} error replies",
        chat.received as f64 / seconds as f64,
        chat.heartbeats as f64 / seconds as f64,
        chat.prompts.len(),
        chat.refused
    );
    let each: Vec<String> = chat.prompts.iter().map(|(at, ticks)| format!("{at:.0} s: {ticks:.0}")).collect();
    println!("  prompt → tick with that stage, in ticks, as sent: {}", each.join(", "));
    println!("  p50 {:.0}, p99 {:.0}, max {:.0} ticks", pct(&mut lat, 0.5), pct(&mut lat, 0.99), pct(&mut lat, 1.0));
    !lat.is_empty() && pct(&mut lat, 0.99) <= arg("--prompt-ticks", 2) as f64
}

/// `--soak MINUTES`.
fn soak(minutes: f64) -> bool {
    let viewers = arg("--viewers", 20) as usize;
    let run_seconds = arg("--run-seconds", 20);
    let warmup = arg("--warmup-runs", 1).max(1);
    let prompt_budget = arg("--prompt-ticks", 2) as f64;
    let fd_slack = arg("--fd-slack", 0) as usize;
    let c = if flag("--child") { Soaked::child() } else { Soaked::in_process() };
    eprintln!(
        "soak: console on {} ({}, pid {}); {viewers} viewers, runs of {run_seconds} s for {minutes} min",
        c.addr,
        if c.child.is_some() { "a `stageact serve` child" } else { "in this process" },
        c.pid
    );
    let stop = Arc::new(AtomicBool::new(false));
    let threads = spawn_viewers(&c.addr, &c.token, viewers, &stop);
    let mut op = console::ws_at(&c.addr, &c.token, "operator");
    op.send(&json!({"type": "acquire_control"}));
    let deadline = Instant::now() + Duration::try_from_secs_f64(minutes * 60.0).unwrap_or(Duration::from_secs(1800));
    let (mut runs, mut latencies, mut refused) = (Vec::new(), Vec::new(), 0u64);
    let first_status = c.status();
    // (resident KiB, descriptors) after each run from the warm-up on; the first is the baseline.
    let mut samples: Vec<(u64, usize)> = Vec::new();
    while Instant::now() < deadline {
        op.send(&json!({"type": "start", "stage_source": "operator"}));
        let t = op.until("running", Duration::from_secs(20), |v| v["type"] == "tick" && v["state"] == "running");
        let chat = chatty(&mut op, t["tick"].as_u64().unwrap(), Duration::from_secs(run_seconds));
        latencies.extend(chat.prompts.iter().map(|p| p.1));
        refused += chat.refused;
        op.send(&json!({"type": "abort"}));
        let e = op.until("the abort", Duration::from_secs(5), |v| v["type"] == "event" && v["kind"] == "abort");
        runs.push(e["run"].as_u64().unwrap());
        // Let the recorder close the run before measuring.
        std::thread::sleep(Duration::from_millis(500));
        let usage = process_usage(c.pid);
        eprintln!("  run {}: resident {:.1} MiB, {} descriptors", runs.len(), usage.0 as f64 / 1024.0, usage.1);
        if runs.len() as u64 >= warmup {
            samples.push(usage);
        }
    }
    let end_usage = process_usage(c.pid);
    let status = c.status();
    stop.store(true, Ordering::Relaxed);
    let reports: Vec<ViewerReport> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let overruns = status["loop"]["overruns"].as_u64().unwrap() - first_status["loop"]["overruns"].as_u64().unwrap();
    let unreadable: Vec<String> = runs
        .iter()
        .filter_map(|&id| match stageact_server::record::read::run_data(&c.runs.mcap_path(id)) {
            Ok(d) if !d.ticks.is_empty() && !d.recovery_mode => None,
            Ok(d) => Some(format!("run {id}: {} ticks, recovery mode {}", d.ticks.len(), d.recovery_mode)),
            Err(e) => Some(format!("run {id}: {e}")),
        })
        .collect();
    // The independent reader (Python `mcap`, tests/tools/read_mcap.py) over every run, where
    // STAGEACT_PYTHON names a Python with it (scripts/check sets it).
    let python = std::env::var("STAGEACT_PYTHON").ok();
    let mut python_unreadable = Vec::new();
    if let Some(py) = &python {
        let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/read_mcap.py");
        for &id in &runs {
            let path = c.runs.mcap_path(id);
            let out = std::process::Command::new(py).arg(&script).arg(&path).output();
            let verdict = match out {
                Ok(o) if o.status.success() => match serde_json::from_slice::<serde_json::Value>(&o.stdout) {
                    Ok(v) => {
                        let (frames, ok) = (v["camera"]["frames"].as_u64(), v["camera"]["jpeg_ok"].as_u64());
                        let ticks = v["channels"]["/robot/joint_state"]["count"].as_u64().unwrap_or(0);
                        if frames.is_some() && frames == ok && frames > Some(0) && ticks > 0 {
                            None
                        } else {
                            Some(format!("{ticks} ticks, {frames:?} frames of which {ok:?} decode"))
                        }
                    }
                    Err(e) => Some(format!("its output is not JSON: {e}")),
                },
                Ok(o) => Some(String::from_utf8_lossy(&o.stderr).trim().to_owned()),
                Err(e) => Some(format!("running {py}: {e}")),
            };
            if let Some(v) = verdict {
                python_unreadable.push(format!("run {id}: {v}"));
            }
        }
    }
    let (base_rss, base_fds) = samples.first().copied().unwrap_or(end_usage);
    let growth = (end_usage.0 as f64 / base_rss.max(1) as f64 - 1.0) * 100.0;
    let missed: u64 = reports.iter().map(|r| r.missed).sum();
    let mut lat = latencies.clone();
    println!("soak: {} runs in {minutes} min, {viewers} viewers, a chatty operator", runs.len());
    println!(
        "  resident memory: {:.1} MiB after run {warmup}, {:.1} MiB at the end ({growth:+.1} %)",
        base_rss as f64 / 1024.0,
        end_usage.0 as f64 / 1024.0
    );
    // A descriptor leak grows with the runs; a socket or file that is open at some samples and
    // not at others (a `serve` child alternates 57/58 from run to run) does not. So the soak's
    // two ends are compared: the fewest over the last third of the samples against the most over
    // the first third (from the warm-up run on).
    let tail = samples.len().div_ceil(3).max(1);
    let early_fds = samples.iter().take(tail).map(|u| u.1).max().unwrap_or(base_fds);
    let kept_fds = samples.iter().rev().take(tail).map(|u| u.1).min().unwrap_or(end_usage.1);
    println!(
        "  open file descriptors: {base_fds} after run {warmup}, {} at the end; at most {early_fds} over the first {tail} runs, at least {kept_fds} over the last {tail}",
        end_usage.1
    );
    println!("  control-loop overruns: {overruns}; viewers missed {missed} ticks (lagged)");
    println!(
        "  prompt → tick with that stage: p50 {:.0}, p99 {:.0}, max {:.0} ticks ({} prompts, {refused} error replies)",
        pct(&mut lat, 0.5),
        pct(&mut lat, 0.99),
        pct(&mut lat, 1.0),
        latencies.len()
    );
    println!("  recorded runs that read back: {} of {}", runs.len() - unreadable.len(), runs.len());
    for u in &unreadable {
        println!("    {u}");
    }
    match &python {
        Some(_) => {
            println!(
                "  runs the Python mcap reader reads (every frame a JPEG): {} of {}",
                runs.len() - python_unreadable.len(),
                runs.len()
            );
            for u in &python_unreadable {
                println!("    {u}");
            }
        }
        None => println!("  the Python reader: not run (STAGEACT_PYTHON not set)"),
    }
    let mut failures = Vec::new();
    if growth > 5.0 {
        failures.push(format!("resident memory grew {growth:.1} % after run {warmup} (budget 5 %)"));
    }
    if kept_fds > early_fds + fd_slack {
        failures.push(format!(
            "open file descriptors grew: at most {early_fds} over the first {tail} runs, at least {kept_fds} over the last {tail}"
        ));
    }
    if !unreadable.is_empty() {
        failures.push(format!("{} recorded runs do not read back", unreadable.len()));
    }
    if !python_unreadable.is_empty() {
        failures.push(format!("{} recorded runs do not read back in the Python reader", python_unreadable.len()));
    }
    if latencies.is_empty() || pct(&mut lat, 0.99) > prompt_budget {
        failures.push(format!("prompt latency p99 {:.0} ticks (budget {prompt_budget})", pct(&mut lat, 0.99)));
    }
    if let Some(code) = c.stop() {
        println!("  the `stageact serve` child, sent SIGTERM: {code}");
        if !code.success() {
            failures.push(format!("the console did not exit cleanly on SIGTERM: {code}"));
        }
    }
    for f in &failures {
        println!("  BUDGET MISSED: {f}");
    }
    failures.is_empty()
}

/// The console a soak measures: in this process (its memory and descriptors then include the
/// viewers' and the harness's), or with `--child` a `stageact serve` child of the build beside
/// this binary, measured alone through `/proc/<pid>`.
struct Soaked {
    addr: String,
    token: String,
    pid: u32,
    runs: stageact_server::record::store::RunStore,
    in_process: Option<console::Running>,
    child: Option<std::process::Child>,
}

impl Soaked {
    fn in_process() -> Soaked {
        let c = console::start(&[]);
        Soaked {
            addr: c.addr().to_string(),
            token: c.token().to_owned(),
            pid: std::process::id(),
            runs: c.runs().clone(),
            in_process: Some(c),
            child: None,
        }
    }

    /// Starts `stageact serve` on a free loopback port with its own data directory; its first
    /// line of output names the address.
    fn child() -> Soaked {
        use std::io::BufRead;
        let exe = std::env::current_exe().unwrap().with_file_name("stageact");
        let data = stageact_tests::scratch_dir("soak-child");
        let token = format!("soak-{:016x}", SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64);
        let mut child = std::process::Command::new(&exe)
            .args(["serve", "--bind", "127.0.0.1:0", "--token", &token, "--data-dir"])
            .arg(&data)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::fs::File::create(data.join("serve.log")).unwrap())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {} (build it: cargo build -p stageact-server): {e}", exe.display()));
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut first = String::new();
        out.read_line(&mut first).unwrap();
        let addr = first
            .split("://")
            .nth(1)
            .and_then(|rest| rest.split('/').next())
            .unwrap_or_else(|| {
                panic!("{}: expected `StageACT console: http://HOST:PORT/…`, found {first:?}", exe.display())
            })
            .to_owned();
        // Keep reading its output so that it never blocks on a full pipe.
        std::thread::Builder::new().name("serve-stdout".into()).spawn(move || for _ in out.lines() {}).unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        // Ready as `Console::wait_ready` has it: robot state and camera both fresh.
        let fresh = |v: &serde_json::Value| v.as_f64().is_some_and(|ms| ms < 1000.0);
        loop {
            let s = console::api_at(&addr, &token, "GET", "/api/status", "").1;
            if fresh(&s["streams"]["lowstate_age_ms"]) && fresh(&s["streams"]["camera_age_ms"]) {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "the `stageact serve` child at {addr}: robot state or camera missing after 60 s: {}",
                s["streams"]
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        eprintln!("soak: the child's log: {}", data.join("serve.log").display());
        Soaked {
            addr,
            token,
            pid: child.id(),
            runs: stageact_server::record::store::RunStore::open(&data).unwrap(),
            in_process: None,
            child: Some(child),
        }
    }

    fn status(&self) -> serde_json::Value {
        console::api_at(&self.addr, &self.token, "GET", "/api/status", "").1
    }

    /// Stops the console: a child with SIGTERM, as a service manager would; its exit status.
    /// (A bench that panics before this kills the child in `drop`: no console outlives it.)
    fn stop(mut self) -> Option<std::process::ExitStatus> {
        drop(self.in_process.take());
        let mut child = self.child.take()?;
        let _ = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
        Some(child.wait().unwrap())
    }
}

impl Drop for Soaked {
    fn drop(&mut self) {
        if let Some(child) = self.child.as_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

const USAGE: &str = "usage: console-bench [--viewers 50] [--seconds 300] [--aborts 20] [--check]
       console-bench --chatty SECONDS [--addr HOST:PORT --token T] [--prompt-ticks 2] [--check]
       console-bench --soak MINUTES [--child] [--viewers 20] [--run-seconds 20] [--warmup-runs 1] [--prompt-ticks 2] [--fd-slack 0] [--check]
(the module documentation of tests/bench/console.rs says what each measures)";

fn main() {
    if flag("--help") || flag("-h") {
        println!("{USAGE}");
        return;
    }
    if flag("--chatty") {
        let ok = chatty_run(arg("--chatty", 15));
        if flag("--check") && !ok {
            std::process::exit(1);
        }
        return;
    }
    if flag("--soak") {
        let minutes = std::env::args()
            .skip_while(|a| a != "--soak")
            .nth(1)
            .and_then(|m| m.parse::<f64>().ok())
            .filter(|m| *m > 0.0)
            .unwrap_or(30.0);
        let ok = soak(minutes);
        if flag("--check") && !ok {
            std::process::exit(1);
        }
        return;
    }
    let viewers = arg("--viewers", 50) as usize;
    let seconds = arg("--seconds", 300);
    let aborts = arg("--aborts", 20);
    let c = console::start(&[]);
    let bearer = format!("Bearer {}", c.token());
    eprintln!("console on {}; {viewers} viewers for {seconds} s, then {aborts} aborts", c.addr());

    let stop = Arc::new(AtomicBool::new(false));
    let threads = spawn_viewers(&c.addr().to_string(), c.token(), viewers, &stop);

    let mut op = ws(&c, "operator");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    op.until("running", Duration::from_secs(10), |v| v["type"] == "tick" && v["state"] == "running");
    let before =
        serde_json::from_str::<serde_json::Value>(&http(&c, "GET", "/api/status", &[("Authorization", &bearer)], "").1)
            .unwrap();
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(seconds) {
        let _ = op.next(Duration::from_millis(100));
        op.send(&json!({"type": "heartbeat"}));
    }
    let elapsed = started.elapsed().as_secs_f64();
    let after =
        serde_json::from_str::<serde_json::Value>(&http(&c, "GET", "/api/status", &[("Authorization", &bearer)], "").1)
            .unwrap();
    stop.store(true, Ordering::Relaxed);
    let reports: Vec<ViewerReport> = threads.into_iter().map(|t| t.join().unwrap()).collect();

    let l0 = &before["loop"];
    let l1 = &after["loop"];
    let ticks = l1["ticks"].as_u64().unwrap() - l0["ticks"].as_u64().unwrap();
    let overruns = l1["overruns"].as_u64().unwrap() - l0["overruns"].as_u64().unwrap();
    let expected = (elapsed * 30.0).round() as u64;
    let viewer_missed: u64 = reports.iter().map(|r| r.missed).sum();
    let viewer_ticks: u64 = reports.iter().map(|r| r.ticks).sum();
    let mut cam: Vec<f64> = reports.iter().flat_map(|r| r.camera_ms.iter().copied()).collect();
    let frames: u64 = reports.iter().map(|r| r.frames).sum();
    println!("run with {viewers} viewers for {elapsed:.0} s (run state {}):", after["run"]["state"]);
    println!("  control ticks: {ticks} run, {expected} expected at 30 Hz, {overruns} overruns (skipped)");
    println!(
        "  tick work (everything but the model), last 1024 ticks: p50 {:.3} ms, p99 {:.3} ms; max over the run {:.3} ms",
        l1["tick_p50_ms"].as_f64().unwrap(),
        l1["tick_p99_ms"].as_f64().unwrap(),
        l1["max_tick_ms"].as_f64().unwrap()
    );
    println!(
        "  the control thread's own CPU time per tick (work without preemption), last 1024 ticks: p50 {:.3} ms, p99 {:.3} ms",
        l1["tick_cpu_p50_ms"].as_f64().unwrap(),
        l1["tick_cpu_p99_ms"].as_f64().unwrap()
    );
    println!("  viewers: {viewer_ticks} ticks received, {viewer_missed} missed (lagged), {frames} camera frames");
    println!(
        "  camera, simulator capture → viewer: p50 {:.1} ms, p99 {:.1} ms ({} samples)",
        pct(&mut cam, 0.5),
        pct(&mut cam, 0.99),
        cam.len()
    );
    println!("  inference (last): {:.1} ms", l1["inference_ms"].as_f64().unwrap());

    // Abort latency on the wire.
    let watch = console::watch_velocity(&c);
    let rx = &watch.rx;
    // (ms from the abort to zero velocity on the wire, abort number)
    let mut stops = Vec::new();
    let stops_sent = || console::api(&c, "GET", "/api/status", "").1["bridge"]["stop_sent"].as_u64();
    for i in 0..aborts {
        op.send(&json!({"type": "start", "stage_source": "constant", "stage": "S4"}));
        op.until("running", Duration::from_secs(10), |v| v["type"] == "tick" && v["state"] == "running");
        std::thread::sleep(Duration::from_millis(300));
        while rx.try_recv().is_ok() {}
        let stops_before = stops_sent();
        let sent = Instant::now();
        op.send(&json!({"type": "abort"}));
        let end = Instant::now() + Duration::from_millis(500);
        let mut seen = Vec::new();
        while Instant::now() < end {
            if let Ok((at, v)) = rx.recv_timeout(Duration::from_millis(10)) {
                let ms = at.duration_since(sent).as_secs_f64() * 1e3;
                seen.push((ms, v));
                if v.iter().all(|x| *x == 0.0) {
                    stops.push((ms, i));
                    break;
                }
            }
        }
        let ended = op.until("aborted", Duration::from_secs(2), |v| v["type"] == "event" && v["kind"] == "abort");
        if seen.last().is_none_or(|(_, v)| v.iter().any(|x| *x != 0.0)) {
            // Say what the watcher and the bridge saw, so that a miss can be told apart: no
            // StopMove published, or one published but not delivered to this subscriber.
            println!(
                "  abort {i}: no zero velocity seen within 500 ms; StopMove count {stops_before:?} → {:?}; \
                 watcher got {} requests after the abort {:?}; abort event {ended}",
                stops_sent(),
                seen.len(),
                seen.iter().take(4).collect::<Vec<_>>()
            );
        }
    }
    stops.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut lat: Vec<f64> = stops.iter().map(|s| s.0).collect();
    let n = lat.len();
    println!(
        "  abort → zero velocity on rt/api/sport/request: median {:.2} ms, max {:.2} ms ({n} of {aborts}); slowest (ms, abort): {:.2?}",
        pct(&mut lat, 0.5),
        pct(&mut lat, 1.0),
        &stops[..n.min(3)]
    );

    // DESIGN §11's budgets (release build): `--check` fails the process on a miss. A NaN (no
    // sample) is a miss.
    let within = |v: f64, budget: f64| v.is_finite() && v <= budget;
    let mut missed = Vec::new();
    let cpu_p99 = l1["tick_cpu_p99_ms"].as_f64().unwrap_or(f64::NAN);
    if !within(cpu_p99, 0.5) {
        missed.push(format!("per-tick console work p99 {cpu_p99:.3} ms (budget 0.5 ms)"));
    }
    if overruns > 0 || viewer_missed > 0 {
        missed.push(format!("{overruns} overruns, {viewer_missed} ticks viewers missed (budget: none)"));
    }
    if n < aborts as usize || !within(pct(&mut lat, 1.0), 34.0) {
        missed
            .push(format!("aborts: {n} of {aborts} seen, slowest {:.2} ms (budget: all, ≤ 34 ms)", pct(&mut lat, 1.0)));
    }
    if !within(pct(&mut cam, 0.99), 100.0) {
        missed.push(format!("camera p99 {:.1} ms (budget 100 ms)", pct(&mut cam, 0.99)));
    }
    let inference = l1["inference_ms"].as_f64().unwrap_or(f64::NAN);
    if !within(inference, 10.0) {
        missed.push(format!("inference {inference:.1} ms (budget 10 ms)"));
    }
    for m in &missed {
        println!("  BUDGET MISSED: {m}");
    }
    if flag("--check") && !missed.is_empty() {
        std::process::exit(1);
    }
}
