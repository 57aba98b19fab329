//! `stageact bridge …` as a user runs it: CDR → JSON → CDR gives the same bytes, and a corrupt
//! payload fails with a one-line reason.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::path::PathBuf;
use std::process::{Command, Output};

fn stageact(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stageact")).args(args).output().expect("stageact runs")
}

fn vector(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/vectors").join(name)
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
