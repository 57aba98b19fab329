//! [`TiledConv`]: a tract op that runs a 2-D f32 convolution directly, register-tiled for
//! AVX-512 (or AVX2), in place of tract's lazy im2col and matrix product for the convolutions of
//! an image backbone.
//!
//! Why it exists (measured on the bundled model, BENCHMARKS.md): tract runs a 3×3 stride-2 conv
//! over 32–128 channels as a matrix product whose right operand it gathers from the image on the
//! fly (lazy im2col) plus an explicit Pad node, at 20–30 GMAC/s on the project's AVX-512 VM where
//! onnxruntime's direct NCHWc convolution reaches 40–50. This op computes the convolution
//! straight from the (zero-padded) image: with AVX-512 a tile holds 32 output channels × up to
//! 10 output points of one row in 20 zmm accumulators, and each step of the reduction over
//! (input channel, kernel row, kernel column) loads two 16-channel weight vectors and broadcasts
//! one input value per output point from a zero-padded copy of the input, whose channels are
//! interleaved by 8 from 8 channels on ([`Interleave`]: a tile's reads are then whole cache lines
//! rather than `c · kh` rows a plane apart — ResNet-18's layers 1–3 at 480 × 640 run in 0.51–0.66
//! of the planar copy's time on AVX2, the same bits). With AVX2 (no AVX-512: most laptops) the same kernel
//! runs on 8-lane ymm registers, 16 channels × up to 6 points ([`Isa`]). Same sums as tract's in a
//! different order: results agree to float rounding.
//!
//! Scope: built only by [`crate::tune::tiled_convs`], for what the kernel is written for (one
//! group, batch 1, NCHW, dilation 1, stride 1 or 2 along W, output channels a multiple of 16,
//! constant weights and bias) and only on an x86-64 host with AVX-512F or AVX2 + FMA; everything
//! else stays with tract. Runs on the calling thread, or splits its rows over the current rayon
//! pool when it runs on one (as `Policy` does with more than one thread) — the zero-padded copy of
//! the input as well as the output rows (a copy, the same bits either way).
//!
//! Unsafe code is confined to this module: the SIMD intrinsics and the pointer arithmetic of the
//! tile kernels, whose bounds follow from [`Geometry`] (checked in [`TiledConv::with_isa`] and
//! exercised against a direct reference over odd shapes, for each instruction set, in the
//! tests).

#![allow(unsafe_code)]

use std::sync::Arc;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// The vector instruction set a [`TiledConv`] runs with, the widest the host has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// 16 f32 lanes, 32 registers: tiles of 2 × 16 channels × up to 10 points (20 accumulators
    /// beside 2 weight vectors and the broadcast; 12 points spill).
    Avx512,
    /// AVX2 + FMA, 8 lanes, 16 registers: tiles of 2 × 8 channels × up to 6 points (12
    /// accumulators, 2 weight vectors, the broadcast).
    Avx2,
}

impl Isa {
    /// The widest one this host runs, if any. `STAGEACT_TILED_ISA=avx2` caps it at AVX2 and
    /// `=off` gives none (to A/B against tract's own convolutions, or the AVX2 kernel on an
    /// AVX-512 machine).
    pub fn detect() -> Option<Isa> {
        let cap = std::env::var("STAGEACT_TILED_ISA").unwrap_or_default();
        if cap == "off" {
            return None;
        }
        let widest = if cap == "avx2" { Isa::Avx2 } else { Isa::Avx512 };
        [Isa::Avx512, Isa::Avx2].into_iter().skip_while(|i| *i != widest).find(|i| i.supported())
    }

    fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
                Isa::Avx2 => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// f32 lanes of a vector: the output channels of one block.
    fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 => 8,
        }
    }

    /// Output points of one row a tile covers at most.
    fn max_tile_w(self) -> usize {
        match self {
            Isa::Avx512 => 10,
            Isa::Avx2 => 6,
        }
    }
}

/// The shape of one convolution, all in elements. Input `[1, c, h, w]`, weights `[oc, c, kh, kw]`,
/// output `[1, oc, ho, wo]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Geometry {
    /// Input channels.
    pub c: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub oc: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride along H.
    pub stride_h: usize,
    /// Stride along W (1 or 2).
    pub stride_w: usize,
    /// Zero rows above the input.
    pub pad_top: usize,
    /// Zero columns left of the input.
    pub pad_left: usize,
    /// Zero rows below the input.
    pub pad_bottom: usize,
    /// Zero columns right of the input.
    pub pad_right: usize,
}

impl Geometry {
    fn padded_h(&self) -> usize {
        self.h + self.pad_top + self.pad_bottom
    }

    fn padded_w(&self) -> usize {
        self.w + self.pad_left + self.pad_right
    }

    /// Output height.
    pub fn ho(&self) -> usize {
        (self.padded_h() - self.kh) / self.stride_h + 1
    }

    /// Output width.
    pub fn wo(&self) -> usize {
        (self.padded_w() - self.kw) / self.stride_w + 1
    }

    /// Output channel pairs (two blocks of `lanes` channels, the last pair maybe one block): a
    /// unit of the kernel's work is one pair's output row.
    fn pairs(&self, lanes: usize) -> usize {
        self.oc.div_ceil(2 * lanes)
    }

    /// Elements of the zero-padded copy of the input with `cb` channels side by side
    /// ([`Interleave::width`]): `⌈c / cb⌉` planes of `padded_h × padded_w × cb`.
    fn padded_len(&self, cb: usize) -> usize {
        self.c.div_ceil(cb) * cb * self.padded_h() * self.padded_w()
    }

    /// Why the kernel cannot run this shape, if it cannot.
    fn unsupported(&self) -> Option<&'static str> {
        if self.c == 0 || self.h == 0 || self.w == 0 || self.kh == 0 || self.kw == 0 {
            Some("an empty dimension")
        } else if self.oc == 0 || !self.oc.is_multiple_of(16) {
            Some("output channels not a multiple of 16")
        } else if self.stride_h == 0 || !(1..=2).contains(&self.stride_w) {
            Some("a stride along W other than 1 or 2")
        } else if self.padded_h() < self.kh || self.padded_w() < self.kw {
            Some("a kernel larger than the padded input")
        } else {
            None
        }
    }
}

/// How the zero-padded copy of the input holds its channels: one plane per channel (`Planar`,
/// NCHW as the input comes), or the channels in groups of 8 with each point's 8 values side by
/// side (`By8`, NCHW8c: `[⌈c / 8⌉][h][w][8]`, the last group's missing channels never read).
///
/// The kernel reduces over (input channel, kernel row, kernel column) in the same order either
/// way, so both give the same bits. What differs is where its reads land: a tile reads `kh` rows
/// of every input channel; planar, those are `c · kh` rows a whole plane apart (for ResNet-18's
/// 64 channels at 120 × 160, 192 rows 79 KB apart, each a cache line or two and a page of their
/// own), interleaved by 8 they are `c / 8 · kh` runs of whole cache lines, and eight channels
/// in a row read the same lines. Planar is kept where there are fewer than 8 channels (a stem's
/// 3), whose interleaving would read mostly unused lanes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Interleave {
    /// `[c][h][w]`.
    Planar,
    /// `[⌈c / 8⌉][h][w][8]`.
    By8,
}

impl Interleave {
    /// The one [`TiledConv::new`] uses for `c` input channels.
    pub fn for_channels(c: usize) -> Interleave {
        if c >= 8 { Interleave::By8 } else { Interleave::Planar }
    }

    /// Channels side by side at each point.
    pub fn width(self) -> usize {
        match self {
            Interleave::Planar => 1,
            Interleave::By8 => 8,
        }
    }
}

/// A direct, register-tiled 2-D convolution (see the module docs). Its only input is the image;
/// the weights (packed for the kernel) and the bias are part of the op.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TiledConv {
    geo: Geometry,
    isa: Isa,
    /// The layout of the padded input copy the kernel reads.
    interleave: Interleave,
    /// `[oc / L][c][kh][kw][L]` for L lanes: one L-channel vector per tap.
    packed: Arc<Tensor>,
    bias: Arc<Tensor>,
    /// The output is `max(conv, 0)`: a Relu after the conv, folded in.
    relu: bool,
    /// Channel pairs (2 L-channel blocks) whose weights a run sweeps the rows with together
    /// ([`pair_group`]; 1: one pair after another, each over every row).
    group: usize,
}

/// The packed weights of the channel pairs one sweep over the rows keeps in reach, bytes: about
/// half a Zen 2 core's 512 KB L2, so the rows read for one pair are read from cache for the others.
const GROUP_WEIGHT_BYTES: usize = 192 * 1024;

/// How many channel pairs of `g` to run row by row together: the most that divides the pair
/// count and whose packed weights fit [`GROUP_WEIGHT_BYTES`] (at least 1). One pair after another,
/// every pair reads the whole padded input again — for ResNet-18's layer 1 (64 channels at
/// 120 × 160, 5 MB padded) four times, from L3 or memory; with its four pairs together (144 KB of
/// weights), each input row is read once from memory and three times from L2. Layers with more
/// channels have more weights per pair than the budget holds, and keep one pair at a time (their
/// weights are then read once, the input again per pair).
fn pair_group(g: &Geometry, lanes: usize) -> usize {
    let pairs = g.pairs(lanes);
    let per_pair = 2 * lanes * g.c * g.kh * g.kw * size_of::<f32>();
    (1..=pairs).rev().find(|n| pairs.is_multiple_of(*n) && n * per_pair <= GROUP_WEIGHT_BYTES).unwrap_or(1)
}

impl TiledConv {
    /// The op for `geo` with `weights` in OIHW order (`[oc, c, kh, kw]`) and one bias per output
    /// channel, followed by a Relu when `relu`, for the widest [`Isa`] of this host; `None` when
    /// the host has neither or the kernel does not take the shape.
    ///
    /// `STAGEACT_TILED_LAYOUT=planar` keeps every padded input planar (an A/B of the layouts;
    /// the same bits).
    pub fn new(geo: Geometry, weights: &[f32], bias: &[f32], relu: bool) -> Option<TiledConv> {
        let interleave = match std::env::var("STAGEACT_TILED_LAYOUT").as_deref() {
            Ok("planar") => Interleave::Planar,
            _ => Interleave::for_channels(geo.c),
        };
        let op = TiledConv::with_layout(Isa::detect()?, interleave, geo, weights, bias, relu)?;
        match std::env::var("STAGEACT_TILED_GROUP").ok().and_then(|v| v.parse().ok()) {
            Some(n) => op.with_group(n),
            None => Some(op),
        }
    }

    /// This op with `n` channel pairs swept over the rows together (the same bits for any `n`);
    /// `None` unless `n` divides the pair count. `STAGEACT_TILED_GROUP=N` sets it for an A/B
    /// (1: one pair at a time).
    pub fn with_group(self, n: usize) -> Option<TiledConv> {
        let pairs = self.geo.pairs(self.isa.lanes());
        (n >= 1 && pairs.is_multiple_of(n)).then_some(TiledConv { group: n, ..self })
    }

    /// How many channel pairs a run sweeps the rows with together.
    pub fn group(&self) -> usize {
        self.group
    }

    /// [`Self::new`] for a chosen instruction set (`None` if the host lacks it).
    pub fn with_isa(isa: Isa, geo: Geometry, weights: &[f32], bias: &[f32], relu: bool) -> Option<TiledConv> {
        TiledConv::with_layout(isa, Interleave::for_channels(geo.c), geo, weights, bias, relu)
    }

    /// [`Self::with_isa`] with a chosen layout of the padded input (the same bits either way).
    pub fn with_layout(
        isa: Isa,
        interleave: Interleave,
        geo: Geometry,
        weights: &[f32],
        bias: &[f32],
        relu: bool,
    ) -> Option<TiledConv> {
        if !isa.supported()
            || geo.unsupported().is_some()
            || weights.len() != geo.oc * geo.c * geo.kh * geo.kw
            || bias.len() != geo.oc
        {
            return None;
        }
        let (taps, l) = (geo.kh * geo.kw, isa.lanes());
        let mut packed = vec![0.0f32; weights.len()];
        for o in 0..geo.oc {
            for i in 0..geo.c {
                for t in 0..taps {
                    packed[(((o / l) * geo.c + i) * taps + t) * l + o % l] = weights[(o * geo.c + i) * taps + t];
                }
            }
        }
        let packed = Tensor::from_shape(&[packed.len()], &packed).ok()?;
        let bias = Tensor::from_shape(&[bias.len()], bias).ok()?;
        let group = pair_group(&geo, l);
        Some(TiledConv { geo, isa, interleave, packed: Arc::new(packed), bias: Arc::new(bias), relu, group })
    }

    /// The shape this op computes.
    pub fn geometry(&self) -> Geometry {
        self.geo
    }

    /// The instruction set it runs with.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The layout of its padded input copy.
    pub fn interleave(&self) -> Interleave {
        self.interleave
    }

    /// Computes the convolution of `input` (`[1, c, h, w]`, row-major) into `out` (`[1, oc, ho,
    /// wo]`). `padded` is scratch of [`Self::scratch_len`] elements whose padding border must be
    /// zero; it is left zero, so one buffer serves every run.
    ///
    /// # Panics
    /// If a buffer has the wrong length.
    pub fn run(&self, input: &[f32], padded: &mut [f32], out: &mut [f32]) {
        let g = self.geo;
        let (ho, wo) = (g.ho(), g.wo());
        assert_eq!(input.len(), g.c * g.h * g.w, "TiledConv input length");
        assert_eq!(padded.len(), self.scratch_len(), "TiledConv scratch length");
        assert_eq!(out.len(), g.oc * ho * wo, "TiledConv output length");
        self.pad_input(input, padded);
        let packed = self.packed.try_as_plain_ram().and_then(|t| t.as_slice::<f32>());
        let bias = self.bias.try_as_plain_ram().and_then(|t| t.as_slice::<f32>());
        let (Ok(packed), Ok(bias)) = (packed, bias) else { unreachable!("TiledConv holds f32 tensors") };
        let job = Job {
            g,
            isa: self.isa,
            cb: self.interleave.width(),
            packed,
            bias,
            padded,
            relu: self.relu,
            group: self.group,
            out: Out(out.as_mut_ptr()),
        };
        // Units of work: (pair of L-channel blocks, output row), the pairs of a group row by row.
        // Pairs never overlap, so no two units write the same output element.
        let units = g.pairs(self.isa.lanes()) * ho;
        if crate::tune::on_a_shared_pool() {
            use rayon::prelude::*;
            (0..units).into_par_iter().with_min_len(2).for_each(|u| job.unit(u));
        } else {
            (0..units).for_each(|u| job.unit(u));
        }
    }

    /// Copies `input` into the interior of `padded` in the op's layout, one padded row at a
    /// time: rows are disjoint, so on a worker of a pool of more than one they are split over the
    /// pool (a pure copy: the same bits either way). The border rows and columns are not touched.
    fn pad_input(&self, input: &[f32], padded: &mut [f32]) {
        let g = self.geo;
        let (hp, wp, cb) = (g.padded_h(), g.padded_w(), self.interleave.width());
        let plane = g.h * g.w;
        // Padded row `r` of channel group `r / hp`; only the input's own rows are written.
        let fill = |r: usize, dst: &mut [f32]| {
            let (group, y) = (r / hp, r % hp);
            if y < g.pad_top || y >= g.pad_top + g.h {
                return;
            }
            let y = y - g.pad_top;
            let dst = &mut dst[g.pad_left * cb..(g.pad_left + g.w) * cb];
            match self.interleave {
                Interleave::Planar => dst.copy_from_slice(&input[(group * g.h + y) * g.w..][..g.w]),
                Interleave::By8 => {
                    // The 8 channels of a group side by side: whole groups as an 8-wide transpose
                    // with contiguous writes; the last group's missing lanes stay zero.
                    let lanes = (g.c - group * 8).min(8);
                    let src = &input[group * 8 * plane + y * g.w..];
                    if lanes == 8 {
                        let rows: [&[f32]; 8] = std::array::from_fn(|l| &src[l * plane..][..g.w]);
                        for (x, point) in dst.chunks_exact_mut(8).enumerate() {
                            for (l, d) in point.iter_mut().enumerate() {
                                *d = rows[l][x];
                            }
                        }
                    } else {
                        for l in 0..lanes {
                            let row = &src[l * plane..][..g.w];
                            for (d, v) in dst[l..].iter_mut().step_by(8).zip(row) {
                                *d = *v;
                            }
                        }
                    }
                }
            }
        };
        if crate::tune::on_a_shared_pool() {
            use rayon::prelude::*;
            padded.par_chunks_exact_mut(wp * cb).enumerate().with_min_len(8).for_each(|(r, dst)| fill(r, dst));
        } else {
            padded.chunks_exact_mut(wp * cb).enumerate().for_each(|(r, dst)| fill(r, dst));
        }
    }

    /// Scratch elements [`Self::run`] needs: the zero-padded input.
    pub fn scratch_len(&self) -> usize {
        self.geo.padded_len(self.interleave.width())
    }

    fn eval_with(&self, padded: &mut [f32], inputs: &[TValue]) -> TractResult<TVec<TValue>> {
        let g = self.geo;
        let input = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        ensure!(
            input.len() == g.c * g.h * g.w,
            "TiledConv: input of {} values, expected {}",
            input.len(),
            g.c * g.h * g.w
        );
        // SAFETY: `run` writes every element: the channel pairs cover the output channels, the
        // units every row of each pair, the tiles every point of each row.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[1, g.oc, g.ho(), g.wo()])? };
        self.run(input, padded, out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?);
        Ok(tvec!(out.into_tvalue()))
    }
}

/// The output pointer, shared by the units of one run.
#[derive(Clone, Copy)]
struct Out(*mut f32);
// SAFETY: the units of a run write disjoint output elements (see `TiledConv::run`), and the run
// returns only after all of them.
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

struct Job<'a> {
    g: Geometry,
    isa: Isa,
    /// Channels side by side in `padded` ([`Interleave::width`]).
    cb: usize,
    packed: &'a [f32],
    bias: &'a [f32],
    padded: &'a [f32],
    relu: bool,
    /// Pairs swept over the rows together ([`TiledConv::group`]).
    group: usize,
    out: Out,
}

impl Job<'_> {
    /// One output row of one channel pair — in group `u / (group · ho)`, row by row, the group's
    /// pairs in turn — in tiles of at most `Isa::max_tile_w` points, of balanced widths.
    fn unit(&self, u: usize) {
        let g = &self.g;
        let (ho, wo, l) = (g.ho(), g.wo(), self.isa.lanes());
        let n = self.group;
        let (first, within) = (u / (n * ho) * n, u % (n * ho));
        let (pair, y) = (first + within % n, within / n);
        let oc0 = pair * 2 * l;
        let blocks = if g.oc - oc0 >= 2 * l { 2 } else { 1 };
        let tiles = wo.div_ceil(self.isa.max_tile_w());
        let (base, extra) = (wo / tiles, wo % tiles);
        let mut x0 = 0;
        for t in 0..tiles {
            let nx = base + usize::from(t < extra);
            self.tile(oc0, blocks, y, x0, nx);
            x0 += nx;
        }
    }

    fn tile(&self, oc0: usize, blocks: usize, y: usize, x0: usize, nx: usize) {
        let g = &self.g;
        let (hp, wp) = (g.padded_h(), g.padded_w());
        let (ho, wo) = (g.ho(), g.wo());
        // The tile reads padded rows y·sh .. y·sh + kh and columns x0·sw .. (x0 + nx - 1)·sw + kw
        // of every channel c < g.c (the lane c % cb of group c / cb), all inside the padded image
        // since y < ho and x0 + nx ≤ wo; it writes
        // `blocks` × L channels from oc0 × nx points from (y, x0), inside the output; the weights
        // of block oc0 / L start at oc0 · c · kh · kw.
        let l = self.isa.lanes();
        debug_assert!(y < ho && x0 + nx <= wo && oc0 + blocks * l <= g.oc && (1..=self.isa.max_tile_w()).contains(&nx));
        let cb = self.cb;
        let src = ((y * g.stride_h * wp + x0 * g.stride_w) * cb) as isize;
        let dst = (oc0 * ho * wo + y * wo + x0) as isize;
        let w = (oc0 * g.c * g.kh * g.kw) as isize;
        let args = TileArgs {
            g: *g,
            w: self.packed.as_ptr().wrapping_offset(w),
            bias: self.bias.as_ptr().wrapping_add(oc0),
            src: self.padded.as_ptr().wrapping_offset(src),
            dst: self.out.0.wrapping_offset(dst),
            plane_in: hp * wp * cb,
            row_in: wp * cb,
            plane_out: ho * wo,
            relu: self.relu,
        };
        // SAFETY: `TiledConv::with_isa` built this op only where its instruction set is present,
        // and the reads and writes stay in the bounds argued above.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            match self.isa {
                Isa::Avx512 => dispatch_avx512(&args, blocks, nx, cb),
                Isa::Avx2 => dispatch_avx2(&args, blocks, nx, cb),
            }
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = args;
    }
}

// Read only by the x86 tile kernels; elsewhere the op is never built (`TiledConv::with_isa`).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct TileArgs {
    g: Geometry,
    /// Packed weights of the tile's first channel block.
    w: *const f32,
    bias: *const f32,
    /// Padded input at channel 0, row y·sh, column x0·sw.
    src: *const f32,
    /// From one channel group's plane to the next (a channel's, planar).
    /// Output at channel oc0, row y, column x0.
    dst: *mut f32,
    plane_in: usize,
    /// From one padded row to the next.
    row_in: usize,
    plane_out: usize,
    relu: bool,
}

/// Picks the tile kernel for a block count, a width, the stride along W and the interleave
/// (`$kernel` with its widths `1..=$max`).
macro_rules! dispatcher {
    ($name:ident, $kernel:ident, [$($nx:literal)+]) => {
        /// # Safety
        /// The kernel's instruction set is present and `a` describes reads and writes in bounds
        /// (see `Job::tile`).
        #[cfg(target_arch = "x86_64")]
        unsafe fn $name(a: &TileArgs, blocks: usize, nx: usize, cb: usize) {
            macro_rules! by_width {
                ($ob:literal, $sw:literal, $k3:literal, $cb:literal) => {
                    match nx {
                        $($nx => $kernel::<$ob, $nx, $sw, $k3, $cb>(a),)+
                        _ => unreachable!("tile width {nx}"),
                    }
                };
            }
            macro_rules! by_shape {
                ($cb:literal) => {
                    match (blocks, a.g.stride_w, a.g.kh == 3 && a.g.kw == 3) {
                        (2, 1, true) => by_width!(2, 1, true, $cb),
                        (2, _, true) => by_width!(2, 2, true, $cb),
                        (_, 1, true) => by_width!(1, 1, true, $cb),
                        (_, _, true) => by_width!(1, 2, true, $cb),
                        (2, 1, false) => by_width!(2, 1, false, $cb),
                        (2, _, false) => by_width!(2, 2, false, $cb),
                        (_, 1, false) => by_width!(1, 1, false, $cb),
                        (_, _, false) => by_width!(1, 2, false, $cb),
                    }
                };
            }
            // SAFETY: forwarded from the caller.
            unsafe {
                if cb == 8 { by_shape!(8) } else { by_shape!(1) }
            }
        }
    };
}

/// One tile kernel per instruction set, from one body: `OB` blocks of `$lanes` output channels
/// × `NX` output points of one row, stride `SW` along W; `K3`: the kernel is 3×3 (its tap loops
/// then unroll, with the weight offsets as immediates); `CB`: channels side by side in the
/// padded input ([`Interleave::width`]).
macro_rules! tile_kernel {
    ($name:ident, $feature:literal, $lanes:literal,
     $zero:ident, $load:ident, $splat:ident, $fma:ident, $max:ident, $store:ident) => {
        /// # Safety
        /// The instruction set is present and `a` describes reads and writes in bounds (see
        /// `Job::tile`).
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        #[allow(clippy::needless_range_loop)] // acc[b][j] with constant bounds stays in registers.
        unsafe fn $name<const OB: usize, const NX: usize, const SW: usize, const K3: bool, const CB: usize>(
            a: &TileArgs,
        ) {
            use std::arch::x86_64::*;
            let g = &a.g;
            let (kh, kw) = if K3 { (3, 3) } else { (g.kh, g.kw) };
            let block = g.c * kh * kw * $lanes;
            // SAFETY: every pointer below stays inside the buffers `a` was made from (see
            // `Job::tile`).
            unsafe {
                let mut acc = [[$zero(); NX]; OB];
                for (b, acc) in acc.iter_mut().enumerate() {
                    let v = $load(a.bias.add($lanes * b));
                    acc.fill(v);
                }
                let mut w = a.w;
                for ci in 0..g.c {
                    let plane = a.src.add((ci / CB) * a.plane_in + ci % CB);
                    for ky in 0..kh {
                        let row = plane.add(ky * a.row_in);
                        for kx in 0..kw {
                            let mut wv = [$zero(); OB];
                            for (b, wv) in wv.iter_mut().enumerate() {
                                *wv = $load(w.add(b * block));
                            }
                            w = w.add($lanes);
                            let px = row.add(kx * CB);
                            for j in 0..NX {
                                let x = $splat(*px.add(j * SW * CB));
                                for b in 0..OB {
                                    acc[b][j] = $fma(wv[b], x, acc[b][j]);
                                }
                            }
                        }
                    }
                }
                // Accumulators hold the channels of one point; the output wants each channel's
                // points side by side: through a small transposing buffer.
                let mut t = [[0.0f32; $lanes]; NX];
                for (b, acc) in acc.iter().enumerate() {
                    for j in 0..NX {
                        // Relu as tract's `max(x, 0)`: vmaxps gives its second operand for a NaN.
                        let v = if a.relu { $max(acc[j], $zero()) } else { acc[j] };
                        $store(t[j].as_mut_ptr(), v);
                    }
                    for l in 0..$lanes {
                        let o = a.dst.add(($lanes * b + l) * a.plane_out);
                        for (j, t) in t.iter().enumerate() {
                            *o.add(j) = t[l];
                        }
                    }
                }
            }
        }
    };
}

tile_kernel!(
    tile_avx512,
    "avx512f",
    16,
    _mm512_setzero_ps,
    _mm512_loadu_ps,
    _mm512_set1_ps,
    _mm512_fmadd_ps,
    _mm512_max_ps,
    _mm512_storeu_ps
);
tile_kernel!(
    tile_avx2,
    "avx2,fma",
    8,
    _mm256_setzero_ps,
    _mm256_loadu_ps,
    _mm256_set1_ps,
    _mm256_fmadd_ps,
    _mm256_max_ps,
    _mm256_storeu_ps
);
dispatcher!(dispatch_avx512, tile_avx512, [1 2 3 4 5 6 7 8 9 10]);
dispatcher!(dispatch_avx2, tile_avx2, [1 2 3 4 5 6]);

impl Op for TiledConv {
    fn name(&self) -> StaticName {
        "TiledConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let g = &self.geo;
        Ok(vec![format!(
            "{}→{} {}×{} stride {}×{} on {}×{} → {}×{}{}{}{}",
            g.c,
            g.oc,
            g.kh,
            g.kw,
            g.stride_h,
            g.stride_w,
            g.h,
            g.w,
            g.ho(),
            g.wo(),
            if self.relu { ", Relu" } else { "" },
            if self.interleave == Interleave::By8 { ", input by 8 channels" } else { "" },
            if self.group > 1 { format!(", {} channel pairs a sweep", self.group) } else { String::new() }
        )])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for TiledConv {
    fn eval_out_of_plan(&self, inputs: TVec<TValue>) -> TractResult<Option<TVec<TValue>>> {
        Ok(Some(self.eval_with(&mut vec![0.0; self.scratch_len()], &inputs)?))
    }

    fn state(&self, _ctx: &EvalContext<'_>) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(Scratch(vec![0.0; self.scratch_len()]))))
    }
}

/// The zero-padded input buffer, kept by the plan's state from run to run.
#[derive(Debug, Clone)]
struct Scratch(Vec<f32>);

impl OpState for Scratch {
    fn eval(&mut self, _ctx: &EvalContext<'_>, op: &dyn Op, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let op = op.downcast_ref::<TiledConv>().context("TiledConv state run with another op")?;
        op.eval_with(&mut self.0, &inputs)
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        Ok(())
    }
}

impl TypedOp for TiledConv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let g = &self.geo;
        ensure!(inputs.len() == 1, "TiledConv takes one input, found {}", inputs.len());
        let expected = [1, g.c, g.h, g.w];
        ensure!(
            inputs[0].datum_type == f32::datum_type() && inputs[0].shape.as_concrete() == Some(&expected[..]),
            "TiledConv expects f32 {expected:?}, found {:?}",
            inputs[0]
        );
        Ok(tvec!(f32::fact([1, g.oc, g.ho(), g.wo()])))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let g = &self.geo;
        Ok(tvec!((Cost::FMA(f32::datum_type()), (g.oc * g.c * g.kh * g.kw * g.ho() * g.wo()).into())))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A direct six-loop convolution in f64, the reference.
    fn reference(g: &Geometry, weights: &[f32], bias: &[f32], input: &[f32]) -> Vec<f32> {
        let (ho, wo) = (g.ho(), g.wo());
        let mut out = vec![0.0; g.oc * ho * wo];
        for o in 0..g.oc {
            for y in 0..ho {
                for x in 0..wo {
                    let mut acc = f64::from(bias[o]);
                    for i in 0..g.c {
                        for ky in 0..g.kh {
                            for kx in 0..g.kw {
                                let iy = (y * g.stride_h + ky) as isize - g.pad_top as isize;
                                let ix = (x * g.stride_w + kx) as isize - g.pad_left as isize;
                                if (0..g.h as isize).contains(&iy) && (0..g.w as isize).contains(&ix) {
                                    let wv = weights[((o * g.c + i) * g.kh + ky) * g.kw + kx];
                                    let xv = input[(i * g.h + iy as usize) * g.w + ix as usize];
                                    acc += f64::from(wv) * f64::from(xv);
                                }
                            }
                        }
                    }
                    out[(o * ho + y) * wo + x] = acc as f32;
                }
            }
        }
        out
    }

    fn values(n: usize, salt: usize) -> Vec<f32> {
        (0..n).map(|i| (((i + salt) * 2_654_435_761) >> 7) as u16 as f32 / 32768.0 - 1.0).collect()
    }

    /// Weights, bias and input for shape `g`, the `n`-th of a test's shapes.
    fn operands(g: &Geometry, n: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        (values(g.oc * g.c * g.kh * g.kw, n), values(g.oc, n + 100), values(g.c * g.h * g.w, n + 200))
    }

    /// The instruction sets of [`Isa`] this host has.
    fn host_isas() -> impl Iterator<Item = Isa> {
        [Isa::Avx512, Isa::Avx2].into_iter().filter(|i| i.supported())
    }

    #[allow(clippy::too_many_arguments)]
    fn geo(
        c: usize,
        h: usize,
        w: usize,
        oc: usize,
        k: (usize, usize),
        s: (usize, usize),
        pads: [usize; 4],
    ) -> Geometry {
        let [pad_top, pad_left, pad_bottom, pad_right] = pads;
        Geometry {
            c,
            h,
            w,
            oc,
            kh: k.0,
            kw: k.1,
            stride_h: s.0,
            stride_w: s.1,
            pad_top,
            pad_left,
            pad_bottom,
            pad_right,
        }
    }

    /// With each instruction set the host has: matches the reference over shapes that reach
    /// every tile width, one and two channel blocks, both strides, uneven padding, non-square
    /// kernels, with and without the Relu; three times with one scratch buffer (the border must
    /// stay zero), serially and split over a 3-worker pool.
    #[test]
    fn matches_a_direct_convolution() {
        let isas: Vec<Isa> = host_isas().collect();
        if isas.is_empty() {
            eprintln!("neither AVX-512F nor AVX2 + FMA on this host: TiledConv is never built here");
        }
        for isa in isas {
            matches_with(isa);
        }
    }

    fn matches_with(isa: Isa) {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        let shapes = [
            geo(32, 60, 80, 64, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(64, 30, 40, 128, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(128, 15, 20, 128, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(5, 9, 13, 48, (3, 3), (1, 1), [1, 1, 1, 1]),
            geo(3, 7, 23, 16, (2, 5), (3, 2), [0, 2, 1, 0]),
            geo(7, 11, 29, 32, (3, 1), (1, 1), [2, 0, 0, 0]),
            geo(4, 5, 5, 16, (5, 5), (1, 2), [0, 0, 0, 0]),
            geo(13, 9, 17, 32, (3, 3), (1, 1), [1, 1, 1, 1]),
            geo(21, 8, 19, 48, (1, 1), (2, 2), [0, 0, 0, 0]),
            geo(16, 12, 14, 16, (7, 7), (2, 2), [3, 3, 3, 3]),
        ];
        for (n, g) in shapes.iter().enumerate() {
            let (weights, bias, input) = operands(g, n);
            let relu = n % 2 == 1;
            let op = TiledConv::with_isa(isa, *g, &weights, &bias, relu).expect("supported shape");
            let mut expected = reference(g, &weights, &bias, &input);
            if relu {
                expected.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            let mut padded = vec![0.0; op.scratch_len()];
            for pooled in [false, true, false] {
                let mut out = vec![f32::NAN; expected.len()];
                if pooled {
                    pool.install(|| op.run(&input, &mut padded, &mut out));
                } else {
                    op.run(&input, &mut padded, &mut out);
                }
                let worst = out.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                let scale = expected.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                assert!(worst <= 1e-5 * scale, "{isa:?} {g:?} (pooled: {pooled}): off by {worst} (largest {scale})");
            }
        }
    }

    /// With each instruction set the host has, on the shipped models' own shapes (the policy's
    /// and the stage estimator's backbones) and odd ones: the run writes inside its output and
    /// nowhere else (canaries on both sides of the output and the scratch stay), and reads only
    /// its scratch (a NaN border around the scratch's slice would show in the output).
    #[test]
    fn writes_only_its_output_and_reads_only_its_scratch() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        let shapes = [
            geo(3, 60, 80, 16, (5, 5), (2, 2), [2, 2, 2, 2]), // the estimator's stem
            geo(16, 30, 40, 32, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(32, 15, 20, 64, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(64, 8, 10, 64, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(3, 60, 80, 32, (3, 3), (2, 2), [1, 1, 1, 1]), // the policy's stem
            geo(128, 8, 10, 128, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(5, 9, 13, 48, (3, 3), (1, 1), [1, 1, 1, 1]),
            geo(3, 7, 23, 16, (2, 5), (3, 2), [0, 2, 1, 0]),
            geo(2, 3, 31, 80, (3, 7), (1, 2), [0, 3, 2, 3]),
            geo(13, 9, 17, 32, (3, 3), (1, 1), [1, 1, 1, 1]),
            geo(64, 20, 24, 64, (3, 3), (1, 1), [1, 1, 1, 1]), // ResNet-18's layer 1, cut down
            geo(64, 20, 24, 128, (1, 1), (2, 2), [0, 0, 0, 0]), // its 1×1 downsample
        ];
        const GUARD: usize = 64;
        let isas = host_isas();
        for isa in isas {
            for (n, g) in shapes.iter().enumerate() {
                let (weights, bias, input) = operands(g, n);
                let op = TiledConv::with_isa(isa, *g, &weights, &bias, n % 2 == 0).expect("supported shape");
                let len = g.oc * g.ho() * g.wo();
                let mut expected = vec![0.0; len];
                op.run(&input, &mut vec![0.0; op.scratch_len()], &mut expected);
                for pooled in [false, true] {
                    let mut out = vec![-7.0f32; len + 2 * GUARD];
                    // The scratch's border is zero (as `run` requires); beyond its slice, NaN.
                    let mut scratch = vec![f32::NAN; op.scratch_len() + 2 * GUARD];
                    scratch[GUARD..GUARD + op.scratch_len()].fill(0.0);
                    let (s, o) = (&mut scratch[GUARD..GUARD + op.scratch_len()], &mut out[GUARD..GUARD + len]);
                    if pooled {
                        pool.install(|| op.run(&input, s, o));
                    } else {
                        op.run(&input, s, o);
                    }
                    let touched = |v: &[f32]| v.iter().position(|x| x.to_bits() != (-7.0f32).to_bits());
                    assert_eq!(touched(&out[..GUARD]), None, "{isa:?} {g:?}: wrote before its output");
                    assert_eq!(touched(&out[GUARD + len..]), None, "{isa:?} {g:?}: wrote past its output");
                    assert!(scratch[..GUARD].iter().chain(&scratch[GUARD + op.scratch_len()..]).all(|x| x.is_nan()));
                    assert!(
                        out[GUARD..GUARD + len].iter().zip(&expected).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{isa:?} {g:?} (pooled: {pooled}): read outside its scratch or input"
                    );
                }
            }
        }
    }

    /// With each instruction set the host has: the padded input interleaved by 8 channels gives
    /// the same bits as planar (the same sums in the same order, read from elsewhere), for
    /// channel counts that fill their last group and ones that do not; and `with_isa` picks it
    /// from 8 channels on.
    #[test]
    fn interleaving_by_8_gives_the_planar_bits() {
        let shapes = [
            geo(8, 9, 13, 16, (3, 3), (1, 1), [1, 1, 1, 1]),
            geo(13, 9, 17, 32, (3, 3), (2, 2), [1, 1, 1, 1]),
            geo(64, 24, 30, 64, (3, 3), (1, 1), [1, 1, 1, 1]),
            geo(64, 24, 30, 128, (1, 1), (2, 2), [0, 0, 0, 0]),
            geo(24, 30, 40, 32, (7, 7), (2, 2), [3, 3, 3, 3]),
        ];
        let isas = host_isas();
        for isa in isas {
            for (n, g) in shapes.iter().enumerate() {
                let (weights, bias, input) = operands(g, n);
                let run = |interleave| {
                    let op = TiledConv::with_layout(isa, interleave, *g, &weights, &bias, n % 2 == 0).unwrap();
                    let mut out = vec![f32::NAN; g.oc * g.ho() * g.wo()];
                    op.run(&input, &mut vec![0.0; op.scratch_len()], &mut out);
                    out
                };
                let (planar, by8) = (run(Interleave::Planar), run(Interleave::By8));
                assert!(
                    planar.iter().zip(&by8).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{isa:?} {g:?}: interleaved by 8 differs from planar"
                );
                let chosen = TiledConv::with_isa(isa, *g, &weights, &bias, false).unwrap().interleave();
                assert_eq!(chosen, Interleave::By8, "{g:?}");
            }
            let stem = geo(3, 9, 13, 16, (3, 3), (2, 2), [1, 1, 1, 1]);
            let op = TiledConv::with_isa(isa, stem, &values(16 * 27, 0), &[0.0; 16], false).unwrap();
            assert_eq!(op.interleave(), Interleave::Planar);
        }
    }

    /// With each instruction set the host has: every group of channel pairs swept together gives
    /// the bits of one pair at a time (the same sums, in another order of tiles), with an odd
    /// last block; a group that does not divide the pairs is refused; layer 1 of ResNet-18 takes
    /// all four pairs at once, layer 3 one.
    #[test]
    fn sweeping_channel_pairs_together_gives_the_same_bits() {
        let shapes =
            [geo(16, 7, 11, 48, (3, 3), (1, 1), [1, 1, 1, 1]), geo(8, 9, 13, 64, (3, 3), (2, 2), [1, 0, 1, 1])];
        for isa in host_isas() {
            for (n, g) in shapes.iter().enumerate() {
                let (weights, bias, input) = operands(g, n);
                let pairs = g.pairs(isa.lanes());
                let run = |group| {
                    let op = TiledConv::with_isa(isa, *g, &weights, &bias, true).unwrap().with_group(group).unwrap();
                    let mut out = vec![f32::NAN; g.oc * g.ho() * g.wo()];
                    op.run(&input, &mut vec![0.0; op.scratch_len()], &mut out);
                    out
                };
                let one = run(1);
                assert!(one.iter().all(|v| v.is_finite()), "{isa:?} {g:?}: an output not written");
                for group in (2..=pairs).filter(|k| pairs.is_multiple_of(*k)) {
                    let together = run(group);
                    let same = one.iter().zip(&together).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{isa:?} {g:?}: {group} pairs together differ from one at a time");
                }
                let op = TiledConv::with_isa(isa, *g, &weights, &bias, true).unwrap();
                assert!(op.clone().with_group(pairs + 1).is_none() && op.with_group(0).is_none());
            }
        }
        let layer = |c| geo(c, 120, 160, c, (3, 3), (1, 1), [1, 1, 1, 1]);
        assert_eq!(pair_group(&layer(64), 8), 4, "layer 1 on AVX2: 4 pairs, 144 KB of weights");
        assert_eq!(pair_group(&layer(256), 8), 1, "layer 3: 144 KB a pair");
    }

    #[test]
    fn refuses_what_the_kernel_does_not_take() {
        let ok = geo(8, 8, 8, 32, (3, 3), (1, 1), [1, 1, 1, 1]);
        let w = |g: &Geometry| vec![0.0; g.oc * g.c * g.kh * g.kw];
        let odd_oc = Geometry { oc: 24, ..ok };
        assert!(TiledConv::new(odd_oc, &w(&odd_oc), &[0.0; 24], false).is_none());
        let stride3 = Geometry { stride_w: 3, ..ok };
        assert!(TiledConv::new(stride3, &w(&stride3), &[0.0; 32], false).is_none());
        let too_big = Geometry { kh: 11, ..ok };
        assert!(TiledConv::new(too_big, &w(&too_big), &[0.0; 32], false).is_none());
        assert!(TiledConv::new(ok, &w(&ok)[1..], &[0.0; 32], false).is_none(), "short weights");
        assert_eq!(TiledConv::new(ok, &w(&ok), &[0.0; 32], false).is_some(), Isa::detect().is_some());
        let on_host = |isa: Isa| TiledConv::with_isa(isa, ok, &w(&ok), &[0.0; 32], false).is_some();
        assert_eq!(on_host(Isa::Avx512), Isa::Avx512.supported());
        assert_eq!(on_host(Isa::Avx2), Isa::Avx2.supported());
    }
}
