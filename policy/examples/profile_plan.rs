//! Per-node profile of tract's optimised plan for a model: where the inference time goes.
//!
//! ```sh
//! cargo run --release -p stageact-policy --example profile_plan -- policy/models/fixtures/stageact_tiny.onnx [RUNS] [THREADS]
//! ```
//!
//! Loads the model as `Policy::load` does (concrete input facts, `tune::rewrite` unless
//! `NO_REWRITES` is set — `NO_TILED` keeps only the stem's direct conv —, `into_optimized`, a
//! THREADS-worker pool each run starts on with the other workers awake and tune's threading
//! gate; default 1),
//! runs it RUNS times (default 200, after 10 warm-ups) with a timing wrapper around every node's
//! eval, and prints the median whole-run time, the top nodes by summed time, and the time per op
//! kind (`PROFILE_TOP=N` lists N nodes instead of 40, `PROFILE_OPS` prints each one's op).

use std::collections::HashMap;
use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::eval;

fn main() -> TractResult<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).map_or("policy/models/fixtures/stageact_tiny.onnx", String::as_str);
    let runs: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(200);
    let threads: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1);
    let shapes = stageact_policy::ModelFile::open(std::path::Path::new(path), &stageact_policy::Sidecar::Auto)
        .map_err(|e| TractError::msg(e.to_string()))?
        .contract
        .input_shapes();
    let mut model = onnx().model_for_path(path)?;
    let n_inputs = model.input_outlets()?.len();
    let mut inputs = TVec::new();
    for ix in 0..n_inputs {
        let name = model.node(model.input_outlets()?[ix].node).name.clone();
        // The input shapes the model's own contract declares (as `Policy::load` fixes them).
        let shape: Vec<usize> = shapes
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, s)| s.clone())
            .unwrap_or_else(|| panic!("input {name}: not in the model's contract"));
        model.set_input_fact(ix, InferenceFact::dt_shape(f32::datum_type(), shape.clone()))?;
        inputs.push(Tensor::zero::<f32>(&shape)?);
    }
    let mut typed = model.into_typed()?.into_decluttered()?;
    match (std::env::var_os("NO_REWRITES"), std::env::var_os("NO_TILED")) {
        (Some(_), _) => 0,
        (None, Some(_)) => stageact_policy::tune::direct_convs_for_few_inputs(&mut typed)?,
        (None, None) => stageact_policy::tune::rewrite(&mut typed)?,
    };
    let typed = typed.into_optimized()?;
    let pool = stageact_policy::tune::kernel_pool(threads)?;
    let executor = pool.clone().map(multithread::Executor::MultiThread);
    let plan = typed.into_runnable_with_options(&RunOptions { executor, ..RunOptions::default() })?;
    let mut state = plan.spawn()?;
    let inputs: TVec<TValue> = inputs.into_iter().map(|t| t.into_tvalue()).collect();
    for _ in 0..10 {
        state.run(inputs.clone())?;
    }
    let mut per_node: HashMap<usize, f64> = HashMap::new();
    let mut labels: HashMap<usize, (String, String)> = HashMap::new();
    let mut totals = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = Instant::now();
        let run = || {
            state.run_plan_with_eval(inputs.clone(), |ctx, op_state, node, input| {
                let t = Instant::now();
                let r = eval(ctx, op_state, node, input);
                *per_node.entry(node.id).or_default() += t.elapsed().as_secs_f64();
                labels.entry(node.id).or_insert_with(|| (node.op().name().to_string(), node.name.clone()));
                r
            })
        };
        stageact_policy::tune::run_on(pool.as_deref(), run)?;
        totals.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    totals.sort_by(f64::total_cmp);
    let node_sum: f64 = per_node.values().sum::<f64>() * 1e3 / runs as f64;
    println!(
        "model {path}: {} plan nodes, median run {:.3} ms, sum of node means {:.3} ms",
        per_node.len(),
        totals[runs / 2],
        node_sum
    );
    let mut nodes: Vec<_> = per_node.iter().map(|(id, t)| (*id, t * 1e3 / runs as f64)).collect();
    nodes.sort_by(|a, b| b.1.total_cmp(&a.1));
    let top = std::env::var("PROFILE_TOP").ok().and_then(|s| s.parse().ok()).unwrap_or(40);
    println!("\ntop nodes (mean ms per run):");
    for (id, t) in nodes.iter().take(top) {
        let (op, name) = &labels[id];
        let node = state.model().node(*id);
        let shape = node.outputs.first().map(|o| format!("{:?}", o.fact)).unwrap_or_default();
        println!("{t:8.3}  #{id:<4} {op:<22} {name}  -> {shape}");
        if std::env::var("PROFILE_OPS").is_ok() {
            println!("            {:?}", node.op());
        }
    }
    let mut by_op: HashMap<String, (f64, usize)> = HashMap::new();
    for (id, t) in &nodes {
        let e = by_op.entry(labels[id].0.clone()).or_default();
        e.0 += t;
        e.1 += 1;
    }
    let mut by_op: Vec<_> = by_op.into_iter().collect();
    by_op.sort_by(|a, b| b.1.0.total_cmp(&a.1.0));
    println!("\nper op kind (mean ms per run, node count):");
    for (op, (t, n)) in by_op {
        println!("{t:8.3}  {n:4}  {op}");
    }
    Ok(())
}
