//! `stageact model …` as a user runs it: exit codes, one-line reasons, JSON output.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::path::PathBuf;
use std::process::{Command, Output};

fn stageact(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stageact")).args(args).output().expect("stageact runs")
}

fn models() -> PathBuf {
    stageact_policy::fixtures_dir()
}

fn model(name: &str) -> String {
    models().join(name).display().to_string()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stageact-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A failed command: non-zero exit, nothing on stdout, exactly one line on stderr.
fn assert_one_line_failure(out: &Output) -> String {
    assert!(!out.status.success(), "expected failure, got success: {}", String::from_utf8_lossy(&out.stdout));
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(stderr.trim_end().lines().count(), 1, "one-line reason expected, got:\n{stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    stderr.trim_end().to_owned()
}

#[test]
fn inspect_prints_the_contract_of_the_bundled_model() {
    let out = stageact(&["model", "inspect", &model("stageact_tiny.onnx")]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    for needle in [
        "image  f32 [1, 3, 120, 160]",
        "qpos   f32 [1, 29]",
        "stage  f32 [1, 5]",
        "output:     actions f32 [1, 100, 32]",
        "stages:     S1 S2 S3 S4 S5",
        "left_shoulder_pitch",
        "base_yaw_rate",
        "valid: yes",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in:\n{text}");
    }
    let out = stageact(&["model", "inspect", "--json", &model("act_tiny.onnx")]);
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(doc["contract"]["num_stages"], 0);
    assert_eq!(doc["valid"], true);
}

#[test]
fn inspect_refuses_a_corrupt_file_in_one_line() {
    let dir = temp_dir("corrupt");
    let path = dir.join("corrupt.onnx");
    let bytes = std::fs::read(models().join("stageact_tiny.onnx")).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let line = assert_one_line_failure(&stageact(&["model", "inspect", path.to_str().unwrap()]));
    assert!(line.contains("not a valid ONNX model"), "{line}");
    assert!(line.ends_with(&format!("file {}", path.display())), "{line}");
}

#[test]
fn inspect_refuses_a_file_without_metadata_in_one_line() {
    // The same graph with its metadata_props removed: what a plain `torch.onnx.export` gives.
    let dir = temp_dir("nometa");
    let path = dir.join("plain.onnx");
    std::fs::write(&path, strip_metadata(&std::fs::read(models().join("act_tiny.onnx")).unwrap())).unwrap();
    let line = assert_one_line_failure(&stageact(&["model", "inspect", "--no-sidecar", path.to_str().unwrap()]));
    assert!(
        line.starts_with(
            "error: metadata key `stageact.contract_version` is missing: the file carries no `stageact.*` metadata"
        ),
        "{line}"
    );
}

#[test]
fn inspect_refuses_a_sidecar_with_a_wrong_dimension_in_one_line() {
    let dir = temp_dir("sidecar");
    let path = dir.join("m.onnx");
    std::fs::copy(models().join("stageact_tiny.onnx"), &path).unwrap();
    std::fs::write(dir.join("m.json"), r#"{"stageact.action_dim": "30"}"#).unwrap();
    let line = assert_one_line_failure(&stageact(&["model", "inspect", path.to_str().unwrap()]));
    assert!(
        line.starts_with("error: metadata key `stageact.action_names`: expected 30 names, found 32 names"),
        "{line}"
    );
    std::fs::write(dir.join("m.json"), r#"{"stageact.num_stages": "4", "stageact.stage_names": ["S1","S2","S3","S4"], "stageact.norm.stage": {"mode": "identity"}}"#).unwrap();
    let line = assert_one_line_failure(&stageact(&["model", "inspect", path.to_str().unwrap()]));
    assert!(line.starts_with("error: input `stage`: expected f32 [1, 4], found [1, 5]"), "{line}");
}

#[test]
fn run_prints_the_golden_chunk() {
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(models().join("stageact_tiny.golden.json")).unwrap()).unwrap();
    let case = &doc["cases"][1];
    let qpos = case["qpos"][0].to_string();
    let stage_ix = case["stage"].as_array().unwrap().iter().position(|v| v.as_f64() == Some(1.0)).unwrap();
    let image = model(case["images_png"][0].as_str().unwrap());
    let stage = format!("S{}", stage_ix + 1);
    let out = stageact(&[
        "model",
        "run",
        &model("stageact_tiny.onnx"),
        "--image",
        &image,
        "--qpos",
        &qpos,
        "--stage",
        &stage,
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let got = got["actions"].as_array().unwrap();
    let want = case["actions"].as_array().unwrap();
    assert_eq!(got.len(), 100);
    let mut worst = 0.0f64;
    for (g, w) in got.iter().zip(want) {
        assert_eq!(g.as_array().unwrap().len(), 32);
        for (a, b) in g.as_array().unwrap().iter().zip(w.as_array().unwrap()) {
            worst = worst.max((a.as_f64().unwrap() - b.as_f64().unwrap()).abs());
        }
    }
    assert!(worst < 1e-4, "max abs error {worst}");
    // The stage as a 1-based number gives the same result.
    let out2 = stageact(&[
        "model",
        "run",
        &model("stageact_tiny.onnx"),
        "--image",
        &image,
        "--qpos",
        &qpos,
        "--stage",
        &(stage_ix + 1).to_string(),
    ]);
    assert_eq!(out.stdout, out2.stdout);
}

#[test]
fn run_refuses_bad_arguments_in_one_line() {
    let image = model("stageact_tiny.golden.0.png");
    let line = assert_one_line_failure(&stageact(&[
        "model",
        "run",
        &model("stageact_tiny.onnx"),
        "--image",
        &image,
        "--qpos",
        "[0.0, 1.0]",
    ]));
    assert_eq!(line, "error: observation `qpos`: expected 29 values, found 2 values");
    let zeros = format!("[{}]", vec!["0"; 29].join(","));
    let line = assert_one_line_failure(&stageact(&[
        "model",
        "run",
        &model("stageact_tiny.onnx"),
        "--image",
        &image,
        "--qpos",
        &zeros,
        "--stage",
        "S9",
    ]));
    assert!(
        line.starts_with("error: --stage S9: expected a stage name (S1, S2, S3, S4, S5) or a number 1..=5"),
        "{line}"
    );
    let line = assert_one_line_failure(&stageact(&[
        "model",
        "run",
        &model("stageact_tiny.onnx"),
        "--image",
        "/nonexistent.png",
        "--qpos",
        &zeros,
    ]));
    assert!(line.starts_with("error: failed to read image /nonexistent.png"), "{line}");
}

#[test]
fn bench_reports_latency_at_each_thread_count() {
    let out = stageact(&["model", "bench", &model("stageact_nan.onnx"), "--runs", "3", "--threads", "1,2", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let results = doc["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    for (r, threads) in results.iter().zip([1, 2]) {
        assert_eq!(r["threads"], threads);
        assert!(r["median_ms"].as_f64().unwrap() > 0.0);
        assert!(r["p99_ms"].as_f64().unwrap() >= r["median_ms"].as_f64().unwrap());
    }
}

/// `--device cuda` in a build without the GPU path (this test's) or on a machine without a usable
/// GPU: the model still runs, on the CPU, the reason is on standard error, and the results say
/// where it ran. An unknown device is refused by name.
#[test]
fn a_gpu_asked_for_and_not_usable_runs_on_the_cpu_and_says_why() {
    let args = ["model", "bench", &model("stageact_tiny.onnx"), "--runs", "2", "--threads", "1", "--json"];
    let out = stageact(&[&args[..], &["--device", "cuda"]].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    match doc["results"][0]["device"].as_str() {
        Some("cpu") => assert!(stderr.contains("--device cuda: running on the CPU: "), "{stderr}"),
        Some("cuda") => {}
        other => panic!("device {other:?}"),
    }
    let out = stageact(&[&args[..], &["--device", "cpu"]].concat());
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(doc["results"][0]["device"], "cpu");
    assert!(!String::from_utf8_lossy(&out.stderr).contains("running on the CPU"));

    // clap's own refusal (its usage hint follows on later lines).
    let out = stageact(&[&args[..], &["--device", "tpu"]].concat());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("device \"tpu\": expected cpu, cuda or auto"), "{stderr}");
}

#[test]
fn bench_times_the_network_alone_with_idle_gaps_on_request() {
    let args = ["model", "bench", &model("stageact_tiny.onnx"), "--runs", "4", "--threads", "1", "--json"];
    let started = std::time::Instant::now();
    let out = stageact(&[&args[..], &["--infer-only", "--gap-ms", "25"]].concat());
    let took = started.elapsed();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = &doc["results"][0];
    assert_eq!(r["infer_only"], true);
    assert_eq!(r["gap_ms"], 25.0);
    assert!(r["infer_median_ms"].as_f64().unwrap() > 0.0 && r["preprocess_median_ms"].as_f64().unwrap() > 0.0);
    // 4 pre-processing runs and 4 inferences, each after 25 ms idle.
    assert!(took >= std::time::Duration::from_millis(200), "8 gaps of 25 ms took {took:?} in all");

    let line = assert_one_line_failure(&stageact(&[&args[..], &["--gap-ms=-3"]].concat()));
    assert!(line.contains("--gap-ms -3: expected 0 to 10000"), "{line}");
}

/// Removes every `metadata_props` entry (field 14 of ModelProto) from an ONNX file.
fn strip_metadata(bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let start = i;
        let (key, n) = varint(&bytes[i..]);
        i += n;
        let (field, wire) = (key >> 3, key & 7);
        match wire {
            0 => i += varint(&bytes[i..]).1,
            1 => i += 8,
            2 => {
                let (len, n) = varint(&bytes[i..]);
                i += n + len as usize;
            }
            5 => i += 4,
            _ => panic!("unexpected wire type {wire}"),
        }
        if field != 14 {
            out.extend_from_slice(&bytes[start..i]);
        }
    }
    out
}

fn varint(b: &[u8]) -> (u64, usize) {
    let mut v = 0u64;
    for (i, byte) in b.iter().enumerate() {
        v |= u64::from(byte & 0x7f) << (7 * i);
        if byte & 0x80 == 0 {
            return (v, i + 1);
        }
    }
    panic!("truncated varint")
}
