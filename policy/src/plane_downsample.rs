//! [`PlaneDownsample`]: tract's `Downsample` (every `stride`-th index along one axis) of a
//! contiguous f32 tensor as one tract op of ours — what tract's declutter makes of a strided 1 × 1
//! convolution (ResNet's downsample branch: H, then W, each by 2, before a 1 × 1 matrix product).
//!
//! tract's own `Downsample` copies through a generic strided view; on LeRobot's full-size ACT its
//! six took 2.3 ms a run at one thread and 2.0 ms at two (BENCHMARKS.md, "On an AVX-512 host"),
//! the H one over 64 × 120 × 160 alone 1.06 ms for 0.6 M values. This op copies whole runs of the
//! axes after the downsampled one (for H: each kept row as one slice copy) or, when the axis is the
//! last, takes every `stride`-th value of each row; the leading blocks are split over the current
//! rayon pool when it runs on one (as `Policy` does with more than one thread) and the output is
//! large enough to pay for waking a worker. A copy: the same values as tract's (tested against its
//! plan over odd shapes, axes and strides, at one thread and two). No unsafe code.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::Downsample;

/// The fewest output values a downsample splits over the pool for.
pub const SPLIT_MIN_VALUES: usize = 1 << 15;

/// Every `stride`-th index from 0 along `axis` of a contiguous f32 tensor of `shape`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PlaneDownsample {
    /// The input's shape.
    pub shape: TVec<usize>,
    /// The axis downsampled.
    pub axis: usize,
    /// Kept: index 0, `stride`, 2 · `stride`, … (at least 1).
    pub stride: usize,
}

impl PlaneDownsample {
    /// The output's shape: the axis shortened to ⌈len / stride⌉.
    pub fn output_shape(&self) -> TVec<usize> {
        let mut shape = self.shape.clone();
        shape[self.axis] = shape[self.axis].div_ceil(self.stride);
        shape
    }

    /// Writes the downsampled `input` (row-major, of [`Self::shape`]) into `output` (of
    /// [`Self::output_shape`]).
    ///
    /// # Panics
    /// If a buffer has the wrong length.
    pub fn run(&self, input: &[f32], output: &mut [f32]) {
        let outer: usize = self.shape[..self.axis].iter().product();
        let len = self.shape[self.axis];
        let inner: usize = self.shape[self.axis + 1..].iter().product();
        let kept = len.div_ceil(self.stride);
        assert_eq!(input.len(), outer * len * inner, "PlaneDownsample input length");
        assert_eq!(output.len(), outer * kept * inner, "PlaneDownsample output length");
        if output.is_empty() {
            return;
        }
        let stride = self.stride;
        let block = |src: &[f32], dst: &mut [f32]| {
            if inner == 1 {
                for (d, s) in dst.iter_mut().zip(src.chunks(stride)) {
                    *d = s[0];
                }
            } else {
                for (d, s) in dst.chunks_exact_mut(inner).zip(src.chunks(stride * inner)) {
                    d.copy_from_slice(&s[..inner]);
                }
            }
        };
        let (src_block, dst_block) = (len * inner, kept * inner);
        let split = output.len() >= SPLIT_MIN_VALUES && outer > 1 && crate::tune::on_a_shared_pool();
        if split {
            use rayon::prelude::*;
            input
                .par_chunks_exact(src_block)
                .zip(output.par_chunks_exact_mut(dst_block))
                .for_each(|(s, d)| block(s, d));
        } else {
            for (s, d) in input.chunks_exact(src_block).zip(output.chunks_exact_mut(dst_block)) {
                block(s, d);
            }
        }
    }
}

impl Op for PlaneDownsample {
    fn name(&self) -> StaticName {
        "PlaneDownsample".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{:?}, axis {} stride {}", self.shape, self.axis, self.stride)])
    }

    op_as_typed_op!();
}

impl EvalOp for PlaneDownsample {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext<'_>, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        ensure!(
            input.shape() == &*self.shape && input.strides() == &*Tensor::natural_strides(input.shape()),
            "PlaneDownsample expects a contiguous {:?} input, found shape {:?}, strides {:?}",
            self.shape,
            input.shape(),
            input.strides()
        );
        let mut output = Tensor::zero::<f32>(&self.output_shape())?;
        self.run(input.try_as_plain_ram()?.as_slice::<f32>()?, output.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?);
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for PlaneDownsample {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1, "PlaneDownsample takes one input, found {}", inputs.len());
        let fact = inputs[0];
        ensure!(
            fact.datum_type == f32::datum_type() && fact.shape.as_concrete() == Some(&*self.shape),
            "PlaneDownsample expects an f32 {:?} input, found {fact:?}",
            self.shape
        );
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    as_op!();
}

/// Replaces every tract `Downsample` of an f32 tensor with a concrete shape, from index 0 with a
/// positive stride, by [`PlaneDownsample`]. Returns how many it rewired. Call it on a decluttered
/// model, before `into_optimized`. Only on x86-64, where it was measured (BENCHMARKS.md);
/// elsewhere tract's own stays.
pub fn plane_downsamples(model: &mut TypedModel) -> TractResult<usize> {
    if !cfg!(target_arch = "x86_64") {
        return Ok(0);
    }
    crate::tune::replace_each(model, "plane downsample", |model, node, down: &Downsample| {
        let x_fact = model.outlet_fact(node.inputs[0])?;
        let Some(shape) = x_fact.shape.as_concrete() else { return Ok(None) };
        if x_fact.datum_type != f32::datum_type() || down.modulo != 0 || down.stride < 1 || down.axis >= shape.len() {
            return Ok(None);
        }
        Ok(Some(PlaneDownsample { shape: shape.into(), axis: down.axis, stride: down.stride as usize }))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;

    /// A model of one tract `Downsample`.
    fn one_downsample(shape: &[usize], axis: usize, stride: isize) -> TractResult<TypedModel> {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact(shape))?;
        let y = m.wire_node("down", Downsample::new(axis, stride, 0), &[x])?[0];
        m.select_output_outlets(&[y])?;
        Ok(m)
    }

    fn run(m: &TypedModel, input: &Tensor) -> TractResult<Tensor> {
        let plan = m.clone().into_optimized()?.into_runnable()?;
        Ok(plan.run(tvec!(input.clone().into()))?.remove(0).into_tensor())
    }

    /// ResNet's two (H, then W, by 2) at a size that splits, and odd ones (odd lengths, stride 3,
    /// stride 1, a leading axis, an axis of one): rewired, the same tensor as tract's plan, on one
    /// thread and split over a pool of two.
    #[test]
    fn downsamples_of_odd_shapes_match_tracts_plan() -> TractResult<()> {
        let cases: [(&[usize], usize, isize); 8] = [
            (&[1, 64, 120, 160], 2, 2),
            (&[1, 64, 60, 160], 3, 2),
            (&[1, 3, 17, 13], 2, 2),
            (&[1, 3, 17, 13], 3, 2),
            (&[2, 5, 9, 11], 3, 3),
            (&[2, 5, 9, 11], 0, 2),
            (&[1, 4, 7, 7], 2, 1),
            (&[1, 4, 1, 9], 2, 2),
        ];
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for (shape, axis, stride) in cases {
            let model = one_downsample(shape, axis, stride)?;
            let n = shape.iter().product::<usize>();
            let input = Tensor::from_shape(shape, &values(n, n as u32, 10.0))?;
            let want = run(&model, &input)?;
            let mut tuned = model.clone();
            let x86 = cfg!(target_arch = "x86_64");
            assert_eq!(plane_downsamples(&mut tuned)?, usize::from(x86), "{shape:?} axis {axis} stride {stride}");
            let got = run(&tuned, &input)?;
            assert_eq!(got, want, "{shape:?} axis {axis} stride {stride}");
            let split = pool.install(|| run(&tuned, &input))?;
            assert_eq!(split, want, "{shape:?} axis {axis} stride {stride}, split over two threads");
        }
        Ok(())
    }

    /// What it does not take stays tract's: a downsample from another offset.
    #[test]
    fn a_downsample_with_a_modulo_stays_tracts() -> TractResult<()> {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([1, 2, 6, 6]))?;
        let y = m.wire_node("down", Downsample::new(2, 2, 1), &[x])?[0];
        m.select_output_outlets(&[y])?;
        assert_eq!(plane_downsamples(&mut m)?, 0);
        Ok(())
    }
}
