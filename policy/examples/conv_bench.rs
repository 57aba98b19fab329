//! One [`TiledConv`] alone: its time and GMAC/s for a shape — planar and interleaved by 8, one
//! channel pair at a time, and as `TiledConv::new` builds it (pairs swept together where their
//! weights fit) — in alternating rounds (the machine drifts).
//!
//! ```sh
//! cargo run --release -p stageact-policy --example conv_bench -- C H W OC K STRIDE PAD [ROUNDS] [RUNS]
//! # ResNet-18's layer 1 at 480×640: 64 120 160 64 3 1 1
//! ```
//!
//! Prints, per variant, the median over all runs in ms and the GMAC/s it is, and the median of
//! its per-round ratios to the first (planar, one pair at a time). One thread (the calling one).

use std::time::Instant;

use stageact_policy::tiled_conv::{Geometry, Interleave, Isa, TiledConv};

fn main() {
    let args: Vec<usize> = std::env::args().skip(1).map(|a| a.parse().expect("a whole number")).collect();
    let [c, h, w, oc, k, s, p] = args[..7] else {
        panic!("usage: conv_bench C H W OC K STRIDE PAD [ROUNDS] [RUNS]");
    };
    let (rounds, runs) = (args.get(7).copied().unwrap_or(10), args.get(8).copied().unwrap_or(5));
    let geo = Geometry {
        c,
        h,
        w,
        oc,
        kh: k,
        kw: k,
        stride_h: s,
        stride_w: s,
        pad_top: p,
        pad_left: p,
        pad_bottom: p,
        pad_right: p,
    };
    let Some(isa) = Isa::detect() else {
        println!("neither AVX-512F nor AVX2 + FMA: TiledConv does not run here");
        return;
    };
    let values =
        |n: usize| (0..n).map(|i| ((i * 2_654_435_761) >> 13) as u8 as f32 / 128.0 - 1.0).collect::<Vec<f32>>();
    let (weights, bias, input) = (values(oc * c * k * k), values(oc), values(c * h * w));
    let one_pair = |l| {
        let op = TiledConv::with_layout(isa, l, geo, &weights, &bias, true).expect("a shape TiledConv takes");
        op.with_group(1).expect("one pair at a time")
    };
    let chosen = TiledConv::with_layout(isa, Interleave::for_channels(c), geo, &weights, &bias, true)
        .expect("a shape TiledConv takes");
    let default = match chosen.group() {
        1 => format!("{:?}, one pair at a time (the default)", chosen.interleave()),
        n => format!("{:?}, {n} pairs together (the default)", chosen.interleave()),
    };
    let names = ["planar, one pair at a time".to_string(), "by 8, one pair at a time".to_string(), default];
    let ops = [one_pair(Interleave::Planar), one_pair(Interleave::By8), chosen];
    let mut scratch: Vec<Vec<f32>> = ops.iter().map(|op| vec![0.0; op.scratch_len()]).collect();
    let mut out = vec![0.0f32; oc * geo.ho() * geo.wo()];
    let mut times = vec![Vec::new(); ops.len()];
    let mut ratios = Vec::new();
    for _ in 0..rounds {
        let mut medians = Vec::new();
        for (i, op) in ops.iter().enumerate() {
            op.run(&input, &mut scratch[i], &mut out);
            let mut round: Vec<f64> = (0..runs)
                .map(|_| {
                    let t = Instant::now();
                    op.run(&input, &mut scratch[i], &mut out);
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            round.sort_by(f64::total_cmp);
            medians.push(round[runs / 2]);
            times[i].extend(round);
        }
        ratios.push(medians.iter().map(|m| m / medians[0]).collect::<Vec<f64>>());
    }
    let macs = (oc * c * k * k * geo.ho() * geo.wo()) as f64;
    for (i, name) in names.iter().enumerate() {
        times[i].sort_by(f64::total_cmp);
        let ms = times[i][times[i].len() / 2];
        let mut r: Vec<f64> = ratios.iter().map(|r| r[i]).collect();
        r.sort_by(f64::total_cmp);
        println!(
            "{name}: {ms:.3} ms, {:.1} GMAC/s ({isa:?}); to the first, median of {rounds} rounds: {:.3}",
            macs / ms / 1e6,
            r[rounds / 2]
        );
    }
}
