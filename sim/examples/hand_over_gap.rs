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

use stageact_robot::Command;
use stageact_sim::{DoorVariant, EpisodeParams, Expert, Sim, expert::HELD_OPEN, kinematics};
use stageact_task::Stage;

fn main() {
    let mut args = std::env::args().skip(1);
    let gap: f32 = args.next().map_or(0.4, |s| s.parse().expect("GAP: seconds"));
    let n: u64 = args.next().map_or(30, |s| s.parse().expect("N: a seed count"));
    let dt = 1.0 / 30.0;
    let (mut relatched, mut opened, mut times) = (0, 0, vec![]);
    for seed in 0..n {
        let mut sim = Sim::new(EpisodeParams::from_seed(seed, DoorVariant::Latched));
        let mut expert = Expert::default();
        let mut left: Option<f32> = None;
        let mut latched_again = false;
        while !expert.done() && !sim.truth().success && sim.time() < 40.0 {
            let p = sim.privileged();
            let mut cmd = expert.act(&p, dt);
            if left.is_none() && expert.stage() == Stage::S4 && p.door.door_angle >= HELD_OPEN {
                left = Some(gap);
            }
            if let Some(l) = left.as_mut().filter(|l| **l > 0.0) {
                *l -= dt;
                cmd = Command { body_q: kinematics::default_pose(), velocity: [0.15, 0.0, 0.0], ..Command::default() };
            }
            sim.apply_command(&cmd, 0.3);
            sim.advance(dt);
            latched_again |= left.is_some() && sim.door().latched;
        }
        let t = sim.truth();
        relatched += usize::from(latched_again);
        if t.success {
            opened += 1;
            times.extend(t.success_time);
        }
        println!("seed {seed:3}: latched again {latched_again:5}, opened {} at {:?}", t.success, t.success_time);
    }
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    println!(
        "gap {gap} s, HELD_OPEN {HELD_OPEN} rad: latched again on {relatched}/{n}, opened {opened}/{n} (mean {mean:.1} s)"
    );
}
