//! The runtime and the action scheduler together, the way the control loop uses them: inference
//! that takes several ticks, chunks aligned to the tick of their observation, a stage prompt
//! mid-run (the loop itself is tested in `tests/e2e/console.rs` and through `stageact eval`).

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::collections::VecDeque;

use stageact_policy::{
    ActionScheduler, Frame, Inserted, LoadOptions, Mode, Observation, Policy, SchedulerConfig, StageChange, Ticket,
    fixtures_dir,
};

/// A deterministic high-entropy frame (`h`×`w` RGB).
fn textured_frame(h: usize, w: usize, seed: usize) -> Vec<u8> {
    (0..h * w * 3).map(|i| (((i + seed * 7919) * 2_654_435_761usize) >> 13) as u8).collect()
}

/// Lockstep: a chunk requested at tick t is delivered at tick t + `latency`.
struct Run {
    policy: Policy,
    sched: ActionScheduler,
    in_flight: VecDeque<(u64, Ticket, Vec<f32>)>,
    stage: Vec<f32>,
    frame: Vec<u8>,
    latency: u64,
}

impl Run {
    fn new(mode: Mode, latency: u64) -> Run {
        let policy = Policy::load(&fixtures_dir().join("stageact_tiny.onnx"), &LoadOptions::default()).unwrap();
        let c = policy.contract();
        let sched = ActionScheduler::new(
            SchedulerConfig { mode, on_stage_change: StageChange::Flush },
            c.chunk_size,
            c.action_dim,
        )
        .unwrap();
        let mut stage = vec![0.0; c.num_stages];
        c.one_hot(0, &mut stage);
        Run { policy, sched, in_flight: VecDeque::new(), stage, frame: textured_frame(480, 640, 1), latency }
    }

    /// One tick: deliver due chunks, request one if the (single) inference worker is free and the
    /// scheduler wants one, then take the action for `t`.
    fn tick(&mut self, t: u64) -> (Vec<Inserted>, Option<Vec<f32>>) {
        let mut inserted = Vec::new();
        while self.in_flight.front().is_some_and(|(due, _, _)| *due <= t) {
            let (_, ticket, chunk) = self.in_flight.pop_front().unwrap();
            inserted.push(self.sched.insert(&chunk, ticket, t));
        }
        if self.in_flight.is_empty() && self.sched.wants_chunk(t, self.latency as usize) {
            let qpos: Vec<f32> = (0..29).map(|i| ((t as f32) * 0.01 + i as f32 * 0.1).sin() * 0.3).collect();
            let obs = Observation { frame: Frame::rgb(&self.frame, 640, 480), qpos: &qpos, stage: &self.stage };
            let chunk = self.policy.run(&obs).unwrap().to_vec();
            self.in_flight.push_back((t + self.latency, self.sched.ticket(t), chunk));
        }
        (inserted, self.sched.next(t).map(<[f32]>::to_vec))
    }

    fn prompt(&mut self, stage: usize) {
        self.policy.contract().one_hot(stage, &mut self.stage);
        self.sched.stage_changed();
    }
}

#[test]
fn late_chunks_are_aligned_and_the_loop_never_starves_after_the_first() {
    let latency = 3;
    let mut run = Run::new(Mode::Ensemble { k: 0.01 }, latency);
    let mut first_chunk = None;
    for t in 0..120u64 {
        if t == 0 {
            run.tick(0);
            first_chunk = Some(run.in_flight.front().unwrap().2.clone());
            continue;
        }
        let (inserted, action) = run.tick(t);
        for i in &inserted {
            assert_eq!(*i, Inserted::Accepted { dropped: latency as usize }, "tick {t}");
        }
        if t < latency {
            assert!(action.is_none(), "tick {t}: nothing has arrived yet");
        } else if t == latency {
            // Only the first chunk covers this tick: its entry `latency`, exactly.
            assert_eq!(
                action.unwrap(),
                first_chunk.as_ref().unwrap()[latency as usize * 32..(latency as usize + 1) * 32]
            );
        } else {
            assert!(action.is_some(), "tick {t} starved");
        }
    }
    let stats = *run.sched.stats();
    assert_eq!(stats.ticks_starved, latency);
    assert_eq!(stats.actions_dropped, stats.chunks_accepted * latency);
}

#[test]
fn a_stage_prompt_discards_the_old_stage_and_resumes_with_the_new_one() {
    let latency = 4;
    let mut run = Run::new(Mode::Ensemble { k: 0.01 }, latency);
    for t in 0..60 {
        run.tick(t);
    }
    // Prompt S4 at tick 60 while a chunk for S1 is in flight.
    run.prompt(3);
    let mut refused = 0;
    let mut starved = Vec::new();
    let mut first_after = None;
    for t in 60..100u64 {
        let (inserted, action) = run.tick(t);
        refused += inserted.iter().filter(|i| **i == Inserted::OtherStage).count();
        match action {
            None => starved.push(t),
            Some(a) if first_after.is_none() => first_after = Some((t, a)),
            Some(_) => {}
        }
    }
    assert_eq!(refused, 1, "the S1 chunk in flight is refused");
    // The loop holds until the first S4 chunk arrives: at most the in-flight wait plus one latency.
    assert!(!starved.is_empty() && starved.len() as u64 <= 2 * latency, "starved at {starved:?}");
    assert_eq!(starved, (60..60 + starved.len() as u64).collect::<Vec<_>>(), "starvation only right after the prompt");
    let (t, _) = first_after.unwrap();
    assert_eq!(t, 60 + starved.len() as u64);
}

#[test]
fn chunk_mode_requests_ahead_so_the_queue_never_runs_dry() {
    let latency = 5;
    let mut run = Run::new(Mode::Chunk { n_action_steps: 20 }, latency);
    let mut starved_after_start = 0;
    for t in 0..400u64 {
        let (_, action) = run.tick(t);
        if t >= latency && action.is_none() {
            starved_after_start += 1;
        }
    }
    assert_eq!(starved_after_start, 0);
    // One chunk per ~(20 − latency) ticks, not one per tick.
    let accepted = run.sched.stats().chunks_accepted;
    assert!((20..=30).contains(&accepted), "{accepted} chunks in 400 ticks");
}
