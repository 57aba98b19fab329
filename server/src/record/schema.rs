//! What the recording's channels look like: the camera as Foxglove's `foxglove.CompressedImage`
//! in protobuf (the original JPEG bytes, no base64; Foxglove and Rerun both decode it), and the
//! rest as JSON with a JSON Schema, which Foxglove's plot and raw-message panels read.
//!
//! The protobuf schema is a `FileDescriptorSet` (what MCAP's protobuf profile stores) for
//! `foxglove/CompressedImage.proto` and its import `google/protobuf/timestamp.proto`, written out
//! here field by field with the same small encoder the messages use.

/// Topics, one channel each.
pub mod topic {
    /// The head camera (`foxglove.CompressedImage`, protobuf).
    pub const CAMERA: &str = "/camera/head";
    /// Measured body and hand joints with names (JSON, per tick).
    pub const JOINTS: &str = "/robot/joint_state";
    /// The scheduler's action this tick with the model state it saw (JSON, per tick).
    pub const ACTION: &str = "/policy/action";
    /// A chunk's arrival: which observation, how long it took, whether it was used (JSON).
    pub const CHUNK: &str = "/policy/chunk";
    /// The velocity command as sent, after the safety filter (JSON, per tick).
    pub const VELOCITY: &str = "/command/velocity";
    /// The stage, on every change and once at the start (JSON).
    pub const STAGE: &str = "/run/stage";
    /// Run events: stage changes with their source, prompts, pause/abort, faults, outcome (JSON).
    pub const EVENTS: &str = "/run/events";
    /// Loop timing per tick: lateness, inference latency, run state (JSON).
    pub const TIMING: &str = "/loop/timing";
    /// The stage estimator's probabilities and the suggestion, on every tick with an estimate
    /// (JSON; only when the console runs an estimator).
    pub const ESTIMATE: &str = "/stage/estimate";
}

/// The camera schema's name.
pub const IMAGE_SCHEMA: &str = "foxglove.CompressedImage";

/// A protobuf encoder into a reused buffer (proto3 wire format: varints and length-delimited
/// fields only; that is all these messages need).
#[derive(Debug, Default)]
pub struct Proto {
    buf: Vec<u8>,
}

impl Proto {
    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.buf.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.buf.push(v as u8);
    }

    fn key(&mut self, field: u32, wire: u8) {
        self.varint(u64::from(field) << 3 | u64::from(wire));
    }

    /// A varint field (int32/int64/enum; negative values as ten-byte two's complement).
    fn int(&mut self, field: u32, v: i64) {
        if v != 0 {
            self.key(field, 0);
            self.varint(v as u64);
        }
    }

    fn bytes(&mut self, field: u32, b: &[u8]) {
        self.key(field, 2);
        self.varint(b.len() as u64);
        self.buf.extend_from_slice(b);
    }

    /// A nested message written by `f`.
    fn message(&mut self, field: u32, f: impl FnOnce(&mut Proto)) {
        let mut inner = Proto::default();
        f(&mut inner);
        self.bytes(field, &inner.buf);
    }

    /// A `foxglove.CompressedImage` into the reused buffer: timestamp = 1 (seconds = 1,
    /// nanos = 2), data = 2, format = 3, frame_id = 4.
    pub fn compressed_image(&mut self, unix_ns: u64, frame_id: &str, data: &[u8], format: &str) -> &[u8] {
        self.buf.clear();
        let (sec, nsec) = ((unix_ns / 1_000_000_000) as i64, (unix_ns % 1_000_000_000) as i64);
        // The timestamp is small: encode it in place (key, length, two varints).
        let mut ts = Proto::default();
        ts.int(1, sec);
        ts.int(2, nsec);
        self.bytes(1, &ts.buf);
        self.bytes(2, data);
        self.bytes(3, format.as_bytes());
        self.bytes(4, frame_id.as_bytes());
        &self.buf
    }
}

// descriptor.proto field numbers and enums used below.
const TYPE_INT64: i64 = 3;
const TYPE_INT32: i64 = 5;
const TYPE_STRING: i64 = 9;
const TYPE_MESSAGE: i64 = 11;
const TYPE_BYTES: i64 = 12;
const LABEL_OPTIONAL: i64 = 1;

/// `FieldDescriptorProto`: name = 1, number = 3, label = 4, type = 5, type_name = 6,
/// json_name = 10.
fn field(p: &mut Proto, name: &str, json: &str, number: i64, ty: i64, type_name: Option<&str>) {
    p.message(2, |f| {
        f.bytes(1, name.as_bytes());
        f.int(3, number);
        f.int(4, LABEL_OPTIONAL);
        f.int(5, ty);
        if let Some(t) = type_name {
            f.bytes(6, t.as_bytes());
        }
        f.bytes(10, json.as_bytes());
    });
}

/// The `FileDescriptorSet` for `foxglove.CompressedImage`: `FileDescriptorSet.file` = 1;
/// `FileDescriptorProto` name = 1, package = 2, dependency = 3, message_type = 4, syntax = 12;
/// `DescriptorProto` name = 1, field = 2.
pub fn compressed_image_descriptor() -> Vec<u8> {
    let mut set = Proto::default();
    set.message(1, |file| {
        file.bytes(1, b"google/protobuf/timestamp.proto");
        file.bytes(2, b"google.protobuf");
        file.message(4, |m| {
            m.bytes(1, b"Timestamp");
            field(m, "seconds", "seconds", 1, TYPE_INT64, None);
            field(m, "nanos", "nanos", 2, TYPE_INT32, None);
        });
        file.bytes(12, b"proto3");
    });
    set.message(1, |file| {
        file.bytes(1, b"foxglove/CompressedImage.proto");
        file.bytes(2, b"foxglove");
        file.bytes(3, b"google/protobuf/timestamp.proto");
        file.message(4, |m| {
            m.bytes(1, b"CompressedImage");
            field(m, "timestamp", "timestamp", 1, TYPE_MESSAGE, Some(".google.protobuf.Timestamp"));
            field(m, "frame_id", "frameId", 4, TYPE_STRING, None);
            field(m, "data", "data", 2, TYPE_BYTES, None);
            field(m, "format", "format", 3, TYPE_STRING, None);
        });
        file.bytes(12, b"proto3");
    });
    set.buf
}

/// Reads a `foxglove.CompressedImage` back: (timestamp ns, format, data). For the review API's
/// frame lookup and the tests; unknown fields are skipped.
pub fn parse_compressed_image(mut b: &[u8]) -> Result<(u64, &str, &[u8]), String> {
    fn varint(b: &mut &[u8]) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&byte, rest) = b.split_first().ok_or("truncated varint")?;
            *b = rest;
            v |= u64::from(byte & 0x7f) << shift;
            if byte < 0x80 {
                return Ok(v);
            }
        }
        Err("varint longer than 10 bytes".into())
    }
    fn chunk<'a>(b: &mut &'a [u8]) -> Result<&'a [u8], String> {
        let n = varint(b)? as usize;
        if n > b.len() {
            return Err(format!("field length {n} past the end ({} bytes left)", b.len()));
        }
        let (head, rest) = b.split_at(n);
        *b = rest;
        Ok(head)
    }
    let (mut ns, mut format, mut data) = (0u64, "", &[][..]);
    while !b.is_empty() {
        let key = varint(&mut b)?;
        match (key >> 3, key & 7) {
            (1, 2) => {
                let mut ts = chunk(&mut b)?;
                let (mut sec, mut nsec) = (0u64, 0u64);
                while !ts.is_empty() {
                    match varint(&mut ts)? {
                        0x08 => sec = varint(&mut ts)?,
                        0x10 => nsec = varint(&mut ts)?,
                        k => return Err(format!("timestamp: unexpected field key {k:#x}")),
                    }
                }
                ns = sec.saturating_mul(1_000_000_000).saturating_add(nsec);
            }
            (2, 2) => data = chunk(&mut b)?,
            (3, 2) => format = std::str::from_utf8(chunk(&mut b)?).map_err(|e| format!("format: {e}"))?,
            (_, 2) => {
                chunk(&mut b)?;
            }
            (_, 0) => {
                varint(&mut b)?;
            }
            (f, w) => return Err(format!("field {f}: unsupported wire type {w}")),
        }
    }
    Ok((ns, format, data))
}

/// JSON Schemas for the JSON channels (draft 2020-12, what Foxglove reads).
pub fn json_schema(topic: &str) -> serde_json::Value {
    use serde_json::json;
    let num = json!({"type": "number"});
    let nums = json!({"type": "array", "items": {"type": "number"}});
    let strs = json!({"type": "array", "items": {"type": "string"}});
    let stage = json!({"type": ["string", "null"], "enum": ["S1", "S2", "S3", "S4", "S5", null]});
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let (title, props) = match topic {
        topic::JOINTS => (
            "stageact.JointState",
            json!({"timestamp": time, "tick": num, "name": strs, "position": nums, "velocity": nums, "effort": nums,
                   "hand_name": strs, "hand_position": nums}),
        ),
        topic::ACTION => (
            "stageact.PolicyAction",
            json!({"timestamp": time, "tick": num, "stage": stage, "oracle": stage, "frame_id": {"type": ["integer", "null"]},
                   "state_names": strs, "state": nums, "action_names": strs, "action": nums}),
        ),
        topic::CHUNK => (
            "stageact.Chunk",
            json!({"timestamp": time, "tick": num, "obs_tick": num, "inference_ms": num, "result": {"type": "string"}}),
        ),
        topic::VELOCITY => {
            ("stageact.VelocityCommand", json!({"timestamp": time, "tick": num, "vx": num, "vy": num, "yaw_rate": num}))
        }
        topic::STAGE => {
            ("stageact.Stage", json!({"timestamp": time, "stage": stage, "index": num, "source": {"type": "string"}}))
        }
        topic::EVENTS => (
            "stageact.Event",
            json!({"timestamp": time, "kind": {"type": "string"}, "t": num, "tick": num, "stage": stage,
                   "previous": stage, "source": {"type": "string"}, "detail": {"type": "string"}}),
        ),
        topic::ESTIMATE => (
            "stageact.StageEstimate",
            json!({"timestamp": time, "tick": num, "stage_names": strs, "probs": nums, "suggestion": stage}),
        ),
        _ => (
            "stageact.LoopTiming",
            json!({"timestamp": time, "tick": num, "state": {"type": "string"}, "lateness_ms": num,
                   "inference_ms": num}),
        ),
    };
    json!({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
           "properties": props})
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn compressed_image_round_trips() {
        let mut p = Proto::default();
        let ns = 1_765_650_000_123_456_789;
        let data = vec![0xffu8, 0xd8, 0xff, 0xe0, 1, 2, 3];
        let bytes = p.compressed_image(ns, "head", &data, "jpeg").to_vec();
        let (t, format, back) = parse_compressed_image(&bytes).unwrap();
        assert_eq!((t, format, back), (ns, "jpeg", &data[..]));
        // Field 2 (data) is length-delimited right after the timestamp; a large frame needs a
        // multi-byte length.
        let big = vec![7u8; 70_000];
        let bytes = p.compressed_image(ns, "head", &big, "jpeg").to_vec();
        assert_eq!(parse_compressed_image(&bytes).unwrap().2.len(), 70_000);
    }

    #[test]
    fn truncated_image_is_an_error() {
        let mut p = Proto::default();
        let bytes = p.compressed_image(5, "head", &[1, 2, 3, 4], "jpeg").to_vec();
        let err = parse_compressed_image(&bytes[..bytes.len() - 3]).unwrap_err();
        assert!(err.contains("past the end"), "{err}");
    }

    #[test]
    fn descriptor_names_both_files() {
        let d = compressed_image_descriptor();
        let text = String::from_utf8_lossy(&d);
        for s in ["google/protobuf/timestamp.proto", "foxglove/CompressedImage.proto", ".google.protobuf.Timestamp"] {
            assert!(text.contains(s), "{s}");
        }
    }
}
