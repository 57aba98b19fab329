//! `stageact-sim`: the built-in simulator — a G1-like upper body and base in front of a
//! spring-latched door, taking the robot's own messages (`rt/arm_sdk` `LowCmd_`, `HandCmd_`,
//! `SetVelocity`) and giving its states (`LowState_`, `HandState_`), with the ground truth, stage
//! oracle and scripted expert the evaluation and the demonstrations need. It knows nothing of the
//! console: no network, no async, no control loop. The server crate puts it behind its robot
//! interface (lockstep for evaluation and demonstrations, a real-time Zenoh peer on the robot's
//! keys for `stageact sim`) and drives the expert through the console's safety filter.
//!
//! | module | owns |
//! | --- | --- |
//! | [`world`] | rapier3d: room, wall, door on a spring hinge with the latch, lever handle, the robot's kinematic colliders |
//! | [`kinematics`] | the arms' forward kinematics, head camera pose, the expert's IK |
//! | [`robot`] | the simulated G1's actuation (arm_sdk weight blending, joint tracking, base velocity with dead-man) and its `LowState_` / `HandState_` |
//! | [`episode`] | seeded randomisation and the per-episode ground truth |
//! | [`scene`] | what the head camera sees, as boxes (room, door, handle, the robot's arms) |
//! | [`render`] | the wgpu offscreen renderer for those boxes and the JPEG encoder |
//! | [`expert`] | the stage oracle and the scripted expert (privileged state) |
//!
//! [`Sim`] ties them together and steps physics at 200 Hz; callers feed it commands and read
//! states between steps.
//!
//! ```
//! use stageact_sim::{DoorVariant, EpisodeParams, Expert, Sim};
//!
//! let mut sim = Sim::new(EpisodeParams::from_seed(7, DoorVariant::Latched));
//! let mut expert = Expert::default();
//! for _ in 0..30 {
//!     let cmd = expert.act(&sim.privileged(), 1.0 / 30.0);
//!     sim.apply_command(&cmd, 0.3);
//!     sim.advance(1.0 / 30.0);
//! }
//! // `advance` steps whole physics steps and carries the rest: 1/30 s is 6⅔ steps of 5 ms, so
//! // ticks take 7, 7, 6, … steps and 30 ticks are 200 steps, one second.
//! assert!((sim.time() - 1.0).abs() < 1e-6);
//! assert!(sim.door().latched, "a second in, the latched door is still shut");
//! ```

pub mod episode;
pub mod expert;
pub mod kinematics;
pub mod render;
pub mod robot;
pub mod scene;
pub mod world;

use rapier3d::glamx::{Quat, Vec3};

pub use episode::{DoorMix, DoorVariant, EpisodeParams, GroundTruth};
pub use expert::{Expert, Privileged, StageHolds, oracle};
pub use robot::SimRobot;
pub use world::{DoorState, World};

use stageact_robot::Command;
use stageact_robot::joints::Side;
use stageact_robot::{HandCmd, HandState, LowCmd, LowState};
use stageact_task::Stage;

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
    /// Time asked of [`Sim::advance`] and not yet stepped (under one physics step), s.
    owed: f64,
}

impl Sim {
    /// Sets up the episode.
    pub fn new(params: EpisodeParams) -> Sim {
        let robot = SimRobot::new(params.start);
        let mut world = World::new(&params, PHYSICS_DT);
        world.set_robot(&robot.base, &robot.arm_poses());
        let truth = GroundTruth { variant: params.variant, ..GroundTruth::default() };
        let mut sim = Sim { params, world, robot, truth, oracle_stage: Stage::S1, owed: 0.0 };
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
        low.motor_cmd[stageact_robot::ARM_SDK_WEIGHT_SLOT].q = 1.0;
        self.robot.apply_arm_sdk(&low);
        self.apply_velocity(cmd.velocity, velocity_duration);
    }

    /// Advances by `duration` in whole physics steps, updating the ground truth and the oracle.
    /// What is left under a step is carried to the next call, so a run of calls keeps the clock
    /// they ask for: thirty ticks of 1/30 s are one simulated second (rounding each tick to whole
    /// steps made every 30 Hz tick 7 steps, 35 ms, and lockstep runs 5 % fast against a live
    /// one).
    pub fn advance(&mut self, duration: f32) {
        let dt = f64::from(PHYSICS_DT);
        self.owed += f64::from(duration);
        // The epsilon keeps a request of exactly n steps from becoming n - 1 by rounding.
        let steps = ((self.owed + 1e-9) / dt).floor();
        self.owed = (self.owed - steps * dt).max(0.0);
        let steps = steps as usize;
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

/// One latched episode of the expert with a slower hand-over imposed: from the tick it would let go
/// of the handle (S4, the door at [`expert::HELD_OPEN`]), `gap` seconds with neither fist on the
/// door (arms down, walking on at 0.15 m/s), then the expert again, until it opens the door or 40 s
/// pass. What a policy's smoothed copy of the hand-over does; `sim/examples/hand_over_gap.rs`
/// counts it over seeds.
pub fn hand_over_gap_episode(seed: u64, gap: f32) -> HandOverGap {
    let dt = 1.0 / 30.0;
    let mut sim = Sim::new(EpisodeParams::from_seed(seed, DoorVariant::Latched));
    let mut expert = Expert::default();
    let mut left: Option<f32> = None;
    let mut latched_again = false;
    while !expert.done() && !sim.truth().success && sim.time() < 40.0 {
        let p = sim.privileged();
        let mut cmd = expert.act(&p, dt);
        if left.is_none() && expert.stage() == Stage::S4 && p.door.door_angle >= expert::HELD_OPEN {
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
    HandOverGap { handed_over: left.is_some(), latched_again, truth: sim.truth().clone() }
}

/// What [`hand_over_gap_episode`] saw.
#[derive(Debug, Clone)]
pub struct HandOverGap {
    /// Whether the expert reached its let-go (so the gap was imposed).
    pub handed_over: bool,
    /// Whether the door latched again at any tick after that.
    pub latched_again: bool,
    /// The episode's ground truth.
    pub truth: GroundTruth,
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
    fn the_oracle_prompts_the_push_once_the_latch_is_released_even_during_the_approach() {
        let mut sim = Sim::new(EpisodeParams::from_seed(2, DoorVariant::Latched));
        let mut expert = Expert::default();
        let dt = 1.0 / 30.0;
        assert_eq!(oracle(&sim.privileged(), Stage::S2), Stage::S2, "latched, far from the press point: approach");
        while sim.door().latched {
            assert!(sim.time() < 30.0, "the expert should unlatch");
            let cmd = expert.act(&sim.privileged(), dt);
            sim.apply_command(&cmd, 0.3);
            sim.advance(dt);
        }
        let p = sim.privileged();
        // Whichever stage was prompted before, a released latch on a shut door means: push.
        for previous in [Stage::S2, Stage::S3, Stage::S4] {
            assert_eq!(oracle(&p, previous), Stage::S4, "after {previous}, {:?}", p.door);
        }
    }

    #[test]
    fn thirty_ticks_are_one_simulated_second() {
        let mut sim = Sim::new(EpisodeParams::from_seed(3, DoorVariant::Latched));
        for _ in 0..3 {
            sim.advance(1.0 / 30.0);
        }
        assert!((sim.time() - 0.1).abs() < 1e-6, "three ticks are 20 physics steps: {}", sim.time());
        for _ in 0..20 {
            sim.advance(PHYSICS_DT);
        }
        assert!((sim.time() - 0.2).abs() < 1e-6, "and a step is a step: {}", sim.time());
    }

    #[test]
    fn a_hand_over_slower_than_the_experts_still_leaves_the_door_out_of_the_latch() {
        // What a policy's smoothed copy of the hand-over does: from the moment the expert would let
        // go of the handle, 0.4 s with neither fist on the door (arms down, walking on slowly).
        // The door must not swing back into the latch meanwhile (with the handle let go at
        // 0.15 rad it did on 22 of 30 seeds).
        for seed in 0..10 {
            let run = hand_over_gap_episode(seed, 0.4);
            assert!(!run.latched_again, "seed {seed}: latched again: {:?}", run.truth);
            assert!(run.handed_over && run.truth.success, "seed {seed}: {:?}", run.truth);
        }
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
}
