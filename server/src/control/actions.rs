//! Where each of the model's `state_names` comes from in the robot's observation, and where each
//! of its `action_names` goes in a bridge [`Command`]: built once from the contract, applied every
//! tick without allocating. Joint names are the G1's (`robot::joints`); the base velocity actions
//! are `base_vx`, `base_vy`, `base_yaw_rate`.

use stageact_policy::Contract;

use crate::bridge::{Command, Observation};
use crate::robot::joints::{JointRef, lookup};

/// The velocity action names, in `Command::velocity` order.
pub const VELOCITY_ACTIONS: [&str; 3] = ["base_vx", "base_vy", "base_yaw_rate"];

#[derive(Debug, Clone, Copy, PartialEq)]
enum Slot {
    Joint(JointRef),
    Velocity(usize),
}

/// The model ⇄ robot name mapping.
#[derive(Debug, Clone)]
pub struct ActionMap {
    state: Vec<JointRef>,
    action: Vec<Slot>,
}

impl ActionMap {
    /// Builds the mapping; every name must be a G1 joint (or a velocity action).
    pub fn new(contract: &Contract) -> Result<ActionMap, String> {
        let state = joint_refs("state_names", &contract.state_names)?;
        let action = contract
            .action_names
            .iter()
            .enumerate()
            .map(|(i, n)| match VELOCITY_ACTIONS.iter().position(|v| v == n) {
                Some(k) => Ok(Slot::Velocity(k)),
                None => lookup(n).map(Slot::Joint).ok_or_else(|| {
                    format!("action_names[{i}] = {n:?}: expected a G1 joint name or one of {VELOCITY_ACTIONS:?}")
                }),
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ActionMap { state, action })
    }

    /// Fills the model's `qpos` from an observation.
    pub fn fill_state(&self, obs: &Observation, qpos: &mut [f32]) {
        fill_positions(&self.state, obs, qpos);
    }

    /// Writes an action into `cmd`, on top of what it holds (joints the model does not drive keep
    /// their value; velocity not in the action is 0).
    pub fn apply(&self, action: &[f32], cmd: &mut Command) {
        cmd.velocity = [0.0; 3];
        for (v, slot) in action.iter().zip(&self.action) {
            match *slot {
                Slot::Joint(JointRef::Body(i)) => cmd.body_q[i] = *v,
                Slot::Joint(JointRef::Hand(side, s)) => cmd.hand_q[side.index()][s] = *v,
                Slot::Velocity(k) => cmd.velocity[k] = *v,
            }
        }
    }
}

impl ActionMap {
    /// The inverse of [`apply`](Self::apply): the model's action vector for a command (what a
    /// demonstrator's command is recorded as).
    pub fn fill_action(&self, cmd: &Command, action: &mut [f32]) {
        for (dst, slot) in action.iter_mut().zip(&self.action) {
            *dst = match *slot {
                Slot::Joint(JointRef::Body(i)) => cmd.body_q[i],
                Slot::Joint(JointRef::Hand(side, s)) => cmd.hand_q[side.index()][s],
                Slot::Velocity(k) => cmd.velocity[k],
            };
        }
    }
}

/// Each of `names` (a model's `field`) as a G1 joint, or an error naming the first that is not one.
pub fn joint_refs(field: &str, names: &[String]) -> Result<Vec<JointRef>, String> {
    names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            lookup(n).ok_or_else(|| format!("{field}[{i}] = {n:?}: expected a G1 joint name (e.g. left_elbow)"))
        })
        .collect()
}

/// The measured position of each joint of `joints`, in that order, into `out`.
pub fn fill_positions(joints: &[JointRef], obs: &Observation, out: &mut [f32]) {
    for (dst, j) in out.iter_mut().zip(joints) {
        *dst = match *j {
            JointRef::Body(i) => obs.body_q[i],
            JointRef::Hand(side, slot) => obs.hand_q[side.index()][slot],
        };
    }
}

/// The command that holds what the robot measures now, velocity 0.
pub fn hold_measured(obs: &Observation) -> Command {
    Command { body_q: obs.body_q, hand_q: obs.hand_q, velocity: [0.0; 3] }
}
