//! `stageact bridge …` as a user runs it: CDR → JSON → CDR gives the same bytes, and a corrupt
//! payload fails with a one-line reason.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::path::PathBuf;
use std::process::{Command, Output};

#[path = "common/image_server.rs"]
mod image_server;

use image_server::ImageServer;

fn stageact(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stageact")).args(args).output().expect("stageact runs")
}

fn vector(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../robot/tests/vectors").join(name)
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stageact-bridge-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create a temporary directory");
    dir
}

/// A failed command: non-zero exit, nothing on stdout, exactly one line on stderr.
fn assert_one_line_failure(out: &Output) -> String {
    assert!(!out.status.success(), "expected failure, got success: {}", String::from_utf8_lossy(&out.stdout));
    assert!(out.stdout.is_empty(), "stdout: {}", String::from_utf8_lossy(&out.stdout));
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(stderr.trim_end().lines().count(), 1, "one-line reason expected, got:\n{stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    stderr.trim_end().to_owned()
}

fn decode(ty: &str, file: &str) -> serde_json::Value {
    let out = stageact(&["bridge", "decode", "--type", ty, file]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("decode prints JSON")
}

#[test]
fn every_vector_round_trips_through_json_to_identical_bytes() {
    let dir = temp_dir("roundtrip");
    for (ty, name) in [
        ("LowState_", "lowstate.cdr"),
        ("LowCmd_", "lowcmd.cdr"),
        ("LowCmd_", "lowcmd_gains.cdr"),
        ("MotorState_", "motorstate.cdr"),
        ("MotorCmd_", "motorcmd.cdr"),
        ("IMUState_", "imustate.cdr"),
        ("HandState_", "handstate.cdr"),
        ("HandCmd_", "handcmd.cdr"),
        ("PressSensorState_", "presssensorstate.cdr"),
        ("SportModeState_", "sportmodestate.cdr"),
        ("Request_", "request.cdr"),
        ("Response_", "response.cdr"),
    ] {
        let out = stageact(&["bridge", "decode", "--type", ty, vector(name).to_str().unwrap()]);
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        let json = dir.join(format!("{name}.json"));
        std::fs::write(&json, &out.stdout).unwrap();
        let cdr = dir.join(name);
        let enc = stageact(&["bridge", "encode", "--type", ty, json.to_str().unwrap(), "-o", cdr.to_str().unwrap()]);
        assert!(enc.status.success(), "{name}: {}", String::from_utf8_lossy(&enc.stderr));
        assert_eq!(std::fs::read(&cdr).unwrap(), std::fs::read(vector(name)).unwrap(), "{name}");
    }
}

#[test]
fn decode_prints_the_idl_field_names() {
    let s = decode("LowState_", vector("lowstate.cdr").to_str().unwrap());
    assert_eq!(s["tick"], 123_456_789);
    assert_eq!(s["mode_machine"], 5);
    assert_eq!(s["motor_state"].as_array().unwrap().len(), 35);
    assert_eq!(s["motor_state"][12]["q"], 2.75);
    assert_eq!(s["motor_state"][34]["temperature"], serde_json::json!([54, -35]));
    assert_eq!(s["imu_state"]["quaternion"], serde_json::json!([0.5, -0.5, 0.25, -0.75]));
    assert_eq!(s["crc"], 0xC17E_98C0u32);

    // The big-endian payload and the full DDS type name give the same JSON.
    let be = decode("unitree_hg::msg::dds_::LowState_", vector("lowstate_be.cdr").to_str().unwrap());
    assert_eq!(be, s);

    let r = decode("request", vector("request_set_velocity.cdr").to_str().unwrap());
    assert_eq!(r["header"]["identity"]["api_id"], 7105);
    assert_eq!(r["parameter"], r#"{"velocity": [0.3, 0.0, -0.2], "duration": 1.0}"#);
    assert_eq!(r["binary"], serde_json::json!([]));
}

#[test]
fn encode_fills_the_low_cmd_crc_unless_asked_to_keep_it() {
    let dir = temp_dir("crc");
    let mut cmd = decode("LowCmd_", vector("lowcmd_weight.cdr").to_str().unwrap());
    assert_eq!(cmd["crc"], 0xC6E5_768Du32);
    cmd["crc"] = 0.into();
    let json = dir.join("cmd.json");
    std::fs::write(&json, serde_json::to_vec(&cmd).unwrap()).unwrap();

    let out = stageact(&["bridge", "encode", "--type", "LowCmd_", json.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.stdout, std::fs::read(vector("lowcmd_weight.cdr")).unwrap(), "encode to stdout, crc filled");

    let kept = dir.join("kept.cdr");
    let out = stageact(&[
        "bridge",
        "encode",
        "--keep-crc",
        "--type",
        "LowCmd_",
        json.to_str().unwrap(),
        "-o",
        kept.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let err = assert_one_line_failure(&stageact(&["bridge", "decode", "--type", "LowCmd_", kept.to_str().unwrap()]));
    assert!(err.contains("LowCmd_: crc mismatch: the message carries 0x00000000, its fields give 0xc6e5768d"), "{err}");
    let out = stageact(&["bridge", "decode", "--ignore-crc", "--type", "LowCmd_", kept.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn corrupt_files_fail_in_one_line() {
    let dir = temp_dir("corrupt");
    let mut bytes = std::fs::read(vector("lowstate.cdr")).unwrap();
    bytes.truncate(4 + 72 + 56 * 12 + 3);
    let truncated = dir.join("truncated.cdr");
    std::fs::write(&truncated, &bytes).unwrap();
    let err =
        assert_one_line_failure(&stageact(&["bridge", "decode", "--type", "LowState_", truncated.to_str().unwrap()]));
    assert!(err.starts_with("error: failed to decode "), "{err}");
    assert!(err.ends_with("LowState_: truncated at motor_state[12].q: need 4 bytes at offset 748, have 3"), "{err}");

    let garbage = dir.join("garbage.cdr");
    std::fs::write(&garbage, b"\x89PNG\r\n\x1a\n not a sample").unwrap();
    let err =
        assert_one_line_failure(&stageact(&["bridge", "decode", "--type", "HandState_", garbage.to_str().unwrap()]));
    assert!(err.contains("HandState_: unsupported encapsulation 89 50"), "{err}");

    let err = assert_one_line_failure(&stageact(&["bridge", "decode", "--type", "LowState_", "/nonexistent/x.cdr"]));
    assert!(err.starts_with("error: failed to read /nonexistent/x.cdr: "), "{err}");

    let bad_json = dir.join("bad.json");
    std::fs::write(&bad_json, r#"{"fsm_id": 1, "fsm_mode": 2, "task_id": 3}"#).unwrap();
    let err = assert_one_line_failure(&stageact(&[
        "bridge",
        "encode",
        "--type",
        "SportModeState_",
        bad_json.to_str().unwrap(),
    ]));
    assert!(err.contains("missing field `task_time`"), "{err}");

    let out = stageact(&["bridge", "decode", "--type", "LowStat", truncated.to_str().unwrap()]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("unknown message type `LowStat`: expected one of LowState_, LowCmd_"), "{stderr}");
}

/// `bridge echo` against a publisher in this process: it listens, we connect and publish
/// `rt/lowstate` until it has printed what we asked for.
fn echo_with_publisher(extra: &[&str]) -> Output {
    use stageact_server::robot::{LowState, Message};
    use zenoh::Wait;

    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut args = vec!["bridge", "echo", "--listen", &endpoint];
    args.extend_from_slice(extra);
    let child = Command::new(env!("CARGO_BIN_EXE_stageact"))
        .args(&args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let session = stageact_server::bridge::SessionOptions::connect_to(&endpoint).open().unwrap();
    let publisher = session.declare_publisher("rt/lowstate").wait().unwrap();
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = std::sync::Arc::clone(&done);
    let feeder = std::thread::Builder::new()
        .name("lowstate-feeder".into())
        .spawn(move || {
            let mut tick = 0;
            while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                tick += 1;
                let s = LowState { tick, mode_machine: 5, ..LowState::default() };
                let mut b = Vec::new();
                s.encode_with_crc(&mut b);
                publisher.put(b).wait().unwrap();
                // And one corrupt sample now and then.
                if tick % 10 == 0 {
                    publisher.put(vec![0u8, 1, 0, 0, 9]).wait().unwrap();
                }
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
        })
        .unwrap();
    let out = child.wait_with_output().unwrap();
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    feeder.join().unwrap();
    out
}

#[test]
fn echo_prints_decoded_samples_as_json_lines() {
    let out = echo_with_publisher(&["--json", "--count", "25", "--key", "rt/lowstate"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(lines.len() >= 25, "{}", lines.len());
    let good: Vec<_> = lines.iter().filter(|l| l["error"].is_null()).collect();
    assert!(!good.is_empty());
    assert_eq!(good[0]["key"], "rt/lowstate");
    assert_eq!(good[0]["type"], "LowState_");
    assert_eq!(good[0]["bytes"], 2092);
    assert_eq!(good[0]["message"]["mode_machine"], 5);
    assert!(good[0]["message"]["tick"].as_u64().unwrap() >= 1);
    let bad: Vec<_> = lines.iter().filter(|l| !l["error"].is_null()).collect();
    assert!(!bad.is_empty(), "the corrupt samples are reported");
    assert!(bad[0]["error"].as_str().unwrap().contains("LowState_"), "{}", bad[0]);
}

#[test]
fn echo_prints_a_table_of_rates_and_ages() {
    let out = echo_with_publisher(&["--duration", "2.5"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let row = text.lines().rev().find(|l| l.starts_with("rt/lowstate ")).unwrap_or_else(|| panic!("{text}"));
    let cols: Vec<&str> = row.split_whitespace().collect();
    let rate: f64 = cols[2].parse().unwrap();
    assert!(rate > 20.0, "about 100 Hz published: {row}");
    assert!(cols[6].starts_with("tick"), "{row}");
    assert!(text.contains("rt/arm_sdk"), "every G1 key is listed: {text}");
    assert!(text.contains("last error"), "decode errors are shown: {text}");
}

#[test]
fn echo_refuses_unknown_keys_and_bad_scopes() {
    let e = assert_one_line_failure(&stageact(&["bridge", "echo", "--key", "rt/nope", "--count", "1"]));
    assert!(e.contains("rt/nope") && e.contains("rt/lowstate"), "{e}");
    let e = assert_one_line_failure(&stageact(&["bridge", "echo", "--scope", "a/*", "--count", "1"]));
    assert!(e.contains("scope"), "{e}");
}

/// `bridge echo --camera` against a stand-in for Unitree's image server (a ZeroMQ PUB socket in
/// this process sending its shipped layout: a binocular head, 1280×480, with two wrist cameras
/// beside it, 2560×480): without `--head-columns` the frame is refused and the fix is named; with
/// `--head-columns 1280` echo says the policy gets the left eye, columns 0..640.
#[test]
fn echo_camera_shows_what_of_a_2560_px_frame_the_policy_gets() {
    let img = image::RgbImage::from_fn(2560, 480, |x, y| image::Rgb([(x % 251) as u8, (y % 241) as u8, 90]));
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80).encode_image(&img).unwrap();
    let server = ImageServer::start(0, jpeg);
    let camera = server.endpoint.replacen("tcp://", "zmq://", 1);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let echo = |extra: &[&str]| {
        let mut args = vec!["bridge", "echo", "--listen", &listen, "--camera", &camera, "--duration", "3"];
        args.extend_from_slice(extra);
        let out = stageact(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let refused = echo(&[]);
    assert!(refused.contains("camera frame is 2560x480") && refused.contains("--head-columns 1280"), "{refused}");
    let cut = echo(&["--head-columns", "1280"]);
    assert!(
        cut.contains(
            "2560x480, head = columns 0..1280 (the rest: wrist cameras, dropped); binocular head → the policy gets \
             the left eye: columns 0..640 (640x480)"
        ),
        "{cut}"
    );
    let right = echo(&["--head-columns", "1280", "--eye", "right"]);
    assert!(right.contains("the right eye: columns 640..1280 (640x480)"), "{right}");
    drop(server);
}
