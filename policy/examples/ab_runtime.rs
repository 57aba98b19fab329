//! Interleaved A/B of the ways `Policy` can load and run one model with tract, for a noisy
//! machine: what each step of `stageact_policy::tune` and the pool handling buys.
//!
//! ```sh
//! cargo run --release -p stageact-policy --example ab_runtime -- MODEL ROUNDS RUNS VARIANT@THREADS ...
//! # e.g. policy/models/fixtures/stageact_tiny.onnx 10 25 plain@1 direct@1 tiled@1 plain@2 tiled@2 install@2 awake@2
//! ```
//!
//! Variants, each adding to the one before:
//! - `plain`: concrete inputs, `into_optimized`, a tract executor the caller dispatches to;
//! - `direct`: + `tune::direct_convs_for_few_inputs` between declutter and codegen (the stem);
//! - `tiled`: `tune::rewrite` instead (`TiledConv` for every conv it takes, the direct conv for
//!   the rest);
//! - `install`: + each run started on the pool (`ThreadPool::install`);
//! - `awake`: + `tune::with_awake_workers` inside it and the threading gate at
//!   `tune::THREADING_PANELS` (what `Policy` does);
//! - `home`: + the calling loop itself on a worker of the pool (`tune::on_home`), so a run
//!   starts there instead of being handed to the pool and waited for (what the console's
//!   inference thread does).
//!
//! A `/P` suffix (`awake@2/16`) sets tract's threading panel threshold to P for that variant's
//! runs (`multithread::set_threading_panel_threshold`; default 64, `tune::THREADING_PANELS` for
//! `awake`), and `/P:E` its element
//! threshold too (`set_threading_element_threshold`; default 32768).
//!
//! Every round runs each variant RUNS times in turn (after 10 warm-ups each), so load drift hits
//! them alike. `GAP_US=N` idles N µs after every timed run, as a control loop does between ticks.
//! Prints each variant's median and p10 over all rounds, and its largest difference
//! from the first variant's output.

use std::sync::Arc;
use std::time::Instant;

use stageact_policy::tune;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::bail;

#[derive(Clone, Copy, PartialEq, PartialOrd)]
enum Variant {
    Plain,
    Direct,
    Tiled,
    Install,
    Awake,
    Home,
}

struct Loaded {
    label: String,
    variant: Variant,
    state: TypedSimpleState,
    pool: Option<Arc<rayon::ThreadPool>>,
    panels: usize,
    elements: usize,
    times: Vec<f64>,
}

fn load(
    path: &str,
    variant: Variant,
    threads: usize,
) -> TractResult<(TypedSimpleState, Option<Arc<rayon::ThreadPool>>)> {
    let mut model = onnx().model_for_path(path)?;
    let shapes = input_shapes(path)?;
    for ix in 0..model.input_outlets()?.len() {
        let name = model.node(model.input_outlets()?[ix].node).name.clone();
        let Some((_, shape)) = shapes.iter().find(|(n, _)| *n == name) else {
            bail!("input {name}: not in the contract")
        };
        model.set_input_fact(ix, f32::fact(shape).into())?;
    }
    let mut typed = model.into_typed()?.into_decluttered()?;
    if variant == Variant::Direct {
        tune::direct_convs_for_few_inputs(&mut typed)?;
    } else if variant >= Variant::Tiled {
        tune::rewrite(&mut typed)?;
    }
    let pool = tune::kernel_pool(threads)?;
    let executor = pool.clone().map(multithread::Executor::MultiThread);
    let plan = typed.into_optimized()?.into_runnable_with_options(&RunOptions { executor, ..RunOptions::default() })?;
    Ok((plan.spawn()?, pool))
}

/// The input shapes the model's own contract declares, in its input order.
fn input_shapes(path: &str) -> TractResult<Vec<(String, Vec<usize>)>> {
    let file = stageact_policy::ModelFile::open(std::path::Path::new(path), &stageact_policy::Sidecar::Auto)
        .map_err(|e| TractError::msg(e.to_string()))?;
    Ok(file.contract.input_shapes().into_iter().map(|(n, s)| (n.to_string(), s)).collect())
}

fn run(m: &mut Loaded, inputs: &TVec<TValue>) -> TractResult<TVec<TValue>> {
    let state = &mut m.state;
    match (&m.pool, m.variant) {
        (pool, Variant::Awake | Variant::Home) => tune::run_on(pool.as_deref(), || state.run(inputs.clone())),
        (Some(pool), Variant::Install) => pool.install(|| state.run(inputs.clone())),
        _ => state.run(inputs.clone()),
    }
}

fn main() -> TractResult<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 5 {
        bail!(
            "usage: ab_runtime MODEL ROUNDS RUNS VARIANT@THREADS ... (variants: plain direct tiled install awake home)"
        );
    }
    let (path, rounds, runs): (&str, usize, usize) = (&args[1], args[2].parse()?, args[3].parse()?);
    let inputs: TVec<TValue> = input_shapes(path)?
        .iter()
        .map(|(_, shape)| {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = (0..n).map(|i| ((i * 2_654_435_761) >> 13) as u8 as f32 / 128.0 - 1.0).collect();
            Ok(Tensor::from_shape(shape, &data)?.into_tvalue())
        })
        .collect::<TractResult<_>>()?;
    let mut models = Vec::new();
    for spec in &args[4..] {
        let (spec_main, gates) = spec.split_once('/').unwrap_or((spec.as_str(), ""));
        let (name, threads) = spec_main.split_once('@').unwrap_or((spec_main, "1"));
        let default_panels = if name == "awake" || name == "home" { tune::THREADING_PANELS } else { 64 };
        let (panels, elements) = gates.split_once(':').unwrap_or((gates, "32768"));
        let panels = if panels.is_empty() { default_panels.to_string() } else { panels.to_string() };
        let variant = match name {
            "plain" => Variant::Plain,
            "direct" => Variant::Direct,
            "tiled" => Variant::Tiled,
            "install" => Variant::Install,
            "awake" => Variant::Awake,
            "home" => Variant::Home,
            other => bail!("{spec}: unknown variant {other} (plain, direct, tiled, install, awake, home)"),
        };
        let (state, pool) = load(path, variant, threads.parse()?)?;
        models.push(Loaded {
            label: spec.clone(),
            variant,
            state,
            pool,
            panels: panels.parse()?,
            elements: elements.parse()?,
            times: Vec::with_capacity(rounds * runs),
        });
    }
    // GAP_US: idle this long between timed runs, as a control loop does between its ticks
    // (the pool's workers fall asleep then, and the next run pays for waking them).
    let gap = std::time::Duration::from_micros(std::env::var("GAP_US").ok().and_then(|s| s.parse().ok()).unwrap_or(0));
    let mut first: Option<Vec<f32>> = None;
    for m in &mut models {
        let out = run(m, &inputs)?;
        let values = out[0].try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
        let diff =
            first.as_ref().map_or(0.0, |f| f.iter().zip(&values).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max));
        first.get_or_insert(values);
        println!("{:<12} max |diff| vs {}: {diff:e}", m.label, args[4]);
        for _ in 0..10 {
            run(m, &inputs)?;
        }
    }
    for _ in 0..rounds {
        for m in &mut models {
            multithread::set_threading_panel_threshold(m.panels);
            multithread::set_threading_element_threshold(m.elements);
            let home = if m.variant == Variant::Home { m.pool.clone() } else { None };
            tune::on_home(home.as_deref(), || -> TractResult<()> {
                for _ in 0..runs {
                    let t = Instant::now();
                    run(m, &inputs)?;
                    m.times.push(t.elapsed().as_secs_f64() * 1e3);
                    if !gap.is_zero() {
                        std::thread::sleep(gap);
                    }
                }
                Ok(())
            })?;
        }
    }
    for m in &mut models {
        m.times.sort_by(f64::total_cmp);
        let n = m.times.len();
        println!("{:<12} median {:.3} ms  p10 {:.3} ms", m.label, m.times[n / 2], m.times[n / 10]);
    }
    Ok(())
}
