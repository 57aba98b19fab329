//! Episodes: what a seed randomises, and the ground truth the paper's tables need.
//!
//! A seed fixes everything (xoshiro256++), so `seed 17` is the same episode on every machine:
//! start distance and lateral offset, heading (up to ±1 rad, so the handle is sometimes out of
//! the camera's ±35° view and S1 "search" means turning), handle stiffness and unlatch angle,
//! door closing spring, preload, damping and mass, and the appearance (colours, light).

use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use serde::Serialize;

use super::kinematics::BasePose;
use stageact_task::Stage;

/// Which door.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DoorVariant {
    /// Spring latch: the handle must be pressed past the unlatch angle (S1→S5).
    #[default]
    Latched,
    /// Latch disabled: the door opens with a push (S1→S4→S5).
    NoLatch,
}

/// Which doors a set of episodes opens: one variant, or a seeded mix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DoorMix {
    /// Every episode has this door.
    Only(DoorVariant),
    /// Each seed's door is latch-free with this probability, decided by the seed alone
    /// ([`DoorMix::variant`]), so a seed is the same episode in every model's evaluation and the
    /// demonstrations. The doors look the same either way: the seed's appearance does not depend
    /// on the variant.
    Mixed {
        /// Probability of a latch-free door, 0–1.
        latch_free: f64,
    },
}

impl DoorMix {
    /// The door of episode `seed`.
    pub fn variant(self, seed: u64) -> DoorVariant {
        match self {
            DoorMix::Only(v) => v,
            DoorMix::Mixed { latch_free } => {
                // splitmix64 of the seed (a different stream from the episode's xoshiro draws).
                let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15) ^ 0xD00D_D00D_D00D_D00D;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                let u = (z >> 11) as f64 / (1u64 << 53) as f64;
                if u < latch_free { DoorVariant::NoLatch } else { DoorVariant::Latched }
            }
        }
    }

    /// In words: `latched`, `no-latch`, or `mixed (50% latch-free)`.
    pub fn describe(self) -> String {
        match self {
            DoorMix::Only(DoorVariant::Latched) => "latched".into(),
            DoorMix::Only(DoorVariant::NoLatch) => "no-latch".into(),
            DoorMix::Mixed { latch_free } => format!("mixed ({:.0}% latch-free)", latch_free * 100.0),
        }
    }
}

/// An RGB colour, components 0–1.
pub type Rgb = [f32; 3];

/// Everything one episode's seed decides.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeParams {
    /// The seed.
    pub seed: u64,
    /// Door variant.
    pub variant: DoorVariant,
    /// Whether the latch is active (`variant == Latched`).
    pub latch_enabled: bool,
    /// Robot start pose.
    pub start: BasePose,
    /// Handle return spring, N·m/rad.
    pub handle_stiffness: f32,
    /// Handle angle that releases the latch, rad.
    pub unlatch_angle: f32,
    /// Door closing spring, N·m/rad.
    pub door_stiffness: f32,
    /// Closing torque when shut, N·m.
    pub door_preload: f32,
    /// Hinge damping, N·m·s/rad.
    pub door_damping: f32,
    /// Door mass, kg.
    pub door_mass: f32,
    /// Appearance: wall, door, handle, floor colours.
    pub colors: [Rgb; 4],
    /// Light direction (world, towards the light) and intensity.
    pub light: ([f32; 3], f32),
}

impl EpisodeParams {
    /// The episode for `seed`.
    pub fn from_seed(seed: u64, variant: DoorVariant) -> EpisodeParams {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut u = |lo: f32, hi: f32| rng.random_range(lo..hi);
        let start = BasePose { x: -u(1.0, 1.6), y: u(-0.45, 0.25), yaw: u(-1.0, 1.0) };
        let handle_stiffness = u(1.0, 3.0);
        let unlatch_angle = u(0.40, 0.55);
        let door_stiffness = u(3.0, 8.0);
        let door_preload = u(1.5, 4.0);
        let door_damping = u(2.0, 8.0);
        let door_mass = u(12.0, 20.0);
        let mut color = |base: Rgb, spread: f32| base.map(|c| (c + u(-spread, spread)).clamp(0.0, 1.0));
        let colors = [
            color([0.82, 0.80, 0.74], 0.12),
            color([0.55, 0.36, 0.22], 0.15),
            color([0.75, 0.75, 0.78], 0.10),
            color([0.45, 0.45, 0.48], 0.10),
        ];
        let light = ([u(-0.6, 0.2), u(-0.5, 0.5), 1.0], u(0.7, 1.2));
        EpisodeParams {
            seed,
            variant,
            latch_enabled: variant == DoorVariant::Latched,
            start,
            handle_stiffness,
            unlatch_angle,
            door_stiffness,
            door_preload,
            door_damping,
            door_mass,
            colors,
            light,
        }
    }
}

/// Door angle past which the door counts as open.
pub const OPEN_ANGLE: f32 = 0.9;
/// How far past the wall plane the robot's base must be to count as through.
pub const THROUGH_X: f32 = 0.45;

/// Per-episode ground truth, kept up to date as the episode runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroundTruth {
    /// The episode's door.
    pub variant: DoorVariant,
    /// Door open past [`OPEN_ANGLE`] and the robot through the door plane.
    pub success: bool,
    /// When success was reached, s.
    pub success_time: Option<f64>,
    /// The stage the task was in (by the oracle) when the episode ended without success.
    pub failed_stage: Option<Stage>,
    /// When each stage was first entered (by the oracle), s.
    pub stage_entered: [Option<f64>; 5],
    /// The largest door angle seen, rad.
    pub max_door_angle: f32,
    /// Whether the latch was ever released.
    pub unlatched: bool,
    /// Times the robot bumped into the wall or the closed door.
    pub bumps: u32,
}

impl Default for GroundTruth {
    fn default() -> Self {
        GroundTruth {
            variant: DoorVariant::Latched,
            success: false,
            success_time: None,
            failed_stage: None,
            stage_entered: [None; 5],
            max_door_angle: 0.0,
            unlatched: false,
            bumps: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_are_reproducible_and_spread() {
        let a = EpisodeParams::from_seed(17, DoorVariant::Latched);
        assert_eq!(a, EpisodeParams::from_seed(17, DoorVariant::Latched));
        assert_ne!(a, EpisodeParams::from_seed(18, DoorVariant::Latched));
        let yaws: Vec<f32> = (0..200).map(|s| EpisodeParams::from_seed(s, DoorVariant::Latched).start.yaw).collect();
        assert!(yaws.iter().any(|y| y.abs() > 0.7), "some starts have the handle out of view");
        assert!(yaws.iter().any(|y| y.abs() < 0.2));
        assert!(!EpisodeParams::from_seed(1, DoorVariant::NoLatch).latch_enabled);
    }

    #[test]
    fn a_mix_is_decided_by_the_seed_and_close_to_its_share() {
        let mix = DoorMix::Mixed { latch_free: 0.5 };
        let free = (0..1000).filter(|&s| mix.variant(s) == DoorVariant::NoLatch).count();
        assert!((450..=550).contains(&free), "{free} of 1000 latch-free");
        assert!((0..50).all(|s| mix.variant(s) == mix.variant(s)));
        assert!((0..100).all(|s| DoorMix::Mixed { latch_free: 0.0 }.variant(s) == DoorVariant::Latched));
        assert!((0..100).all(|s| DoorMix::Mixed { latch_free: 1.0 }.variant(s) == DoorVariant::NoLatch));
        // The two doors of a seed look the same.
        let (a, b) =
            (EpisodeParams::from_seed(9, DoorVariant::Latched), EpisodeParams::from_seed(9, DoorVariant::NoLatch));
        assert_eq!((a.colors, a.light, a.start), (b.colors, b.light, b.start));
    }
}
