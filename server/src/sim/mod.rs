//! The built-in simulator: a G1-like upper body and base in front of a spring-latched door,
//! speaking the robot's own messages (`LowState_`, `HandState_` out; `rt/arm_sdk` `LowCmd_`,
//! `HandCmd_`, `SetVelocity` in), with the ground truth, stage oracle and scripted expert the
//! evaluation and the demonstrations need.
//!
//! | module | owns |
//! | --- | --- |
//! | [`world`] | rapier3d: room, wall, door on a spring hinge with the latch, lever handle, the robot's kinematic colliders |
//! | [`kinematics`] | the arms' forward kinematics, head camera pose, the expert's IK |
//! | [`robot`] | the simulated G1's actuation (arm_sdk weight blending, joint tracking, base velocity with dead-man) and its `LowState_` / `HandState_` |
//! | [`episode`] | seeded randomisation and the per-episode ground truth |
//! | [`scene`] | what the head camera sees, as boxes (room, door, handle, the robot's arms) |
//! | [`render`] | the wgpu offscreen renderer for those boxes and the JPEG encoder |
//! | [`camera`] | the head camera in lockstep ([`camera::HeadCamera`]) and on the peer's `sim-camera` thread |
//! | [`peer`] | the simulator as a real-time Zenoh peer on the robot's keys (`stageact sim`) |
//! | [`expert`] | the stage oracle and the scripted expert (privileged state) |
//!
//! [`Sim`] ties them together and steps physics at 200 Hz; callers feed it commands and read
//! states between steps, in lockstep (tests, evaluation) or in real time behind Zenoh.

pub mod camera;
pub mod driver;
pub mod episode;
pub mod expert;
pub mod kinematics;
pub mod lockstep;
pub mod peer;
pub mod render;
pub mod robot;
pub mod scene;
pub mod world;

use rapier3d::glamx::{Quat, Vec3};

pub use camera::HeadCamera;
pub use episode::{DoorMix, DoorVariant, EpisodeParams, GroundTruth};
pub use expert::{Expert, Privileged, oracle};
pub use peer::{PeerOptions, SimPeer};
pub use robot::SimRobot;
pub use world::{DoorState, World};

use crate::bridge::Command;
use crate::robot::joints::Side;
use crate::robot::{HandCmd, HandState, LowCmd, LowState};
use crate::stage::Stage;

/// Physics step, s.
pub const PHYSICS_DT: f32 = 0.005;
/// Physics step as a duration (real-time pacing).
pub const PHYSICS_PERIOD: std::time::Duration = std::time::Duration::from_millis(5);

/// One episode of the simulated task.
#[derive(Debug)]
pub struct Sim {
    params: EpisodeParams,
    world: World,
    robot: SimRobot,
    truth: GroundTruth,
    oracle_stage: Stage,
}

impl Sim {
    /// Sets up the episode.
    pub fn new(params: EpisodeParams) -> Sim {
        let robot = SimRobot::new(params.start);
        let mut world = World::new(&params, PHYSICS_DT);
        world.set_robot(&robot.base, &robot.arm_poses());
        let truth = GroundTruth { variant: params.variant, ..GroundTruth::default() };
        let mut sim = Sim { params, world, robot, truth, oracle_stage: Stage::S1 };
        sim.truth.stage_entered[0] = Some(0.0);
        sim
    }

    /// Contact forces on the robot's links during the last physics step.
    pub fn link_forces(&self) -> world::LinkForces {
        self.world.link_forces()
    }

    /// Where the physical fists are (world).
    pub fn fists(&self) -> [Vec3; 2] {
        self.world.fist_positions()
    }

    /// The episode's parameters.
    pub fn params(&self) -> &EpisodeParams {
        &self.params
    }

    /// Simulated time, s.
    pub fn time(&self) -> f64 {
        self.world.time()
    }

    /// The robot.
    pub fn robot(&self) -> &SimRobot {
        &self.robot
    }

    /// Door, handle and latch.
    pub fn door(&self) -> DoorState {
        self.world.door_state()
    }

    /// The ground truth so far.
    pub fn truth(&self) -> &GroundTruth {
        &self.truth
    }

    /// The stage the oracle gives now.
    pub fn oracle_stage(&self) -> Stage {
        self.oracle_stage
    }

    /// The true state, for the oracle and the expert.
    pub fn privileged(&self) -> Privileged {
        let door = self.world.door_state();
        let normal = Quat::from_rotation_z(door.door_angle) * Vec3::new(-1.0, 0.0, 0.0);
        Privileged {
            base: self.robot.base,
            q: self.robot.q,
            door,
            handle_tip: self.world.handle_tip(),
            push_point: self.world.door_point(0.6, 1.05),
            door_normal: normal,
            latch_enabled: self.params.latch_enabled,
            fists: self.world.fist_positions(),
        }
    }

    /// An `rt/arm_sdk` sample.
    pub fn apply_arm_sdk(&mut self, cmd: &LowCmd) {
        self.robot.apply_arm_sdk(cmd);
    }

    /// An `rt/dex3/*/cmd` sample.
    pub fn apply_hand_cmd(&mut self, side: Side, cmd: &HandCmd) {
        self.robot.apply_hand_cmd(side, cmd);
    }

    /// Shoves the robot's base (see [`SimRobot::shove`]).
    pub fn shove(&mut self, v: [f32; 2], duration: f32) {
        let now = self.world.time();
        self.robot.shove(v, duration, now);
    }

    /// A `SetVelocity` request.
    pub fn apply_velocity(&mut self, v: [f32; 3], duration: f32) {
        self.robot.apply_velocity(v, duration, self.world.time());
    }

    /// Lockstep shortcut for the expert and tests: the command as if streamed at weight 1.
    pub fn apply_command(&mut self, cmd: &Command, velocity_duration: f32) {
        let mut low = LowCmd::default();
        for (j, m) in low.motor_cmd.iter_mut().enumerate().take(cmd.body_q.len()) {
            m.q = cmd.body_q[j];
            m.kp = 1.0;
        }
        low.motor_cmd[crate::robot::ARM_SDK_WEIGHT_SLOT].q = 1.0;
        self.robot.apply_arm_sdk(&low);
        self.apply_velocity(cmd.velocity, velocity_duration);
    }

    /// Advances by `duration` (whole physics steps), updating the ground truth and the oracle.
    pub fn advance(&mut self, duration: f32) {
        let steps = (duration / PHYSICS_DT).round().max(1.0) as usize;
        for _ in 0..steps {
            let now = self.world.time();
            let world = &self.world;
            let bumped = self.robot.step(PHYSICS_DT, now, |b| world.base_penetration(b));
            if bumped {
                self.truth.bumps += 1;
            }
            self.world.set_robot(&self.robot.base, &self.robot.arm_poses());
            self.world.step();
            let forces = self.world.link_forces();
            self.robot.add_contact_torques(&forces);
        }
        self.update_truth();
    }

    fn update_truth(&mut self) {
        let now = self.world.time();
        let door = self.world.door_state();
        let t = &mut self.truth;
        t.max_door_angle = t.max_door_angle.max(door.door_angle);
        t.unlatched |= self.params.latch_enabled && !door.latched;
        if !t.success && t.max_door_angle > episode::OPEN_ANGLE && self.robot.base.x > episode::THROUGH_X {
            t.success = true;
            t.success_time = Some(now);
        }
        let stage = oracle(&self.privileged(), self.oracle_stage);
        if stage != self.oracle_stage {
            self.oracle_stage = stage;
            let slot = &mut self.truth.stage_entered[stage.index()];
            if slot.is_none() {
                *slot = Some(now);
            }
        }
    }

    /// Ends the episode: fills `failed_stage` if it did not succeed.
    pub fn finish(&mut self) -> GroundTruth {
        if !self.truth.success {
            self.truth.failed_stage = Some(self.oracle_stage);
        }
        self.truth.clone()
    }

    /// The `LowState_` to publish now, CRC filled.
    pub fn lowstate(&mut self, out: &mut LowState) {
        self.robot.fill_lowstate(out);
        out.fill_crc();
    }

    /// The `HandState_` of one hand.
    pub fn hand_state(&self, side: Side) -> HandState {
        self.robot.hand_state(side)
    }
}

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
    let mut filter = crate::control::safety::SafetyFilter::new(crate::control::safety::SafetyConfig::default(), hold);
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

    #[test]
    fn the_latched_door_holds_until_the_handle_is_pressed() {
        let mut sim = Sim::new(EpisodeParams::from_seed(3, DoorVariant::Latched));
        sim.advance(1.0);
        let d = sim.door();
        assert!(d.latched && d.door_angle.abs() < 0.01, "{d:?}");
        assert!(d.handle_angle.abs() < 0.05, "the handle rests up: {d:?}");
    }

    #[test]
    fn with_no_command_the_robot_stays_and_the_episode_fails_early() {
        let mut sim = Sim::new(EpisodeParams::from_seed(4, DoorVariant::Latched));
        let start = sim.robot().base;
        sim.advance(3.0);
        assert_eq!(sim.robot().base, start, "no velocity command: no motion");
        let truth = sim.finish();
        assert!(!truth.success);
        assert!(matches!(truth.failed_stage, Some(Stage::S1 | Stage::S2)), "{truth:?}");
    }

    #[test]
    fn velocity_commands_expire_by_themselves() {
        let mut sim = Sim::new(EpisodeParams::from_seed(5, DoorVariant::Latched));
        sim.apply_velocity([0.0, 0.0, 0.5], 0.3);
        sim.advance(1.0);
        let yaw_after = sim.robot().base.yaw;
        sim.advance(1.0);
        assert!((sim.robot().base.yaw - yaw_after).abs() < 0.02, "stopped after the duration (plus lag)");
        assert!((yaw_after - sim.params().start.yaw).abs() > 0.1, "it did turn");
    }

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
    fn the_same_seed_gives_the_same_trajectory() {
        let run = || {
            let mut sim = Sim::new(EpisodeParams::from_seed(11, DoorVariant::Latched));
            let mut expert = Expert::default();
            let mut trace = vec![];
            for _ in 0..450 {
                let cmd = expert.act(&sim.privileged(), 1.0 / 30.0);
                sim.apply_command(&cmd, 0.3);
                sim.advance(1.0 / 30.0);
                let d = sim.door();
                trace.push((sim.robot().base, sim.robot().q, d.door_angle, d.handle_angle));
            }
            trace
        };
        let (a, b) = (run(), run());
        assert!(a == b, "identical, bit for bit");
        assert!(a.iter().any(|t| t.2 > 0.1), "and the trajectory did something: the door opened");
    }

    #[test]
    fn releasing_the_handle_before_the_door_leaves_the_frame_relatches() {
        let mut sim = Sim::new(EpisodeParams::from_seed(2, DoorVariant::Latched));
        let mut expert = Expert::default();
        let dt = 1.0 / 30.0;
        while sim.door().latched {
            assert!(sim.time() < 30.0, "the expert should unlatch");
            let cmd = expert.act(&sim.privileged(), dt);
            sim.apply_command(&cmd, 0.3);
            sim.advance(dt);
        }
        assert!(sim.door().door_angle < world::LATCH_CLEAR, "unlatched while still in the frame");
        // Let go: arms to the default pose, stand still.
        let rest = Command { body_q: kinematics::default_pose(), ..Command::default() };
        sim.apply_command(&rest, 0.3);
        sim.advance(3.0);
        let d = sim.door();
        assert!(d.latched, "the handle sprang up, the door swung shut and the latch re-engaged: {d:?}");
        assert!(d.handle_angle < 0.05 && d.door_angle < world::LATCH_CLEAR, "{d:?}");
        // Walking into it now does not open it.
        let bumps = sim.truth().bumps;
        sim.apply_velocity([0.4, 0.0, 0.0], 3.0);
        sim.advance(3.0);
        assert!(sim.door().door_angle < 0.02, "{:?}", sim.door());
        assert!(sim.truth().bumps > bumps, "the closed door stopped the base");
    }

    #[test]
    fn a_door_that_latches_again_during_the_push_sends_the_expert_back_to_s2_and_it_opens_it() {
        let mut sim = Sim::new(EpisodeParams::from_seed(2, DoorVariant::Latched));
        let mut expert = Expert::default();
        let dt = 1.0 / 30.0;
        let hold = Command { body_q: sim.robot().q, ..Command::default() };
        let mut filter =
            crate::control::safety::SafetyFilter::new(crate::control::safety::SafetyConfig::default(), hold);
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
    fn turning_against_the_wall_or_the_latched_door_never_lets_the_base_through() {
        // In the opening facing the latched door, and in front of the wall beside it: walk in
        // while turning back and forth. Turning swings the torso's corners forward; a robot that
        // had put one into the wall used to walk on through it (and through the shut door).
        for (y, what) in [(0.0, "the latched door"), (-0.75, "the wall")] {
            let mut params = EpisodeParams::from_seed(3, DoorVariant::Latched);
            params.start = kinematics::BasePose { x: -0.3, y, yaw: 0.0 };
            let mut sim = Sim::new(params);
            let mut deepest: f32 = 0.0;
            for i in 0..80 {
                let w = if (i / 4) % 2 == 0 { 1.0 } else { -1.0 };
                sim.apply_velocity([0.5, 0.1, w], 0.5);
                sim.advance(0.125);
                deepest = deepest.max(sim.world.base_penetration(&sim.robot.base));
            }
            let base = sim.robot.base;
            assert!(sim.truth().bumps > 0, "{what}: never reached");
            assert!(deepest < 1e-4, "{what}: the torso went {deepest} m into it");
            assert!(base.x < 0.0, "{what}: the base got to x = {} (through)", base.x);
            assert!(sim.door().door_angle < 0.02, "{what}: {:?}", sim.door());
        }
    }

    #[test]
    fn a_torso_against_the_wall_slides_along_it_when_the_step_has_a_part_along_it() {
        // In front of the wall beside the opening, asked to walk forward and sideways towards
        // the opening: the wall stops the forward part, the sideways part goes on (a refused
        // whole step left the robot where it met the wall, y ≈ −0.55).
        let mut params = EpisodeParams::from_seed(3, DoorVariant::Latched);
        params.start = kinematics::BasePose { x: -0.3, y: -0.75, yaw: 0.0 };
        let mut sim = Sim::new(params);
        let mut deepest: f32 = 0.0;
        for _ in 0..24 {
            sim.apply_velocity([0.3, 0.3, 0.0], 0.5);
            sim.advance(0.125);
            deepest = deepest.max(sim.world.base_penetration(&sim.robot.base));
        }
        let base = sim.robot.base;
        assert!(sim.truth().bumps > 0, "never met the wall: {base:?}");
        assert!(deepest < 1e-4, "the torso went {deepest} m into the wall");
        assert!(base.y > -0.2, "did not slide along the wall towards the opening: {base:?}");
        assert!(base.x < 0.0 && sim.door().door_angle < 0.02, "through the latched door: {base:?}, {:?}", sim.door());
    }

    #[test]
    fn on_a_latch_free_door_the_expert_skips_to_s4() {
        let (truth, labels) = run_expert(EpisodeParams::from_seed(7, DoorVariant::NoLatch), 30.0, 40.0);
        assert!(truth.success, "{truth:?}");
        assert!(!labels.contains(&Stage::S2) && !labels.contains(&Stage::S3));
    }
}
