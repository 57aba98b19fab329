//! `stageact-robot`: the robot side of the G1 bridge — the wire formats of the Unitree messages the
//! console reads and writes, byte-identical to what the robot's DDS topics carry and `zenoh-bridge-dds` forwards
//! (one sample = the 4-byte encapsulation header + XCDR1 CDR), the G1's joint table, and the
//! [`Command`] a control tick gives the robot (the console's bridge and the simulator both take it).
//!
//! | module | owns |
//! | --- | --- |
//! | [`cdr`] | CDR primitives: header, bounds-checked [`Reader`], appending [`Writer`], [`DecodeError`], the [`CdrStruct`] / [`Message`] traits |
//! | [`hg`] | the `unitree_hg` messages: [`LowState`], [`LowCmd`], [`MotorState`], [`MotorCmd`], [`ImuState`], [`HandState`], [`HandCmd`], [`PressSensorState`], [`SportModeState`] |
//! | [`api`] | the `unitree_api` RPC messages [`Request`] and [`Response`] (LocoClient, MotionSwitcher) |
//! | [`crc`] | Unitree's CRC-32 over the C struct layout of `LowCmd_` / `LowState_` |
//! | [`joints`] | the G1 body and Dex-3 joints by name: slots, URDF limits, the arm_sdk joint set |
//! | [`command`] | [`Command`]: what a control tick asks of the robot (body and hand targets, base velocity), shared by the console's bridge and the simulator |
//! | [`any`] | [`MessageType`] / [`AnyMessage`]: a type chosen at run time (CLI, fuzzing) |
//!
//! # On the wire
//!
//! The console speaks the robot's own messages: on the robot, `zenoh-bridge-dds` forwards each DDS
//! topic `T` as Zenoh key `T` with the raw CDR sample (4-byte encapsulation header included), so
//! the bridge encodes and decodes Unitree's `unitree_hg` and `unitree_api` types byte for byte:
//!
//! - [`cdr`]: XCDR1 reader (little and big endian) and writer (little endian, into a reused buffer,
//!   no allocation once it has capacity). A truncated sample, a wrong header, an absurd sequence
//!   length or random bytes give a [`DecodeError`] naming the message, the field path, and the
//!   expected vs found bytes — never a panic (a proptest over every decoder, and a `cargo fuzz`
//!   target in `robot/fuzz/`). Error offsets count from the start of the payload (header
//!   included), so they match a hex dump of the file, e.g. `LowState_: truncated at
//!   motor_state[12].q: need 4 bytes at offset 748, have 3`.
//! - [`hg`]: `LowState_` (2092 B payload), `LowCmd_` (1004 B), `MotorState_`, `MotorCmd_`,
//!   `IMUState_`, `HandState_` (sequences of any length), `HandCmd_` (220 B with 7 motors),
//!   `PressSensorState_`, `SportModeState_`; [`api`]: `Request_` / `Response_` (LocoClient's
//!   SetVelocity is api 7105).
//! - [`crc`]: Unitree's CRC-32 over the **C in-memory struct layout** (not the CDR bytes), filled
//!   on every `LowCmd_` sent and checked on every `LowState_` received (a mismatch is dropped).
//!
//! The test vectors come from an independent implementation: `robot/tests/vectors/make_vectors.py`
//! declares the IDL classes from the public field lists, serialises samples with Cyclone DDS's
//! Python binding, and the Rust tests (`robot/tests/cdr_vectors.rs`) decode them field by field
//! and re-encode them byte-identically. `cargo bench -p stageact-robot --bench codec` times the
//! codec. The `stageact bridge decode | encode | echo` commands that read and write these payloads
//! as files and JSON are documented in the server crate (`stageact_server::cli::bridge`); which
//! Zenoh keys carry which message, at what rate, is in `stageact_server::bridge`.
//!
//! # Why a hand-written codec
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
pub mod command;
pub mod crc;
pub mod hg;
pub mod joints;

pub use any::{AnyMessage, MessageType, UnknownType};
pub use api::{
    Request, RequestHeader, RequestIdentity, RequestLease, RequestPolicy, Response, ResponseHeader, ResponseStatus,
};
pub use cdr::{CdrStruct, DecodeError, Endian, Message, Reader, Writer};
pub use command::Command;
pub use hg::{
    ARM_SDK_WEIGHT_SLOT, HandCmd, HandState, ImuState, LOW_CMD_SIZE, LOW_STATE_SIZE, LowCmd, LowState, MotorCmd,
    MotorState, NUM_MOTORS, PressSensorState, SportModeState,
};
