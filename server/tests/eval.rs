//! `stageact eval`: seeded lockstep episodes through the console's control loop, the JSON shape
//! scripts read (DESIGN §10), determinism, and stage sources.

#![allow(clippy::unwrap_used)]

use std::process::Command;

use serde_json::Value;

fn eval(args: &[&str]) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_stageact")).arg("eval").args(args).arg("--json").output().unwrap();
    assert!(out.status.success(), "stageact eval {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// What must replay identically: everything but wall-clock timings.
fn replayable(v: &Value) -> Vec<Value> {
    v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let mut r = r.clone();
            let o = r.as_object_mut().unwrap();
            o.remove("inference_ms");
            o.remove("realtime_factor");
            r
        })
        .collect()
}

#[test]
fn seeded_episodes_replay_identically_and_report_the_paper_s_counts() {
    let a = eval(&["--n", "2", "--seed", "7", "--timeout", "1.5"]);
    assert_eq!(a["episodes"], 2);
    assert!(a["success_rate"].is_number());
    let results = a["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    assert_eq!(results[0]["seed"], 7);
    assert_eq!(results[1]["seed"], 8);
    for r in results {
        // 1.5 s at 30 Hz, less the arming ticks.
        let ticks = r["ticks"].as_u64().unwrap();
        assert!((38..=46).contains(&ticks), "{ticks} running ticks in a 1.5 s episode: {r}");
        assert!(r["truth"].is_object(), "{r}");
        assert_eq!(r["stages"][0]["entered"], true, "{r}");
        assert!(r["inference_ms"]["p50"].as_f64().unwrap() > 0.0, "the model ran: {r}");
    }
    // Table II's S1 counts every episode; the per-stage map says the same.
    assert_eq!(a["per_stage"]["S1"]["attempts"], 2);
    assert_eq!(a["table_two"]["rows"][0]["stages"][0]["attempts"], 2);
    let b = eval(&["--n", "2", "--seed", "7", "--timeout", "1.5"]);
    assert_eq!(replayable(&a), replayable(&b), "the same seeds replay identically");
}

#[test]
fn a_constant_stage_stays_put_and_bad_input_is_named() {
    let c = eval(&["--n", "1", "--stage-source", "constant", "--stage", "S3", "--timeout", "1.5"]);
    let stages = &c["results"][0]["stages"];
    let entered: Vec<bool> = (0..5).map(|i| stages[i]["entered"].as_bool().unwrap()).collect();
    assert_eq!(entered, [false, false, true, false, false], "{stages}");
    let out = Command::new(env!("CARGO_BIN_EXE_stageact"))
        .args(["eval", "--sequence", "S1 S9", "--stage-source", "sequence"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("\"S9\" is not a stage"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
