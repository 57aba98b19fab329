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
    let mut child = Command::new(env!("CARGO_BIN_EXE_stageact"))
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
    let text = std::fs::read_to_string(&log).unwrap();
    let faults: Vec<Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|l| l["event"] == "fault" && l["run"] == first)
        .collect();
    assert_eq!(faults.len(), 1, "one fault line for run {first}:\n{text}");
    assert_eq!(faults[0]["level"], "WARN", "{}", faults[0]);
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
