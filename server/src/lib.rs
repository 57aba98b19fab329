//! `stageact-server`: the StageACT console — command line today; the HTTP/WebSocket server, the
//! 30 Hz control loop, the G1 bridge, the simulator and the recorder join it as they land.
//!
//! | module | owns |
//! | --- | --- |
//! | [`cli`] | the `stageact` command line (clap derive) and its subcommands |
//! | [`robot`] | the Unitree G1 wire formats: CDR codec for the hg / api messages, the LowCmd_/LowState_ CRC |

pub mod cli;
pub mod robot;
