//! The `unitree_api` RPC messages: [`Request`] on `rt/api/<service>/request` and [`Response`] on
//! `…/response`, as the LocoClient ("sport") and MotionSwitcher services use them.
//!
//! Layout (XCDR1, `@final`): the header's `int64` fields align to 8, `parameter` / `data` are CDR
//! strings at the next 4-aligned offset, `binary` is a `sequence<uint8>`. A SetVelocity request
//! with an empty `binary` is 92 bytes on the wire.

use serde::{Deserialize, Serialize};

use super::cdr::{CdrStruct, DecodeError, Message, Reader, Writer};

/// `unitree_api::msg::dds_::RequestIdentity_`: matches a response to its request.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequestIdentity {
    /// Unique request id (sdk2py uses `time.monotonic_ns()`).
    pub id: i64,
    /// The API number, e.g. 7105 for SetVelocity.
    pub api_id: i64,
}

/// `unitree_api::msg::dds_::RequestLease_` (0: the G1 services take no lease).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequestLease {
    /// Lease id.
    pub id: i64,
}

/// `unitree_api::msg::dds_::RequestPolicy_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequestPolicy {
    /// Priority (0 in the SDK clients).
    pub priority: i32,
    /// Ask the service not to answer.
    pub noreply: bool,
}

/// `unitree_api::msg::dds_::RequestHeader_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequestHeader {
    /// Request id and API number.
    pub identity: RequestIdentity,
    /// Lease.
    pub lease: RequestLease,
    /// Priority and no-reply flag.
    pub policy: RequestPolicy,
}

/// `unitree_api::msg::dds_::Request_`: one RPC call.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Request {
    /// Who is calling what.
    pub header: RequestHeader,
    /// The call's JSON parameter, e.g. `{"velocity": [vx, vy, omega], "duration": 1.0}`.
    pub parameter: String,
    /// Binary parameter (empty for the LocoClient calls).
    pub binary: Vec<u8>,
}

/// `unitree_api::msg::dds_::ResponseStatus_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResponseStatus {
    /// 0 means success.
    pub code: i32,
}

/// `unitree_api::msg::dds_::ResponseHeader_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResponseHeader {
    /// The identity of the request answered.
    pub identity: RequestIdentity,
    /// The outcome.
    pub status: ResponseStatus,
}

/// `unitree_api::msg::dds_::Response_`: the answer to one [`Request`].
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Response {
    /// Which request, and how it went.
    pub header: ResponseHeader,
    /// The JSON result, e.g. `{"data": 500}`.
    pub data: String,
    /// Binary result.
    pub binary: Vec<u8>,
}

impl CdrStruct for RequestIdentity {
    const MIN_CDR_SIZE: usize = 16;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(RequestIdentity { id: r.i64("id")?, api_id: r.i64("api_id")? })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.i64(self.id);
        w.i64(self.api_id);
    }
}

impl CdrStruct for RequestLease {
    const MIN_CDR_SIZE: usize = 8;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(RequestLease { id: r.i64("id")? })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.i64(self.id);
    }
}

impl CdrStruct for RequestPolicy {
    const MIN_CDR_SIZE: usize = 5;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(RequestPolicy { priority: r.i32("priority")?, noreply: r.bool("noreply")? })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.i32(self.priority);
        w.bool(self.noreply);
    }
}

impl CdrStruct for RequestHeader {
    const MIN_CDR_SIZE: usize = 16 + 8 + 5;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(RequestHeader {
            identity: r.read_struct("identity")?,
            lease: r.read_struct("lease")?,
            policy: r.read_struct("policy")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        self.identity.write_cdr(w);
        self.lease.write_cdr(w);
        self.policy.write_cdr(w);
    }
}

impl CdrStruct for Request {
    const MIN_CDR_SIZE: usize = RequestHeader::MIN_CDR_SIZE + 5 + 4;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(Request {
            header: r.read_struct("header")?,
            parameter: r.string("parameter")?,
            binary: r.byte_seq("binary")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        self.header.write_cdr(w);
        w.string(&self.parameter);
        w.byte_seq(&self.binary);
    }
}

impl CdrStruct for ResponseStatus {
    const MIN_CDR_SIZE: usize = 4;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(ResponseStatus { code: r.i32("code")? })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.i32(self.code);
    }
}

impl CdrStruct for ResponseHeader {
    const MIN_CDR_SIZE: usize = 16 + 4;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(ResponseHeader { identity: r.read_struct("identity")?, status: r.read_struct("status")? })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        self.identity.write_cdr(w);
        self.status.write_cdr(w);
    }
}

impl CdrStruct for Response {
    const MIN_CDR_SIZE: usize = ResponseHeader::MIN_CDR_SIZE + 5 + 4;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(Response { header: r.read_struct("header")?, data: r.string("data")?, binary: r.byte_seq("binary")? })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        self.header.write_cdr(w);
        w.string(&self.data);
        w.byte_seq(&self.binary);
    }
}

impl Message for Request {
    const NAME: &'static str = "Request_";
    const TYPE_NAME: &'static str = "unitree_api::msg::dds_::Request_";

    fn size_hint(&self) -> usize {
        4 + 32 + 4 + self.parameter.len() + 1 + 3 + 4 + self.binary.len()
    }
}

impl Message for Response {
    const NAME: &'static str = "Response_";
    const TYPE_NAME: &'static str = "unitree_api::msg::dds_::Response_";

    fn size_hint(&self) -> usize {
        4 + 24 + 4 + self.data.len() + 1 + 3 + 4 + self.binary.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set_velocity() -> Request {
        Request {
            header: RequestHeader { identity: RequestIdentity { id: 1, api_id: 7105 }, ..RequestHeader::default() },
            parameter: r#"{"velocity": [0.3, 0.0, -0.2], "duration": 1.0}"#.to_owned(),
            binary: Vec::new(),
        }
    }

    #[test]
    fn a_set_velocity_request_is_92_bytes_with_the_note_offsets() {
        let req = set_velocity();
        let b = req.to_bytes();
        assert_eq!(b.len(), 92);
        assert!(req.size_hint() >= b.len());
        let body = &b[4..];
        assert_eq!(&body[8..16], &7105i64.to_le_bytes());
        assert_eq!(&body[32..36], &(req.parameter.len() as u32 + 1).to_le_bytes());
        assert_eq!(&body[36..36 + req.parameter.len()], req.parameter.as_bytes());
        assert_eq!(Request::decode(&b).unwrap(), req);
    }

    #[test]
    fn a_bad_bool_is_named_with_its_path() {
        let mut b = set_velocity().to_bytes();
        b[4 + 28] = 7;
        assert_eq!(
            Request::decode(&b).unwrap_err().to_string(),
            "Request_: header.policy.noreply at offset 32: expected a bool (0 or 1), found 7"
        );
    }

    #[test]
    fn responses_round_trip() {
        let res = Response {
            header: ResponseHeader {
                identity: RequestIdentity { id: -5, api_id: 7001 },
                status: ResponseStatus { code: 3 },
            },
            data: String::new(),
            binary: vec![1, 2, 3],
        };
        let b = res.to_bytes();
        assert_eq!(b.len(), 4 + 20 + 4 + 1 + 3 + 4 + 3);
        assert_eq!(Response::decode(&b).unwrap(), res);
    }
}
