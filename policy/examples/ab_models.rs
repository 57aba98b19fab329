//! Interleaved A/B timing of several ONNX models with tract, for a noisy machine.
//!
//! ```sh
//! cargo run --release -p stageact-policy --example ab_models -- ROUNDS RUNS THREADS A.onnx B.onnx ...
//! ```
//!
//! Each model is loaded as `Policy::load` does (concrete inputs, `into_optimized`, one state).
//! Every round runs each model RUNS times in turn, so load drift hits them alike; prints each
//! model's median and p10 over all ROUNDS x RUNS timed runs (after 10 warm-ups each).

use std::time::Instant;

use tract_onnx::prelude::*;

fn load(path: &str, threads: usize) -> TractResult<(TypedSimpleState, TVec<TValue>)> {
    let mut model = onnx().model_for_path(path)?;
    let mut inputs = TVec::new();
    for ix in 0..model.input_outlets()?.len() {
        let name = model.node(model.input_outlets()?[ix].node).name.clone();
        let shape: Vec<usize> = match name.as_str() {
            "image" => vec![1, 3, 120, 160],
            "qpos" => vec![1, 29],
            "stage" => vec![1, 5],
            other => panic!("unknown input {other}"),
        };
        model.set_input_fact(ix, InferenceFact::dt_shape(f32::datum_type(), shape.clone()))?;
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|i| ((i * 2_654_435_761usize) >> 13) as u8 as f32 / 128.0 - 1.0).collect();
        inputs.push(Tensor::from_shape(&shape, &data)?.into_tvalue());
    }
    let executor = if threads > 1 { Some(multithread::Executor::multithread_with_name(threads, "ab")) } else { None };
    let options = RunOptions { executor, ..RunOptions::default() };
    let plan = model.into_optimized()?.into_runnable_with_options(&options)?;
    Ok((plan.spawn()?, inputs))
}

fn main() -> TractResult<()> {
    let args: Vec<String> = std::env::args().collect();
    let rounds: usize = args[1].parse()?;
    let runs: usize = args[2].parse()?;
    let threads: usize = args[3].parse()?;
    let paths = &args[4..];
    let mut models = Vec::new();
    for p in paths {
        let (mut state, inputs) = load(p, threads)?;
        for _ in 0..10 {
            state.run(inputs.clone())?;
        }
        models.push((state, inputs, Vec::with_capacity(rounds * runs)));
    }
    for _ in 0..rounds {
        for (state, inputs, times) in models.iter_mut() {
            for _ in 0..runs {
                let t = Instant::now();
                state.run(inputs.clone())?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    for (p, (_, _, times)) in paths.iter().zip(models.iter_mut()) {
        times.sort_by(f64::total_cmp);
        let n = times.len();
        println!("{:8.3} ms median  {:8.3} p10  {p}", times[n / 2], times[n / 10]);
    }
    Ok(())
}
