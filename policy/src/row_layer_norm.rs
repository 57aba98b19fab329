//! Layer normalisation over the last axis with its learned scale and shift, as one tract op of
//! ours: the transformer's seven `LayerNormalization`s (each token's 128 values).
//!
//! tract detects the exported `LayerNormalization` as its `LayerNorm` op (the statistics) followed
//! by two broadcast binary ops, `· γ` and `+ β`, which its codegen fuses into an `OptBinChain`.
//! `LayerNorm` runs each row through two linalg kernels looked up per call (a sum, then a fused
//! RMS norm) and hands the rows to its thread pool; the affine part is a second pass over the
//! tensor, split over the pool again. Measured on the shipped default on an AVX2 host
//! (BENCHMARKS.md): the seven norms took 0.157 ms of a 1.72 ms run at one thread and 0.19 ms at two
//! (the wake-ups cost more than a 24- or 100-row tensor gives back). [`layer_norm_rows`] does each
//! row in three passes on one thread — the mean, the variance about it, then
//! `(x − mean) · (1 / √(var + ε)) · γ + β` — with eight running sums the compiler vectorises, built
//! for the target's baseline and, where the CPU has it, for AVX2: the same operations in the same
//! order, so the same bits on either (tested). The one `unsafe` is the call into the AVX2 build
//! after the CPU was checked for it. [`row_layer_norms`] puts [`RowLayerNorm`] where the three
//! nodes were (where tract folded an untrained γ = 1, β = 0 away, as in an export of random
//! weights, where the norm alone was). The values agree with tract's to float rounding (the sums
//! are taken in another order; tested against a double-precision reference and against tract's
//! plan).

use std::sync::Arc;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::{Add, Mul};
use tract_onnx::tract_core::ops::nn::LayerNorm;

/// Lanes the row loops are written for: one AVX register of f32, two SSE ones.
const LANES: usize = 8;

/// Normalises every `gamma.len()` values of `buf` in place: `(x − mean) / √(var + eps) · γ + β`,
/// mean and (biased) variance over the row. Runs the AVX2 build of [`layer_norm_rows_portable`]
/// where the CPU has AVX2 (the same operations in the same order, so the same bits).
pub fn layer_norm_rows(buf: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[allow(unsafe_code)]
        // SAFETY: `layer_norm_rows_avx2` only needs AVX2, which the CPU was just found to have.
        unsafe {
            layer_norm_rows_avx2(buf, gamma, beta, eps)
        };
        return;
    }
    layer_norm_rows_portable(buf, gamma, beta, eps);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn layer_norm_rows_avx2(buf: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    layer_norm_rows_portable(buf, gamma, beta, eps);
}

/// The sum of `row` as eight running sums over its whole chunks of eight, added up, then its last
/// values one by one.
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let (body, tail) = row.split_at(row.len() - row.len() % LANES);
    let mut s = [0.0f32; LANES];
    for chunk in body.chunks_exact(LANES) {
        for (s, &x) in s.iter_mut().zip(chunk) {
            *s += f(x);
        }
    }
    tail.iter().fold(s.iter().sum::<f32>(), |a, &x| a + f(x))
}

/// [`layer_norm_rows`] for any CPU, written so that the compiler vectorises it for the
/// instruction set it is compiled for (no fused multiply-adds: the same bits on every build).
#[inline(always)]
pub fn layer_norm_rows_portable(buf: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let n = gamma.len();
    if n == 0 {
        return;
    }
    assert_eq!(beta.len(), n, "γ has {n} values, β {}", beta.len());
    debug_assert!(buf.len().is_multiple_of(n), "{} values are not whole rows of {n}", buf.len());
    let inv_n = 1.0 / n as f32;
    for row in buf.chunks_exact_mut(n) {
        let mean = lane_sum(row, |x| x) * inv_n;
        let var = lane_sum(row, |x| (x - mean) * (x - mean)) * inv_n;
        let inv_std = 1.0 / (var + eps).sqrt();
        for ((x, &g), &b) in row.iter_mut().zip(gamma).zip(beta) {
            *x = (*x - mean) * inv_std * g + b;
        }
    }
}

/// tract's f32 `LayerNorm` over the last axis with the `· γ + β` that follows it, run by
/// [`layer_norm_rows`].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowLayerNorm {
    /// ε under the square root.
    pub eps: Arc<Tensor>,
    /// The scale γ, one value per position of the last axis.
    pub gamma: Arc<Tensor>,
    /// The shift β, likewise.
    pub beta: Arc<Tensor>,
}

impl Op for RowLayerNorm {
    fn name(&self) -> StaticName {
        "RowLayerNorm".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("over the last axis ({} values), eps {:?}, with γ and β", self.gamma.len(), self.eps)])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for RowLayerNorm {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext<'_>, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        ensure!(
            input.strides() == &*Tensor::natural_strides(input.shape()),
            "RowLayerNorm expects rows one after another in memory, found strides {:?} for shape {:?}",
            input.strides(),
            input.shape()
        );
        let mut output = input.into_tensor();
        let eps = self.eps.cast_to_scalar::<f32>()?;
        let gamma = self.gamma.try_as_plain_ram()?.as_slice::<f32>()?;
        let beta = self.beta.try_as_plain_ram()?.as_slice::<f32>()?;
        layer_norm_rows(output.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?, gamma, beta, eps);
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for RowLayerNorm {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1, "RowLayerNorm takes one input, found {}", inputs.len());
        let fact = inputs[0];
        let last = fact.shape.last().and_then(|d| d.to_usize().ok());
        ensure!(
            fact.datum_type == f32::datum_type() && last == Some(self.gamma.len()),
            "RowLayerNorm with {} values of γ expects f32 rows of that length, found {fact:?}",
            self.gamma.len()
        );
        Ok(tvec!(f32::fact(fact.shape.clone())))
    }

    as_op!();
}

/// For the binary op `node` of kind `B` with one input `x` and the other a constant of `n` f32
/// values along the last axis (all other axes 1): that constant, flattened.
fn last_axis_const<B: tract_onnx::tract_core::ops::binary::BinMiniOp>(
    model: &TypedModel,
    node: &TypedNode,
    x: OutletId,
    n: usize,
) -> Option<Arc<Tensor>> {
    let op = node.op_as::<TypedBinOp>()?;
    if !op.0.is::<B>() || op.1.is_some() || node.inputs.len() != 2 {
        return None;
    }
    let other = if node.inputs[0] == x { node.inputs[1] } else { node.inputs[0] };
    if !node.inputs.contains(&x) || other == x {
        return None;
    }
    let k = model.outlet_fact(other).ok()?.konst.clone()?;
    let shape = k.shape();
    let along_last = shape.last() == Some(&n) && shape[..shape.len() - 1].iter().all(|&d| d == 1);
    if k.datum_type() != f32::datum_type() || !along_last || shape.len() > model.outlet_fact(x).ok()?.rank() {
        return None;
    }
    Some(Arc::new(k.clone().into_tensor().into_shape(&[n]).ok()?))
}

/// The only reader of `outlet`, if it has exactly one and is not a model output.
fn sole_reader(model: &TypedModel, outlet: OutletId) -> TractResult<Option<&TypedNode>> {
    let [reader] = model.outlet_successors(outlet) else { return Ok(None) };
    if model.output_outlets()?.contains(&outlet) {
        return Ok(None);
    }
    Ok(Some(model.node(reader.node)))
}

/// γ, β and the outlet their `+ β` writes.
type Affine = (Arc<Tensor>, Arc<Tensor>, OutletId);

/// The `· γ` then `+ β` that follow the norm's output `normed` (constants of `n` values along the
/// last axis, each op the only reader of what it reads): γ, β and the output of the `+ β`.
fn affine_after(model: &TypedModel, normed: OutletId, n: usize) -> TractResult<Option<Affine>> {
    let Some(mul) = sole_reader(model, normed)? else { return Ok(None) };
    let Some(gamma) = last_axis_const::<Mul>(model, mul, normed, n) else { return Ok(None) };
    let scaled = OutletId::new(mul.id, 0);
    let Some(add) = sole_reader(model, scaled)? else { return Ok(None) };
    let Some(beta) = last_axis_const::<Add>(model, add, scaled, n) else { return Ok(None) };
    Ok(Some((gamma, beta, OutletId::new(add.id, 0))))
}

/// Replaces every f32 `LayerNorm` over the last axis with [`RowLayerNorm`], the `· γ` and `+ β`
/// that follow it folded in (constants along that axis, each the only reader of what it reads);
/// a norm without them gets γ = 1, β = 0. Returns how many
/// it rewired. Call it on a decluttered model, before `into_optimized`. Only on x86-64, where it
/// was measured (BENCHMARKS.md); elsewhere tract's own stays.
pub fn row_layer_norms(model: &mut TypedModel) -> TractResult<usize> {
    if !cfg!(target_arch = "x86_64") {
        return Ok(0);
    }
    let mut rewired = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(ln) = node.op_as::<LayerNorm>() else { continue };
        let x = node.inputs[0];
        let fact = model.outlet_fact(x)?;
        let Some(n) = fact.shape.last().and_then(|d| d.to_usize().ok()) else { continue };
        if fact.datum_type != f32::datum_type() || ln.axis + 1 != fact.rank() || node.inputs.len() != 1 {
            continue;
        }
        let normed = OutletId::new(id, 0);
        let (gamma, beta, out) = match affine_after(model, normed, n)? {
            Some(affine) => affine,
            // A norm whose γ = 1 and β = 0 were folded away at declutter (as in an export of
            // untrained weights): the same op with those.
            None => {
                let ones = Arc::new(Tensor::from_shape(&[n], &vec![1.0f32; n])?);
                let zeros = Arc::new(Tensor::from_shape(&[n], &vec![0.0f32; n])?);
                (ones, zeros, normed)
            }
        };
        let name = node.name.clone();
        let op = RowLayerNorm { eps: ln.eps.clone(), gamma, beta };
        let mut patch = TypedModelPatch::new(format!("row layer norm for {name}"));
        let tapped = patch.tap_model(model, x)?;
        let y = patch.wire_node(format!("{name}.row"), op, &[tapped])?[0];
        patch.shunt_outside(model, out, y)?;
        patch.apply(model)?;
        rewired += 1;
    }
    Ok(rewired)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;

    fn reference(buf: &[f32], gamma: &[f32], beta: &[f32], eps: f32) -> Vec<f32> {
        let n = gamma.len();
        let mut out = Vec::with_capacity(buf.len());
        for row in buf.chunks(n) {
            let mean = row.iter().map(|&x| f64::from(x)).sum::<f64>() / n as f64;
            let var = row.iter().map(|&x| (f64::from(x) - mean).powi(2)).sum::<f64>() / n as f64;
            let inv = 1.0 / (var + f64::from(eps)).sqrt();
            out.extend(
                row.iter()
                    .zip(gamma.iter().zip(beta))
                    .map(|(&x, (&g, &b))| ((f64::from(x) - mean) * inv * f64::from(g) + f64::from(b)) as f32),
            );
        }
        out
    }

    /// Rows of every length (whole chunks of eight, a tail, fewer than eight), offset and
    /// spread, against a double-precision layer norm.
    #[test]
    fn rows_of_every_length_match_a_double_precision_layer_norm() {
        for n in (1..=40).chain([127, 128, 256]) {
            for (rows, offset, scale) in [(1, 0.0, 1.0), (5, 3.0, 0.5), (3, -20.0, 40.0)] {
                let input: Vec<f32> = values(rows * n, n as u32, scale).iter().map(|v| v + offset).collect();
                let gamma = values(n, 7, 1.5);
                let beta = values(n, 9, 0.3);
                let mut got = input.clone();
                layer_norm_rows(&mut got, &gamma, &beta, 1e-5);
                let want = reference(&input, &gamma, &beta, 1e-5);
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!((g - w).abs() <= 2e-5 + 2e-5 * w.abs(), "n {n}, value {i}: {g} against {w}");
                }
            }
        }
        // A constant row: 0 · γ + β, not NaN.
        let mut flat = [2.5f32; 16];
        layer_norm_rows(&mut flat, &[1.0; 16], &[0.25; 16], 1e-5);
        assert!(flat.iter().all(|&v| v == 0.25), "{flat:?}");
    }

    /// The AVX2 build and the portable one compute the same bits.
    #[test]
    fn every_instruction_set_gives_the_same_bits() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            for n in [1usize, 7, 8, 20, 128, 131] {
                let input = values(9 * n, 3 + n as u32, 12.0);
                let (gamma, beta) = (values(n, 1, 2.0), values(n, 2, 1.0));
                let (mut fast, mut portable) = (input.clone(), input);
                layer_norm_rows(&mut fast, &gamma, &beta, 1e-5);
                layer_norm_rows_portable(&mut portable, &gamma, &beta, 1e-5);
                assert!(fast.iter().zip(&portable).all(|(a, b)| a.to_bits() == b.to_bits()), "n {n}");
            }
            return;
        }
        eprintln!("skipped: one instruction set on this host (no AVX2), nothing to compare");
    }

    /// tract's layer norm with γ and β (as the ONNX import leaves it: `LayerNorm`, `Mul`, `Add`
    /// with rank-3 constants, β added on the left), rewired to one `RowLayerNorm`, the output
    /// kept; where the scaled value is read twice, only the norm.
    #[test]
    fn the_rewrite_folds_scale_and_shift_and_keeps_the_output() -> TractResult<()> {
        let build = |shared: bool| -> TractResult<TypedModel> {
            let mut m = TypedModel::default();
            let x = m.add_source("x", f32::fact([1, 24, 128]))?;
            let eps = tensor0(1e-5f32).into_arc_tensor();
            let ln = m.wire_node("ln", LayerNorm { axis: 2, eps }, &[x])?[0];
            let g = m.add_const("g", Tensor::from_shape(&[1, 1, 128], &values(128, 1, 2.0))?)?;
            let b = m.add_const("b", Tensor::from_shape(&[1, 1, 128], &values(128, 2, 0.5))?)?;
            let scaled = m.wire_node("mul", TypedBinOp(Box::new(Mul), None), &[ln, g])?[0];
            let y = m.wire_node("add", TypedBinOp(Box::new(Add), None), &[b, scaled])?[0];
            let outputs = if shared { vec![y, scaled] } else { vec![y] };
            m.select_output_outlets(&outputs)?;
            Ok(m)
        };
        let input = Tensor::from_shape(&[1, 24, 128], &values(24 * 128, 5, 3.0))?;
        let run = |m: &TypedModel| -> TractResult<Vec<f32>> {
            let plan = m.clone().into_optimized()?.into_runnable()?;
            let out = plan.run(tvec!(input.clone().into()))?.remove(0).into_tensor();
            Ok(out.try_as_plain_ram()?.as_slice::<f32>()?.to_vec())
        };
        let model = build(false)?;
        let want = run(&model)?;
        let mut tuned = model.clone();
        let x86 = cfg!(target_arch = "x86_64");
        assert_eq!(row_layer_norms(&mut tuned)?, usize::from(x86));
        let live = tuned.eval_order()?;
        let ops: Vec<String> = live.iter().map(|&id| tuned.node(id).op().name().to_string()).collect();
        if x86 {
            assert_eq!(ops.iter().filter(|o| *o == "RowLayerNorm").count(), 1, "{ops:?}");
            assert!(!ops.iter().any(|o| o == "LayerNorm" || o.contains("Mul") || o.contains("Add")), "{ops:?}");
        }
        let got = run(&tuned)?;
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{worst}");
        // The scaled value read twice: the norm alone is rewired (γ = 1, β = 0), the scale and shift
        // stay, and the outputs are kept.
        let shared = build(true)?;
        let want = run(&shared)?;
        let mut tuned = shared.clone();
        assert_eq!(row_layer_norms(&mut tuned)?, usize::from(x86));
        if x86 {
            let live = tuned.eval_order()?;
            let norm = live.iter().find_map(|&id| tuned.node(id).op_as::<RowLayerNorm>()).expect("a row norm");
            let gamma = norm.gamma.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
            assert!(gamma.iter().all(|&g| g == 1.0), "the norm alone");
        }
        let got = run(&tuned)?;
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{worst}");
        Ok(())
    }
}
