//! Softmax over many short rows, as one tract op of ours: the keypoint token's spatial softmax
//! (one row of a few dozen positions per feature channel) and the attention scores (one row of
//! keys per query and head).
//!
//! tract's own softmax has a whole-row kernel only on aarch64 and wasm; on x86 it runs every row
//! through three of its linalg kernels (max, exp-and-sum, scale), each with its own set-up, so a
//! row of 20 values costs about what a row of a thousand does. Measured on the shipped default on
//! an AVX2 host (BENCHMARKS.md): the four softmaxes took 0.113 ms of a 1.29 ms run, against
//! onnxruntime's 0.033. [`softmax_rows`] does each row in one pass per step (max, exp and sum,
//! scale) with an exponential written so that the compiler vectorises it (no calls, no branches,
//! no float-to-int conversion), built twice: for the target's baseline (SSE2 on x86-64) and, where
//! the CPU has it, for AVX2 — the same operations in the same order, so the same bits on either
//! (tested). The one `unsafe` is the call into the AVX2 build after the CPU was checked for it.
//! [`row_softmaxes`] puts [`RowSoftmax`] where tract's `Softmax` was.
//!
//! The exponential is Cephes' single-precision `expf` (range reduction by ln 2 in two parts, a
//! degree-5 polynomial, the power of two built in the exponent bits): within 2 ulp of `f32::exp`
//! over the softmax's domain (x − max ≤ 0), tested against it; inputs below −87 (where `f32::exp`
//! is subnormal) give e^−87 ≈ 1.6e−38, which changes no normalised value by more than that.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

/// Lanes the row loops are written for: one AVX register of f32, two SSE ones.
const LANES: usize = 8;

/// `e^x` for `x ≤ 0` (the softmax's shifted values); see the module docs for its accuracy.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 in two parts, so that n·LN2_HI is exact for the n that occur.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5·2^23 rounds to an integer in the FPU's own rounding, and leaves that integer in
    // the low bits of the sum (so no float-to-int conversion, which would not vectorise).
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n in the exponent field; n is in −126 ..= 0 here.
    let n_bits = t.to_bits().wrapping_sub(ROUND.to_bits());
    y * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

/// Softmax of every `row_len` values of `buf` in place (`buf.len()` a multiple of `row_len`).
/// Runs the AVX2 build of [`softmax_rows_portable`] where the CPU has AVX2 (the same
/// operations in the same order, so the same bits, 8 lanes at a time instead of SSE's 4).
pub fn softmax_rows(buf: &mut [f32], row_len: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[allow(unsafe_code)]
        // SAFETY: `softmax_rows_avx2` only needs AVX2, which the CPU was just found to have.
        unsafe {
            softmax_rows_avx2(buf, row_len)
        };
        return;
    }
    softmax_rows_portable(buf, row_len);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn softmax_rows_avx2(buf: &mut [f32], row_len: usize) {
    softmax_rows_portable(buf, row_len);
}

/// [`softmax_rows`] for any CPU, written so that the compiler vectorises it for the instruction
/// set it is compiled for (SSE2 on a plain x86-64 build; AVX2 inlined into `softmax_rows_avx2`).
#[inline(always)]
pub fn softmax_rows_portable(buf: &mut [f32], row_len: usize) {
    if row_len == 0 {
        return;
    }
    debug_assert!(buf.len().is_multiple_of(row_len), "{} values are not whole rows of {row_len}", buf.len());
    for row in buf.chunks_exact_mut(row_len) {
        let (body, tail) = row.split_at_mut(row_len - row_len % LANES);
        let mut m = [f32::NEG_INFINITY; LANES];
        for chunk in body.chunks_exact(LANES) {
            for (m, &x) in m.iter_mut().zip(chunk) {
                *m = if x > *m { x } else { *m };
            }
        }
        let max = tail.iter().chain(&m).fold(f32::NEG_INFINITY, |a, &x| if x > a { x } else { a });
        let mut s = [0.0f32; LANES];
        for chunk in body.chunks_exact_mut(LANES) {
            for (s, x) in s.iter_mut().zip(chunk) {
                *x = exp_nonpositive(*x - max);
                *s += *x;
            }
        }
        let mut sum: f32 = s.iter().sum();
        for x in tail.iter_mut() {
            *x = exp_nonpositive(*x - max);
            sum += *x;
        }
        let inv = 1.0 / sum;
        for x in row.iter_mut() {
            *x *= inv;
        }
    }
}

/// tract's f32 `Softmax` over trailing axes, run by [`softmax_rows`].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowSoftmax {
    /// How many trailing axes a row spans.
    pub trailing_axes: usize,
}

impl RowSoftmax {
    fn row_len(&self, shape: &[usize]) -> usize {
        shape[shape.len() - self.trailing_axes..].iter().product()
    }
}

impl Op for RowSoftmax {
    fn name(&self) -> StaticName {
        "RowSoftmax".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("over the last {} axes", self.trailing_axes)])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for RowSoftmax {
    op_out_of_plan!();

    fn eval(&self, ctx: &EvalContext<'_>, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        if input.strides() != &*Tensor::natural_strides(input.shape()) {
            // Not one row after another in memory: tract's own softmax walks any layout.
            let rank = input.rank();
            let axes = (rank - self.trailing_axes..rank).collect();
            return Softmax::new(axes, None, SoftmaxKind::Softmax).eval(ctx, tvec!(input));
        }
        let mut output = input.into_tensor();
        let row_len = self.row_len(output.shape());
        softmax_rows(output.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?, row_len);
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for RowSoftmax {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1, "RowSoftmax takes one input, found {}", inputs.len());
        let fact = inputs[0];
        ensure!(
            fact.datum_type == f32::datum_type() && fact.rank() >= self.trailing_axes && self.trailing_axes > 0,
            "RowSoftmax over {} trailing axes expects f32 of at least that rank, found {fact:?}",
            self.trailing_axes
        );
        Ok(tvec!(f32::fact(fact.shape.clone())))
    }

    as_op!();
}

/// Replaces every f32 `Softmax` over trailing axes with [`RowSoftmax`]. Returns how many nodes it
/// rewired. Call it on a decluttered model, before `into_optimized`. Not on aarch64 (nor wasm),
/// where tract has a whole-row kernel of its own.
pub fn row_softmaxes(model: &mut TypedModel) -> TractResult<usize> {
    if !cfg!(target_arch = "x86_64") {
        return Ok(0);
    }
    let mut rewired = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(sm) = node.op_as::<Softmax>() else { continue };
        let fact = model.outlet_fact(node.inputs[0])?;
        let rank = fact.rank();
        let mut axes = sm.axes.to_vec();
        axes.sort_unstable();
        let trailing = !axes.is_empty() && axes.iter().enumerate().all(|(i, &a)| a + axes.len() == rank + i);
        if sm.kind != SoftmaxKind::Softmax
            || sm.quant_output_dt.is_some()
            || fact.datum_type != f32::datum_type()
            || !trailing
        {
            continue;
        }
        let op = RowSoftmax { trailing_axes: axes.len() };
        let (name, x) = (node.name.clone(), node.inputs[0]);
        let patch =
            TypedModelPatch::replace_single_op(model, node, &[x], op)?.with_context(format!("row softmax for {name}"));
        patch.apply(model)?;
        rewired += 1;
    }
    Ok(rewired)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(buf: &[f32], row_len: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(buf.len());
        for row in buf.chunks(row_len) {
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
            let exps: Vec<f64> = row.iter().map(|&x| (x as f64 - max).exp()).collect();
            let sum: f64 = exps.iter().sum();
            out.extend(exps.iter().map(|e| (e / sum) as f32));
        }
        out
    }

    fn values(n: usize, salt: u32, scale: f32) -> Vec<f32> {
        (0..n as u32)
            .map(|i| {
                let h = (i.wrapping_mul(2_654_435_761) ^ salt.wrapping_mul(40_503)).rotate_left(13);
                ((h % 20_001) as f32 / 10_000.0 - 1.0) * scale
            })
            .collect()
    }

    #[test]
    fn the_exponential_is_within_two_ulp_of_libm_on_the_softmax_domain() {
        let mut worst = 0u32;
        let mut x = 0.0f32;
        while x > -87.0 {
            let (got, want) = (exp_nonpositive(x), x.exp());
            worst = worst.max(got.to_bits().abs_diff(want.to_bits()));
            x -= 0.000_731;
        }
        assert!(worst <= 2, "{worst} ulp");
        // Below the clamp: tiny and positive, never 0/0 or a negative.
        let tiny = exp_nonpositive(f32::NEG_INFINITY);
        assert!(tiny > 0.0 && tiny < 1e-37, "{tiny}");
    }

    #[test]
    fn rows_of_every_length_match_a_double_precision_softmax() {
        for row_len in (1..=70).chain([128, 301]) {
            for (rows, scale) in [(1, 1.0), (7, 8.0), (3, 40.0)] {
                let input = values(rows * row_len, row_len as u32, scale);
                let mut got = input.clone();
                softmax_rows(&mut got, row_len);
                let want = reference(&input, row_len);
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!((g - w).abs() <= 1e-6 + 1e-5 * w, "row_len {row_len}, value {i}: {g} against {w}");
                }
                for row in got.chunks(row_len) {
                    let sum: f32 = row.iter().sum();
                    assert!((sum - 1.0).abs() < 1e-5, "row_len {row_len}: sums to {sum}");
                }
            }
        }
    }

    /// The AVX2 build and the portable one compute the same bits (no fused multiply-adds, the same
    /// order of operations), so a result does not depend on the CPU it ran on.
    #[test]
    fn every_instruction_set_gives_the_same_bits() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            for row_len in [1, 7, 8, 20, 64, 67] {
                let input = values(9 * row_len, 3 + row_len as u32, 12.0);
                let (mut fast, mut portable) = (input.clone(), input);
                softmax_rows(&mut fast, row_len);
                softmax_rows_portable(&mut portable, row_len);
                assert!(fast.iter().zip(&portable).all(|(a, b)| a.to_bits() == b.to_bits()), "row_len {row_len}");
            }
            return;
        }
        eprintln!("skipped: one instruction set on this host (no AVX2), nothing to compare");
    }

    #[test]
    fn keys_masked_with_minus_infinity_get_no_weight() {
        let mut row = [0.5, f32::NEG_INFINITY, 1.5, f32::NEG_INFINITY, -0.5, 2.0, f32::NEG_INFINITY, 0.0, 1.0];
        let input = row;
        softmax_rows(&mut row, 9);
        let kept: Vec<f32> = input.iter().copied().filter(|x| x.is_finite()).collect();
        let want = reference(&kept, kept.len());
        let got: Vec<f32> = row.iter().zip(&input).filter(|(_, x)| x.is_finite()).map(|(g, _)| *g).collect();
        assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-6), "{got:?} against {want:?}");
        assert!(row.iter().zip(&input).filter(|(_, x)| !x.is_finite()).all(|(g, _)| *g < 1e-37));
    }

    /// A graph with tract's softmax over the last axis and over the last two, rewired.
    #[test]
    fn the_rewrite_replaces_trailing_softmaxes_and_keeps_the_output() -> TractResult<()> {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact([2, 3, 5, 20]))?;
        let last = model.wire_node("last", Softmax::new(tvec![3], None, SoftmaxKind::Softmax), &[x])?[0];
        let two = model.wire_node("two", Softmax::new(tvec![2, 3], None, SoftmaxKind::Softmax), &[last])?[0];
        // Not trailing: left with tract.
        let inner = model.wire_node("inner", Softmax::new(tvec![1], None, SoftmaxKind::Softmax), &[two])?[0];
        model.select_output_outlets(&[inner])?;
        let input = Tensor::from_shape(&[2, 3, 5, 20], &values(600, 9, 6.0))?;
        let run = |m: &TypedModel| -> TractResult<Tensor> {
            let plan = m.clone().into_optimized()?.into_runnable()?;
            Ok(plan.run(tvec!(input.clone().into()))?.remove(0).into_tensor())
        };
        let want = run(&model)?;
        let mut tuned = model.clone();
        assert_eq!(row_softmaxes(&mut tuned)?, if cfg!(target_arch = "x86_64") { 2 } else { 0 });
        let names: Vec<String> = tuned.nodes().iter().map(|n| n.op().name().to_string()).collect();
        if cfg!(target_arch = "x86_64") {
            assert_eq!(names.iter().filter(|n| *n == "RowSoftmax").count(), 2, "{names:?}");
            assert_eq!(names.iter().filter(|n| *n == "Softmax").count(), 1, "{names:?}");
        }
        let got = run(&tuned)?;
        let (g, w) =
            (got.try_as_plain_ram()?.as_slice::<f32>()?.to_vec(), want.try_as_plain_ram()?.as_slice::<f32>()?.to_vec());
        let worst = g.iter().zip(&w).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "{worst}");
        Ok(())
    }
}
