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
//! [`row_softmaxes`] puts [`RowSoftmax`] where tract's `Softmax` was. Where the exported attention
//! padded its scores with −∞ keys for tract's own softmax (`Attention` in
//! `policy/train/stageact/model.py`: a concatenation before the softmax, a slice after it), the
//! row softmax runs on the unpadded scores and the concatenation and slice drop out; it sums each
//! row in the padded row's order, the padding's e^−∞ included, so the weights keep their bits
//! (tested for every row length against several paddings).
//!
//! The exponential is Cephes' single-precision `expf` (range reduction by ln 2 in two parts, a
//! degree-5 polynomial, the power of two built in the exponent bits): within 2 ulp of `f32::exp`
//! over the softmax's domain (x − max ≤ 0), tested against it; inputs below −87 (where `f32::exp`
//! is subnormal) give e^−87 ≈ 1.6e−38, which changes no normalised value by more than that.
//!
//! A softmax of at least [`SPLIT_MIN_VALUES`] values run on a pool of more than one worker (as
//! `Policy` runs its plan) splits its rows over the pool: LeRobot's full-size ACT's attention, 8
//! × 303 rows of 303, took 0.48 ms a layer at one thread and at two alike (BENCHMARKS.md, "On an
//! AVX-512 host"). Rows are independent, so the bits do not depend on the split (tested).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{Slice, TypedConcat};
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

/// Lanes the row loops are written for: one AVX register of f32, two SSE ones.
const LANES: usize = 8;

/// The fewest values a softmax splits its rows over the pool for: below it, waking the second
/// worker costs about what it saves (the shipped default's attention, 8 × 83 × 83 values, about
/// 5 µs a softmax, stays on one thread; the full-size ACT's, 8 × 303 × 303, splits).
pub const SPLIT_MIN_VALUES: usize = 1 << 17;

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
    softmax_rows_padded(buf, row_len, row_len);
}

/// [`softmax_rows`] of rows padded with −∞ to `padded_len` values, without the padding: each
/// row of `row_len` values in `buf` gets the first `row_len` values of the softmax of itself
/// followed by `padded_len − row_len` times −∞, bit for bit (the sums are taken in the padded
/// row's order, the padding's e^−∞ included).
pub fn softmax_rows_padded(buf: &mut [f32], row_len: usize, padded_len: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[allow(unsafe_code)]
        // SAFETY: `softmax_rows_avx2` only needs AVX2, which the CPU was just found to have.
        unsafe {
            softmax_rows_avx2(buf, row_len, padded_len)
        };
        return;
    }
    softmax_rows_portable(buf, row_len, padded_len);
}

/// [`softmax_rows_padded`], its rows split in one run of whole rows per worker when called on a
/// worker of a pool of more than one and `buf` holds at least [`SPLIT_MIN_VALUES`] values.
pub fn softmax_rows_pooled(buf: &mut [f32], row_len: usize, padded_len: usize) {
    if row_len == 0 || buf.len() < SPLIT_MIN_VALUES || !crate::tune::on_a_shared_pool() {
        softmax_rows_padded(buf, row_len, padded_len);
        return;
    }
    use rayon::prelude::*;
    let rows_each = (buf.len() / row_len).div_ceil(rayon::current_num_threads());
    buf.par_chunks_mut(rows_each * row_len).for_each(|rows| softmax_rows_padded(rows, row_len, padded_len));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn softmax_rows_avx2(buf: &mut [f32], row_len: usize, padded_len: usize) {
    softmax_rows_portable(buf, row_len, padded_len);
}

/// [`softmax_rows_padded`] for any CPU, written so that the compiler vectorises it for the
/// instruction set it is compiled for (SSE2 on a plain x86-64 build; AVX2 inlined into
/// `softmax_rows_avx2`). The row's sum is taken as eight running sums (one AVX register) over
/// the padded row's whole chunks of eight, added up, then its last values one by one. The
/// exponentials of the whole chunks are one loop and their sums another: written as one loop,
/// the AVX2 build ran the exponential a lane at a time (2.6× slower on rows of 302, LeRobot's
/// full-size ACT's attention).
#[inline(always)]
pub fn softmax_rows_portable(buf: &mut [f32], row_len: usize, padded_len: usize) {
    if row_len == 0 {
        return;
    }
    debug_assert!(buf.len().is_multiple_of(row_len), "{} values are not whole rows of {row_len}", buf.len());
    let padded_len = padded_len.max(row_len);
    // The padded row: whole chunks up to `padded_body`, then its tail.
    let padded_body = padded_len - padded_len % LANES;
    // The row's values in whole chunks of the padded row; the rest of the row follows them.
    let whole = row_len.min(padded_body) / LANES * LANES;
    // What the padded row's exponential gives a −∞ (its clamp: e^−87, not 0).
    let pad = exp_nonpositive(f32::NEG_INFINITY);
    for row in buf.chunks_exact_mut(row_len) {
        let (body, tail) = row.split_at(row_len - row_len % LANES);
        let mut m = [f32::NEG_INFINITY; LANES];
        for chunk in body.chunks_exact(LANES) {
            for (m, &x) in m.iter_mut().zip(chunk) {
                *m = if x > *m { x } else { *m };
            }
        }
        let max = tail.iter().chain(&m).fold(f32::NEG_INFINITY, |a, &x| if x > a { x } else { a });
        let (body, rest) = row.split_at_mut(whole);
        // The exponentials, then their sums: two simple loops the compiler vectorises (the one
        // loop doing both it did not, on AVX2); the same values and the same order of sums.
        for x in body.iter_mut() {
            *x = exp_nonpositive(*x - max);
        }
        let mut s = [0.0f32; LANES];
        for chunk in body.chunks_exact(LANES) {
            for (s, x) in s.iter_mut().zip(chunk) {
                *s += *x;
            }
        }
        // Past the row's whole chunks: its last values, then the padding, in the padded order.
        let mut rest = rest.iter_mut();
        let mut next = || match rest.next() {
            Some(x) => {
                *x = exp_nonpositive(*x - max);
                *x
            }
            None => pad,
        };
        let mut pad_chunks = (padded_body - whole) / LANES;
        if pad_chunks > 0 && whole < row_len {
            // The chunk the row ends in.
            for s in s.iter_mut() {
                *s += next();
            }
            pad_chunks -= 1;
        }
        for _ in 0..pad_chunks {
            for s in s.iter_mut() {
                *s += pad;
            }
        }
        let mut sum: f32 = s.iter().sum();
        for _ in padded_body..padded_len {
            sum += next();
        }
        let inv = 1.0 / sum;
        for x in row.iter_mut() {
            *x *= inv;
        }
    }
}

/// tract's f32 `Softmax` over trailing axes, run by [`softmax_rows_padded`].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowSoftmax {
    /// How many trailing axes a row spans.
    pub trailing_axes: usize,
    /// Where the row stands for the first values of a row padded with −∞ to this many (the
    /// exported attention's padding, taken out by [`row_softmaxes`]); `None`: the row itself.
    pub padded_len: Option<usize>,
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
        Ok(vec![match self.padded_len {
            Some(p) => format!("over the last {} axes, as padded with −∞ to {p}", self.trailing_axes),
            None => format!("over the last {} axes", self.trailing_axes),
        }])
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
            // Not one row after another in memory: tract's own softmax walks any layout (for an
            // unpadded row, the same weights to rounding, without the padded row's bits).
            let rank = input.rank();
            let axes = (rank - self.trailing_axes..rank).collect();
            return Softmax::new(axes, None, SoftmaxKind::Softmax).eval(ctx, tvec!(input));
        }
        let mut output = input.into_tensor();
        let row_len = self.row_len(output.shape());
        let padded_len = self.padded_len.unwrap_or(row_len);
        softmax_rows_pooled(output.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?, row_len, padded_len);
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
        let op = RowSoftmax { trailing_axes: axes.len(), padded_len: None };
        let (name, x) = (node.name.clone(), node.inputs[0]);
        // A padded row is one axis long (the attention's keys).
        let padding = if axes.len() == 1 { padding_around(model, node)? } else { None };
        let patch = if let Some((scores, sliced, padded_len)) = padding {
            let op = RowSoftmax { padded_len: Some(padded_len), ..op };
            let mut patch = TypedModelPatch::new(format!("row softmax for {name}, unpadded"));
            let scores = patch.tap_model(model, scores)?;
            let weights = patch.wire_node(format!("{name}.unpadded"), op, &[scores])?[0];
            patch.shunt_outside(model, sliced, weights)?;
            patch
        } else {
            TypedModelPatch::replace_single_op(model, node, &[x], op)?.with_context(format!("row softmax for {name}"))
        };
        patch.apply(model)?;
        rewired += 1;
    }
    Ok(rewired)
}

/// For a softmax over the last axis whose input is its scores concatenated with −∞ constants on
/// that axis, and whose only use is the slice of the scores' own keys: the scores, the slice's
/// output and the padded row's length. The concatenation and the slice must have no other use,
/// the softmax's output must not be a model output.
fn padding_around(model: &TypedModel, softmax: &TypedNode) -> TractResult<Option<(OutletId, OutletId, usize)>> {
    let padded = model.outlet_fact(softmax.inputs[0])?;
    let rank = padded.rank();
    let concat = model.node(softmax.inputs[0].node);
    let Some(cat) = concat.op_as::<TypedConcat>() else { return Ok(None) };
    if cat.axis + 1 != rank || concat.inputs.len() < 2 || concat.outputs[0].successors.len() != 1 {
        return Ok(None);
    }
    for pad in &concat.inputs[1..] {
        let Some(k) = &model.outlet_fact(*pad)?.konst else { return Ok(None) };
        if k.datum_type() != f32::datum_type()
            || !k.try_as_plain_ram()?.as_slice::<f32>()?.iter().all(|&v| v == f32::NEG_INFINITY)
        {
            return Ok(None);
        }
    }
    let scores = concat.inputs[0];
    let keys = model.outlet_fact(scores)?.shape[cat.axis].clone();
    let [use_] = &*softmax.outputs[0].successors else { return Ok(None) };
    if model.output_outlets()?.contains(&softmax.id.into()) {
        return Ok(None);
    }
    let slice = model.node(use_.node);
    match slice.op_as::<Slice>() {
        Some(sl) if sl.axis == cat.axis && sl.start == TDim::from(0) && sl.end == keys => {
            Ok(Some((scores, slice.id.into(), padded.shape[cat.axis].to_usize()?)))
        }
        _ => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;

    /// The exported attention's pattern: 23 keys padded with 41 −∞ to 64, the softmax, the slice
    /// back to 23. Rewritten on x86 to one row softmax over the 23 keys (no concatenation or
    /// slice left in the plan), with the same bits as the row softmax of the padded rows.
    #[test]
    fn a_softmax_over_minus_infinity_padding_runs_on_the_unpadded_scores() -> TractResult<()> {
        let build = |pad: f32, axes: TVec<usize>| -> TractResult<TypedModel> {
            let mut model = TypedModel::default();
            let x = model.add_source("scores", f32::fact([2, 3, 23]))?;
            let fill = model.add_const("fill", tensor3(&[[[pad; 41]; 3]; 2]))?;
            let cat = model.wire_node("cat", TypedConcat { axis: 2 }, &[x, fill])?[0];
            let sm = model.wire_node("softmax", Softmax::new(axes, None, SoftmaxKind::Softmax), &[cat])?[0];
            let sl = model.wire_node("slice", Slice::new(2, 0, 23), &[sm])?[0];
            model.select_output_outlets(&[sl])?;
            Ok(model)
        };
        let input = Tensor::from_shape(&[2, 3, 23], &values(138, 5, 8.0))?;
        let run = |m: TypedModel| -> TractResult<(Vec<f32>, Vec<String>)> {
            let plan = m.into_optimized()?.into_runnable()?;
            let ops = plan.model().nodes().iter().map(|n| n.op().name().to_string()).collect();
            let out = plan.run(tvec!(input.clone().into()))?.remove(0).into_tensor();
            Ok((out.try_as_plain_ram()?.as_slice::<f32>()?.to_vec(), ops))
        };
        let mut tuned = build(f32::NEG_INFINITY, tvec![2])?;
        let rewired = row_softmaxes(&mut tuned)?;
        let (got, ops) = run(tuned)?;
        if !cfg!(target_arch = "x86_64") {
            assert_eq!(rewired, 0);
            return Ok(());
        }
        assert_eq!(rewired, 1);
        assert!(!ops.iter().any(|o| o.contains("Concat") || o.contains("Slice") || o == "Softmax"), "{ops:?}");
        assert_eq!(ops.iter().filter(|o| *o == "RowSoftmax").count(), 1, "{ops:?}");
        // The padded rows through the row softmax, sliced: the same bits.
        let mut padded: Vec<f32> = input
            .try_as_plain_ram()?
            .as_slice::<f32>()?
            .chunks(23)
            .flat_map(|row| row.iter().copied().chain([f32::NEG_INFINITY; 41]))
            .collect();
        softmax_rows(&mut padded, 64);
        let want: Vec<f32> = padded.chunks(64).flat_map(|r| r[..23].to_vec()).collect();
        assert_eq!(got, want);
        // Padding that is not −∞, or a softmax over the last two axes of a padded concatenation
        // (not an attention's): the softmax is rewired in place, the concatenation kept.
        for mut other in [build(-1e9, tvec![2])?, build(f32::NEG_INFINITY, tvec![1, 2])?] {
            assert_eq!(row_softmaxes(&mut other)?, 1);
            let (_, ops) = run(other)?;
            assert!(ops.iter().any(|o| o.contains("Concat")), "{ops:?}");
        }
        Ok(())
    }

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
            for row_len in [1usize, 7, 8, 20, 23, 64, 67] {
                for padded_len in [row_len, row_len.next_multiple_of(64)] {
                    let input = values(9 * row_len, 3 + row_len as u32, 12.0);
                    let (mut fast, mut portable) = (input.clone(), input);
                    softmax_rows_padded(&mut fast, row_len, padded_len);
                    softmax_rows_portable(&mut portable, row_len, padded_len);
                    let same = fast.iter().zip(&portable).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "row_len {row_len} padded to {padded_len}");
                }
            }
            return;
        }
        eprintln!("skipped: one instruction set on this host (no AVX2), nothing to compare");
    }

    /// Split over a pool of two or three workers, a softmax past [`SPLIT_MIN_VALUES`] (an odd
    /// number of rows, so the runs differ in length) gets the bits of the one-thread run, and every
    /// row is a softmax (a split that cut a row, or left rows out, fails).
    #[test]
    fn rows_split_over_the_pool_get_the_one_thread_bits() {
        for (row_len, padded_len) in [(303usize, 303usize), (301, 320)] {
            let rows = (SPLIT_MIN_VALUES / row_len) | 1;
            let input = values(rows * row_len, row_len as u32, 12.0);
            let mut one = input.clone();
            softmax_rows_padded(&mut one, row_len, padded_len);
            for threads in [2, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let mut split = input.clone();
                pool.install(|| softmax_rows_pooled(&mut split, row_len, padded_len));
                let same = split.iter().zip(&one).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "row_len {row_len} padded to {padded_len}, {threads} threads");
            }
            if row_len == padded_len {
                for row in one.chunks_exact(row_len) {
                    let sum: f32 = row.iter().sum();
                    assert!((sum - 1.0).abs() < 1e-4, "a row sums to {sum}");
                }
            }
        }
    }

    /// A row without its −∞ padding gets the bits the padded row gets, for every length against
    /// paddings of whole, partial and several chunks.
    #[test]
    fn an_unpadded_row_gets_the_padded_rows_bits() {
        for row_len in 1usize..=70 {
            for padded_len in
                [row_len, row_len + 1, row_len + 5, row_len.next_multiple_of(64), row_len.next_multiple_of(64) + 64]
            {
                let input = values(3 * row_len, 11 + row_len as u32, 9.0);
                let mut got = input.clone();
                softmax_rows_padded(&mut got, row_len, padded_len);
                let mut padded: Vec<f32> = input
                    .chunks(row_len)
                    .flat_map(|r| r.iter().copied().chain(std::iter::repeat_n(f32::NEG_INFINITY, padded_len - row_len)))
                    .collect();
                softmax_rows(&mut padded, padded_len);
                let want: Vec<f32> = padded.chunks(padded_len).flat_map(|r| r[..row_len].to_vec()).collect();
                let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{row_len} values padded to {padded_len}");
            }
        }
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
