//! Kernel choices made at load, between tract's declutter and its codegen, where tract's own
//! cost model picks a slow path for the small networks a 30 Hz policy uses.
//!
//! [`rewrite`] is what `Policy::load` applies (unless [`crate::LoadOptions::rewrites`] is off, so
//! a user can A/B it with `stageact model bench --no-rewrites`): [`tiled_convs`] runs the image
//! backbone's convolutions as [`TiledConv`], a direct AVX-512 (or AVX2) convolution with the
//! following Relu folded in, and [`direct_convs_for_few_inputs`] runs what it left with few inputs
//! per output point (a 3-channel stem on a host with neither) as tract's `DirectSpatialConv`, and
//! on x86 [`row_softmaxes`] runs every softmax over trailing axes as
//! [`crate::row_softmax::RowSoftmax`] (tract has a whole-row softmax kernel only on aarch64), and
//! [`row_layer_norms`] every layer norm with its scale and shift as one
//! [`crate::row_layer_norm::RowLayerNorm`] (tract's norm, then a second pass for the affine part,
//! each split over the pool), and [`plane_max_pools`] every 2-D max pool (a ResNet backbone's,
//! after its stem) as [`crate::plane_max_pool::PlaneMaxPool`] (row maxima instead of tract's
//! per-point window walk), and [`plane_downsamples`] every `Downsample` (a strided 1 × 1 conv's,
//! once decluttered) as [`crate::plane_downsample::PlaneDownsample`] (slice copies, split over the
//! pool). All are exact up to float rounding (the pool and the downsample exactly). The pool side:
//! [`kernel_pool`] builds the kernels' pool (and lowers tract's threading gate for it), [`run_on`]
//! starts a run on it with the other workers awake ([`with_awake_workers`]).
//!
//! Why, measured on the bundled model (BENCHMARKS.md): tract lowers every convolution to a
//! matrix product over an im2col operand it gathers on the fly (plus a Pad node), which on the
//! project's AVX-512 VM reaches 20–30 GMAC/s for a 3×3 conv over 32–128 channels and a tenth of
//! its usual speed for a 3-channel stem (`k` = 27, gathered 3 columns at a time); onnxruntime's
//! direct NCHWc convolutions run the same layers at 40–50 GMAC/s. tract's own direct convolution
//! suits the stem but is only taken for output rows of ≥ 128 points (a 160-wide input at stride 2
//! gives 80), and is slower than im2col for the wider layers.
//!
//! What it gives: every f32 conv [`TiledConv`] takes (one group, batch 1, stride 1 or 2 along W,
//! output channels a multiple of 16, constant weights) is rewired to it; on the 120×160 reference
//! network all four are, and the whole network runs about 25 % faster than with tract's
//! convolutions (one thread). On a CPU without AVX-512 (most Intel laptops) the same kernel runs on
//! AVX2 + FMA (16 channels × up to 6 points; about 20 % off the run, emulated). Without either
//! (aarch64), the convs stay with tract, and a first conv with ≤ 64 inputs per output point
//! ([`MAX_DIRECT_K`]) is rewired to tract's own direct convolution instead (a filter along W, which
//! tract only takes for output rows ≥ 128 points). `LoadOptions::rewrites = false` / `model bench
//! --no-rewrites` turns both off for an A/B; `STAGEACT_TILED_ISA=avx2|off` caps `TiledConv` alone,
//! `STAGEACT_TILED_LAYOUT=planar` keeps its padded inputs planar (same bits, the old reads),
//! `STAGEACT_TILED_GROUP=N` sweeps N channel pairs together (default: as many as have their
//! weights in 192 KB; same bits).
//! [`TiledConv`] holds the crate's unsafe code (SIMD intrinsics and the tile's pointer
//! arithmetic), confined to its module and tested against a direct convolution over odd shapes;
//! results agree with tract's to float rounding, and the golden tests run through it. The only
//! other `unsafe` is `row_softmax`'s and `row_layer_norm`'s calls into their AVX2 builds once the
//! CPU has been checked for AVX2. All three are tract ops of ours (tract's `TypedOp`/`EvalOp`
//! traits, no fork of tract).

use std::sync::Arc;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::KernelFormat;
use tract_onnx::tract_core::ops::cnn::conv::{Conv, DirectSpatialConv};
use tract_onnx::tract_core::ops::cnn::wire_reshape_bias_for_bin;
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::DataFormat;

use crate::plane_downsample::plane_downsamples;
use crate::plane_max_pool::plane_max_pools;
use crate::row_layer_norm::row_layer_norms;
use crate::row_softmax::row_softmaxes;
use crate::tiled_conv::{Geometry, TiledConv};

/// The most inputs per output point (input channels × kernel taps) a convolution may have to be
/// run directly; tract's own limit for its direct convolution. Past it im2col's matrix product
/// reuses each load over more output channels, which `convs 2–4` of the bundled model confirm
/// (the direct form is slower for them).
pub const MAX_DIRECT_K: usize = 64;

/// Runs every f32 2-D convolution with at most [`MAX_DIRECT_K`] inputs per output point as
/// tract's `DirectSpatialConv`, whatever its output row length. Returns how many nodes it
/// rewired. Call it on a decluttered model, before `into_optimized`.
///
/// Eligible: one group, NCHW, f32, concrete input shape, at least two kernel taps, a stride along
/// W of at most 2, output channels a multiple of 4, and a host with tract's `conv_w4` kernel.
pub fn direct_convs_for_few_inputs(model: &mut TypedModel) -> TractResult<usize> {
    if tract_linalg::routines::conv_w4_f32().is_none() {
        return Ok(0);
    }
    let mut rewired = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(conv) = node.op_as::<Conv>() else { continue };
        let x_fact = model.outlet_fact(node.inputs[0])?;
        let Some(x_shape) = x_fact.shape.as_concrete().map(<[usize]>::to_vec) else { continue };
        let spec = &conv.pool_spec;
        let taps: usize = spec.kernel_shape.iter().product();
        if !plain_f32_2d(conv, x_fact)
            || conv.input_channels() * taps > MAX_DIRECT_K
            || spec.stride(1) > 2
            || !conv.output_channels().is_multiple_of(4)
        {
            continue;
        }
        let (conv, name, inputs, rank) = (conv.clone(), node.name.clone(), node.inputs.clone(), x_fact.rank());
        let geometry = conv.pool_spec.compute_geo(&x_fact.shape.to_tvec())?.to_concrete(&x_shape)?.into_owned();
        let c_axis = conv.pool_spec.data_format.shape(x_shape.as_slice())?.c_axis();

        let mut patch = TypedModelPatch::new(format!("direct conv for {name}"));
        let wires = patch.taps(model, &inputs)?;
        let kernel = conv.wire_kernel_as_g_o_ihw(&mut patch, &name, wires[1])?[0];
        let bias = wire_reshape_bias_for_bin(&mut patch, &name, wires[2], rank, c_axis, conv.output_channels())?[0];
        let op = DirectSpatialConv::new(geometry.patch, geometry.input_shape, geometry.output_shape);
        let out = patch.wire_node(&name, op, &[wires[0], kernel, bias])?[0];
        patch.shunt_outside(model, OutletId::new(id, 0), out)?;
        patch.obliterate(id)?;
        patch.apply(model)?;
        rewired += 1;
    }
    Ok(rewired)
}

/// What both conv rewrites take: an f32, unquantized, one-group 2-D NCHW convolution with at
/// least two kernel taps.
fn plain_f32_2d(conv: &Conv, x_fact: &TypedFact) -> bool {
    let spec = &conv.pool_spec;
    conv.q_params.is_none()
        && x_fact.datum_type == f32::datum_type()
        && spec.data_format == DataFormat::NCHW
        && conv.group == 1
        && spec.rank() == 2
        && spec.kernel_shape.iter().product::<usize>() >= 2
}

/// The rewrites `Policy::load` applies between declutter and codegen: [`tiled_convs`], then
/// [`direct_convs_for_few_inputs`] for the convolutions the first left (all of them on a host
/// without AVX-512F or AVX2), then [`row_softmaxes`], [`row_layer_norms`], [`plane_max_pools`]
/// and [`plane_downsamples`] on x86. Returns how many nodes were rewired.
pub fn rewrite(model: &mut TypedModel) -> TractResult<usize> {
    Ok(tiled_convs(model)?
        + direct_convs_for_few_inputs(model)?
        + row_softmaxes(model)?
        + row_layer_norms(model)?
        + plane_max_pools(model)?
        + plane_downsamples(model)?)
}

/// Whether the caller runs on a worker of a rayon pool of more than one (as `Policy` runs its
/// plan with more than one thread): where the kernels of our ops split their work over the pool.
pub fn on_a_shared_pool() -> bool {
    rayon::current_thread_index().is_some() && rayon::current_num_threads() > 1
}

/// Replaces every node whose op is an `O` by the op `replacement` makes of it, on the same inputs
/// (`TypedModelPatch::replace_single_op`; a patch labelled `what` and the node's name), skipping
/// the nodes it gives `None` for. Returns how many it replaced. The loop of [`plane_max_pools`]
/// and [`plane_downsamples`], whose `replacement` says what they take.
pub(crate) fn replace_each<O: Op, N: TypedOp>(
    model: &mut TypedModel,
    what: &str,
    mut replacement: impl FnMut(&TypedModel, &TypedNode, &O) -> TractResult<Option<N>>,
) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(op) = node.op_as::<O>() else { continue };
        let Some(new) = replacement(model, node, op)? else { continue };
        let patch = TypedModelPatch::replace_single_op(model, node, &node.inputs, new)?
            .with_context(format!("{what} for {}", node.name));
        patch.apply(model)?;
        replaced += 1;
    }
    Ok(replaced)
}

/// Runs every f32 2-D convolution that [`TiledConv`] takes as one, with the Relu that follows it
/// folded in. Returns how many nodes it rewired. Call it on a decluttered model, before
/// `into_optimized`.
///
/// Eligible: what [`TiledConv::new`] takes (an AVX-512F or AVX2 host, output channels a multiple
/// of 16, a stride along W of 1 or 2), one group, NCHW, f32, batch 1, concrete input shape,
/// dilation 1, at least two kernel taps, OIHW weights and a bias that are constants of the graph. The Relu is
/// folded when it is the conv's only reader (`max(x, 0)` with a scalar constant 0).
pub fn tiled_convs(model: &mut TypedModel) -> TractResult<usize> {
    let mut rewired = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(conv) = node.op_as::<Conv>() else { continue };
        let x_fact = model.outlet_fact(node.inputs[0])?;
        let Some(&[1, c, h, w]) = x_fact.shape.as_concrete() else { continue };
        let spec = &conv.pool_spec;
        if !plain_f32_2d(conv, x_fact)
            || conv.kernel_fmt != KernelFormat::OIHW
            || spec.dilations().iter().any(|&d| d != 1)
            || node.inputs.len() != 3
        {
            continue;
        }
        let konst = |ix: usize| model.outlet_fact(node.inputs[ix]).ok().and_then(|f| f.konst.clone());
        let (Some(kernel), Some(bias)) = (konst(1), konst(2)) else { continue };
        let (oc, kh, kw) = (conv.output_channels(), spec.kernel_shape[0], spec.kernel_shape[1]);
        if kernel.shape() != [oc, c, kh, kw] || kernel.datum_type() != f32::datum_type() {
            continue;
        }
        let bias: Vec<f32> = match bias.cast_to::<f32>()?.try_as_plain_ram()?.as_slice::<f32>()? {
            [] => vec![0.0; oc],
            [b] => vec![*b; oc],
            all if all.len() == oc => all.to_vec(),
            _ => continue,
        };
        let pads = spec.computed_padding(&[h, w]);
        let geo = Geometry {
            c,
            h,
            w,
            oc,
            kh,
            kw,
            stride_h: spec.stride(0),
            stride_w: spec.stride(1),
            pad_top: pads[0].pad_before,
            pad_left: pads[1].pad_before,
            pad_bottom: pads[0].pad_after,
            pad_right: pads[1].pad_after,
        };
        if pads[0].convoluted != geo.ho() || pads[1].convoluted != geo.wo() {
            continue; // A padding convention the geometry does not describe.
        }
        let relu = relu_after(model, id);
        let weights = kernel.try_as_plain_ram()?.as_slice::<f32>()?;
        let Some(op) = TiledConv::new(geo, weights, &bias, relu.is_some()) else { continue };
        let (name, x) = (node.name.clone(), node.inputs[0]);
        let mut patch = TypedModelPatch::new(format!("tiled conv for {name}"));
        let tap = patch.tap_model(model, x)?;
        let out = patch.wire_node(&name, op, &[tap])?[0];
        // With the Relu fused, the conv's output is the Relu's.
        let replaced = relu.unwrap_or(id);
        patch.shunt_outside(model, OutletId::new(replaced, 0), out)?;
        patch.obliterate(id)?;
        patch.obliterate(replaced)?;
        patch.apply(model)?;
        rewired += 1;
    }
    Ok(rewired)
}

/// The Relu node (`max(x, 0)` once decluttered) that is the only reader of node `id`'s output, if
/// there is one: [`tiled_convs`] folds it into the conv.
fn relu_after(model: &TypedModel, id: usize) -> Option<usize> {
    let outlet = OutletId::new(id, 0);
    let [next] = model.outlet_successors(outlet) else { return None };
    if model.output_outlets().ok()?.contains(&outlet) {
        return None;
    }
    let node = model.node(next.node);
    node.op_as::<TypedBinOp>().filter(|op| op.0.is::<Max>() && node.inputs.len() == 2)?;
    let other = node.inputs.iter().find(|o| **o != outlet)?;
    let zero = model.outlet_fact(*other).ok()?.konst.clone()?.cast_to::<f32>().ok()?.into_owned();
    (zero.try_as_plain_ram().ok()?.as_slice::<f32>().ok()? == [0.0]).then_some(next.node)
}

/// The matmul size, in kernel tiles (panels), from which tract splits a matmul over the pool, set
/// by [`kernel_pool`] (tract's default is 64).
///
/// tract's default prices a wake of a sleeping worker; with the workers kept awake by
/// [`with_awake_workers`] a split costs a steal, and the transformer's 83–100-row matmuls
/// are worth splitting too: the bundled model at 2 threads runs 7 % faster with 16 (8 and 32
/// are within noise of 16, 256 is 30 % slower; BENCHMARKS.md).
pub const THREADING_PANELS: usize = 16;

/// The kernels' pool for `threads` > 1 (workers named `policy-N`), `None` for one thread.
///
/// Building one sets tract's threading gate to [`THREADING_PANELS`]. The gate is process-wide in
/// tract, so it applies to every pooled tract plan in the process; single-threaded plans never
/// read it.
pub fn kernel_pool(threads: usize) -> Result<Option<Arc<rayon::ThreadPool>>, rayon::ThreadPoolBuildError> {
    if threads <= 1 {
        return Ok(None);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("policy-{i}")).build()?;
    multithread::set_threading_panel_threshold(THREADING_PANELS);
    Ok(Some(Arc::new(pool)))
}

/// Runs one inference as `Policy::infer` does: started on `pool` with its other workers awake
/// ([`with_awake_workers`]), or on the caller when there is no pool.
pub fn run_on<R: Send>(pool: Option<&rayon::ThreadPool>, run: impl FnOnce() -> R + Send) -> R {
    match pool {
        Some(pool) => pool.install(|| with_awake_workers(run)),
        None => run(),
    }
}

/// Runs `body` on a worker of `pool` (the caller waits for it), or on the caller when there is
/// no pool: a thread that runs inference after inference lives there, so that each
/// [`run_on`] starts on the spot instead of handing the run to the pool and sleeping until it
/// is done — two wake-ups a run (a worker's, then the caller's), which at 30 Hz, when the
/// pool has gone to sleep between runs, cost more than the second thread saves (BENCHMARKS.md,
/// "On an AVX2 host: … a run's thread inside its pool"). The worker that `body` occupies is one
/// of the pool's: a run splits with the others.
pub fn on_home<R: Send>(pool: Option<&rayon::ThreadPool>, body: impl FnOnce() -> R + Send) -> R {
    match pool {
        Some(pool) => pool.install(body),
        None => body(),
    }
}

/// Where a thread that runs a policy's inferences should live: a handle on the policy's kernel
/// pool (none at one thread), from `Policy::home`. [`Home::run`] is [`on_home`].
#[derive(Debug, Clone, Default)]
pub struct Home(Option<Arc<rayon::ThreadPool>>);

impl Home {
    /// The handle for `pool`.
    pub fn new(pool: Option<Arc<rayon::ThreadPool>>) -> Home {
        Home(pool)
    }

    /// Runs `body` on a worker of the pool (the caller waits), or on the caller without one.
    pub fn run<R: Send>(&self, body: impl FnOnce() -> R + Send) -> R {
        on_home(self.0.as_deref(), body)
    }
}

/// Runs `run` (one inference, started on a worker of the kernels' pool by `install`) while the
/// pool's other workers stay awake for it.
///
/// Two costs of tract's per-node dispatch are avoided this way (measured on the bundled model at
/// 2 threads, 0.5 ms each of a 4–5 ms run; BENCHMARKS.md). Started from outside the pool, every
/// parallel node would wake a worker and park the caller; run on a worker, the kernels' parallel
/// loops split with the other workers by stealing. And a worker that found no work for a moment
/// goes to sleep, so the next parallel node waits for the OS (on a VM, for a vCPU) to wake it;
/// here each other worker runs a job that keeps taking the run's pending work
/// (`rayon::yield_now`) and spins between pieces until the run ends, as onnxruntime's intra-op
/// pool spins. The spinning lasts for one run only: the workers sleep between runs and take no
/// time from the control loop then.
///
/// Outside a pool (no current rayon worker) it just calls `run`.
pub fn with_awake_workers<R: Send>(run: impl FnOnce() -> R + Send) -> R {
    use std::sync::atomic::{AtomicBool, Ordering};
    let Some(runner) = rayon::current_thread_index() else { return run() };
    let done = AtomicBool::new(false);
    rayon::scope(|scope| {
        for _ in 1..rayon::current_num_threads() {
            scope.spawn(|_| {
                // The runner may pop this job itself while it waits inside a parallel loop;
                // spinning there would wait for the end of the run it is part of.
                if rayon::current_thread_index() == Some(runner) {
                    return;
                }
                while !done.load(Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        let out = run();
        done.store(true, Ordering::Release);
        out
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::row_layer_norm::RowLayerNorm;
    use crate::row_softmax::RowSoftmax;
    use rayon::prelude::*;
    use tract_onnx::tract_core::ops::nn::{LayerNorm, Softmax};

    /// Runs with nested parallel loops finish, give the serial result, and leave no spinner
    /// behind (the next run would hang on a busy pool otherwise), at 2 and 3 workers and
    /// outside any pool.
    #[test]
    fn awake_workers_runs_finish_with_the_serial_result() {
        let work = || {
            (0..4096u64).into_par_iter().map(|i| (0..64u64).into_par_iter().map(|j| i ^ j).sum::<u64>()).sum::<u64>()
        };
        let serial: u64 = (0..4096u64).map(|i| (0..64u64).map(|j| i ^ j).sum::<u64>()).sum();
        for threads in [2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            for _ in 0..200 {
                assert_eq!(pool.install(|| with_awake_workers(work)), serial);
            }
        }
        assert_eq!(with_awake_workers(|| 7), 7);
    }

    /// The bundled model, concrete inputs, decluttered: what `Policy::load` rewrites.
    fn bundled_decluttered() -> TypedModel {
        let mut model = onnx().model_for_path(crate::fixtures_dir().join("stageact_tiny.onnx")).unwrap();
        for (ix, shape) in [[1usize, 3, 120, 160].as_slice(), &[1, 29], &[1, 5]].into_iter().enumerate() {
            model.set_input_fact(ix, f32::fact(shape).into()).unwrap();
        }
        model.into_typed().unwrap().into_decluttered().unwrap()
    }

    /// The largest difference between the chunk of `tuned` and that of the plain plan.
    fn max_diff_from_plain(tuned: TypedModel) -> f32 {
        let inputs: TVec<TValue> = [vec![1usize, 3, 120, 160], vec![1, 29], vec![1, 5]]
            .iter()
            .map(|shape| {
                let n: usize = shape.iter().product();
                let data: Vec<f32> = (0..n).map(|i| ((i * 2_654_435_761) >> 13) as u8 as f32 / 128.0 - 1.0).collect();
                Tensor::from_shape(shape, &data).unwrap().into_tvalue()
            })
            .collect();
        let run = |m: TypedModel| -> Vec<f32> {
            let out = m.into_optimized().unwrap().into_runnable().unwrap().run(inputs.clone()).unwrap();
            out[0].try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec()
        };
        let (a, b) = (run(bundled_decluttered()), run(tuned));
        a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max)
    }

    /// The bundled model's first conv (3 → 32, 3×3, stride 2) is rewired and nothing else; the
    /// rewritten model computes the same chunk within float rounding.
    #[test]
    fn rewires_the_three_channel_stem_only_and_keeps_the_output() {
        if tract_linalg::routines::conv_w4_f32().is_none() {
            // tract has this kernel on every x86-64 CPU with AVX2+FMA (all our CI machines): there
            // its absence is a failure, not a skip. Elsewhere say that nothing was checked.
            #[cfg(target_arch = "x86_64")]
            assert!(
                !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")),
                "tract's direct conv kernel is missing on an AVX2+FMA x86-64 host"
            );
            eprintln!("skipped: no direct conv kernel in tract on this host; nothing to rewire");
            return;
        }
        let mut tuned = bundled_decluttered();
        assert_eq!(direct_convs_for_few_inputs(&mut tuned).unwrap(), 1);
        assert_eq!(tuned.nodes().iter().filter(|n| n.op_is::<DirectSpatialConv>()).count(), 1);
        assert_eq!(tuned.nodes().iter().filter(|n| n.op_is::<Conv>()).count(), 3, "convs 2-4 keep im2col");
        let worst = max_diff_from_plain(tuned);
        assert!(worst < 1e-4, "rewired model differs by {worst}");
    }

    /// `rewrite` on the bundled model: where `TiledConv` has an instruction set, all four
    /// backbone convs become one with their Relus folded in (no `Conv` and no `max` left in the
    /// backbone); elsewhere the stem becomes the direct conv. On x86 every softmax (the keypoint
    /// token's and the attention's) becomes a `RowSoftmax`, and every layer norm with its scale and
    /// shift a `RowLayerNorm`. Either way the chunk matches the plain plan's.
    #[test]
    fn rewrite_tiles_the_backbone_and_keeps_the_output() {
        let mut tuned = bundled_decluttered();
        let softmaxes = tuned.nodes().iter().filter(|n| n.op_is::<Softmax>()).count();
        let attention = tuned.nodes().iter().filter(|n| n.op_is::<Softmax>() && n.name.contains("attn")).count();
        assert!(softmaxes >= 2, "the keypoint token's softmax and at least one attention's, found {softmaxes}");
        let norms = tuned.nodes().iter().filter(|n| n.op_is::<LayerNorm>()).count();
        assert!(norms >= 3, "the encoder's and decoder's layer norms, found {norms}");
        let rewired = rewrite(&mut tuned).unwrap();
        // The nodes still in use (a padded softmax's replacement leaves the old nodes unwired).
        let live = tuned.eval_order().unwrap();
        let count = |pred: &dyn Fn(&TypedNode) -> bool| live.iter().filter(|&&id| pred(tuned.node(id))).count();
        let row_softmaxes = if cfg!(target_arch = "x86_64") { softmaxes } else { 0 };
        assert_eq!(count(&|n| n.op_is::<RowSoftmax>()), row_softmaxes);
        assert_eq!(count(&|n| n.op_is::<Softmax>()), softmaxes - row_softmaxes);
        // Every attention softmax (padded by the export) runs on its unpadded scores.
        let unpadded = count(&|n| n.op_as::<RowSoftmax>().is_some_and(|r| r.padded_len.is_some()));
        let want = if cfg!(target_arch = "x86_64") { attention } else { 0 };
        assert!(attention >= 1, "the fixture's attention softmaxes");
        assert_eq!(unpadded, want, "attention softmaxes without their padding");
        // Every layer norm, its scale and shift folded in.
        let row_norms = if cfg!(target_arch = "x86_64") { norms } else { 0 };
        assert_eq!(count(&|n| n.op_is::<RowLayerNorm>()), row_norms);
        assert_eq!(count(&|n| n.op_is::<LayerNorm>()), norms - row_norms);
        if crate::tiled_conv::Isa::detect().is_some() {
            assert_eq!(rewired, 4 + row_softmaxes + row_norms);
            assert_eq!(count(&|n| n.op_is::<TiledConv>()), 4);
            assert_eq!(count(&|n| n.op_is::<Conv>()), 0);
            let relus =
                count(&|n| n.name.starts_with("/backbone") && n.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<Max>()));
            assert_eq!(relus, 0, "every backbone Relu folded into its conv");
        } else if tract_linalg::routines::conv_w4_f32().is_some() {
            assert_eq!(count(&|n| n.op_is::<DirectSpatialConv>()), 1);
        }
        let worst = max_diff_from_plain(tuned);
        assert!(worst < 1e-4, "rewritten model differs by {worst}");
    }
}
