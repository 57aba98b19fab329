//! `stageact-server`: the StageACT console — the 30 Hz control loop, the HTTP/WebSocket server,
//! the G1 bridge, camera input, the simulator, the recorder and the command line.
//!
//! | module | owns |
//! | --- | --- |
//! | [`bridge`] | the G1 bridge at run time: the [`bridge::Robot`] trait, the Zenoh session and keys, arm_sdk / Dex-3 / LocoClient command streams |
//! | [`catalog`] | the models a console offers for `select_model`: the shipped ones (compiled in), `--model`, `--model-dir` |
//! | [`camera`] | camera input: the Unitree image server (ZeroMQ) or a Zenoh key, JPEG decoding off the control thread, the latest frame |
//! | [`cli`] | the `stageact` command line (clap derive) and its subcommands |
//! | [`control`] | the control loop thread: run controller, stage sources, inference thread, safety filter, watchdogs |
//! | [`http`] | the axum server: `/ws`, REST, `/metrics`, `/healthz`, token auth, Origin check |
//! | [`protocol`] | the v1 client/server messages (DESIGN §10) |
//! | [`record`] | the recorder (one MCAP + summary per run, crash recovery), run review reads, the paper's metrics and tables |
//! | [`sim`] | the built-in simulated G1 and door behind the robot interface (feature `sim`, on by default): the `stageact-sim` crate re-exported, with the lockstep robot, the episode driver, the expert through the safety filter and the real-time Zenoh peer |
//! | [`sync`] | the poison-tolerant `lock` helper the threads share |
//! | [`stage`] | re-export of the `stageact-task` crate: the task's stages S1–S5 |
//! | [`robot`] | re-export of the `stageact-robot` crate: the Unitree G1 wire formats (CDR codec for the hg / api messages, the LowCmd_/LowState_ CRC), the joint table, the [`robot::Command`] |

pub mod bridge;
pub mod camera;
pub mod catalog;
pub mod cli;
pub mod control;
pub mod http;
pub mod protocol;
/// The Unitree G1 wire formats, from their own crate (`stageact-robot`, no async or network
/// dependency), under the name the server's modules use.
pub use stageact_robot as robot;
pub mod record;
#[cfg(feature = "sim")]
pub mod sim;
/// The task's stages, from their own crate (`stageact-task`, shared with the simulator).
pub use stageact_task as stage;
pub mod sync;
