//! The safety filter between the scheduler and the bridge, and the watchdog limits. No client can
//! turn any of it off: joint targets are clamped to the G1 limits and rate-limited per tick, the
//! base velocity is bounded, non-finite values never reach the robot.

use std::time::Duration;

use serde::Serialize;

use crate::bridge::Command;
use crate::robot::joints::{BODY, HAND_JOINTS, Side, hand_limits};

/// The hard velocity bounds; configuration may only lower them.
pub const MAX_LINEAR: f32 = 1.0;
/// rad/s.
pub const MAX_YAW_RATE: f32 = 1.0;

/// Limits and watchdog timeouts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyConfig {
    /// Largest change of a joint target per control tick, rad.
    pub max_step: f32,
    /// |vx|, |vy| bound, m/s (≤ 1).
    pub max_linear: f32,
    /// |yaw rate| bound, rad/s (≤ 1).
    pub max_yaw_rate: f32,
    /// Robot state older than this faults the run.
    #[serde(with = "millis")]
    pub state_timeout: Duration,
    /// A camera frame older than this faults the run.
    #[serde(with = "millis")]
    pub camera_timeout: Duration,
    /// The controlling operator's heartbeat older than this pauses the run.
    #[serde(with = "millis")]
    pub heartbeat_timeout: Duration,
    /// Arming that has not reached full weight after this faults the run.
    #[serde(with = "millis")]
    pub arming_timeout: Duration,
}

mod millis {
    use std::time::Duration;

    pub fn serialize<S: serde::Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(d.as_millis() as u64)
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let ms: u64 = serde::Deserialize::deserialize(d)?;
        Ok(Duration::from_millis(ms))
    }
}

impl Default for SafetyConfig {
    fn default() -> SafetyConfig {
        SafetyConfig {
            max_step: 0.05,
            max_linear: MAX_LINEAR,
            max_yaw_rate: MAX_YAW_RATE,
            state_timeout: Duration::from_millis(100),
            camera_timeout: Duration::from_millis(200),
            heartbeat_timeout: Duration::from_secs(1),
            arming_timeout: Duration::from_secs(5),
        }
    }
}

/// A named set of limits for `serve --profile`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Profile {
    /// The defaults: the policy's own bounds (|v| ≤ 1 m/s, |yaw rate| ≤ 1 rad/s, 0.05 rad per tick).
    #[default]
    Standard,
    /// The first sessions on a robot: walking at most 0.3 m/s and 0.3 rad/s (the cap of Unitree's
    /// xr_teleoperate joystick mapping) and joint targets stepping at most 0.02 rad per tick
    /// (0.6 rad/s at 30 Hz).
    FirstRun,
}

impl SafetyConfig {
    /// This configuration under `profile`: `Standard` leaves it as it is; `FirstRun` lowers the
    /// motion limits (joint step, walking and turning speed) to the first-run values where they
    /// are higher, and never raises any. Timeouts are the table's own either way.
    pub fn with_profile(&self, profile: Profile) -> SafetyConfig {
        match profile {
            Profile::Standard => *self,
            Profile::FirstRun => SafetyConfig {
                max_step: self.max_step.min(0.02),
                max_linear: self.max_linear.min(0.3),
                max_yaw_rate: self.max_yaw_rate.min(0.3),
                ..*self
            },
        }
    }

    /// Checks the values: velocity bounds may only be lowered, steps and timeouts must be positive.
    pub fn validate(&self) -> Result<(), String> {
        let bad = |field: &str, expected: &str, found: String| {
            Err(format!("safety.{field}: expected {expected}, found {found}"))
        };
        if !(self.max_step > 0.0 && self.max_step <= 0.5) {
            return bad("max_step", "a step in (0, 0.5] rad per tick", self.max_step.to_string());
        }
        if !(self.max_linear >= 0.0 && self.max_linear <= MAX_LINEAR) {
            return bad("max_linear", "0 ≤ m/s ≤ 1 (the bound can only be lowered)", self.max_linear.to_string());
        }
        if !(self.max_yaw_rate >= 0.0 && self.max_yaw_rate <= MAX_YAW_RATE) {
            return bad("max_yaw_rate", "0 ≤ rad/s ≤ 1 (the bound can only be lowered)", self.max_yaw_rate.to_string());
        }
        for (name, d) in [
            ("state_timeout", self.state_timeout),
            ("camera_timeout", self.camera_timeout),
            ("heartbeat_timeout", self.heartbeat_timeout),
            ("arming_timeout", self.arming_timeout),
        ] {
            if d.is_zero() {
                return bad(name, "a timeout above 0 ms", "0".into());
            }
        }
        Ok(())
    }
}

/// What the filter changed this tick.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Clamped {
    /// Targets moved to a joint limit.
    pub limits: u32,
    /// Targets held back by the step limit.
    pub steps: u32,
    /// Velocity components bounded.
    pub velocity: u32,
}

/// Non-finite values in a command: the model misbehaved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("non-finite {what} at index {index}")]
pub struct NonFinite {
    /// `body target`, `hand target` or `velocity`.
    pub what: &'static str,
    /// Index within it.
    pub index: usize,
}

/// Clamps commands; remembers the last safe one for the step limit and for holding.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    cfg: SafetyConfig,
    last: Command,
}

fn step_toward(last: f32, target: f32, max: f32, clamped: &mut u32) -> f32 {
    let d = target - last;
    if d.abs() > max {
        *clamped += 1;
        last + max.copysign(d)
    } else {
        target
    }
}

impl SafetyFilter {
    /// A filter starting from `hold` (the measured pose when a run starts).
    pub fn new(cfg: SafetyConfig, hold: Command) -> SafetyFilter {
        SafetyFilter { cfg, last: Command { velocity: [0.0; 3], ..hold } }
    }

    /// Restarts from `hold`.
    pub fn reset(&mut self, hold: Command) {
        self.last = Command { velocity: [0.0; 3], ..hold };
    }

    /// The settings.
    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// The last command that passed, with zero velocity: what "hold" sends.
    pub fn hold(&self) -> Command {
        Command { velocity: [0.0; 3], ..self.last }
    }

    /// Makes `cmd` safe in place: refuses non-finite values (leaving `cmd` untouched and the last
    /// safe command in force), clamps to the limits, limits the step from the last command and
    /// bounds the velocity.
    pub fn apply(&mut self, cmd: &mut Command) -> Result<Clamped, NonFinite> {
        if let Some(index) = cmd.body_q.iter().position(|v| !v.is_finite()) {
            return Err(NonFinite { what: "body target", index });
        }
        if let Some(index) = cmd.hand_q.iter().flatten().position(|v| !v.is_finite()) {
            return Err(NonFinite { what: "hand target", index });
        }
        if let Some(index) = cmd.velocity.iter().position(|v| !v.is_finite()) {
            return Err(NonFinite { what: "velocity", index });
        }
        let mut c = Clamped::default();
        for ((q, joint), last) in cmd.body_q.iter_mut().zip(&BODY).zip(&self.last.body_q) {
            let limited = q.clamp(joint.lower, joint.upper);
            c.limits += u32::from(limited != *q);
            *q = step_toward(*last, limited, self.cfg.max_step, &mut c.steps);
        }
        for side in Side::BOTH {
            for slot in 0..HAND_JOINTS {
                let [lo, hi] = hand_limits(side, slot);
                let q = &mut cmd.hand_q[side.index()][slot];
                let limited = q.clamp(lo.min(hi), hi.max(lo));
                c.limits += u32::from(limited != *q);
                *q = step_toward(self.last.hand_q[side.index()][slot], limited, self.cfg.max_step, &mut c.steps);
            }
        }
        let bounds = [self.cfg.max_linear, self.cfg.max_linear, self.cfg.max_yaw_rate];
        for (v, b) in cmd.velocity.iter_mut().zip(bounds) {
            let bounded = v.clamp(-b, b);
            c.velocity += u32::from(bounded != *v);
            *v = bounded;
        }
        self.last = *cmd;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_run_profile_only_tightens() {
        let first = SafetyConfig::default().with_profile(Profile::FirstRun);
        assert!(first.validate().is_ok());
        assert_eq!((first.max_linear, first.max_yaw_rate, first.max_step), (0.3, 0.3, 0.02));
        // A table looser than the profile is tightened to it; a stricter value and the table's
        // timeouts (a test's generous camera timeout, say) are kept.
        let table = SafetyConfig {
            max_linear: 0.8,
            max_yaw_rate: 0.1,
            camera_timeout: Duration::from_millis(1500),
            ..SafetyConfig::default()
        };
        let both = table.with_profile(Profile::FirstRun);
        assert_eq!((both.max_linear, both.max_yaw_rate, both.max_step), (0.3, 0.1, 0.02));
        assert_eq!(both.camera_timeout, Duration::from_millis(1500));
        assert_eq!(table.with_profile(Profile::Standard), table, "the standard profile changes nothing");
        // Through the filter: a policy asking 1 m/s and 1 rad/s walks at 0.3.
        let hold = Command::default();
        let mut f = SafetyFilter::new(first, hold);
        let mut cmd = Command { velocity: [1.0, -1.0, 1.0], ..Command::default() };
        f.apply(&mut cmd).unwrap();
        assert_eq!(cmd.velocity, [0.3, -0.3, 0.3]);
    }

    fn zero() -> Command {
        Command::default()
    }

    #[test]
    fn limits_steps_and_velocity_are_enforced() {
        let mut f = SafetyFilter::new(SafetyConfig::default(), zero());
        let mut cmd = zero();
        cmd.body_q[15] = 10.0; // far past the shoulder pitch limit
        cmd.velocity = [3.0, -2.0, 0.5];
        let c = f.apply(&mut cmd).unwrap();
        assert_eq!(cmd.body_q[15], 0.05, "one step toward the clamped target");
        assert_eq!(cmd.velocity, [1.0, -1.0, 0.5]);
        assert_eq!((c.limits, c.steps, c.velocity), (1, 1, 2));
        for _ in 0..200 {
            let mut again = zero();
            again.body_q[15] = 10.0;
            f.apply(&mut again).unwrap();
            cmd = again;
        }
        assert_eq!(cmd.body_q[15], BODY[15].upper, "converges to the limit, never past it");
    }

    #[test]
    fn non_finite_commands_are_refused_and_hold_stays() {
        let mut f = SafetyFilter::new(SafetyConfig::default(), zero());
        let mut ok = zero();
        ok.body_q[18] = 0.04;
        f.apply(&mut ok).unwrap();
        let mut bad = zero();
        bad.velocity[2] = f32::NAN;
        assert_eq!(f.apply(&mut bad), Err(NonFinite { what: "velocity", index: 2 }));
        assert_eq!(f.hold().body_q[18], 0.04);
        assert_eq!(f.hold().velocity, [0.0; 3]);
    }

    #[test]
    fn the_velocity_bound_can_only_be_lowered() {
        let cfg = SafetyConfig { max_linear: 2.0, ..SafetyConfig::default() };
        let e = cfg.validate().unwrap_err();
        assert!(e.contains("safety.max_linear") && e.contains("found 2"), "{e}");
        assert!(SafetyConfig { max_linear: 0.3, ..SafetyConfig::default() }.validate().is_ok());
    }
}
