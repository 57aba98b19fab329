//! The scripted expert driven through the console's safety filter in lockstep: one episode of
//! the simulator with every expert command bounded as the console bounds a policy's (the
//! expert must work with the filter's rate limits, not only without them). `stageact sim
//! --expert` and the expert's own tests run it; `stageact demos` records the expert through the
//! full control loop instead ([`super::driver`]).

use super::{EpisodeParams, Expert, GroundTruth, Sim};
use crate::bridge::Command;
use crate::control::safety::{SafetyConfig, SafetyFilter};
use crate::stage::Stage;

/// Runs the scripted expert for one episode in lockstep at `control_hz`, up to `timeout` s.
/// Returns the ground truth and the expert's own stage label per control tick.
pub fn run_expert(params: EpisodeParams, control_hz: f32, timeout: f32) -> (GroundTruth, Vec<Stage>) {
    run_with(params, Expert::default(), control_hz, timeout)
}

/// [`run_expert`] with a given expert.
pub fn run_with(params: EpisodeParams, expert: Expert, control_hz: f32, timeout: f32) -> (GroundTruth, Vec<Stage>) {
    run_observed(params, expert, control_hz, timeout, |_, _| Ok::<(), std::convert::Infallible>(()))
        .unwrap_or_else(|never| match never {})
}

/// [`run_with`], calling `observe(sim, expert_stage)` at every control tick before the expert
/// acts (to render frames, record, …); an error from it ends the episode and is returned.
pub fn run_observed<E>(
    params: EpisodeParams,
    mut expert: Expert,
    control_hz: f32,
    timeout: f32,
    mut observe: impl FnMut(&Sim, Stage) -> Result<(), E>,
) -> Result<(GroundTruth, Vec<Stage>), E> {
    let mut sim = Sim::new(params);
    let dt = 1.0 / control_hz;
    let mut labels = Vec::new();
    // The console's safety filter, as every command to the robot passes it (the expert must work
    // with its rate limits, not only without them).
    let hold = Command { body_q: sim.robot().q, ..Command::default() };
    let mut filter = SafetyFilter::new(SafetyConfig::default(), hold);
    while sim.time() < f64::from(timeout) && !expert.done() {
        observe(&sim, expert.stage())?;
        let p = sim.privileged();
        let mut cmd = expert.act(&p, dt);
        labels.push(expert.stage());
        if filter.apply(&mut cmd).is_err() {
            cmd = filter.hold();
        }
        sim.apply_command(&cmd, 0.3);
        sim.advance(dt);
    }
    Ok((sim.finish(), labels))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{DoorVariant, StageHolds, kinematics};

    #[test]
    fn the_expert_opens_the_door_and_walks_through_in_95_percent_of_50_episodes() {
        let mut successes = 0;
        let mut failures = vec![];
        for seed in 0..50 {
            let (truth, labels) = run_expert(EpisodeParams::from_seed(seed, DoorVariant::Latched), 30.0, 40.0);
            if truth.success {
                successes += 1;
                assert!(truth.unlatched, "seed {seed}: a latched door was unlatched");
                // Stages only advance, but for the fall-back from S4 to S2 on a door latched again.
                let advance = |w: &[Stage]| w[1] >= w[0] || (w[0] == Stage::S4 && w[1] == Stage::S2);
                let changes: Vec<_> =
                    labels.windows(2).enumerate().filter(|(_, w)| w[0] != w[1]).map(|(i, w)| (i, w[0], w[1])).collect();
                assert!(labels.windows(2).all(advance), "seed {seed}: the expert's stages only advance: {changes:?}");
                assert!(truth.stage_entered.iter().all(Option::is_some), "seed {seed}: the oracle saw every stage");
            } else {
                failures.push((seed, truth.failed_stage));
            }
        }
        assert!(successes >= 48, "{successes}/50; failed: {failures:?}");
    }

    #[test]
    fn skipping_the_press_on_a_latched_door_fails_the_door_open_check() {
        for seed in 0..6 {
            let params = EpisodeParams::from_seed(seed, DoorVariant::Latched);
            let (truth, labels) = run_with(params, Expert::skipping_the_press(), 30.0, 25.0);
            assert!(!truth.success, "seed {seed}: {truth:?}");
            assert!(truth.max_door_angle < 0.05, "seed {seed}: the latch held: {}", truth.max_door_angle);
            assert!(!truth.unlatched);
            assert!(labels.contains(&Stage::S4) && !labels.contains(&Stage::S3));
        }
    }

    #[test]
    fn a_door_that_latches_again_during_the_push_sends_the_expert_back_to_s2_and_it_opens_it() {
        let mut sim = Sim::new(EpisodeParams::from_seed(2, DoorVariant::Latched));
        let mut expert = Expert::default();
        let dt = 1.0 / 30.0;
        let hold = Command { body_q: sim.robot().q, ..Command::default() };
        let mut filter = SafetyFilter::new(SafetyConfig::default(), hold);
        let mut send = |sim: &mut Sim, mut cmd: Command| {
            if filter.apply(&mut cmd).is_err() {
                cmd = filter.hold();
            }
            sim.apply_command(&cmd, 0.3);
            sim.advance(dt);
        };
        while expert.stage() != Stage::S4 {
            assert!(sim.time() < 30.0, "the expert should press the handle");
            let cmd = expert.act(&sim.privileged(), dt);
            send(&mut sim, cmd);
        }
        // The fist slips off the handle before the door is out of the frame: arms down, standing,
        // for 3 s. The handle springs up and the door shuts and latches again.
        let rest = Command { body_q: kinematics::default_pose(), ..Command::default() };
        for _ in 0..90 {
            send(&mut sim, rest);
        }
        assert!(sim.door().latched, "{:?}", sim.door());
        let mut labels = vec![];
        while !expert.done() && sim.time() < 60.0 {
            let cmd = expert.act(&sim.privileged(), dt);
            labels.push(expert.stage());
            send(&mut sim, cmd);
        }
        // Within a little over `RELATCHED_FOR` of pushing on a shut door, back to S2.
        let back = labels.iter().position(|s| *s != Stage::S4);
        assert_eq!(
            back.map(|i| labels[i]),
            Some(Stage::S2),
            "{} ticks in S4, then {:?}",
            back.unwrap_or(labels.len()),
            back.map(|i| labels[i])
        );
        assert!(back.is_some_and(|i| i <= 33), "after {back:?} ticks");
        assert!(labels.contains(&Stage::S3), "pressed again");
        let truth = sim.finish();
        assert!(truth.success, "and opened the door: {truth:?}");
    }

    #[test]
    fn held_stages_wait_where_each_stage_ends_and_the_expert_still_opens_the_door() {
        let holds = StageHolds { share: 1.0, seconds: (2.0, 2.0) };
        for (seed, variant, held_stages) in [
            (3, DoorVariant::Latched, &[Stage::S1, Stage::S2, Stage::S3][..]),
            (7, DoorVariant::NoLatch, &[Stage::S1][..]),
        ] {
            let params = EpisodeParams::from_seed(seed, variant);
            let (_, plain) = run_expert(params.clone(), 30.0, 60.0);
            let count = |labels: &[Stage], s: Stage| labels.iter().filter(|l| **l == s).count();
            let first_s1 = count(&plain, Stage::S1);
            // Where the base is on each tick the expert holds S1 past its own change.
            let mut s1_xy = vec![];
            let (truth, labels) =
                run_observed(params, Expert::holding_stages(holds, seed), 30.0, 60.0, |sim, stage| {
                    if stage == Stage::S1 {
                        let b = sim.privileged().base;
                        s1_xy.push((b.x, b.y));
                    }
                    Ok::<(), std::convert::Infallible>(())
                })
                .unwrap_or_else(|never| match never {});
            assert!(truth.success, "seed {seed}: {truth:?}");
            for &s in held_stages {
                let (a, b) = (count(&plain, s), count(&labels, s));
                assert!(
                    (a + 55..=a + 65).contains(&b),
                    "seed {seed}: {s:?} {a} ticks without holds, {b} with 2 s holds"
                );
            }
            // Held in S1, it only turns to the handle: the base does not walk up to the door.
            let (x0, y0) = s1_xy[first_s1 - 1];
            let walked = s1_xy[first_s1..].iter().map(|(x, y)| (x - x0).hypot(y - y0)).fold(0.0f32, f32::max);
            assert!(walked < 0.03, "seed {seed}: the base moved {walked} m while S1 was held");
        }
    }

    #[test]
    fn on_a_latch_free_door_the_expert_skips_to_s4() {
        let (truth, labels) = run_expert(EpisodeParams::from_seed(7, DoorVariant::NoLatch), 30.0, 40.0);
        assert!(truth.success, "{truth:?}");
        assert!(!labels.contains(&Stage::S2) && !labels.contains(&Stage::S3));
    }
}
