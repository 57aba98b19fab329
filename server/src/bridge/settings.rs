//! The `[bridge]` table of the console's config file: what a lab may tune on its robot — the
//! arm_sdk gains per joint group or joint, the joint set and the joints held, the weight ramps,
//! the publish rates, the robot-side dead-man time, the CRC check, the gravity feed-forward's
//! URDF — on top of the defaults
//! (which come from Unitree's examples). Times are in milliseconds, as in `[safety]`; joints are
//! named as in the URDF without `_joint` (`left_elbow`, `waist_pitch`). Unknown keys and joint
//! names are refused by name, and the result goes through the bridge's own checks (those of
//! [`BridgeConfig::validate`]: no joint at weight > 0 with zero gains, ramps > 0, rates 1–1000 Hz).
//!
//! ```toml
//! [bridge]
//! arm_ramp_down = 3000
//! velocity_duration = 200
//! [bridge.gains]
//! shoulder = { kp = 60, kd = 2 }      # a group: every joint whose name has this word
//! left_wrist_yaw = { kp = 30 }        # one joint (applied after the groups)
//! ```

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Deserialize;

use super::BridgeConfig;
use crate::robot::joints::{ARM_SDK_JOINTS, BODY};

/// The joint groups `[bridge.gains]` accepts besides joint names: a group covers every body joint
/// whose name contains the word.
pub const GAIN_GROUPS: [&str; 4] = ["waist", "shoulder", "elbow", "wrist"];

/// One entry of `[bridge.gains]`: either gain may be left out (kept).
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// Stiffness, N·m/rad.
    pub kp: Option<f32>,
    /// Damping, N·m·s/rad.
    pub kd: Option<f32>,
}

/// The `[bridge]` table as written; every field optional.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BridgeSettings {
    /// `rt/arm_sdk` rate, Hz.
    pub arm_rate_hz: Option<f64>,
    /// The body joints commanded through arm_sdk, by name.
    pub arm_joints: Option<Vec<String>>,
    /// Of those, the ones held at the pose measured on engage.
    pub arm_held: Option<Vec<String>>,
    /// Velocity limit of the commanded arm positions, rad/s.
    pub arm_max_velocity: Option<f32>,
    /// Weight ramp 0 → 1, ms.
    pub arm_ramp_up: Option<u64>,
    /// Weight ramp 1 → 0, ms.
    pub arm_ramp_down: Option<u64>,
    /// Gains per group ([`GAIN_GROUPS`]) or joint name.
    pub gains: Option<BTreeMap<String, Gains>>,
    /// Dex-3 command rate, Hz.
    pub hand_rate_hz: Option<f64>,
    /// Dex-3 stiffness.
    pub hand_kp: Option<f32>,
    /// Dex-3 damping.
    pub hand_kd: Option<f32>,
    /// Dex-3 velocity limit, rad/s.
    pub hand_max_velocity: Option<f32>,
    /// The `duration` of every SetVelocity (the robot-side dead-man time), ms.
    pub velocity_duration: Option<u64>,
    /// How long a LocoClient request may go unanswered, ms.
    pub response_timeout: Option<u64>,
    /// Drop `rt/lowstate` samples whose CRC fails.
    pub check_lowstate_crc: Option<bool>,
    /// Engaging is refused when the latest `rt/lowstate` is older than this, ms.
    pub engage_max_state_age: Option<u64>,
    /// The robot's URDF for the gravity feed-forward (off without it).
    pub gravity_urdf: Option<std::path::PathBuf>,
    /// How much of the feed-forward is sent (0–1.5, default 1).
    pub gravity_scale: Option<f32>,
}

/// A waist or arm joint by name (arm_sdk commands those only; the legs are the locomotion
/// controller's).
fn slot(name: &str, field: &str) -> Result<usize, String> {
    ARM_SDK_JOINTS.iter().copied().find(|&i| BODY[i].name == name).ok_or_else(|| {
        format!(
            "[bridge] {field}: `{name}` is not a G1 waist or arm joint (arm_sdk commands slots 12–28); expected one of {}",
            ARM_SDK_JOINTS.iter().map(|&i| BODY[i].name).collect::<Vec<_>>().join(", ")
        )
    })
}

fn slots(names: &[String], field: &str) -> Result<Vec<usize>, String> {
    names.iter().map(|n| slot(n, field)).collect()
}

impl BridgeSettings {
    /// The defaults with this table applied, validated; errors name the field.
    pub fn apply(&self, mut cfg: BridgeConfig) -> Result<BridgeConfig, String> {
        let ms = Duration::from_millis;
        let arm = &mut cfg.arm;
        if let Some(v) = self.arm_rate_hz {
            arm.rate_hz = v;
        }
        if let Some(j) = &self.arm_joints {
            arm.joints = slots(j, "arm_joints")?;
            // Held joints must be commanded: keep only those still in the set unless given.
            arm.held.retain(|h| arm.joints.contains(h));
        }
        if let Some(h) = &self.arm_held {
            arm.held = slots(h, "arm_held")?;
        }
        if let Some(v) = self.arm_max_velocity {
            arm.max_velocity = v;
        }
        if let Some(v) = self.arm_ramp_up {
            arm.ramp_up = ms(v);
        }
        if let Some(v) = self.arm_ramp_down {
            arm.ramp_down = ms(v);
        }
        if let Some(path) = &self.gravity_urdf {
            let model = super::gravity::GravityModel::from_urdf_file(path)
                .map_err(|e| format!("[bridge] gravity_urdf: {e}"))?;
            arm.gravity = Some(std::sync::Arc::new(model));
        }
        if let Some(v) = self.gravity_scale {
            arm.gravity_scale = v;
        }
        if let Some(gains) = &self.gains {
            // Groups first, then single joints, so that a joint's own entry wins.
            let (groups, joints): (Vec<_>, Vec<_>) = gains.iter().partition(|(k, _)| GAIN_GROUPS.contains(&k.as_str()));
            for (key, g) in groups {
                for &i in &ARM_SDK_JOINTS {
                    if BODY[i].name.split('_').any(|w| w == key) {
                        set_gains(&mut arm.kp[i], &mut arm.kd[i], g, key)?;
                    }
                }
            }
            for (key, g) in joints {
                let i = slot(key, "gains").map_err(|e| format!("{e}; or a group: {}", GAIN_GROUPS.join(", ")))?;
                set_gains(&mut arm.kp[i], &mut arm.kd[i], g, key)?;
            }
        }
        let hand = &mut cfg.hand;
        if let Some(v) = self.hand_rate_hz {
            hand.rate_hz = v;
        }
        if let Some(v) = self.hand_kp {
            hand.kp = v;
        }
        if let Some(v) = self.hand_kd {
            hand.kd = v;
        }
        if let Some(v) = self.hand_max_velocity {
            hand.max_velocity = v;
        }
        if let Some(v) = self.velocity_duration {
            cfg.sport.velocity_duration = ms(v);
        }
        if let Some(v) = self.response_timeout {
            cfg.sport.response_timeout = ms(v);
        }
        if let Some(v) = self.check_lowstate_crc {
            cfg.check_lowstate_crc = v;
        }
        if let Some(v) = self.engage_max_state_age {
            cfg.engage_max_state_age = ms(v);
        }
        (cfg.arm.validate().and(cfg.hand.validate()).and(cfg.sport.validate())).map_err(|e| format!("[bridge] {e}"))?;
        Ok(cfg)
    }
}

fn set_gains(kp: &mut f32, kd: &mut f32, g: &Gains, key: &str) -> Result<(), String> {
    for (name, v) in [("kp", g.kp), ("kd", g.kd)] {
        if let Some(v) = v
            && !(v.is_finite() && v > 0.0 && v <= 500.0)
        {
            return Err(format!("[bridge.gains] {key}.{name}: expected 0 < {name} ≤ 500, found {v}"));
        }
    }
    *kp = g.kp.unwrap_or(*kp);
    *kd = g.kd.unwrap_or(*kd);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::joints::{WAIST_PITCH, WAIST_ROLL};

    fn parse(toml_text: &str) -> Result<BridgeConfig, String> {
        let s: BridgeSettings = toml::from_str(toml_text).map_err(|e| e.to_string())?;
        s.apply(BridgeConfig::default())
    }

    fn at(name: &str) -> usize {
        BODY.iter().position(|j| j.name == name).unwrap()
    }

    #[test]
    fn an_empty_table_keeps_the_defaults() {
        assert_eq!(parse("").unwrap(), BridgeConfig::default());
    }

    #[test]
    fn groups_then_joints_set_the_gains_and_times_are_milliseconds() {
        let c = parse(
            "arm_ramp_down = 3000\nvelocity_duration = 200\ncheck_lowstate_crc = false\n\
             [gains]\nshoulder = { kp = 60, kd = 2 }\nleft_shoulder_yaw = { kp = 30 }\n",
        )
        .unwrap();
        assert_eq!(c.arm.ramp_down, Duration::from_secs(3));
        assert_eq!(c.sport.velocity_duration, Duration::from_millis(200));
        assert!(!c.check_lowstate_crc);
        assert_eq!((c.arm.kp[at("right_shoulder_pitch")], c.arm.kd[at("right_shoulder_pitch")]), (60.0, 2.0));
        assert_eq!((c.arm.kp[at("left_shoulder_yaw")], c.arm.kd[at("left_shoulder_yaw")]), (30.0, 2.0));
        let d = BridgeConfig::default();
        assert_eq!(c.arm.kp[at("left_elbow")], d.arm.kp[at("left_elbow")], "other joints keep theirs");
    }

    #[test]
    fn the_joint_set_and_held_joints_are_named_and_checked() {
        let c = parse("arm_joints = [\"waist_yaw\", \"left_elbow\", \"right_elbow\"]\n").unwrap();
        assert_eq!(c.arm.joints, vec![at("waist_yaw"), at("left_elbow"), at("right_elbow")]);
        assert!(c.arm.held.is_empty(), "waist roll/pitch are no longer commanded, so not held");
        let c = parse("arm_held = [\"waist_roll\"]\n").unwrap();
        assert_eq!(c.arm.held, vec![WAIST_ROLL]);
        assert!(!c.arm.held.contains(&WAIST_PITCH));
        let e = parse("arm_joints = [\"left_elbow_joint\"]\n").unwrap_err();
        assert!(e.contains("arm_joints") && e.contains("`left_elbow_joint` is not a G1 waist or arm joint"), "{e}");
        let e = parse("arm_joints = [\"left_knee\"]\n").unwrap_err();
        assert!(e.contains("`left_knee` is not a G1 waist or arm joint"), "the legs are locomotion's: {e}");
        let e = parse("arm_joints = [\"left_elbow\"]\narm_held = [\"waist_roll\"]\n").unwrap_err();
        assert!(e.contains("[bridge] arm held: slot 13 is not among the commanded joints"), "{e}");
    }

    #[test]
    fn the_gravity_urdf_is_loaded_or_refused_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("stageact-gravity-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let urdf = dir.join("arm.urdf");
        std::fs::write(&urdf, super::super::gravity::TEST_ARM_URDF).unwrap();
        let c = parse(&format!("gravity_urdf = {:?}\ngravity_scale = 0.8\n", urdf.display().to_string())).unwrap();
        assert!((c.arm.gravity.as_ref().unwrap().mass() - 13.0).abs() < 1e-9);
        assert_eq!(c.arm.gravity_scale, 0.8);
        let e = parse("gravity_urdf = \"/nonexistent/g1.urdf\"\n").unwrap_err();
        assert!(e.starts_with("[bridge] gravity_urdf: reading the URDF /nonexistent/g1.urdf"), "{e}");
        let e = parse(&format!("gravity_urdf = {:?}\ngravity_scale = 3\n", urdf.display().to_string())).unwrap_err();
        assert!(e.contains("gravity_scale: expected 0–1.5, found 3"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn settings_that_would_hurt_are_refused_by_name() {
        let e = parse("[gains]\nwaist = { kp = 0 }\n").unwrap_err();
        assert!(e.contains("[bridge.gains] waist.kp: expected 0 < kp ≤ 500, found 0"), "{e}");
        let e = parse("[gains]\nelbows = { kp = 10 }\n").unwrap_err();
        assert!(e.contains("`elbows` is not a G1 waist or arm joint") && e.contains("or a group: waist"), "{e}");
        let e = parse("arm_ramp_up = 0\n").unwrap_err();
        assert!(e.contains("ramp"), "{e}");
        let e = parse("velocity_duration = 5000\n").unwrap_err();
        assert!(e.contains("velocity_duration"), "{e}");
        let e = parse("arm_rate = 250\n").unwrap_err();
        assert!(e.contains("arm_rate"), "unknown keys are refused: {e}");
        let e = parse("[gains]\nwaist = { kp = 60, kq = 1 }\n").unwrap_err();
        assert!(e.contains("kq"), "{e}");
    }
}
