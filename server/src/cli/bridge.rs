//! `stageact bridge …`: look at and make the Unitree messages the G1 bridge sends and receives.
//!
//! A payload file holds one sample as it travels on DDS or Zenoh: the 4-byte encapsulation header
//! and the CDR. `decode` prints it as JSON with the IDL's field names; `encode` reads that JSON
//! back, so a message can be edited by hand:
//!
//! ```sh
//! cargo run -- bridge decode --type LowState_ server/tests/vectors/lowstate.cdr > state.json
//! cargo run -- bridge encode --type LowCmd_ cmd.json -o cmd.cdr
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand};

use crate::robot::{AnyMessage, MessageType};

/// Bridge subcommands.
#[derive(Debug, Subcommand)]
pub enum BridgeCommand {
    /// Decode a CDR payload file (header + CDR, as on the wire) and print it as JSON.
    Decode(DecodeArgs),
    /// Encode a message given as JSON (as `decode` prints it) into a CDR payload file.
    Encode(EncodeArgs),
}

/// `bridge decode`.
#[derive(Debug, Args)]
pub struct DecodeArgs {
    /// Message type: LowState_, LowCmd_, MotorState_, MotorCmd_, IMUState_, HandState_, HandCmd_,
    /// PressSensorState_, SportModeState_, Request_, Response_ (the trailing `_` is optional).
    #[arg(long = "type", value_name = "T")]
    pub ty: MessageType,
    /// The payload file.
    pub file: PathBuf,
    /// Print a LowState_ / LowCmd_ whose CRC does not match instead of refusing it.
    #[arg(long)]
    pub ignore_crc: bool,
}

/// `bridge encode`.
#[derive(Debug, Args)]
pub struct EncodeArgs {
    /// Message type (as for `decode`).
    #[arg(long = "type", value_name = "T")]
    pub ty: MessageType,
    /// The JSON file.
    pub file: PathBuf,
    /// Where to write the payload (default: standard output).
    #[arg(short, long, value_name = "OUT")]
    pub output: Option<PathBuf>,
    /// Write the JSON's `crc` as given instead of computing it (LowState_ / LowCmd_).
    #[arg(long)]
    pub keep_crc: bool,
}

/// Runs a bridge subcommand.
pub fn run(cmd: &BridgeCommand) -> anyhow::Result<()> {
    match cmd {
        BridgeCommand::Decode(args) => decode(args),
        BridgeCommand::Encode(args) => encode(args),
    }
}

fn decode(args: &DecodeArgs) -> anyhow::Result<()> {
    let bytes = read(&args.file)?;
    let msg = AnyMessage::decode(args.ty, &bytes, !args.ignore_crc)
        .with_context(|| format!("failed to decode {}", args.file.display()))?;
    let mut json = serde_json::to_string_pretty(&msg).context("failed to print the message as JSON")?;
    json.push('\n');
    std::io::stdout().lock().write_all(json.as_bytes()).context("failed to write to standard output")
}

fn encode(args: &EncodeArgs) -> anyhow::Result<()> {
    let bytes = read(&args.file)?;
    let text = std::str::from_utf8(&bytes)
        .with_context(|| format!("failed to read UTF-8 JSON from {}", args.file.display()))?;
    let msg = AnyMessage::from_json(args.ty, text)
        .with_context(|| format!("failed to parse a {} from {}", args.ty, args.file.display()))?;
    let mut out = Vec::new();
    msg.encode(&mut out, !args.keep_crc);
    match &args.output {
        Some(path) => std::fs::write(path, &out).with_context(|| format!("failed to write {}", path.display())),
        None => std::io::stdout().lock().write_all(&out).context("failed to write to standard output"),
    }
}

fn read(path: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("failed to read {}", path.display()))
}
