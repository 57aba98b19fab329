//! Criterion benchmarks of the policy hot paths: frame pre-processing, one scheduler tick, one
//! inference of the bundled model, one estimate of the shipped stage estimator.
//!
//! Run with `cargo bench -p stageact-policy`. Figures are recorded in `BENCHMARKS.md`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use stageact_policy::{
    ActionScheduler, Frame, ImagePreprocessor, LoadOptions, Mode, Observation, Policy, SchedulerConfig, Sidecar,
    StageChange, StageEstimator, fixtures_dir, models_dir,
};

fn textured(h: usize, w: usize) -> Vec<u8> {
    (0..h * w * 3).map(|i| ((i * 2_654_435_761usize) >> 13) as u8).collect()
}

fn bundled(threads: usize) -> Policy {
    Policy::load(
        &fixtures_dir().join("stageact_tiny.onnx"),
        &LoadOptions { threads, sidecar: Sidecar::Ignore, ..LoadOptions::default() },
    )
    .expect("bundled model loads")
}

fn preprocess(c: &mut Criterion) {
    let policy = bundled(1);
    let spec = policy.contract().image.clone();
    let mut pre = ImagePreprocessor::new(&spec);
    let mut out = vec![0.0f32; pre.tensor_len()];
    let big = textured(480, 640);
    c.bench_function("preprocess 480x640 -> 120x160 (resize + normalise)", |b| {
        b.iter(|| pre.process(&Frame::rgb(black_box(&big), 640, 480), &mut out).expect("frame fits"))
    });
    let small = textured(spec.height, spec.width);
    c.bench_function("preprocess 120x160 (normalise only)", |b| {
        b.iter(|| pre.process(&Frame::rgb(black_box(&small), spec.width, spec.height), &mut out).expect("frame fits"))
    });
}

fn scheduler(c: &mut Criterion) {
    let chunk: Vec<f32> = (0..100 * 32).map(|i| (i as f32 * 0.01).sin()).collect();
    for (name, mode) in [
        ("scheduler tick: ensemble insert 100x32 + next", Mode::Ensemble { k: 0.01 }),
        ("scheduler tick: chunk(25) insert 100x32 + next", Mode::Chunk { n_action_steps: 25 }),
    ] {
        let config = SchedulerConfig { mode, on_stage_change: StageChange::Flush };
        let mut s = ActionScheduler::new(config, 100, 32).expect("valid settings");
        let mut t = 0u64;
        c.bench_function(name, |b| {
            b.iter(|| {
                let ticket = s.ticket(t.saturating_sub(2));
                s.insert(black_box(&chunk), ticket, t);
                black_box(s.next(t));
                t += 1;
            })
        });
    }
    let mut s = ActionScheduler::new(SchedulerConfig::default(), 100, 32).expect("valid settings");
    s.insert(&chunk, s.ticket(0), 0);
    c.bench_function("scheduler tick: next only", |b| {
        let mut t = 0u64;
        b.iter(|| {
            if t.is_multiple_of(100) {
                s.insert(&chunk, s.ticket(t), t);
            }
            black_box(s.next(t));
            t += 1;
        })
    });
}

fn inference(c: &mut Criterion) {
    let mut group = c.benchmark_group("inference stageact_tiny (480x640 frame, preprocess + run)");
    group.sample_size(30);
    let frame = textured(480, 640);
    let qpos = vec![0.1f32; 29];
    let stage = [1.0f32, 0.0, 0.0, 0.0, 0.0];
    for threads in [1usize, 2] {
        let mut policy = bundled(threads);
        group.bench_function(format!("{threads} thread(s)"), |b| {
            b.iter(|| {
                let obs = Observation { frame: Frame::rgb(&frame, 640, 480), qpos: &qpos, stage: &stage };
                black_box(policy.run(&obs).expect("inference runs").len())
            })
        });
    }
    group.finish();
}

/// The shipped stage estimator as the console runs it (its own thread, one thread of compute):
/// a torque row pushed and one estimate of a 480×640 frame (resize to 60×80 included).
fn estimate(c: &mut Criterion) {
    let mut est = StageEstimator::load(&models_dir().join("estimator/stage_estimator.onnx")).expect("estimator loads");
    let frame = textured(480, 640);
    let state = vec![0.1f32; est.contract().state_names.len()];
    let row = vec![0.5f32; est.contract().effort_names.len()];
    c.bench_function("stage estimator (480x640 frame, push + estimate)", |b| {
        b.iter(|| {
            est.push_effort(black_box(&row)).expect("a row of the right length");
            black_box(est.estimate(&Frame::rgb(&frame, 640, 480), &state).expect("estimate runs")[0])
        })
    });
}

criterion_group!(benches, preprocess, scheduler, inference, estimate);
criterion_main!(benches);
