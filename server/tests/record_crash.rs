//! Crash safety of the recorder: `stageact serve` killed with SIGKILL mid-run; on the next start
//! the run is listed as interrupted and its data up to the last flush is readable.

#![allow(clippy::unwrap_used)]

use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use stageact_server::record::read;

#[path = "common/rest.rs"]
mod rest;

use rest::{TOKEN, request};

/// The tests of this file run one at a time: each serves a console with a simulator that renders
/// its camera, and two of them at once on two cores starve the camera past its watchdog.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A `stageact serve` child process, killed when dropped.
struct Server {
    child: Child,
    addr: SocketAddr,
    lines: Vec<String>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(data: &Path) -> Server {
    serve_logging_to(data, Stdio::inherit(), &[])
}

/// [`serve`] with its standard error (the log) going to `stderr`, and `extra` flags.
fn serve_logging_to(data: &Path, stderr: Stdio, extra: &[&str]) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_stageact"))
        .args(extra)
        .args(["serve", "--bind", "127.0.0.1:0", "--token", TOKEN, "--duration", "120", "--data-dir"])
        .arg(data)
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut lines = Vec::new();
    let mut addr = None;
    // The banner: the URL first, then robot/model/estimator/runs and any recovery lines, up to
    // the line that says how to stop it.
    loop {
        let mut line = String::new();
        if out.read_line(&mut line).unwrap() == 0 {
            panic!("stageact serve exited; said:\n{}", lines.join(""));
        }
        if let Some(rest) = line.strip_prefix("StageACT console: http://") {
            addr = Some(rest.split('/').next().unwrap().parse().unwrap());
        }
        let done = line.contains("Ctrl-C stops");
        lines.push(line);
        if done {
            break;
        }
    }
    let addr = addr.unwrap_or_else(|| panic!("no URL in the banner:\n{}", lines.join("")));
    // Keep draining stdout so the child never blocks on a full pipe.
    std::thread::Builder::new()
        .name("serve-stdout".into())
        .spawn(move || {
            let mut sink = Vec::new();
            let _ = out.read_to_end(&mut sink);
        })
        .unwrap();
    Server { child, addr, lines }
}

/// Takes control, starts an oracle run (retrying while the simulator's streams arrive), keeps it
/// running with heartbeats for `d`, checks it still runs and returns its id.
fn run_for(server: &Server, d: Duration) -> u64 {
    let (code, _) = request(server.addr, "POST", "/api/commands", r#"{"type": "acquire_control"}"#);
    assert_eq!(code, 200);
    // The simulator's streams take a moment to arrive; start refuses until they have.
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        let (code, v) = request(server.addr, "POST", "/api/commands", r#"{"type": "start", "stage_source": "oracle"}"#);
        if code == 200 {
            break;
        }
        assert!(Instant::now() < end, "start refused for 30 s: {v}");
        std::thread::sleep(Duration::from_millis(200));
    }
    let t0 = Instant::now();
    while t0.elapsed() < d {
        request(server.addr, "POST", "/api/commands", r#"{"type": "heartbeat"}"#);
        std::thread::sleep(Duration::from_millis(250));
    }
    let (_, status) = request(server.addr, "GET", "/api/status", "");
    assert_eq!(status["run"]["state"], "running", "{status}");
    status["run"]["id"].as_u64().unwrap()
}

fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("stageact-crash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_run_cut_off_by_sigkill_is_listed_as_interrupted_and_readable_after_restart() {
    let _serial = one_at_a_time();
    let data = scratch();
    let server = serve(&data);
    // Three and a half seconds of run, so three flushes have happened.
    let id = run_for(&server, Duration::from_millis(3500));
    drop(server); // SIGKILL: no shutdown code runs.

    let run = data.join("runs").join(id.to_string());
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["status"], "recording", "the killed server never closed the run");
    let cut = read::run_data(&run.join("run.mcap")).unwrap();
    assert!(cut.recovery_mode, "a killed recording has no footer");

    // Restart: the run is recovered, listed as interrupted, and reads through its index.
    let server = serve(&data);
    let banner = server.lines.join("");
    assert!(banner.contains(&format!("recovered run {id}: interrupted")), "{banner}");
    let (code, list) = request(server.addr, "GET", "/api/runs", "");
    assert_eq!(code, 200);
    let listed = list.as_array().unwrap().iter().find(|r| r["id"] == id).unwrap_or_else(|| panic!("{list}"));
    assert_eq!(listed["status"], "interrupted");
    assert_eq!(listed["result"], "interrupted");
    let (_, s) = request(server.addr, "GET", &format!("/api/runs/{id}"), "");
    assert!(s["recording"]["recovered"].as_str().unwrap().contains("recovered"), "{s}");
    assert!(run.join("run.truncated.mcap").is_file(), "the cut-off original is kept");
    let d = read::run_data(&run.join("run.mcap")).unwrap();
    assert!(!d.recovery_mode, "the recovered file is finished and indexed");
    // At least two seconds of ticks (flushes every second; 3.5 s ran) at ~30 Hz, and frames.
    let span = d.ticks.last().unwrap().t - d.ticks[0].t;
    assert!(span >= 2.0 && d.ticks.len() >= 55, "{} ticks over {span:.2} s recovered", d.ticks.len());
    assert!(!d.frames.is_empty());
    assert!(d.events.iter().any(|e| e.kind == stageact_server::protocol::EventKind::RunStarted));
    assert!(s["metrics"]["ticks"].as_u64().unwrap() > 0, "{s}");
    let (_, status) = request(server.addr, "GET", "/api/status", "");
    assert!(status["run"].is_null(), "{status}");
    drop(server);

    // The same run from the command line.
    let runs = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_stageact"))
            .arg("runs")
            .args(args)
            .arg("--data-dir")
            .arg(&data)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (ok, list, err) = runs(&["list"]);
    assert!(ok, "{err}");
    assert!(list.lines().any(|l| l.starts_with(&format!("| {id} |")) && l.contains("interrupted")), "{list}");
    let (ok, show, err) = runs(&["show", &id.to_string()]);
    assert!(ok, "{err}");
    assert_eq!(serde_json::from_str::<Value>(&show).unwrap()["status"], "interrupted");
    let (ok, table, err) = runs(&["table"]);
    assert!(ok, "{err}");
    assert!(table.contains("| Policy | Runs | SR |") && table.contains("| S1 |"), "{table}");
    let reference = data.join("reference.json");
    let (ok, said, err) =
        runs(&["reference", "--runs", &id.to_string(), "--samples", "50", "--out", reference.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(said.contains("1 demonstrations, 50 samples"), "{said}");
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&reference).unwrap()).unwrap();
    assert_eq!(r["state"].as_array().unwrap().len(), 50);
    assert_eq!(r["state_names"].as_array().unwrap().len(), 29);
    let (ok, _, err) = runs(&["show", "../1"]);
    assert!(!ok && err.contains("run id \"../1\""), "{err}");
}

/// SIGTERM (what `systemctl stop`, `docker stop` and Kubernetes send) mid-run takes the same path
/// as Ctrl-C: the process exits 0 within a few seconds, and the run is closed — its MCAP finished
/// and indexed, not left for crash recovery.
#[test]
fn a_run_stopped_by_sigterm_is_closed_cleanly_not_interrupted() {
    let _serial = one_at_a_time();
    let data = scratch().join("sigterm");
    std::fs::create_dir_all(&data).unwrap();
    let log_path = data.join("serve.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let mut server = serve_logging_to(&data, Stdio::from(log), &["--log-format", "json"]);
    let id = run_for(&server, Duration::from_millis(1500));

    let pid = server.child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let t_signal = Instant::now();
    let exit = loop {
        if let Some(exit) = server.child.try_wait().unwrap() {
            break exit;
        }
        assert!(t_signal.elapsed() < Duration::from_secs(10), "still running 10 s after SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    let took = t_signal.elapsed();
    assert!(exit.success(), "exit status after SIGTERM: {exit}");
    assert!(took < Duration::from_secs(6), "shutdown took {took:?}");

    let run = data.join("runs").join(id.to_string());
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["status"], "complete", "the run was closed: {summary}");
    assert_eq!(summary["end"]["result"], "aborted", "{summary}");
    assert!(summary["end"]["reason"].as_str().unwrap().contains("shutting down"), "{summary}");
    let d = read::run_data(&run.join("run.mcap")).unwrap();
    assert!(!d.recovery_mode, "a finished, indexed MCAP: {summary}");
    // The log (--log-format json): one JSON object a line, the run's start and its end with the
    // reason, each with the run's id.
    let log = std::fs::read_to_string(&log_path).unwrap();
    let lines: Vec<Value> = log
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    let of_run = |kind: &str| lines.iter().find(|l| l["event"] == kind && l["run"] == id).cloned();
    let started = of_run("run_started").unwrap_or_else(|| panic!("no run_started line in:\n{log}"));
    assert_eq!(started["level"], "INFO", "{started}");
    let ended = of_run("abort").or_else(|| of_run("run_finished")).unwrap_or_else(|| panic!("no end in:\n{log}"));
    assert!(ended["message"].as_str().unwrap().contains("shutting down"), "{ended}");
    assert!(ended["timestamp"].is_string() && ended["tick"].as_u64().unwrap() > 0, "{ended}");
    assert!(d.ticks.len() >= 30, "{} ticks", d.ticks.len());
    drop(server);
    // Restarting finds nothing to recover.
    let server = serve(&data);
    let banner = server.lines.join("");
    assert!(!banner.contains("recovered run"), "{banner}");
}
