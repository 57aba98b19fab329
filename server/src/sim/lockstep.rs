//! The simulator as the console's robot in lockstep: [`LockstepRobot`] implements the bridge's
//! [`Robot`] trait straight over an in-process [`Sim`] (no Zenoh, no wall clock), and
//! [`LockstepHooks`] gives the loop the same oracle, truth and episode resets the Zenoh peer does.
//! The driver (`stageact eval`, tests) advances physics, renders the camera and steps the control
//! loop in turn, so an episode runs as fast as the machine allows and replays identically.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::bridge::{ArmPhase, BridgeError, BridgeStats, Command, Observation, Robot};
use crate::control::SimHooks;
use crate::robot::joints::{BODY_JOINTS, HAND_JOINTS, Side};
use crate::robot::{HandCmd, LowState, MotorCmd};
use crate::sim::{DoorMix, EpisodeParams, Sim};
use crate::stage::Stage;
use crate::sync::lock;

/// How long a velocity command holds in the simulator (the bridge's SetVelocity duration).
const VELOCITY_HOLD_S: f32 = 0.3;

#[derive(Debug)]
struct Arms {
    phase: ArmPhase,
    stopped: bool,
    cmd: Command,
    commands: u64,
    ignored: u64,
    stops: u64,
}

/// The simulator behind the [`Robot`] trait, stepped by the caller.
#[derive(Debug)]
pub struct LockstepRobot {
    sim: Arc<Mutex<Sim>>,
    arms: Mutex<Arms>,
    low: Mutex<LowState>,
}

impl LockstepRobot {
    /// A robot over `sim` (shared with the hooks and the camera).
    pub fn new(sim: Arc<Mutex<Sim>>) -> LockstepRobot {
        LockstepRobot {
            sim,
            arms: Mutex::new(Arms {
                phase: ArmPhase::Released,
                stopped: false,
                cmd: Command::default(),
                commands: 0,
                ignored: 0,
                stops: 0,
            }),
            low: Mutex::new(LowState::default()),
        }
    }

    /// The shared simulator.
    pub fn sim(&self) -> &Arc<Mutex<Sim>> {
        &self.sim
    }

    /// Applies the current command (arms at weight 1 while engaged; the velocity held for
    /// 0.3 s, as the bridge's SetVelocity) and advances physics by `dt`.
    pub fn advance(&self, dt: Duration) {
        let arms = lock(&self.arms);
        let mut sim = lock(&self.sim);
        if matches!(arms.phase, ArmPhase::Engaged) && !arms.stopped {
            sim.apply_command(&arms.cmd, VELOCITY_HOLD_S);
            let mut hand = HandCmd { motor_cmd: vec![MotorCmd::default(); HAND_JOINTS], reserve: [0; 4] };
            for side in Side::BOTH {
                for (slot, m) in hand.motor_cmd.iter_mut().enumerate() {
                    m.q = arms.cmd.hand_q[side.index()][slot];
                }
                sim.apply_hand_cmd(side, &hand);
            }
        } else {
            sim.apply_velocity([0.0; 3], VELOCITY_HOLD_S);
        }
        drop(arms);
        sim.advance(dt.as_secs_f32());
    }
}

impl Robot for LockstepRobot {
    fn observe(&self, _now: Instant, out: &mut Observation) {
        let mut low = lock(&self.low);
        let mut sim = lock(&self.sim);
        sim.lowstate(&mut low);
        out.set_lowstate(&low);
        for side in Side::BOTH {
            let h = sim.hand_state(side);
            for (i, m) in h.motor_state.iter().take(HAND_JOINTS).enumerate() {
                out.hand_q[side.index()][i] = m.q;
                out.hand_dq[side.index()][i] = m.dq;
                out.hand_tau[side.index()][i] = m.tau_est;
            }
        }
        drop(sim);
        // In lockstep the state is always this tick's.
        out.lowstate_age = Some(Duration::ZERO);
        out.hand_age = [Some(Duration::ZERO); 2];
        // The simulated robot is always in its walking controller.
        out.fsm = Some((500, 0));
        out.sport_state_age = Some(Duration::ZERO);
        let arms = lock(&self.arms);
        out.arm_phase = arms.phase;
        out.arm_weight = if matches!(arms.phase, ArmPhase::Engaged) { 1.0 } else { 0.0 };
    }

    fn command(&self, cmd: &Command) {
        let mut arms = lock(&self.arms);
        if arms.stopped {
            arms.ignored += 1;
            return;
        }
        arms.cmd = *cmd;
        arms.commands += 1;
    }

    fn engage(&self) -> Result<(), BridgeError> {
        let mut hold = Command::default();
        {
            let mut low = lock(&self.low);
            lock(&self.sim).lowstate(&mut low);
            for (i, m) in low.motor_state.iter().take(BODY_JOINTS).enumerate() {
                hold.body_q[i] = m.q;
            }
        }
        let mut arms = lock(&self.arms);
        arms.cmd = hold;
        arms.stopped = false;
        // The simulator takes the arms at once (the real bridge ramps the weight over ~1 s).
        arms.phase = ArmPhase::Engaged;
        Ok(())
    }

    fn release(&self) {
        lock(&self.arms).phase = ArmPhase::Released;
    }

    fn stop(&self) {
        let mut obs = Observation::default();
        self.observe(Instant::now(), &mut obs);
        let mut arms = lock(&self.arms);
        arms.stopped = true;
        arms.stops += 1;
        arms.cmd.velocity = [0.0; 3];
        arms.cmd.body_q = obs.body_q;
        arms.cmd.hand_q = obs.hand_q;
        drop(arms);
        lock(&self.sim).apply_velocity([0.0; 3], VELOCITY_HOLD_S);
    }

    fn stats(&self) -> BridgeStats {
        let arms = lock(&self.arms);
        BridgeStats {
            arm_sdk_sent: arms.commands,
            velocity_sent: arms.commands,
            stop_sent: arms.stops,
            commands_ignored: arms.ignored,
            ..BridgeStats::default()
        }
    }
}

/// The loop's simulator hooks over the lockstep simulator.
#[derive(Debug)]
pub struct LockstepHooks {
    sim: Arc<Mutex<Sim>>,
    doors: DoorMix,
    base_seed: u64,
}

impl LockstepHooks {
    /// Hooks over `sim`; the loop's k-th run gets episode seed `base_seed + k − 1`, with the door
    /// `doors` gives that seed.
    pub fn new(sim: Arc<Mutex<Sim>>, doors: DoorMix, base_seed: u64) -> LockstepHooks {
        LockstepHooks { sim, doors, base_seed }
    }
}

impl SimHooks for LockstepHooks {
    fn oracle(&self) -> Option<Stage> {
        Some(lock(&self.sim).oracle_stage())
    }

    fn truth(&self) -> Option<serde_json::Value> {
        serde_json::to_value(lock(&self.sim).truth()).ok()
    }

    fn reset(&self, seed: u64, door: Option<crate::protocol::Door>) {
        let variant = door.map_or_else(|| self.doors.variant(seed), super::DoorVariant::from);
        *lock(&self.sim) = Sim::new(EpisodeParams::from_seed(seed, variant));
    }

    fn base_seed(&self) -> u64 {
        self.base_seed
    }
}
