//! `stageact demos`: expert episodes recorded as ordinary runs that the run store, the Rust
//! reader and the independent Python reader all accept, with the expert's stage on every tick
//! and the camera frame each tick saw.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use stageact_server::record::read::run_data;
use stageact_server::record::store::{RecordingStatus, RunStore};

fn python_read(path: &Path) -> Value {
    let python = std::env::var("STAGEACT_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/tools/read_mcap.py");
    let out = Command::new(&python).arg(&script).arg(path).output().unwrap();
    assert!(
        out.status.success(),
        "{python} {} failed (scripts/check installs mcap into target/pytools):\n{}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn demonstrations_are_runs_that_both_readers_accept_with_a_label_and_a_frame_per_tick() {
    let dir = std::env::temp_dir().join(format!("stageact-demos-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // Three short episodes in two jobs; in the 50 % mix seeds 1 and 2 are latch-free, seed 3 latched.
    let out = Command::new(env!("CARGO_BIN_EXE_stageact"))
        .args(["demos", "--n", "3", "--seed", "1", "--variant-mix", "0.5", "--timeout", "4", "--jobs", "2", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "stageact demos: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("3 demonstrations") && stdout.contains("runs 1–3"), "{stdout}");

    let store = RunStore::open(&dir).unwrap();
    assert_eq!(store.ids().unwrap(), vec![1, 2, 3]);
    let mut doors = Vec::new();
    for id in 1..=3 {
        let s = store.summary(id).unwrap();
        assert_eq!(s.status, RecordingStatus::Complete, "run {id}");
        assert_eq!(s.episode_seed, Some(id), "run {id}: one seed per run, in order");
        assert_eq!(serde_json::to_value(s.stage_source).unwrap(), "expert");
        assert_eq!(s.model.name, "scripted-expert");
        assert!(s.outcome.is_some(), "run {id}: every demonstration is marked");
        doors.push(s.truth.as_ref().unwrap()["variant"].as_str().unwrap().to_owned());
        assert_eq!(s.recording.dropped, 0, "run {id}: lockstep loses nothing");
        assert_eq!(s.recording.frames_missed, 0, "run {id}: every frame a tick saw is recorded");

        let mcap = store.mcap_path(id);
        let d = run_data(&mcap).unwrap();
        let acting: Vec<_> = d.ticks.iter().filter(|t| !t.action.is_empty()).collect();
        assert!(acting.len() > 90, "run {id}: {} ticks with an action in 4 s", acting.len());
        let frames: std::collections::BTreeSet<u64> = d.frames.iter().map(|f| f.1).collect();
        for t in &acting {
            assert!(t.stage.is_some(), "run {id} tick {}: the expert's label", t.tick);
            assert_eq!(t.action.len(), 32, "run {id} tick {}", t.tick);
            let f = t.frame_id.unwrap_or_else(|| panic!("run {id} tick {}: no frame id", t.tick));
            assert!(frames.contains(&f), "run {id} tick {}: frame {f} is not in the camera channel", t.tick);
        }
        // Labels come from the expert, and it moves: the base turns or walks in S1.
        let moving = acting.iter().any(|t| t.action[29..].iter().any(|v| v.abs() > 0.01));
        assert!(moving, "run {id}: the expert commanded a base velocity");

        let py = python_read(&mcap);
        assert_eq!(py["camera"]["frames"].as_u64().unwrap(), frames.len() as u64, "run {id}: {py}");
        assert_eq!(py["camera"]["jpeg_ok"], py["camera"]["frames"], "run {id}: every frame a whole JPEG");
        assert_eq!(py["channels"]["/policy/action"]["count"].as_u64().unwrap(), d.messages["/policy/action"]);
        assert!(py["events"].as_array().unwrap().iter().any(|e| e["source"] == "expert"), "{py}");
    }
    assert!(doors.contains(&"latched".to_owned()) && doors.contains(&"no_latch".to_owned()), "{doors:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
