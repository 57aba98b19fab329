//! Recording and review end to end: a simulator run recorded to MCAP and read back by the Rust
//! reader, by the Python `mcap` package (an independent implementation) and through the review
//! API; a recording that fails mid-run.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use stageact_server::record::read;
use stageact_tests::console::{self, Running, api, get_bytes, ws};

fn event(v: &Value, kind: &str) -> bool {
    v["type"] == "event" && v["kind"] == kind
}

/// Waits until run `id`'s summary has left `recording` (the recorder closed it).
fn closed_summary(c: &Running, id: u64) -> Value {
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        let (code, s) = api(c, "GET", &format!("/api/runs/{id}"), "");
        if code == 200 && s["status"] != "recording" {
            return s;
        }
        assert!(Instant::now() < end, "run {id} still recording 10 s after it finished: {code} {s}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The Python reader, from `STAGEACT_PYTHON` (scripts/check sets it to its tooling venv) or
/// `python3`, with the `mcap` and `mcap-protobuf-support` packages.
fn python_read(path: &Path) -> Value {
    let python = std::env::var("STAGEACT_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/read_mcap.py");
    let out = std::process::Command::new(&python)
        .arg(&script)
        .arg(path)
        .output()
        .unwrap_or_else(|e| panic!("running {python} {}: {e}", script.display()));
    assert!(
        out.status.success(),
        "{python} {} failed (the test tooling needs `pip install mcap mcap-protobuf-support`; scripts/check \
         installs them into target/pytools):\n{}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_simulator_run_is_recorded_to_mcap_and_reads_back_in_rust_python_and_the_review_api() {
    // Generous stream timeouts: this test is about the recording, and a debug build on loaded
    // cores renders the camera slowly enough to trip the 200 ms default.
    let cfg = console::config("recording", "[safety]\ncamera_timeout = 1500\nstate_timeout = 1000\n");
    let c = console::start(&["--config", &cfg]);
    let mut op = ws(&c, "alice");
    op.send(&json!({"type": "acquire_control"}));
    op.until("the lease", Duration::from_secs(5), |v| event(v, "control"));
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    let started = op.until("run_started", Duration::from_secs(5), |v| event(v, "run_started"));
    let id = started["run"].as_u64().unwrap();
    op.until("running", Duration::from_secs(10), |v| v["type"] == "tick" && v["state"] == "running");
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(4) {
        op.until("ticks", Duration::from_secs(2), |v| v["type"] == "tick");
    }
    let (_, st) = api(&c, "GET", "/api/status", "");
    assert_eq!(
        st["run"]["state"],
        "running",
        "the run ended early: {st}\n{}",
        api(&c, "GET", &format!("/api/runs/{id}"), "").1["events"]
    );
    // The trained default can be in S4 by now, or get there between a status read and a prompt
    // (the oracle moves on as the policy does): the prompt to S4 must be a change, so it comes
    // from S1, where the oracle never goes back by itself.
    if st["run"]["stage"] != "S1" {
        op.send(&json!({"type": "prompt_stage", "stage": "S1"}));
        op.until("the prompt to S1", Duration::from_secs(2), |v| event(v, "stage_change") && v["stage"] == "S1");
    }
    op.send(&json!({"type": "prompt_stage", "stage": "S4"}));
    op.until("the prompt", Duration::from_secs(2), |v| event(v, "stage_change") && v["stage"] == "S4");
    let t1 = Instant::now();
    while t1.elapsed() < Duration::from_secs(1) {
        op.until("ticks", Duration::from_secs(2), |v| v["type"] == "tick");
    }
    op.send(&json!({"type": "mark_outcome", "success": false, "failed_stage": "S4", "note": "e2e"}));
    op.until("run_finished", Duration::from_secs(2), |v| event(v, "run_finished"));

    // The summary: complete, the model's hash, the simulator's seed and truth, the events.
    let s = closed_summary(&c, id);
    assert_eq!(s["status"], "complete", "{s}");
    assert_eq!(s["model"]["sha256"].as_str().unwrap().len(), 64);
    assert!(s["episode_seed"].is_u64() && s["truth"].is_object(), "{s}");
    assert_eq!(s["outcome"]["failed_stage"], "S4");
    assert!(s["recording"]["error"].is_null(), "{s}");
    let kinds: Vec<&str> = s["events"].as_array().unwrap().iter().map(|e| e["kind"].as_str().unwrap()).collect();
    for k in ["run_started", "stage_change", "outcome", "run_finished"] {
        assert!(kinds.contains(&k), "{k} missing from {kinds:?}");
    }
    let prompt = s["events"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["kind"] == "stage_change" && e["stage"] == "S4" && e["source"] == "operator:alice");
    assert!(prompt.is_some(), "the operator's prompt to S4 is an event: {kinds:?}");
    let m = &s["metrics"];
    assert_eq!(m["success"], false);
    assert_eq!(m["stages"][0]["entered"], true, "{m}");
    assert_eq!(m["stages"][3]["entered"], true, "S4 was prompted: {m}");
    assert_eq!(m["stages"][3]["succeeded"], false, "{m}");

    // The Rust reader (through the index): ~30 Hz over the run, JPEG frames.
    let path = c.runs().mcap_path(id);
    let d = read::run_data(&path).unwrap();
    assert!(!d.recovery_mode, "a finished file is read through its index");
    let duration = s["duration_s"].as_f64().unwrap();
    let hz = d.ticks.len() as f64 / duration;
    assert!((27.0..=31.0).contains(&hz), "{} ticks over {duration:.2} s = {hz:.1} Hz", d.ticks.len());
    assert!(d.ticks.iter().all(|t| t.q.len() == 29 && t.model_state.len() == 29));
    assert!(d.ticks.iter().filter(|t| t.action.len() == 32).count() > 60, "ticks with an action");
    // The simulator renders 30 fps; a debug build on two loaded cores manages about a third of
    // that. What the recorder must not do is miss frames the feed delivered.
    assert!(d.frames.len() as f64 > duration * 4.0, "{} camera frames over {duration:.2} s", d.frames.len());
    let missed = s["recording"]["frames_missed"].as_u64().unwrap();
    assert!(missed * 10 <= d.frames.len() as u64, "{missed} frames missed of {}", d.frames.len());
    assert!(d.ticks.iter().any(|t| t.stage == Some(stageact_server::stage::Stage::S4)));

    // The Python reader agrees on channels, schemas, counts, events; every frame is a JPEG.
    let py = python_read(&path);
    let counts = s["recording"]["messages"].as_object().unwrap();
    let ours: std::collections::BTreeSet<&String> = counts.keys().collect();
    let theirs: std::collections::BTreeSet<&String> = py["channels"].as_object().unwrap().keys().collect();
    // Every topic the recording format documents (`stageact_server::record`, "Topics"), spelt out
    // here (not taken from the recorder's constants): a topic the recorder drops or renames fails
    // this.
    let documented = [
        "/camera/head",
        "/command/velocity",
        "/loop/timing",
        "/policy/action",
        "/policy/chunk",
        "/robot/joint_state",
        "/run/events",
        "/run/stage",
        "/stage/estimate",
    ];
    assert_eq!(ours.iter().map(|t| t.as_str()).collect::<Vec<_>>(), documented, "the topics the summary counts");
    assert_eq!(ours, theirs, "the topics the summary counts and the ones the Python reader finds");
    for (topic, n) in counts {
        assert_eq!(&py["channels"][topic]["count"], n, "{topic}: python {py}");
    }
    assert_eq!(py["channels"]["/camera/head"]["schema"], "foxglove.CompressedImage");
    assert_eq!(py["channels"]["/camera/head"]["message_encoding"], "protobuf");
    assert_eq!(py["channels"]["/robot/joint_state"]["schema_encoding"], "jsonschema");
    let cam = &py["camera"];
    assert!(cam["frames"].as_u64().unwrap() > 0 && cam["frames"] == cam["jpeg_ok"], "{cam}");
    assert_eq!(cam["formats"], json!(["jpeg"]));
    assert!(py["summary"]["chunks"].as_u64().unwrap() > 0 && py["summary"]["has_statistics"] == true, "{py}");
    let py_kinds: Vec<&str> = py["events"].as_array().unwrap().iter().map(|e| e["kind"].as_str().unwrap()).collect();
    assert!(py_kinds.contains(&"stage_change") && py_kinds.contains(&"outcome"), "{py_kinds:?}");
    assert!(py["stages"].as_array().unwrap().contains(&json!("S4")), "{}", py["stages"]);

    // The review API: list, filters, series, frame, download, edit, tables, bad ids.
    let (code, list) = api(&c, "GET", "/api/runs", "");
    assert_eq!(code, 200);
    assert_eq!(list[0]["id"], id, "{list}");
    assert_eq!(list[0]["result"], "failed");
    assert_eq!(api(&c, "GET", "/api/runs?outcome=success", "").1, json!([]));
    let (code, series) = api(&c, "GET", &format!("/api/runs/{id}/series?width=50"), "");
    assert_eq!(code, 200, "{series}");
    let n = series["t"].as_array().unwrap().len();
    assert!((25..=50).contains(&n), "decimated to {n} points");
    assert_eq!(series["q"].as_object().unwrap().len(), 29);
    assert_eq!(series["action"].as_object().unwrap().len(), 32);
    let (code, head, jpeg) = get_bytes(&c, &format!("/api/runs/{id}/frame?t=2.0"));
    assert_eq!(code, 200, "{head}");
    let frame_t: f64 = head
        .lines()
        .find_map(|l| l.strip_prefix("x-frame-time: "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("x-frame-time in {head}"));
    assert!((frame_t - 2.0).abs() < 0.2, "nearest frame to 2.0 s is at {frame_t}");
    let img = image::load_from_memory(&jpeg).unwrap();
    assert_eq!((img.width(), img.height()), (640, 480));
    let (code, _, file) = get_bytes(&c, &format!("/api/runs/{id}/mcap"));
    assert_eq!(code, 200);
    assert_eq!(file.len() as u64, std::fs::metadata(&path).unwrap().len());
    assert_eq!(&file[..8], b"\x89MCAP0\r\n");
    let (code, edited) = api(&c, "PATCH", &format!("/api/runs/{id}"), r#"{"tags": ["e2e"], "notes": "door 3"}"#);
    assert_eq!(code, 200, "{edited}");
    assert_eq!(api(&c, "GET", "/api/runs?tag=e2e", "").1.as_array().unwrap().len(), 1);
    // A late event (the arms' release) is added to the summary without undoing the edit.
    op.send(&json!({"type": "release"}));
    op.until("released", Duration::from_secs(10), |v| event(v, "released"));
    let end = Instant::now() + Duration::from_secs(5);
    let after = loop {
        let s = api(&c, "GET", &format!("/api/runs/{id}"), "").1;
        if s["events"].as_array().unwrap().iter().any(|e| e["kind"] == "released") || Instant::now() > end {
            break s;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(after["events"].as_array().unwrap().iter().any(|e| e["kind"] == "released"), "{after}");
    assert_eq!(after["tags"], json!(["e2e"]), "the edit survived the late event: {after}");
    assert_eq!(after["notes"], "door 3");
    assert_eq!(api(&c, "GET", "/api/runs?tag=other", "").1, json!([]));
    let (code, t) = api(&c, "GET", &format!("/api/tables?runs={id}"), "");
    assert_eq!(code, 200, "{t}");
    assert_eq!(t["table_two"]["rows"][0]["stages"][0], json!({"succeeded": 1, "attempts": 1}), "{t}");
    assert!(t["markdown"].as_str().unwrap().contains("| stageact_door |"), "{t}");
    assert_eq!(api(&c, "GET", "/api/runs/..%2F..%2Fetc", "").0, 400);
    assert_eq!(api(&c, "GET", "/api/runs/999", "").0, 404);
    assert_eq!(api(&c, "PATCH", &format!("/api/runs/{id}"), r#"{"outcome": "yes"}"#).0, 400);
    annotate_and_import(&c, id, &path, &series);
}

/// The stage annotation API on a finished run (saved beside the recording, which is left
/// byte for byte as it was), the arm torques in the series, and the same recording imported into
/// another run store with `stageact runs import-mcap`.
fn annotate_and_import(c: &Running, id: u64, path: &Path, series: &Value) {
    // The annotator's cue: the arm joints' estimated torque, 14 of them, not all zero.
    let tau = series["tau"].as_object().unwrap();
    assert_eq!(tau.len(), 14, "arm joints only: {:?}", tau.keys().collect::<Vec<_>>());
    assert!(tau.keys().all(|k| k.contains("shoulder") || k.contains("elbow") || k.contains("wrist")));
    let moving =
        tau.values().flat_map(|v| v.as_array().unwrap()).filter(|x| x.as_f64().is_some_and(|x| x.abs() > 1e-3));
    assert!(moving.count() > 10, "the arms' torques are recorded");

    let before = std::fs::read(path).unwrap();
    let stages = format!("/api/runs/{id}/stages");
    let (code, got) = api(c, "GET", &stages, "");
    assert_eq!(code, 200, "{got}");
    assert_eq!(got["annotation"], Value::Null);
    assert_eq!(got["recorded"][0]["stage"], "S1", "{got}");
    let body = r#"{"segments": [{"stage": "S1", "t": 0.0}, {"stage": "S2", "t": 1.0}, {"stage": "S4", "t": 2.5}]}"#;
    let (code, saved) = api(c, "PUT", &stages, body);
    assert_eq!(code, 200, "{saved}");
    let segs = saved["annotation"]["segments"].as_array().unwrap();
    assert_eq!(segs.len(), 3);
    let ticks: Vec<u64> = segs.iter().map(|s| s["tick"].as_u64().unwrap()).collect();
    assert!(ticks.windows(2).all(|w| w[0] < w[1]), "ticks in order: {ticks:?}");
    // 1.5 s between the second and third: about 45 ticks at 30 Hz.
    assert!((40..=50).contains(&(ticks[2] - ticks[1])), "{ticks:?}");
    let file = c.runs().run_dir(id).join("stages.json");
    let on_disk: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(on_disk, saved["annotation"], "the file holds what was answered");
    assert_eq!(api(c, "GET", &stages, "").1["annotation"], saved["annotation"]);
    assert_eq!(std::fs::read(path).unwrap(), before, "the recording is never rewritten");
    let (code, err) = api(c, "PUT", &stages, r#"{"segments": [{"stage": "S1", "t": 0.0}, {"stage": "S1", "t": 1.0}]}"#);
    assert_eq!(code, 400, "{err}");
    assert!(err["error"].as_str().unwrap().contains("segments[1]: S1 again"), "{err}");
    let (code, err) = api(c, "PUT", &stages, r#"{"segments": [{"stage": "S9", "t": 0.0}]}"#);
    assert_eq!(code, 400, "{err}");
    assert_eq!(api(c, "GET", &stages, "").1["annotation"], saved["annotation"], "a refused edit changes nothing");
    assert_eq!(api(c, "GET", "/api/runs/999/stages", "").0, 404);
    let (code, gone) = api(c, "DELETE", &stages, "");
    assert_eq!((code, gone["removed"].clone()), (200, json!(true)), "{gone}");
    assert!(!file.exists());

    // The same file into another store, through the command line.
    let other = stageact_tests::scratch_dir("import");
    let argv = [
        "stageact",
        "runs",
        "import-mcap",
        path.to_str().unwrap(),
        "--tag",
        "lab-b",
        "--data-dir",
        other.to_str().unwrap(),
    ];
    stageact_server::cli::run(&clap::Parser::parse_from(argv)).unwrap();
    let store = stageact_server::record::store::RunStore::open(&other).unwrap();
    let s = store.summary(1).unwrap();
    assert_eq!(s.tags, ["imported", "lab-b"]);
    assert_eq!(std::fs::read(store.mcap_path(1)).unwrap(), before, "copied unchanged");
    assert_eq!(s.model.action_names.len(), 32);
    let ours = c.runs().summary(id).unwrap();
    // The file's events (the summary of the original also has the ones that came after the file closed).
    assert_eq!(s.events.len(), read::run_data(path).unwrap().events.len(), "the events read back from the file");
    assert!(s.events.len() + 2 >= ours.events.len() && !s.events.is_empty());
    assert!(
        (s.duration_s.unwrap() - ours.duration_s.unwrap()).abs() < 0.5,
        "{:?} vs {:?}",
        s.duration_s,
        ours.duration_s
    );
    assert!(s.metrics.as_ref().unwrap().stages[3].entered, "S4 is in the imported run's metrics");
    // Something that is not a console recording is refused, naming what it lacks.
    let junk = other.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap").unwrap();
    let e = store.import_mcap(&junk, &[]).unwrap_err().to_string();
    assert!(e.contains("junk.mcap"), "{e}");
    assert_eq!(store.ids().unwrap(), [1], "a refused file makes no run");
    let _ = std::fs::remove_dir_all(&other);
}

#[test]
fn a_failing_disk_stops_the_recording_with_a_fault_and_the_run_goes_on() {
    // Every write past 150 kB fails, as a full disk would.
    let cfg = console::config("recording-fault", "[safety]\ncamera_timeout = 1500\nstate_timeout = 1000\n");
    let c = console::start(&["--inject-record-failure", "150000", "--config", &cfg]);
    let mut op = ws(&c, "alice");
    op.send(&json!({"type": "acquire_control"}));
    op.until("the lease", Duration::from_secs(5), |v| event(v, "control"));
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    let id = op.until("run_started", Duration::from_secs(5), |v| event(v, "run_started"))["run"].as_u64().unwrap();
    let fault = op.until("the recording fault", Duration::from_secs(30), |v| event(v, "recording_fault"));
    assert!(fault["detail"].as_str().unwrap().contains("no space left"), "{fault}");
    // The run is still running afterwards, with actions, and the status shows the fault.
    let after = op.until("a running tick after the fault", Duration::from_secs(5), |v| {
        v["type"] == "tick" && v["state"] == "running" && v["action"].as_array().is_some_and(|a| a.len() == 32)
    });
    assert_eq!(after["run"], id);
    let s = op.until("status with the recorder error", Duration::from_secs(2), |v| {
        v["type"] == "status" && v["recorder"]["error"].is_string()
    });
    assert_eq!(s["run"]["state"], "running", "{s}");
    op.send(&json!({"type": "abort"}));
    op.until("run_finished", Duration::from_secs(2), |v| event(v, "run_finished"));
    let summary = closed_summary(&c, id);
    assert_eq!(summary["status"], "failed", "{summary}");
    assert!(summary["recording"]["error"].as_str().unwrap().contains("no space left"), "{summary}");
    // What was flushed before the failure reads back in recovery mode.
    let d = read::run_data(&c.runs().mcap_path(id)).unwrap();
    assert!(d.recovery_mode, "the file was never finished");
    assert!(!d.ticks.is_empty(), "ticks flushed before the failure");
}
