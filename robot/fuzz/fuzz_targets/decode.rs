//! Every decoder on arbitrary bytes: each must return a value or a `DecodeError`, never panic,
//! and whatever decodes must re-encode to bytes that decode again.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stageact_robot::{AnyMessage, MessageType};

fuzz_target!(|data: &[u8]| {
    for &ty in MessageType::ALL {
        for check in [false, true] {
            if let Ok(msg) = AnyMessage::decode(ty, data, check) {
                let mut out = Vec::new();
                msg.encode(&mut out, false);
                assert!(AnyMessage::decode(ty, &out, check).is_ok(), "{ty}: re-encoded payload does not decode");
            }
        }
    }
});
