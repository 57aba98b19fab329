//! How often the door latches again when the expert's hand-over on a latched door is slower than
//! its own: from the tick it would let go of the handle (the door at `HELD_OPEN`), `GAP` seconds
//! with neither fist on the door (arms down, walking on at 0.15 m/s), then the expert again.
//!
//! ```sh
//! cargo run --release -p stageact-sim --example hand_over_gap -- 0.4 30   # GAP s, seeds 0..N
//! ```
//!
//! Prints per seed whether the door latched again after the let-go and the episode's outcome, then
//! the counts (BENCHMARKS.md, "A 33.3 ms tick, a hand-over the spring cannot undo …").

use stageact_sim::expert::HELD_OPEN;
use stageact_sim::hand_over_gap_episode;

fn main() {
    let mut args = std::env::args().skip(1);
    let gap: f32 = args.next().map_or(0.4, |s| s.parse().expect("GAP: seconds"));
    let n: u64 = args.next().map_or(30, |s| s.parse().expect("N: a seed count"));
    let (mut relatched, mut opened, mut times) = (0, 0, vec![]);
    for seed in 0..n {
        let run = hand_over_gap_episode(seed, gap);
        let t = &run.truth;
        relatched += usize::from(run.latched_again);
        if t.success {
            opened += 1;
            times.extend(t.success_time);
        }
        println!("seed {seed:3}: latched again {:5}, opened {} at {:?}", run.latched_again, t.success, t.success_time);
    }
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    println!(
        "gap {gap} s, HELD_OPEN {HELD_OPEN} rad: latched again on {relatched}/{n}, opened {opened}/{n} (mean {mean:.1} s)"
    );
}
