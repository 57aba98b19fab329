//! [`PlaneMaxPool`]: a 2-D f32 max pool over NCHW planes as one tract op of ours — ResNet's
//! 3 × 3 stride-2 pool after the stem (LeRobot's ACT at 480 × 640: 64 planes of 240 × 320).
//!
//! tract's `OptMaxPool` walks every output point's window through its generic patch iterator
//! (each tap's offset looked up and bounds-checked per point); measured on LeRobot's full-size ACT
//! on an AVX2 host it took 8.2 ms a run against onnxruntime's 2.8 ms (BENCHMARKS.md). This op does
//! each output row in two passes over memory: the element-wise max of the window's input rows
//! (whole rows, which the compiler vectorises), then the max along each window's columns of that
//! one row. Padding counts as −∞ (ONNX's `MaxPool`): a window's max is over the taps inside the
//! image. Channels are split over the current rayon pool when it runs on one (as `Policy` does
//! with more than one thread). No unsafe code; the values are the same as tract's (a max does not
//! round), tested against a direct reference over odd shapes, paddings and strides and against
//! tract's own plan.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::MaxPool;
use tract_onnx::tract_core::ops::nn::DataFormat;

/// Where each output point's window lies in the input: sizes, kernel, strides and leading
/// padding along H and W.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PoolGeometry {
    /// Channels (planes).
    pub c: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output height.
    pub ho: usize,
    /// Output width.
    pub wo: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride along H.
    pub stride_h: usize,
    /// Stride along W.
    pub stride_w: usize,
    /// Padding before the first row.
    pub pad_top: usize,
    /// Padding before the first column.
    pub pad_left: usize,
}

impl PoolGeometry {
    /// The input range `[lo, hi)` a window starting at `start` (padded coordinates) covers along
    /// an axis of `len` with a kernel of `k` taps and `pad` leading padding.
    fn taps(start: usize, k: usize, pad: usize, len: usize) -> (usize, usize) {
        let lo = start.saturating_sub(pad).min(len);
        let hi = (start + k).saturating_sub(pad).min(len);
        (lo, hi)
    }

    /// Every window has at least one tap inside the image (a window of padding alone has no
    /// max; ONNX forbids padding as wide as the kernel).
    fn windows_see_the_image(&self) -> bool {
        // Windows move monotonically, so the first and the last along each axis are the ones
        // that can miss it.
        let sees = |o: usize, s: usize, k: usize, p: usize, len: usize| {
            [0, o.saturating_sub(1)].into_iter().all(|i| {
                let (lo, hi) = Self::taps(i * s, k, p, len);
                lo < hi
            })
        };
        [self.kh, self.kw, self.stride_h, self.stride_w].iter().all(|&v| v >= 1)
            && sees(self.ho, self.stride_h, self.kh, self.pad_top, self.h)
            && sees(self.wo, self.stride_w, self.kw, self.pad_left, self.w)
    }
}

/// The larger of `a` and `b` as one `maxps` lane (`b` where they are unordered; the pool's inputs
/// are a convolution's finite outputs).
#[inline(always)]
fn larger(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

/// Max-pools one plane `input` (`h × w`) into `output` (`ho × wo`), `row` a scratch row of `w`:
/// per output row, the element-wise max of the window's rows, then along each window's columns —
/// for the windows wholly inside the row a tap at a time over all of them (loops the compiler
/// vectorises), for those that overlap the padding one by one.
fn pool_plane(g: &PoolGeometry, input: &[f32], output: &mut [f32], row: &mut [f32]) {
    // Output columns [inner_lo, inner_hi) have every tap inside the row.
    let inner_lo = g.pad_left.div_ceil(g.stride_w).min(g.wo);
    let inner_hi = if g.w + g.pad_left >= g.kw { ((g.w + g.pad_left - g.kw) / g.stride_w + 1).min(g.wo) } else { 0 };
    let inner_hi = inner_hi.max(inner_lo);
    for (oy, out_row) in output.chunks_exact_mut(g.wo).enumerate() {
        let (r0, r1) = PoolGeometry::taps(oy * g.stride_h, g.kh, g.pad_top, g.h);
        row.copy_from_slice(&input[r0 * g.w..(r0 + 1) * g.w]);
        for r in r0 + 1..r1 {
            for (m, &x) in row.iter_mut().zip(&input[r * g.w..(r + 1) * g.w]) {
                *m = larger(*m, x);
            }
        }
        let edge = |ox: usize| {
            let (c0, c1) = PoolGeometry::taps(ox * g.stride_w, g.kw, g.pad_left, g.w);
            row[c0..c1].iter().copied().fold(f32::NEG_INFINITY, larger)
        };
        for ox in (0..inner_lo).chain(inner_hi..g.wo) {
            out_row[ox] = edge(ox);
        }
        let inner = &mut out_row[inner_lo..inner_hi];
        if inner.is_empty() {
            continue;
        }
        let first = inner_lo * g.stride_w - g.pad_left;
        for k in 0..g.kw {
            let taps = row[first + k..].iter().step_by(g.stride_w);
            if k == 0 {
                inner.iter_mut().zip(taps).for_each(|(o, &x)| *o = x);
            } else {
                inner.iter_mut().zip(taps).for_each(|(o, &x)| *o = larger(*o, x));
            }
        }
    }
}

/// Max-pools `input` (`c` planes of `h × w`) into `output` (`c` planes of `ho × wo`), the planes
/// split over the current rayon pool when called on one of its workers.
pub fn max_pool_planes(g: &PoolGeometry, input: &[f32], output: &mut [f32]) {
    assert_eq!(input.len(), g.c * g.h * g.w, "input of {} values for {g:?}", input.len());
    assert_eq!(output.len(), g.c * g.ho * g.wo, "output of {} values for {g:?}", output.len());
    if g.c == 0 || g.ho == 0 || g.wo == 0 {
        return;
    }
    let (plane, out_plane) = (g.h * g.w, g.ho * g.wo);
    if crate::tune::on_a_shared_pool() {
        use rayon::prelude::*;
        input
            .par_chunks_exact(plane)
            .zip(output.par_chunks_exact_mut(out_plane))
            .for_each_init(|| vec![0.0f32; g.w], |row, (i, o)| pool_plane(g, i, o, row));
    } else {
        let mut row = vec![0.0f32; g.w];
        for (i, o) in input.chunks_exact(plane).zip(output.chunks_exact_mut(out_plane)) {
            pool_plane(g, i, o, &mut row);
        }
    }
}

/// tract's f32 `MaxPool` over an NCHW batch of one, without index outputs, run by
/// [`max_pool_planes`].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PlaneMaxPool {
    /// The windows.
    pub geometry: PoolGeometry,
}

impl Op for PlaneMaxPool {
    fn name(&self) -> StaticName {
        "PlaneMaxPool".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{:?}", self.geometry)])
    }

    op_as_typed_op!();
}

impl EvalOp for PlaneMaxPool {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext<'_>, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let g = &self.geometry;
        ensure!(
            input.shape() == [1, g.c, g.h, g.w] && input.strides() == &*Tensor::natural_strides(input.shape()),
            "PlaneMaxPool expects a contiguous 1 × {} × {} × {} input, found shape {:?}, strides {:?}",
            g.c,
            g.h,
            g.w,
            input.shape(),
            input.strides()
        );
        let mut output = Tensor::zero::<f32>(&[1, g.c, g.ho, g.wo])?;
        max_pool_planes(
            g,
            input.try_as_plain_ram()?.as_slice::<f32>()?,
            output.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?,
        );
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for PlaneMaxPool {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let g = &self.geometry;
        ensure!(inputs.len() == 1, "PlaneMaxPool takes one input, found {}", inputs.len());
        let fact = inputs[0];
        ensure!(
            fact.datum_type == f32::datum_type() && fact.shape.as_concrete() == Some(&[1, g.c, g.h, g.w][..]),
            "PlaneMaxPool for {g:?} expects an f32 1 × {} × {} × {} input, found {fact:?}",
            g.c,
            g.h,
            g.w
        );
        Ok(tvec!(f32::fact([1, g.c, g.ho, g.wo])))
    }

    as_op!();
}

/// Replaces every f32 2-D `MaxPool` over an NCHW batch of one with a concrete shape, dilation 1
/// and no index output by [`PlaneMaxPool`]. Returns how many it rewired. Call it on a
/// decluttered model, before `into_optimized`. Only on x86-64, where it was measured
/// (BENCHMARKS.md); elsewhere tract's own stays.
pub fn plane_max_pools(model: &mut TypedModel) -> TractResult<usize> {
    if !cfg!(target_arch = "x86_64") {
        return Ok(0);
    }
    crate::tune::replace_each(model, "plane max pool", |model, node, pool: &MaxPool| {
        let x_fact = model.outlet_fact(node.inputs[0])?;
        let Some(&[1, c, h, w]) = x_fact.shape.as_concrete() else { return Ok(None) };
        let spec = &pool.pool_spec;
        if pool.with_index_outputs.is_some()
            || x_fact.datum_type != f32::datum_type()
            || spec.data_format != DataFormat::NCHW
            || spec.kernel_shape.len() != 2
            || spec.dilations().iter().any(|&d| d != 1)
        {
            return Ok(None);
        }
        let pads = spec.computed_padding(&[h, w]);
        let geometry = PoolGeometry {
            c,
            h,
            w,
            ho: pads[0].convoluted,
            wo: pads[1].convoluted,
            kh: spec.kernel_shape[0],
            kw: spec.kernel_shape[1],
            stride_h: spec.stride(0),
            stride_w: spec.stride(1),
            pad_top: pads[0].pad_before,
            pad_left: pads[1].pad_before,
        };
        Ok(geometry.windows_see_the_image().then_some(PlaneMaxPool { geometry }))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_values::values;
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};

    /// The max over each window's taps inside the image, point by point.
    fn reference(g: &PoolGeometry, input: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(g.c * g.ho * g.wo);
        for ch in 0..g.c {
            for oy in 0..g.ho {
                for ox in 0..g.wo {
                    let mut m = f32::NEG_INFINITY;
                    for ky in 0..g.kh {
                        for kx in 0..g.kw {
                            let (y, x) = (
                                (oy * g.stride_h + ky) as isize - g.pad_top as isize,
                                (ox * g.stride_w + kx) as isize - g.pad_left as isize,
                            );
                            if (0..g.h as isize).contains(&y) && (0..g.w as isize).contains(&x) {
                                m = m.max(input[ch * g.h * g.w + y as usize * g.w + x as usize]);
                            }
                        }
                    }
                    out.push(m);
                }
            }
        }
        out
    }

    /// A model of one tract `MaxPool` (explicit ONNX padding, `ceil` as given).
    fn one_pool(
        c: usize,
        h: usize,
        w: usize,
        k: [usize; 2],
        s: [usize; 2],
        pad: [usize; 2],
        ceil: bool,
    ) -> TractResult<TypedModel> {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([1, c, h, w]))?;
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: k.into_iter().collect(),
            padding: PaddingSpec::ExplicitOnnxPool(pad.into_iter().collect(), pad.into_iter().collect(), ceil),
            dilations: None,
            strides: Some(s.into_iter().collect()),
            input_channels: c,
            output_channels: c,
        };
        let y = m.wire_node("pool", MaxPool { pool_spec: spec, with_index_outputs: None }, &[x])?[0];
        m.select_output_outlets(&[y])?;
        Ok(m)
    }

    fn run(m: &TypedModel, input: &Tensor) -> TractResult<Vec<f32>> {
        let plan = m.clone().into_optimized()?.into_runnable()?;
        let out = plan.run(tvec!(input.clone().into()))?.remove(0).into_tensor();
        Ok(out.try_as_plain_ram()?.as_slice::<f32>()?.to_vec())
    }

    /// Channels, height, width, kernel, strides, padding, ceil mode.
    type Case = (usize, usize, usize, [usize; 2], [usize; 2], [usize; 2], bool);

    /// ResNet's pool and odd ones (no padding, a wide kernel, stride 1, ceil mode, a one-pixel
    /// image): rewired, the same values as tract's plan and as the direct reference, on one
    /// thread and split over a pool of two.
    #[test]
    fn pools_of_odd_shapes_match_tracts_plan_and_a_direct_reference() -> TractResult<()> {
        let cases: [Case; 7] = [
            (4, 24, 32, [3, 3], [2, 2], [1, 1], false),
            (3, 17, 13, [3, 3], [2, 2], [1, 1], false),
            (2, 9, 11, [2, 2], [2, 2], [0, 0], false),
            (5, 7, 10, [3, 5], [1, 2], [1, 2], false),
            (2, 8, 9, [3, 3], [2, 2], [0, 0], true),
            (1, 1, 1, [3, 3], [2, 2], [1, 1], false),
            (3, 6, 6, [1, 1], [1, 1], [0, 0], false),
        ];
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for (c, h, w, k, s, pad, ceil) in cases {
            let model = one_pool(c, h, w, k, s, pad, ceil)?;
            let data = values(c * h * w, (c * 31 + h * 7 + w) as u32, 10.0);
            let input = Tensor::from_shape(&[1, c, h, w], &data)?;
            let want = run(&model, &input)?;
            let mut tuned = model.clone();
            let x86 = cfg!(target_arch = "x86_64");
            assert_eq!(plane_max_pools(&mut tuned)?, usize::from(x86), "case {c}×{h}×{w} k {k:?} s {s:?} pad {pad:?}");
            let got = run(&tuned, &input)?;
            assert_eq!(got, want, "case {c}×{h}×{w} k {k:?} s {s:?} pad {pad:?} ceil {ceil}");
            if x86 {
                let op = tuned.nodes().iter().find_map(|n| n.op_as::<PlaneMaxPool>()).expect("a plane max pool");
                assert_eq!(got, reference(&op.geometry, &data));
                let split = pool.install(|| run(&tuned, &input))?;
                assert_eq!(split, want, "split over two threads");
            }
        }
        Ok(())
    }

    /// Windows that see only padding are not this op's: the geometry check refuses them.
    #[test]
    fn a_geometry_whose_windows_miss_the_image_is_refused() {
        let g = PoolGeometry {
            c: 1,
            h: 4,
            w: 4,
            ho: 2,
            wo: 2,
            kh: 2,
            kw: 2,
            stride_h: 2,
            stride_w: 2,
            pad_top: 2,
            pad_left: 0,
        };
        assert!(!g.windows_see_the_image());
        let ok = PoolGeometry { pad_top: 1, ..g };
        assert!(ok.windows_see_the_image());
    }
}
