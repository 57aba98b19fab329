//! Faults as an operator meets them, across processes: `stageact serve --robot zenoh` as a child
//! process talking over Zenoh to `stageact sim`, a second child process playing the robot (state,
//! FSM, camera on `rt/camera/head`). The robot process is killed mid-run and started again; the
//! image server (a ZeroMQ PUB in this test, as Unitree's) is stopped mid-run and started again.
//! Each time the console faults the run and is usable again without a restart. The same pair of
//! processes checks a model that takes both eyes of the binocular head camera against Unitree's
//! composite frame (head eyes + wrist cameras) and against a camera it cannot use.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

#[path = "common/rest.rs"]
mod rest;

#[path = "common/image_server.rs"]
mod image_server;

use image_server::ImageServer;
use rest::{TOKEN, request};

/// One pair of processes at a time: two cores do not hold two simulators and consoles at 30 Hz.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A child process, killed when dropped.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn robot(endpoint: &str, extra: &[&str]) -> Proc {
    Proc(
        Command::new(env!("CARGO_BIN_EXE_stageact"))
            .args(["sim", "--listen", endpoint])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    )
}

fn console(endpoint: &str, camera: &str, data: &Path, log: &Path) -> (Proc, SocketAddr) {
    console_with(endpoint, camera, data, log, &[])
}

fn console_with(endpoint: &str, camera: &str, data: &Path, log: &Path, extra: &[&str]) -> (Proc, SocketAddr) {
    serve(Command::new(env!("CARGO_BIN_EXE_stageact")), endpoint, camera, data, log, extra)
}

/// `stageact serve` in a process whose files may not grow past `kib` KiB: a write past it fails
/// with EFBIG ("File too large") from the kernel, as a write to a full disk fails with ENOSPC
/// (SIGXFSZ, which would kill the process instead, is ignored; `exec` keeps the process id, so
/// dropping the [`Proc`] kills the console itself).
fn console_with_file_limit(
    endpoint: &str,
    camera: &str,
    data: &Path,
    log: &Path,
    kib: u64,
    extra: &[&str],
) -> (Proc, SocketAddr) {
    let mut cmd = Command::new("bash");
    cmd.args(["-c", &format!("ulimit -f {kib} && trap '' XFSZ && exec \"$0\" \"$@\""), env!("CARGO_BIN_EXE_stageact")]);
    serve(cmd, endpoint, camera, data, log, extra)
}

fn serve(
    mut cmd: Command,
    endpoint: &str,
    camera: &str,
    data: &Path,
    log: &Path,
    extra: &[&str],
) -> (Proc, SocketAddr) {
    let mut child = cmd
        .args(["--log-format", "json", "serve", "--robot", "zenoh", "--connect", endpoint])
        .args(["--camera", camera, "--bind", "127.0.0.1:0", "--token", TOKEN, "--duration", "120"])
        .args(extra)
        .arg("--data-dir")
        .arg(data)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    let addr = loop {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0, "stageact serve exited before printing its URL");
        if let Some(rest) = line.strip_prefix("StageACT console: http://") {
            break rest.split('/').next().unwrap().parse().unwrap();
        }
    };
    std::thread::Builder::new()
        .name("serve-stdout".into())
        .spawn(move || {
            let mut sink = Vec::new();
            let _ = out.read_to_end(&mut sink);
        })
        .unwrap();
    (Proc(child), addr)
}

/// Starts a run (retrying while the robot's streams arrive: start is refused until they are
/// fresh); returns its id.
fn start_run(addr: SocketAddr, within: Duration) -> u64 {
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "acquire_control"}"#);
    assert_eq!(code, 200, "{v}");
    let end = Instant::now() + within;
    let mut last = Value::Null;
    while Instant::now() < end {
        let (code, v) =
            request(addr, "POST", "/api/commands", r#"{"type": "start", "stage_source": "constant", "stage": "S1"}"#);
        if code == 200 {
            // The status snapshot is refreshed at 5 Hz.
            let shown = Instant::now() + Duration::from_secs(2);
            while Instant::now() < shown {
                let run = run_state(addr);
                if run["state"] == "running" || run["state"] == "arming" {
                    return run["id"].as_u64().unwrap();
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            panic!("started, but the status never showed the run: {}", run_state(addr));
        }
        last = v;
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("start refused for {within:?}: {last}");
}

fn run_state(addr: SocketAddr) -> Value {
    request(addr, "GET", "/api/status", "").1["run"].clone()
}

#[test]
fn the_robot_process_killed_mid_run_faults_the_run_and_the_console_recovers_when_it_returns() {
    let _serial = one_at_a_time();
    let dir = std::env::temp_dir().join(format!("stageact-faults-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut sim = robot(&endpoint, &[]);
    let log = dir.join("serve.log");
    let (_serve, addr) = console(&endpoint, "zenoh:rt/camera/head", &dir.join("data"), &log);

    let first = start_run(addr, Duration::from_secs(60));
    // Keep the lease's heartbeat fresh while the run goes.
    let heartbeat = || request(addr, "POST", "/api/commands", r#"{"type": "heartbeat"}"#);
    for _ in 0..6 {
        heartbeat();
        std::thread::sleep(Duration::from_millis(250));
    }
    assert_eq!(run_state(addr)["state"], "running");

    // The robot process dies (SIGKILL: no goodbye on the wire).
    sim.0.kill().unwrap();
    let killed = Instant::now();
    sim.0.wait().unwrap();
    let run = loop {
        let run = run_state(addr);
        if run["state"] != "running" {
            break run;
        }
        assert!(killed.elapsed() < Duration::from_secs(3), "still running 3 s after the robot died: {run}");
        std::thread::sleep(Duration::from_millis(5));
    };
    let faulted_after = killed.elapsed();
    assert_eq!(run["id"], first);
    assert_eq!(run["end"]["result"], "faulted", "{run}");
    let reason = run["end"]["reason"].as_str().unwrap_or_default().to_owned();
    assert!(reason.contains("rt/lowstate") || reason.contains("state"), "the reason names the stale stream: {reason}");
    // The default state_timeout is 100 ms; the loop checks every tick (33 ms), the status
    // snapshot is refreshed at 5 Hz.
    println!("run faulted {faulted_after:?} after the robot process was killed: {reason}");
    assert!(faulted_after < Duration::from_millis(500), "faulted only after {faulted_after:?}");
    // The loop faulted the run at the first tick past the 100 ms limit: the state's age it saw.
    let age: f64 = reason
        .split(" ms old")
        .next()
        .and_then(|h| h.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no age in the reason: {reason}"));
    assert!((100.0..=100.0 + 2.0 * 33.4).contains(&age), "faulted at a state age of {age} ms: {reason}");

    // A real robot's door is the one in front of it: a start that picks a simulated one is refused.
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "start", "door": "no_latch"}"#);
    assert_eq!(code, 409, "{v}");
    assert!(v["error"].as_str().unwrap().contains("simulated episode"), "{v}");

    // While the robot is gone, a new run is refused with the reason.
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "start", "stage_source": "constant"}"#);
    assert_eq!(code, 409, "{v}");

    // The robot comes back on the same endpoint: the console reconnects and runs again, no restart.
    let returned = Instant::now();
    let _sim = robot(&endpoint, &[]);
    let second = start_run(addr, Duration::from_secs(60));
    println!("a new run started {:?} after the robot process came back", returned.elapsed());
    assert!(second > first);
    heartbeat();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(run_state(addr)["state"], "running", "the second run runs");

    // The fault is in the log once, with the run's id and the reason.
    let fault = logged_once(&log, "fault", first);
    assert_eq!(fault["level"], "WARN", "{fault}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_image_server_stopped_mid_run_faults_the_run_and_the_console_recovers_when_it_restarts() {
    let _serial = one_at_a_time();
    let dir = std::env::temp_dir().join(format!("stageact-faults-cam-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let free = || std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (zenoh_port, camera_port) = (free(), free());
    let endpoint = format!("tcp/127.0.0.1:{zenoh_port}");
    let _sim = robot(&endpoint, &["--no-camera"]);
    let img = image::RgbImage::from_fn(640, 480, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, 64]));
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80).encode_image(&img).unwrap();
    let camera = ImageServer::start(camera_port, jpeg.clone());
    let (_serve, addr) =
        console(&endpoint, &camera.endpoint.replacen("tcp://", "zmq://", 1), &dir.join("data"), &dir.join("serve.log"));
    let first = start_run(addr, Duration::from_secs(60));
    let armed = Instant::now() + Duration::from_secs(10);
    while run_state(addr)["state"] != "running" {
        assert!(Instant::now() < armed, "not running 10 s after start: {}", run_state(addr));
        request(addr, "POST", "/api/commands", r#"{"type": "heartbeat"}"#);
        std::thread::sleep(Duration::from_millis(50));
    }

    drop(camera);
    let stopped = Instant::now();
    let run = loop {
        let run = run_state(addr);
        if run["state"] != "running" {
            break run;
        }
        assert!(stopped.elapsed() < Duration::from_secs(3), "still running 3 s after the camera stopped: {run}");
        request(addr, "POST", "/api/commands", r#"{"type": "heartbeat"}"#);
        std::thread::sleep(Duration::from_millis(20));
    };
    println!("run faulted {:?} after the image server stopped: {}", stopped.elapsed(), run["end"]["reason"]);
    assert_eq!(run["id"], first);
    assert_eq!(run["end"]["result"], "faulted", "{run}");
    assert!(run["end"]["reason"].as_str().unwrap_or_default().contains("camera"), "{run}");

    // The image server comes back on the same port: the console's subscriber reconnects.
    let restarted = Instant::now();
    let _camera = ImageServer::start(camera_port, jpeg);
    let second = start_run(addr, Duration::from_secs(30));
    println!("a new run started {:?} after the image server restarted", restarted.elapsed());
    assert!(second > first);
    let _ = std::fs::remove_dir_all(&dir);
}

fn jpeg_of(img: &image::RgbImage) -> Vec<u8> {
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80).encode_image(img).unwrap();
    jpeg
}

#[test]
fn a_two_eye_model_gets_both_eyes_of_unitree_s_composite_frame_and_a_camera_without_them_is_refused() {
    let _serial = one_at_a_time();
    let dir = std::env::temp_dir().join(format!("stageact-faults-eyes-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let _sim = robot(&endpoint, &["--no-camera"]);
    // Unitree's image server with a binocular head and two wrist cameras: 2560×480, the head's
    // left eye, its right eye, then the wrists.
    let composite = image::RgbImage::from_fn(2560, 480, |x, y| match x {
        0..640 => image::Rgb([200, (y % 256) as u8, 40]),
        640..1280 => image::Rgb([40, (y % 256) as u8, 200]),
        _ => image::Rgb([40, 220, 40]),
    });
    let camera = ImageServer::start(0, jpeg_of(&composite));
    let zmq = camera.endpoint.replacen("tcp://", "zmq://", 1);
    let stereo = concat!(env!("CARGO_MANIFEST_DIR"), "/../policy/models/fixtures/stageact_stereo.onnx");
    let layout = ["--model", stereo, "--head-columns", "1280"];

    // One eye for a model that takes two is refused at start-up, with the reason.
    let out = Command::new(env!("CARGO_BIN_EXE_stageact"))
        .args(["serve", "--robot", "zenoh", "--connect", &endpoint, "--camera", &zmq, "--bind", "127.0.0.1:0"])
        .args(["--token", TOKEN, "--duration", "20", "--eye", "left"])
        .args(layout)
        .arg("--data-dir")
        .arg(dir.join("refused"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "serve ran with --eye left: {stderr}");
    assert!(stderr.contains("--eye left would give it one"), "{stderr}");

    // Without --eye the console keeps the whole head (columns 0..1280) and the model cuts both
    // eyes from it: a run starts and runs.
    {
        let (_serve, addr) = console_with(&endpoint, &zmq, &dir.join("data"), &dir.join("serve.log"), &layout);
        let id = start_run(addr, Duration::from_secs(60));
        let until = Instant::now() + Duration::from_secs(2);
        while Instant::now() < until {
            request(addr, "POST", "/api/commands", r#"{"type": "heartbeat"}"#);
            std::thread::sleep(Duration::from_millis(100));
        }
        let run = run_state(addr);
        assert_eq!((run["id"].as_u64(), run["state"].as_str()), (Some(id), Some("running")), "{run}");
        let streams = request(addr, "GET", "/api/status", "").1["streams"].clone();
        assert_eq!(streams["camera_size"], serde_json::json!([1280, 480]), "the whole head, both eyes: {streams}");
        assert_eq!(streams["camera_source_size"], serde_json::json!([2560, 480]), "{streams}");
    }
    drop(camera);

    // A monocular camera: start is refused, naming the frame, instead of a run that faults.
    let mono = ImageServer::start(0, jpeg_of(&image::RgbImage::from_pixel(640, 480, image::Rgb([90, 90, 90]))));
    let zmq = mono.endpoint.replacen("tcp://", "zmq://", 1);
    let (_serve, addr) =
        console_with(&endpoint, &zmq, &dir.join("data"), &dir.join("serve-mono.log"), &["--model", stereo]);
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "acquire_control"}"#);
    assert_eq!(code, 200, "{v}");
    let end = Instant::now() + Duration::from_secs(60);
    let refusal = loop {
        let (code, v) =
            request(addr, "POST", "/api/commands", r#"{"type": "start", "stage_source": "constant", "stage": "S1"}"#);
        assert_ne!(code, 200, "a two-eye model started on a 640x480 camera: {v}");
        let why = v["error"].as_str().unwrap_or_default().to_owned();
        if why.contains("binocular") {
            break why;
        }
        assert!(Instant::now() < end, "never refused for the camera: {v}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(refusal.contains("640x480"), "{refusal}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A fresh scratch folder for one test.
fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("stageact-faults-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A Zenoh endpoint on a free loopback port.
fn free_endpoint() -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    format!("tcp/127.0.0.1:{port}")
}

fn heartbeat(addr: SocketAddr) {
    request(addr, "POST", "/api/commands", r#"{"type": "heartbeat"}"#);
}

/// Heartbeats until the status shows run `id` in `state` (the status is refreshed at 5 Hz);
/// returns the run.
fn until_state(addr: SocketAddr, id: u64, state: &str, within: Duration) -> Value {
    let end = Instant::now() + within;
    loop {
        let run = run_state(addr);
        if run["id"] == id && run["state"] == state {
            return run;
        }
        assert!(Instant::now() < end, "run {id} not {state} within {within:?}: {run}");
        heartbeat(addr);
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The JSON log's lines for `event` about run `run`.
fn logged(log: &Path, event: &str, run: u64) -> Vec<Value> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|l| l["event"] == event && l["run"] == run)
        .collect()
}

/// The one JSON log line for `event` about run `run` (fails unless there is exactly one). The
/// child writes its log on its own thread, so a state the API already shows may be logged a
/// moment later: the line is waited for (up to 3 s), then a short while more for a second one.
fn logged_once(log: &Path, event: &str, run: u64) -> Value {
    let end = Instant::now() + Duration::from_secs(3);
    while logged(log, event, run).is_empty() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(100));
    let mut lines = logged(log, event, run);
    assert_eq!(lines.len(), 1, "one {event} line for run {run}: {lines:?}");
    lines.remove(0)
}

/// The run's summary (`GET /api/runs/{id}`) once the recorder has closed it.
fn closed_summary(addr: SocketAddr, id: u64) -> Value {
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        let (code, v) = request(addr, "GET", &format!("/api/runs/{id}"), "");
        if code == 200 && v["status"] != "recording" && !v["status"].is_null() {
            return v;
        }
        assert!(Instant::now() < end, "run {id}'s summary not closed within 10 s: {code} {v}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn has_event(summary: &Value, kind: &str) -> Option<Value> {
    summary["events"].as_array().unwrap().iter().find(|e| e["kind"] == kind).cloned()
}

#[test]
fn a_full_disk_stops_the_recording_with_one_logged_fault_and_the_run_goes_on() {
    let _serial = one_at_a_time();
    let dir = scratch("disk");
    let endpoint = free_endpoint();
    let _sim = robot(&endpoint, &[]);
    let log = dir.join("serve.log");
    // The kernel refuses every write that would take a file of the console's past 256 KiB: the
    // run's MCAP reaches it within a second or two of camera frames (the JSON log stays far
    // below). The stream limits are relaxed so that a loaded machine's late frame does not fault
    // the run first (what is tested here is the disk).
    let config = dir.join("console.toml");
    std::fs::write(&config, "[safety]\ncamera_timeout = 1500\nstate_timeout = 1000\n").unwrap();
    let (_serve, addr) = console_with_file_limit(
        &endpoint,
        "zenoh:rt/camera/head",
        &dir.join("data"),
        &log,
        256,
        &["--config", config.to_str().unwrap()],
    );
    let id = start_run(addr, Duration::from_secs(60));
    until_state(addr, id, "running", Duration::from_secs(10));

    let end = Instant::now() + Duration::from_secs(40);
    let status = loop {
        heartbeat(addr);
        let (_, s) = request(addr, "GET", "/api/status", "");
        if s["recorder"]["error"].is_string() {
            break s;
        }
        assert!(Instant::now() < end, "no recording fault 40 s into a run with a 256 KiB file limit: {s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    let error = status["recorder"]["error"].as_str().unwrap().to_owned();
    println!("the recorder's error: {error}");
    assert!(error.contains("too large"), "the kernel's EFBIG named: {error}");
    // The robot side never depends on the disk: the run goes on.
    assert_eq!(status["run"]["state"], "running", "{status}");
    for _ in 0..10 {
        heartbeat(addr);
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(run_state(addr)["state"], "running", "still running a second after the fault");

    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "abort"}"#);
    assert_eq!(code, 200, "{v}");
    until_state(addr, id, "finished", Duration::from_secs(3));
    let summary = closed_summary(addr, id);
    assert_eq!(summary["status"], "failed", "{summary}");
    assert!(summary["recording"]["error"].as_str().unwrap_or_default().contains("too large"), "{summary}");
    let fault = has_event(&summary, "recording_fault").unwrap_or_else(|| panic!("no recording_fault event: {summary}"));
    assert!(fault["detail"].as_str().unwrap().contains("too large"), "{fault}");
    let line = logged_once(&log, "recording_fault", id);
    assert_eq!(line["level"], "WARN", "{line}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_model_that_emits_nan_aborts_the_run_nothing_non_finite_is_sent_and_the_abort_is_logged_once() {
    let _serial = one_at_a_time();
    let dir = scratch("nan");
    let endpoint = free_endpoint();
    let _sim = robot(&endpoint, &[]);
    let log = dir.join("serve.log");
    // This fixture emits NaN for every action while S5 is given, finite actions otherwise.
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../policy/models/fixtures/stageact_nan.onnx");
    let (_serve, addr) =
        console_with(&endpoint, "zenoh:rt/camera/head", &dir.join("data"), &log, &["--model", model.to_str().unwrap()]);
    let id = start_run(addr, Duration::from_secs(60));
    until_state(addr, id, "running", Duration::from_secs(10));
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "prompt_stage", "stage": "S5"}"#);
    assert_eq!(code, 200, "{v}");
    let run = until_state(addr, id, "finished", Duration::from_secs(3));
    assert_eq!(run["end"]["result"], "aborted", "{run}");
    let reason = run["end"]["reason"].as_str().unwrap_or_default();
    assert!(reason.contains("not finite"), "the reason names the model's output: {reason}");
    println!("run {id}: {reason}");

    let summary = closed_summary(addr, id);
    let abort = has_event(&summary, "abort").unwrap_or_else(|| panic!("no abort event: {summary}"));
    assert_eq!(abort["source"], "safety", "{abort}");
    let line = logged_once(&log, "abort", id);
    assert_eq!(line["level"], "WARN", "{line}");
    // The console is usable again at once: a new run (S1, finite actions) starts and runs.
    let second = start_run(addr, Duration::from_secs(10));
    assert!(second > id);
    until_state(addr, second, "running", Duration::from_secs(10));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_operator_whose_connection_vanishes_pauses_the_run_and_another_operator_resumes_it() {
    let _serial = one_at_a_time();
    let dir = scratch("vanish");
    let endpoint = free_endpoint();
    let _sim = robot(&endpoint, &[]);
    let log = dir.join("serve.log");
    let (_serve, addr) = console(&endpoint, "zenoh:rt/camera/head", &dir.join("data"), &log);

    // The operator holds the lease over a WebSocket, as the live page does, and starts a run.
    let url = format!("ws://{addr}/ws?token={TOKEN}&name=vanishing");
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    }
    let send = |ws: &mut tungstenite::WebSocket<_>, text: &str| ws.send(tungstenite::Message::text(text)).unwrap();
    send(&mut ws, r#"{"type": "acquire_control"}"#);
    let end = Instant::now() + Duration::from_secs(60);
    let id = loop {
        send(&mut ws, r#"{"type": "start", "stage_source": "constant", "stage": "S1"}"#);
        // Read what came (heartbeating as the page does), then look at the status.
        let until = Instant::now() + Duration::from_millis(300);
        while Instant::now() < until {
            let _ = ws.read();
            send(&mut ws, r#"{"type": "heartbeat"}"#);
        }
        let run = run_state(addr);
        if run["state"] == "running" {
            break run["id"].as_u64().unwrap();
        }
        assert!(Instant::now() < end, "the WebSocket operator's start never ran: {run}");
    };
    let (_, s) = request(addr, "GET", "/api/status", "");
    assert_eq!(s["control"]["holder"]["name"], "vanishing", "{s}");

    // The connection is cut: no close frame, no goodbye (a laptop lid shut, a cable pulled).
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.shutdown(std::net::Shutdown::Both).unwrap();
    }
    drop(ws);
    let cut = Instant::now();
    let run = loop {
        let run = run_state(addr);
        if run["state"] != "running" {
            break run;
        }
        assert!(cut.elapsed() < Duration::from_secs(5), "still running 5 s after the operator vanished: {run}");
        std::thread::sleep(Duration::from_millis(20));
    };
    println!("run {id} {} {:?} after the operator's connection was cut", run["state"], cut.elapsed());
    assert_eq!(run["state"], "paused", "{run}");
    // The default heartbeat timeout is 1 s; the status is refreshed at 5 Hz.
    assert!(cut.elapsed() < Duration::from_millis(1800), "paused only after {:?}", cut.elapsed());
    let (_, s) = request(addr, "GET", "/api/status", "");
    assert!(s["control"]["holder"].is_null(), "the vanished operator's lease is released: {s}");
    logged_once(&log, "pause", id);

    // Another operator takes the lease and resumes the same run; nothing was restarted.
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "acquire_control"}"#);
    assert_eq!(code, 200, "{v}");
    heartbeat(addr);
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "resume"}"#);
    assert_eq!(code, 200, "{v}");
    until_state(addr, id, "running", Duration::from_secs(2));
    let (code, v) = request(addr, "POST", "/api/commands", r#"{"type": "abort"}"#);
    assert_eq!(code, 200, "{v}");
    until_state(addr, id, "finished", Duration::from_secs(3));
    let summary = closed_summary(addr, id);
    let pause = has_event(&summary, "pause").unwrap_or_else(|| panic!("no pause event: {summary}"));
    assert_eq!(pause["source"], "watchdog", "{pause}");
    assert!(pause["detail"].as_str().unwrap().contains("heartbeat"), "{pause}");
    let released = summary["events"]
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["kind"] == "control" && e["detail"].as_str().unwrap_or_default().contains("disconnected"));
    assert!(released, "the release is an event of the run: {summary}");
    let _ = std::fs::remove_dir_all(&dir);
}
