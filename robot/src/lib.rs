//! `stageact-robot`: the robot side of the G1 bridge — the wire formats of the Unitree messages the
//! console reads and writes, byte-identical to what the robot's DDS topics carry and `zenoh-bridge-dds` forwards
//! (one sample = the 4-byte encapsulation header + XCDR1 CDR).
//!
//! | module | owns |
//! | --- | --- |
//! | [`cdr`] | CDR primitives: header, bounds-checked [`Reader`], appending [`Writer`], [`DecodeError`], the [`CdrStruct`] / [`Message`] traits |
//! | [`hg`] | the `unitree_hg` messages: [`LowState`], [`LowCmd`], [`MotorState`], [`MotorCmd`], [`ImuState`], [`HandState`], [`HandCmd`], [`PressSensorState`], [`SportModeState`] |
//! | [`api`] | the `unitree_api` RPC messages [`Request`] and [`Response`] (LocoClient, MotionSwitcher) |
//! | [`crc`] | Unitree's CRC-32 over the C struct layout of `LowCmd_` / `LowState_` |
//! | [`joints`] | the G1 body and Dex-3 joints by name: slots, URDF limits, the arm_sdk joint set |
//! | [`any`] | [`MessageType`] / [`AnyMessage`]: a type chosen at run time (CLI, fuzzing) |
//!
//! The codec is written by hand rather than with a serialisation crate: the Unitree types are a
//! few fixed `@final` layouts, and no well-kept Rust CDR crate reproduces them exactly (XCDR1
//! alignment counted from the end of the header, either byte order on read, field-level error
//! paths) while encoding into a reused buffer without allocating. The CRC in particular needs the
//! C struct layout, which no CDR crate knows about.
//!
//! Receivers call [`Message::decode_checked`] (which drops a `LowState_` whose CRC does not
//! match, as the SDK does); senders call [`Message::encode_with_crc`] into a buffer they keep:
//!
//! ```
//! use stageact_robot::{LowCmd, Message};
//!
//! let mut cmd = LowCmd { mode_machine: 5, ..LowCmd::default() };
//! cmd.motor_cmd[29].q = 1.0; // the rt/arm_sdk weight
//! let mut buf = Vec::with_capacity(1004);
//! buf.clear();
//! cmd.encode_with_crc(&mut buf); // no allocation: the capacity is there
//! assert_eq!(buf.len(), 1004);
//! assert!(LowCmd::decode_checked(&buf).is_ok());
//! ```
//!
//! The layouts and the CRC come from `shared/reference/g1-interface.md` §2; the test vectors in
//! `robot/tests/vectors/` are serialised by Cyclone DDS's Python binding
//! (`robot/tests/vectors/make_vectors.py`).

#![warn(missing_docs)]

pub mod any;
pub mod api;
pub mod cdr;
pub mod crc;
pub mod hg;
pub mod joints;

pub use any::{AnyMessage, MessageType, UnknownType};
pub use api::{
    Request, RequestHeader, RequestIdentity, RequestLease, RequestPolicy, Response, ResponseHeader, ResponseStatus,
};
pub use cdr::{CdrStruct, DecodeError, Endian, Message, Reader, Writer};
pub use hg::{
    ARM_SDK_WEIGHT_SLOT, HandCmd, HandState, ImuState, LOW_CMD_SIZE, LOW_STATE_SIZE, LowCmd, LowState, MotorCmd,
    MotorState, NUM_MOTORS, PressSensorState, SportModeState,
};
