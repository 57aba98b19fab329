//! The simulator behind the console's robot interface. The simulator itself — physics, the
//! simulated G1, episodes, the head camera's scene and renderer, the oracle and the expert — is
//! the `stageact-sim` crate, re-exported here whole; this module is what connects it to the
//! console and to Zenoh.
//!
//! | module | owns |
//! | --- | --- |
//! | [`camera`] | the head camera in lockstep ([`camera::HeadCamera`]) and on the peer's `sim-camera` thread, with the image server's header |
//! | [`lockstep`] | [`lockstep::LockstepRobot`]: the simulator as the control loop's robot, one tick = one physics step of 1/30 s |
//! | [`driver`] | lockstep episodes through the full control loop (`stageact eval`, `stageact demos`) |
//! | [`expert_run`] | the scripted expert through the console's safety filter, without the loop |
//! | [`peer`] | the simulator as a real-time Zenoh peer on the robot's keys (`stageact sim`) |

pub use stageact_sim::*;

pub mod camera;
pub mod driver;
pub mod expert_run;
pub mod lockstep;
pub mod peer;

pub use camera::HeadCamera;
pub use expert_run::{run_expert, run_observed, run_with};
pub use peer::{PeerOptions, SimPeer};

impl From<crate::protocol::Door> for DoorVariant {
    fn from(d: crate::protocol::Door) -> Self {
        match d {
            crate::protocol::Door::Latched => DoorVariant::Latched,
            crate::protocol::Door::NoLatch => DoorVariant::NoLatch,
        }
    }
}
