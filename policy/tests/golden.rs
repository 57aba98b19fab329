//! Golden tests: tract raw → raw against the PyTorch pipeline, and the contract's refusals.
//!
//! The fixtures in `policy/models/fixtures/` (random weights) come from
//! `policy/train/export_reference.py`; the trained models in `policy/models/` and their vectors
//! (raw frames from the training data) from `python -m stageact.export`.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::path::{Path, PathBuf};

use stageact_policy::{
    ColorOrder, Device, Frame, ImagePreprocessor, LoadOptions, ModelFile, Observation, Policy, PolicyError, Sidecar,
    View, fixtures_dir, models_dir,
};

fn model(name: &str) -> PathBuf {
    fixtures_dir().join(name)
}

fn read_png(path: &Path) -> (Vec<u8>, usize, usize) {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}

/// Runs every case of the fixture `<stem>.golden.json` through tract and compares the raw chunk.
fn check_golden(stem: &str, threads: usize) {
    check_golden_in(&fixtures_dir(), stem, threads);
}

/// The same for a model in `dir`.
fn check_golden_in(dir: &Path, stem: &str, threads: usize) {
    check_golden_on(dir, stem, threads, Device::Cpu);
}

/// The same for a model in `dir` asked onto `device`: the golden tolerance where it runs on the CPU,
/// [`GPU_TOLERANCE`] where it runs on the GPU.
fn check_golden_on(dir: &Path, stem: &str, threads: usize, device: Device) {
    let model = |name: &str| dir.join(name);
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model(&format!("{stem}.golden.json"))).unwrap()).unwrap();
    let mut tol = doc["tolerance_abs"].as_f64().unwrap() as f32;
    assert!(tol <= 1e-4);
    let mut policy = Policy::load(
        &model(&format!("{stem}.onnx")),
        &LoadOptions { threads, sidecar: Sidecar::Ignore, device, ..LoadOptions::default() },
    )
    .unwrap();
    let placement = policy.placement().clone();
    assert_eq!(placement.requested, device);
    if placement.runs_on == "cuda" {
        tol = GPU_TOLERANCE;
    }
    let (chunk, dims) = (policy.contract().chunk_size, policy.contract().action_dim);
    for (ci, case) in doc["cases"].as_array().unwrap().iter().enumerate() {
        policy.reset();
        let qpos: Vec<Vec<f32>> = serde_json::from_value(case["qpos"].clone()).unwrap();
        let stage: Vec<f32> = serde_json::from_value(case["stage"].clone()).unwrap_or_default();
        let pngs: Vec<String> = serde_json::from_value(case["images_png"].clone()).unwrap();
        assert_eq!(pngs.len(), qpos.len());
        let mut result = Vec::new();
        for (png, q) in pngs.iter().zip(&qpos) {
            let (rgb, w, h) = read_png(&model(png));
            result =
                policy.run(&Observation { frame: Frame::rgb(&rgb, w, h), qpos: q, stage: &stage }).unwrap().to_vec();
        }
        let want: Vec<Vec<f32>> = serde_json::from_value(case["actions"].clone()).unwrap();
        assert_eq!(want.len(), chunk);
        let mut worst = 0.0f32;
        for (step, row) in want.iter().enumerate() {
            assert_eq!(row.len(), dims);
            for (j, w) in row.iter().enumerate() {
                worst = worst.max((result[step * dims + j] - w).abs());
            }
        }
        assert!(worst <= tol, "{stem} case {ci} ({threads} threads, {placement}): max abs error {worst:e} > {tol:e}");
        eprintln!("{stem} case {ci} ({threads} threads, {placement}): max abs error {worst:e}");
    }
}

/// On a GPU the kernels' summation order differs from PyTorch's CPU run (and cuBLAS may use TF32),
/// so a GPU run is held to 1e-2 in raw action units (radians) rather than the CPU's 1e-4.
const GPU_TOLERANCE: f32 = 1e-2;

/// `--device cuda|auto`: where a CUDA GPU is usable (a build with the `cuda` feature on such a
/// machine) the fixtures and the shipped default run there and match their golden vectors to
/// [`GPU_TOLERANCE`]; elsewhere they load on the CPU, say why, and match as the CPU does.
#[test]
fn a_policy_asked_onto_the_gpu_runs_there_or_on_the_cpu_saying_why() {
    for device in [Device::Cuda, Device::Auto] {
        let p = Policy::load(
            &model("stageact_tiny.onnx"),
            &LoadOptions { sidecar: Sidecar::Ignore, device, ..LoadOptions::default() },
        )
        .unwrap();
        let placement = p.placement();
        match (placement.runs_on, &placement.fallback) {
            ("cuda", None) => eprintln!("--device {device}: on the GPU"),
            ("cpu", Some(why)) if !stageact_policy::device::CUDA_BUILT => {
                assert!(why.contains("no CUDA runtime") && why.contains("--features cuda"), "{why}");
            }
            ("cpu", Some(why)) => assert!(why.contains("CUDA"), "{why}"),
            other => panic!("--device {device}: {other:?}"),
        }
        assert!(placement.to_string().contains(device.as_str()) || placement.runs_on == "cuda", "{placement}");
        check_golden_on(&fixtures_dir(), "stageact_tiny", 1, device);
        check_golden_on(&fixtures_dir(), "lerobot_act_tiny", 1, device);
        check_golden_on(&models_dir(), "stageact_door", 1, device);
    }
    let cpu =
        Policy::load(&model("stageact_tiny.onnx"), &LoadOptions { sidecar: Sidecar::Ignore, ..LoadOptions::default() })
            .unwrap();
    assert_eq!((cpu.placement().runs_on, cpu.placement().fallback.as_deref()), ("cpu", None));
}

#[test]
fn stage_model_matches_pytorch_raw_to_raw() {
    check_golden("stageact_tiny", 1);
}

#[test]
fn stage_model_matches_pytorch_with_two_threads() {
    check_golden("stageact_tiny", 2);
}

#[test]
fn baseline_model_without_stage_input_matches_pytorch() {
    check_golden("act_tiny", 1);
    let policy = Policy::load(&model("act_tiny.onnx"), &LoadOptions::default()).unwrap();
    assert_eq!(policy.contract().num_stages, 0);
}

/// A LeRobot `ACTPolicy` (randomly initialised, small: LeRobot's ACT with a ResNet-shaped backbone
/// of 8–32 channels, the stage as `observation.environment_state`) exported by
/// `python -m stageact.lerobot_act export`: tract reproduces LeRobot's own chunk — its
/// pre-processor, `predict_action_chunk` and post-processor — raw to raw.
#[test]
fn a_lerobot_act_policy_matches_lerobots_own_chunk() {
    check_golden("lerobot_act_tiny", 1);
    check_golden("lerobot_act_tiny", 2);
    let policy = Policy::load(&model("lerobot_act_tiny.onnx"), &LoadOptions::default()).unwrap();
    assert_eq!(policy.contract().num_stages, 5, "the stage goes in as observation.environment_state");
    let source = policy.contract().source.clone().unwrap_or_default();
    assert!(source.contains("LeRobot ACTPolicy"), "{source}");
}

#[test]
fn history_model_matches_pytorch() {
    check_golden("stageact_hist2", 1);
}

#[test]
fn two_eye_model_matches_pytorch_on_whole_binocular_frames() {
    // The golden frames are 320×120 binocular images; the runtime cuts the eyes itself.
    check_golden("stageact_stereo", 1);
    let file = ModelFile::open(&model("stageact_stereo.onnx"), &Sidecar::Ignore).unwrap();
    assert_eq!(file.contract.image.views, [View::HeadLeft, View::HeadRight]);
    assert_eq!(file.contract.input_shapes()[0], ("image", vec![1, 2, 3, 120, 160]));
}

#[test]
fn eye_views_are_fed_in_contract_order_and_a_monocular_frame_is_refused() {
    let dir = temp_dir("stereo");
    let onnx = dir.join("s.onnx");
    std::fs::copy(model("stageact_stereo.onnx"), &onnx).unwrap();
    let (rgb, w, h) = read_png(&model("stageact_stereo.golden.0.png"));
    let qpos = vec![0.1; 29];
    let stage = [0.0, 0.0, 1.0, 0.0, 0.0];
    let run = |sidecar: Sidecar, frame: Frame<'_>| {
        let mut p = Policy::load(&onnx, &LoadOptions { threads: 1, sidecar, ..LoadOptions::default() }).unwrap();
        p.run(&Observation { frame, qpos: &qpos, stage: &stage }).map(<[f32]>::to_vec)
    };
    let own = run(Sidecar::Ignore, Frame::rgb(&rgb, w, h)).unwrap();
    // The same frame with its halves swapped, or the views named the other way round: either
    // swaps what each view slot sees, and the chunk changes (so the order is not lost on the way).
    let swapped: Vec<u8> =
        rgb.chunks_exact(w * 3).flat_map(|row| [&row[w / 2 * 3..], &row[..w / 2 * 3]].concat()).collect();
    let a = run(Sidecar::Ignore, Frame::rgb(&swapped, w, h)).unwrap();
    std::fs::write(dir.join("s.json"), views_sidecar(&onnx, &["head_right", "head_left"])).unwrap();
    let b = run(Sidecar::Auto, Frame::rgb(&rgb, w, h)).unwrap();
    assert_eq!(a, b, "swapping the halves and swapping the view names are the same input");
    let diff = own.iter().zip(&a).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    assert!(diff > 1e-3, "the eyes' order changed nothing: {diff:e}");

    // A monocular 160×120 frame has no eyes to cut.
    let mono = vec![128u8; 160 * 120 * 3];
    let err = run(Sidecar::Ignore, Frame::rgb(&mono, 160, 120)).unwrap_err().to_string();
    assert!(err.contains("binocular head image") && err.contains("found 160×120"), "{err}");

    // Views that do not fit the graph, or do not make sense together, are named.
    std::fs::write(dir.join("s.json"), views_sidecar(&onnx, &["head"])).unwrap();
    let msg = ModelFile::open(&onnx, &Sidecar::Auto).unwrap_err().to_string();
    assert!(msg.starts_with("input `image`: expected f32 [1, 3, 120, 160], found [1, 2, 3, 120, 160]"), "{msg}");
    std::fs::write(dir.join("s.json"), views_sidecar(&onnx, &["head", "head_left"])).unwrap();
    let msg = ModelFile::open(&onnx, &Sidecar::Auto).unwrap_err().to_string();
    assert!(msg.contains("stageact.image.views") && msg.contains("head_left"), "{msg}");
}

/// A sidecar that keeps the model's `stageact.image` but names other views.
fn views_sidecar(onnx: &Path, views: &[&str]) -> String {
    let file = ModelFile::open(onnx, &Sidecar::Ignore).unwrap();
    let mut image = serde_json::to_value(&file.contract.image).unwrap();
    image["views"] = serde_json::json!(views);
    image["color"] = serde_json::json!("RGB");
    serde_json::json!({ "stageact.image": image }).to_string()
}

#[test]
fn bgr_frames_give_the_same_chunk_as_rgb() {
    let mut policy = Policy::load(&model("stageact_tiny.onnx"), &LoadOptions::default()).unwrap();
    let (rgb, w, h) = read_png(&model("stageact_tiny.golden.0.png"));
    let bgr: Vec<u8> = rgb.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
    let qpos = vec![0.1; 29];
    let stage = [0.0, 1.0, 0.0, 0.0, 0.0];
    let a = policy.run(&Observation { frame: Frame::rgb(&rgb, w, h), qpos: &qpos, stage: &stage }).unwrap().to_vec();
    let frame = Frame { data: &bgr, width: w, height: h, order: ColorOrder::Bgr };
    let b = policy.run(&Observation { frame, qpos: &qpos, stage: &stage }).unwrap().to_vec();
    assert_eq!(a, b);
}

#[test]
fn stage_input_changes_the_chunk() {
    let mut policy = Policy::load(&model("stageact_tiny.onnx"), &LoadOptions::default()).unwrap();
    let (rgb, w, h) = read_png(&model("stageact_tiny.golden.0.png"));
    let qpos = vec![0.0; 29];
    let mut outs = Vec::new();
    for s in 0..5 {
        let mut stage = [0.0; 5];
        policy.contract().one_hot(s, &mut stage);
        outs.push(
            policy.run(&Observation { frame: Frame::rgb(&rgb, w, h), qpos: &qpos, stage: &stage }).unwrap().to_vec(),
        );
    }
    for i in 1..5 {
        assert_ne!(outs[0], outs[i], "stage S{} gave the same chunk as S1", i + 1);
    }
}

#[test]
fn resize_matches_pil_bilinear() {
    let (big, w, h) = read_png(&model("resize.golden.480x640.png"));
    let (pil, sw, sh) = read_png(&model("resize.golden.120x160.png"));
    let policy = Policy::load(&model("stageact_tiny.onnx"), &LoadOptions::default()).unwrap();
    let spec = policy.contract().image.clone();
    assert_eq!((spec.width, spec.height), (sw, sh));
    let mut pre = ImagePreprocessor::new(&spec);
    let ours = pre.resize(&Frame::rgb(&big, w, h)).unwrap().to_vec();
    let diffs: Vec<i32> = ours.iter().zip(&pil).map(|(a, b)| (*a as i32 - *b as i32).abs()).collect();
    let max = *diffs.iter().max().unwrap();
    let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
    eprintln!("resize vs PIL: max |diff| {max}, mean {mean:.4}");
    // Not bit-exact: fast_image_resize's fixed-point rounding differs from PIL's by one level on
    // some pixels (about 13 % on this frame, measured). Exact parity needs frames at model size.
    assert!(max <= 1, "max |diff| {max}");
    assert!(mean < 0.2, "mean |diff| {mean}");
}

/// A 640×480 frame through the runtime's resize gives the chunk that PIL's resize of it gives
/// (the model run on `resize.golden.120x160.png`, PIL's bilinear output), within what the one-level
/// rounding differences of the resize move it; a nearest-neighbour resize moves it much further.
#[test]
fn a_full_size_frame_gives_the_chunk_of_its_pil_resized_frame() {
    let (big, w, h) = read_png(&model("resize.golden.480x640.png"));
    let (pil, sw, sh) = read_png(&model("resize.golden.120x160.png"));
    let (qpos, stage) = ([0.0f32; 29], [1.0f32, 0.0, 0.0, 0.0, 0.0]);
    let run = |sidecar: Sidecar, frame: Frame<'_>| {
        let onnx = model("stageact_tiny.onnx");
        let mut p = Policy::load(&onnx, &LoadOptions { threads: 1, sidecar, ..LoadOptions::default() }).unwrap();
        p.run(&Observation { frame, qpos: &qpos, stage: &stage }).unwrap().to_vec()
    };
    let want = run(Sidecar::Ignore, Frame::rgb(&pil, sw, sh));
    let ours = run(Sidecar::Ignore, Frame::rgb(&big, w, h));
    let dir = temp_dir("nearest");
    let image =
        serde_json::to_value(&ModelFile::open(&model("stageact_tiny.onnx"), &Sidecar::Ignore).unwrap().contract.image)
            .unwrap();
    let mut nearest = image;
    nearest["resize"] = serde_json::json!("nearest");
    nearest["color"] = serde_json::json!("RGB");
    let sidecar = dir.join("nearest.json");
    std::fs::write(&sidecar, serde_json::json!({ "stageact.image": nearest }).to_string()).unwrap();
    let crude = run(Sidecar::Path(sidecar), Frame::rgb(&big, w, h));
    let diff = |x: &[f32]| x.iter().zip(&want).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    let (d_ours, d_crude) = (diff(&ours), diff(&crude));
    eprintln!("full-size frame vs its PIL resize: max |Δ| {d_ours:e} (pil_bilinear), {d_crude:e} (nearest)");
    assert_eq!(ours.len(), 100 * 32);
    // Measured: 1.2e-4 (bilinear) against 8.0e-3 (nearest).
    assert!(d_ours < 1e-3, "the resize path moved the chunk by {d_ours}");
    assert!(d_crude > 10.0 * d_ours, "nearest ({d_crude}) is not told apart from bilinear ({d_ours})");
}

#[test]
fn nan_model_reports_the_non_finite_output_by_name() {
    let mut policy = Policy::load(&model("stageact_nan.onnx"), &LoadOptions::default()).unwrap();
    let frame = vec![100u8; 120 * 160 * 3];
    let obs = |stage| Observation { frame: Frame::rgb(&frame, 160, 120), qpos: &[0.0; 29], stage };
    assert!(policy.run(&obs(&[1.0, 0.0, 0.0, 0.0, 0.0])).is_ok(), "finite under S1");
    let err = policy.run(&obs(&[0.0, 0.0, 0.0, 0.0, 1.0])).unwrap_err();
    assert!(matches!(err, PolicyError::NonFinite { step: 0, index: 0, .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.starts_with("output `actions` is not finite: NaN at step 0, action `left_shoulder_pitch` (index 0)"),
        "{msg}"
    );
}

#[test]
fn wrong_shape_model_names_the_tensor() {
    let err = ModelFile::open(&model("broken_qpos28.onnx"), &Sidecar::Ignore).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(&err, PolicyError::Tensor { tensor, .. } if tensor == "qpos"), "{msg}");
    assert!(msg.starts_with("input `qpos`: expected f32 [1, 29], found [1, 28]; model "), "{msg}");
    assert!(msg.ends_with("broken_qpos28.onnx"), "{msg}");
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stageact-policy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn sidecar_overrides_metadata_and_a_wrong_dimension_is_named() {
    let dir = temp_dir("sidecar");
    let onnx = dir.join("m.onnx");
    std::fs::copy(model("stageact_tiny.onnx"), &onnx).unwrap();

    // A sidecar that changes stats is applied.
    let stats = serde_json::json!({"stageact.norm.stage": {"mode": "mean_std", "mean": [0.2, 0.2, 0.2, 0.2, 0.2], "std": [0.4, 0.4, 0.4, 0.4, 0.4], "eps": 0.0}});
    std::fs::write(dir.join("m.json"), stats.to_string()).unwrap();
    let file = ModelFile::open(&onnx, &Sidecar::Auto).unwrap();
    assert_eq!(file.contract.norm_stage.mode(), "mean_std");
    assert_eq!(file.sidecar.as_deref(), Some(dir.join("m.json").as_path()));
    // ... and inference uses it: with the sidecar, stage s gives what the file's own statistics
    // give for (s − 0.2) / 0.4.
    assert_eq!(ModelFile::open(&onnx, &Sidecar::Ignore).unwrap().contract.norm_stage.mode(), "identity");
    let load = |sidecar| Policy::load(&onnx, &LoadOptions { threads: 1, sidecar, ..LoadOptions::default() }).unwrap();
    let (rgb, w, h) = read_png(&model("stageact_tiny.golden.0.png"));
    let q = vec![0.1f32; 29];
    let stage = [0.0f32, 0.0, 1.0, 0.0, 0.0];
    let normalised: Vec<f32> = stage.iter().map(|s| (s - 0.2) / 0.4).collect();
    let mut with = load(Sidecar::Auto);
    let a = with.run(&Observation { frame: Frame::rgb(&rgb, w, h), qpos: &q, stage: &stage }).unwrap().to_vec();
    let mut own = load(Sidecar::Ignore);
    let b = own.run(&Observation { frame: Frame::rgb(&rgb, w, h), qpos: &q, stage: &normalised }).unwrap().to_vec();
    let c = own.run(&Observation { frame: Frame::rgb(&rgb, w, h), qpos: &q, stage: &stage }).unwrap().to_vec();
    let diff = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    assert!(diff(&a, &b) < 1e-5, "the sidecar's statistics at inference: {:e}", diff(&a, &b));
    assert!(diff(&a, &c) > 1e-3, "the sidecar changed nothing at inference: {:e}", diff(&a, &c));

    // A sidecar claiming a state of 30 joints no longer fits the names or the graph.
    std::fs::write(dir.join("m.json"), r#"{"stageact.state_dim": "30"}"#).unwrap();
    let msg = ModelFile::open(&onnx, &Sidecar::Auto).unwrap_err().to_string();
    assert!(msg.starts_with("metadata key `stageact.state_names`: expected 30 names, found 29 names"), "{msg}");

    std::fs::write(dir.join("m.json"), r#"{"stageact.chunk_size": 50}"#).unwrap();
    let msg = ModelFile::open(&onnx, &Sidecar::Auto).unwrap_err().to_string();
    assert!(msg.starts_with("output `actions`: expected f32 [1, 50, 32], found [1, 100, 32]"), "{msg}");

    std::fs::write(dir.join("m.json"), r#"{"stageact.norm.qpos": {"mode": "mean_std", "mean": [0.0], "std": [1.0]}}"#)
        .unwrap();
    let msg = ModelFile::open(&onnx, &Sidecar::Auto).unwrap_err().to_string();
    assert!(
        msg.starts_with(&format!(
            "metadata key `stageact.norm.qpos.mean` (from sidecar {}): expected 29 values, found 1 values",
            dir.join("m.json").display()
        )),
        "{msg}"
    );

    std::fs::write(dir.join("m.json"), r#"{"state_dim": 29}"#).unwrap();
    let msg = ModelFile::open(&onnx, &Sidecar::Auto).unwrap_err().to_string();
    assert!(msg.contains("key `state_dim` does not start with `stageact.`"), "{msg}");

    // Ignoring the sidecar restores the file's own metadata.
    assert!(ModelFile::open(&onnx, &Sidecar::Ignore).is_ok());
}

#[test]
fn corrupt_file_and_missing_metadata_are_refused() {
    let dir = temp_dir("corrupt");
    let corrupt = dir.join("corrupt.onnx");
    let mut bytes = std::fs::read(model("act_tiny.onnx")).unwrap();
    bytes.truncate(bytes.len() / 3);
    std::fs::write(&corrupt, &bytes).unwrap();
    let err = ModelFile::open(&corrupt, &Sidecar::Ignore).unwrap_err();
    assert!(matches!(err, PolicyError::Onnx { .. }), "{err}");

    let junk = dir.join("junk.onnx");
    std::fs::write(&junk, b"this is not a protobuf at all \xff\xff\xff").unwrap();
    assert!(ModelFile::open(&junk, &Sidecar::Ignore).is_err());

    let missing = ModelFile::open(&dir.join("absent.onnx"), &Sidecar::Ignore).unwrap_err();
    assert!(missing.to_string().starts_with("failed to read model: "), "{missing}");
}

#[test]
fn history_input_is_validated_against_stageact_history() {
    let dir = temp_dir("history");
    let onnx = dir.join("h.onnx");
    std::fs::copy(model("stageact_hist2.onnx"), &onnx).unwrap();
    std::fs::write(dir.join("h.json"), r#"{"stageact.history": "3"}"#).unwrap();
    let msg = ModelFile::open(&onnx, &Sidecar::Auto).unwrap_err().to_string();
    assert!(msg.starts_with("input `image`: expected f32 [1, 3, 3, 120, 160], found [1, 2, 3, 120, 160]"), "{msg}");
}

#[test]
fn observations_of_the_wrong_size_are_refused() {
    let mut policy = Policy::load(&model("stageact_tiny.onnx"), &LoadOptions::default()).unwrap();
    let frame = vec![0u8; 120 * 160 * 3];
    let err = policy
        .run(&Observation { frame: Frame::rgb(&frame, 160, 120), qpos: &[0.0; 28], stage: &[1.0, 0.0, 0.0, 0.0, 0.0] })
        .unwrap_err();
    assert_eq!(err.to_string(), "observation `qpos`: expected 29 values, found 28 values");
    let err =
        policy.run(&Observation { frame: Frame::rgb(&frame, 160, 120), qpos: &[0.0; 29], stage: &[1.0] }).unwrap_err();
    assert_eq!(err.to_string(), "observation `stage`: expected 5 values, found 1 values");
    let mut q = [0.0; 29];
    q[3] = f32::NAN;
    let err = policy
        .run(&Observation { frame: Frame::rgb(&frame, 160, 120), qpos: &q, stage: &[1.0, 0.0, 0.0, 0.0, 0.0] })
        .unwrap_err();
    assert_eq!(err.to_string(), "observation `qpos`: expected finite values, found NaN at index 3 (`left_elbow`)");
}

/// The trained policies shipped in `policy/models/`: each reproduces its PyTorch pipeline on
/// real training frames (1 and 2 threads), carries its training provenance, and fits the size
/// budget (≤ 10 MB).
#[test]
fn the_shipped_trained_policies_match_pytorch_and_say_how_they_were_trained() {
    for (stem, stages, history) in [
        ("stageact_door", 5, 1),
        ("stageact_door_v4", 5, 1),
        ("act_door", 0, 1),
        ("act_door_equal", 0, 1),
        ("act_history_door", 0, 5),
    ] {
        let path = models_dir().join(format!("{stem}.onnx"));
        if stem != "stageact_door" && !path.exists() {
            // The default (compiled into the server) is always there; act-history is not trained yet.
            eprintln!("{stem}: not shipped yet, skipped");
            continue;
        }
        let size = std::fs::metadata(&path).unwrap().len();
        assert!(size <= 10_000_000, "{stem}: {size} bytes > 10 MB");
        for threads in [1, 2] {
            check_golden_in(&models_dir(), stem, threads);
        }
        let file = ModelFile::open(&path, &Sidecar::Ignore).unwrap();
        assert_eq!(file.contract.num_stages, stages, "{stem}");
        assert_eq!(file.contract.history, history, "{stem}");
        let training: serde_json::Value = serde_json::from_str(
            file.props.get("stageact.training").unwrap_or_else(|| panic!("{stem}: no stageact.training")),
        )
        .unwrap();
        for key in ["kind", "steps", "seed", "git_commit", "data"] {
            assert!(!training[key].is_null(), "{stem}: stageact.training.{key}: {training}");
        }
        assert!(training["steps"].as_u64().unwrap() >= 1000, "{stem}: a trained policy, not a smoke test: {training}");
        assert!(!training["data"]["seeds"].as_array().unwrap().is_empty(), "{stem}: {training}");
    }
}
