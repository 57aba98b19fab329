//! The stage estimator's runtime against its golden cases (PyTorch's probabilities on ticks of
//! the training data), its torque history, and its contract's refusals.
//!
//! `fixtures/stage_estimator_tiny.onnx` is a briefly trained estimator (300 steps on 16 of the
//! expert's demonstrations, `python -m stageact.estimate`): a fixture.
//! `policy/models/estimator/stage_estimator.onnx` is the trained one (3000 steps on the current
//! demonstrations).

#![allow(clippy::unwrap_used)]

use stageact_policy::{Frame, PolicyError, StageEstimator, fixtures_dir, models_dir};

fn golden() -> serde_json::Value {
    golden_in(&fixtures_dir().join("stage_estimator_tiny.golden.json"))
}

fn golden_in(path: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    let mut out = vec![];
    fn walk(v: &serde_json::Value, out: &mut Vec<f32>) {
        match v {
            serde_json::Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            x => out.push(x.as_f64().unwrap() as f32),
        }
    }
    walk(v, &mut out);
    out
}

/// The case's frame as H×W×RGB bytes.
fn frame_bytes(case: &serde_json::Value) -> Vec<u8> {
    floats(&case["image_hwc_u8"]).into_iter().map(|v| v as u8).collect()
}

#[test]
fn tract_reproduces_pytorch_s_probabilities_on_every_golden_case() {
    check_golden(&fixtures_dir(), "stage_estimator_tiny");
}

/// The trained estimator in `policy/models/estimator/` (not yet used by the console).
#[test]
fn the_trained_estimator_matches_its_golden_cases_and_names_each_stage_once() {
    let argmax = check_golden(&models_dir().join("estimator"), "stage_estimator");
    assert_eq!(argmax, [0, 1, 2, 3, 4], "one case per stage, each estimated right");
}

/// Runs `dir/<stem>.golden.json` through tract; returns each case's most likely stage.
fn check_golden(dir: &std::path::Path, stem: &str) -> Vec<usize> {
    let doc = golden_in(&dir.join(format!("{stem}.golden.json")));
    let tol = doc["tolerance_abs"].as_f64().unwrap() as f32;
    let mut est = StageEstimator::load(&dir.join(format!("{stem}.onnx"))).unwrap();
    let c = est.contract().clone();
    assert_eq!((c.height, c.width, c.history, c.stage_names.len(), c.effort_names.len()), (60, 80, 8, 5, 14));
    let cases = doc["cases"].as_array().unwrap();
    assert!(cases.len() >= 2);
    let mut argmax = vec![];
    for (i, case) in cases.iter().enumerate() {
        let hwc = frame_bytes(case);
        // HWC u8 → CHW / 255, exactly as the export's input.
        let (h, w) = (c.height, c.width);
        let mut chw = vec![0.0f32; 3 * h * w];
        for (p, px) in hwc.chunks_exact(3).enumerate() {
            for ch in 0..3 {
                chw[ch * h * w + p] = f32::from(px[ch]) / 255.0;
            }
        }
        let want = floats(&case["stage_probs"]);
        let got = est.run(&chw, &floats(&case["state"]), &floats(&case["effort"])).unwrap().to_vec();
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst <= tol, "case {i}: |tract − PyTorch| = {worst:e} > {tol:e}: {got:?} vs {want:?}");
        assert!((got.iter().sum::<f32>() - 1.0).abs() < 1e-5, "a probability vector: {got:?}");
        argmax.push(got.iter().enumerate().fold(0, |b, (j, p)| if *p > got[b] { j } else { b }));
    }
    // The cases are ticks of different stages: a model that ignored its inputs would give them
    // all the same answer.
    assert!(argmax.iter().any(|a| *a != argmax[0]), "{argmax:?}");
    argmax
}

#[test]
fn estimate_resizes_the_frame_and_keeps_the_torque_history_oldest_first() {
    let doc = golden();
    let case = &doc["cases"][0];
    let mut est = StageEstimator::load(&fixtures_dir().join("stage_estimator_tiny.onnx")).unwrap();
    let (k, e) = (est.contract().history, est.contract().effort_names.len());
    let effort = floats(&case["effort"]);
    let state = floats(&case["state"]);
    let hwc = frame_bytes(case);
    // Push the case's k rows one by one: the history is then exactly the case's.
    for row in effort.chunks_exact(e) {
        est.push_effort(row).unwrap();
    }
    let frame = Frame::rgb(&hwc, est.contract().width, est.contract().height);
    let got = est.estimate(&frame, &state).unwrap().to_vec();
    let want = floats(&case["stage_probs"]);
    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(worst <= 1e-4, "{got:?} vs {want:?}");
    // k more rows of zeros push the case's rows out: a different history, a different answer (on
    // some case: a confident one may not move).
    let mut moved = 0.0f32;
    for case in doc["cases"].as_array().unwrap() {
        let hwc = frame_bytes(case);
        let frame = Frame::rgb(&hwc, est.contract().width, est.contract().height);
        for _ in 0..k {
            est.push_effort(&vec![0.0; e]).unwrap();
        }
        let zeros = est.estimate(&frame, &floats(&case["state"])).unwrap().to_vec();
        let want = floats(&case["stage_probs"]);
        moved = moved.max(zeros.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max));
    }
    assert!(moved > 1e-3, "the torques are an input: at most {moved:e} moved");
    // After a reset the first row stands for the whole history: one row of the case's last torques
    // equals k of them.
    est.reset();
    let last = &effort[(k - 1) * e..];
    est.push_effort(last).unwrap();
    let one = est.estimate(&frame, &state).unwrap().to_vec();
    est.reset();
    for _ in 0..k {
        est.push_effort(last).unwrap();
    }
    assert_eq!(one, est.estimate(&frame, &state).unwrap().to_vec());
}

#[test]
fn wrong_inputs_and_a_policy_file_are_refused_by_name() {
    let mut est = StageEstimator::load(&fixtures_dir().join("stage_estimator_tiny.onnx")).unwrap();
    let frame = vec![0u8; 60 * 80 * 3];
    let err = est.estimate(&Frame::rgb(&frame, 80, 60), &[0.0; 29]).unwrap_err().to_string();
    assert!(err.contains("effort") && err.contains("at least one torque row"), "{err}");
    let err = est.push_effort(&[0.0; 13]).unwrap_err().to_string();
    assert!(err.contains("effort") && err.contains("14 values") && err.contains("found 13"), "{err}");
    est.push_effort(&[0.0; 14]).unwrap();
    let err = est.estimate(&Frame::rgb(&frame, 80, 60), &[0.0; 28]).unwrap_err().to_string();
    assert!(err.contains("state") && err.contains("29 values") && err.contains("found 28"), "{err}");
    let err = StageEstimator::load(&models_dir().join("stageact_door.onnx")).unwrap_err();
    assert!(matches!(err, PolicyError::MissingKey { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("stageact.role") && msg.contains("this is a policy"), "{msg}");
}
