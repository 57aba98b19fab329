//! The LocoClient calls the console makes over DDS RPC: `SetVelocity` (api 7105) on
//! `rt/api/sport/request`, with `StopMove` being `SetVelocity(0, 0, 0)`, and the matching of
//! `rt/api/sport/response` samples to the requests by `identity.id`
//! (`shared/reference/g1-interface.md` §4).
//!
//! Every velocity goes out with a short `duration`: the robot keeps walking for that long and then
//! stops by itself, so if the console dies mid-step the robot stops within `duration`. The request
//! is built in a reused [`Request`] (its JSON parameter written into a kept `String`), so sending
//! one does not allocate after the first.

use std::fmt::Write as _;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::robot::{Message, Request, RequestHeader, RequestIdentity, Response};

/// `SET_VELOCITY`.
pub const API_SET_VELOCITY: i64 = 7105;

/// Settings of the velocity channel.
#[derive(Debug, Clone, PartialEq)]
pub struct SportConfig {
    /// The `duration` sent with every `SetVelocity`: the robot-side dead-man time. Several control
    /// ticks long so that network jitter does not make the robot stutter, short enough to stop
    /// soon after commands stop.
    pub velocity_duration: Duration,
    /// How long to wait for a response before counting the request unanswered.
    pub response_timeout: Duration,
}

impl Default for SportConfig {
    fn default() -> Self {
        SportConfig { velocity_duration: Duration::from_millis(300), response_timeout: Duration::from_secs(1) }
    }
}

impl SportConfig {
    /// Refuses settings that cannot work, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        let d = self.velocity_duration.as_secs_f64();
        if !(0.01..=1.0).contains(&d) {
            return Err(format!(
                "sport velocity_duration: expected 0.01–1 s (the robot-side dead-man time), found {d} s"
            ));
        }
        Ok(())
    }
}

/// What a response matched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ResponseMatch {
    /// A request we sent; `code` 0 is success; `latency` since we sent it.
    Ours {
        /// `status.code`.
        code: i32,
        /// Time from sending to the response arriving.
        latency: Duration,
    },
    /// No pending request has this id (another client's, or answered too late).
    Unmatched,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    id: i64,
    api_id: i64,
    sent: Instant,
}

/// Builds sport requests and tracks their responses.
#[derive(Debug)]
pub struct SportClient {
    cfg: SportConfig,
    next_id: i64,
    request: Request,
    buf: Vec<u8>,
    pending: [Option<Pending>; 64],
    slot: usize,
}

impl SportClient {
    /// A client whose request ids start from the wall clock in nanoseconds (unique across restarts,
    /// as sdk2py's `monotonic_ns()` ids are within one run).
    pub fn new(cfg: SportConfig) -> Self {
        let start = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(1);
        let request = Request {
            header: RequestHeader {
                identity: RequestIdentity { id: 0, api_id: API_SET_VELOCITY },
                ..RequestHeader::default()
            },
            parameter: String::with_capacity(96),
            binary: Vec::new(),
        };
        SportClient { cfg, next_id: start, request, buf: Vec::with_capacity(160), pending: [None; 64], slot: 0 }
    }

    /// Encodes a `SetVelocity` with the configured duration; returns the payload and its id.
    /// Non-finite components are sent as 0.
    pub fn set_velocity(&mut self, v: [f32; 3], now: Instant) -> (&[u8], i64) {
        let v = v.map(|x| if x.is_finite() { x } else { 0.0 });
        let duration = self.cfg.velocity_duration.as_secs_f32();
        self.next_id += 1;
        let id = self.next_id;
        self.request.header.identity = RequestIdentity { id, api_id: API_SET_VELOCITY };
        self.request.parameter.clear();
        // `{}` on f32 prints the shortest exact decimal (never an exponent for these magnitudes).
        let _ =
            write!(self.request.parameter, "{{\"velocity\":[{},{},{}],\"duration\":{}}}", v[0], v[1], v[2], duration);
        self.buf.clear();
        self.request.encode(&mut self.buf);
        self.pending[self.slot] = Some(Pending { id, api_id: API_SET_VELOCITY, sent: now });
        self.slot = (self.slot + 1) % self.pending.len();
        (&self.buf, id)
    }

    /// Matches a response to a pending request (and forgets the request).
    pub fn on_response(&mut self, response: &Response, now: Instant) -> ResponseMatch {
        let identity = response.header.identity;
        for p in &mut self.pending {
            if let Some(req) = *p
                && req.id == identity.id
                && req.api_id == identity.api_id
            {
                *p = None;
                return ResponseMatch::Ours {
                    code: response.header.status.code,
                    latency: now.saturating_duration_since(req.sent),
                };
            }
        }
        ResponseMatch::Unmatched
    }

    /// Forgets requests older than the response timeout; returns how many were dropped.
    pub fn expire(&mut self, now: Instant) -> u64 {
        let mut n = 0;
        for p in &mut self.pending {
            if p.is_some_and(|req| now.saturating_duration_since(req.sent) > self.cfg.response_timeout) {
                *p = None;
                n += 1;
            }
        }
        n
    }
}

/// Parses a `SetVelocity` parameter (`{"velocity":[vx,vy,w],"duration":s}`): for the simulator
/// and for tests.
pub fn parse_set_velocity(parameter: &str) -> Result<([f32; 3], f32), String> {
    #[derive(serde::Deserialize)]
    struct P {
        velocity: [f32; 3],
        duration: f32,
    }
    let p: P = serde_json::from_str(parameter).map_err(|e| {
        format!("SetVelocity parameter {parameter:?}: expected {{\"velocity\":[vx,vy,w],\"duration\":s}}: {e}")
    })?;
    Ok((p.velocity, p.duration))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{ResponseHeader, ResponseStatus};

    #[test]
    fn set_velocity_is_a_valid_request_with_a_fresh_id() {
        let mut c = SportClient::new(SportConfig::default());
        let now = Instant::now();
        let (bytes, id1) = c.set_velocity([0.25, -0.1, 0.5], now);
        let r = Request::decode(bytes).unwrap();
        assert_eq!(r.header.identity, RequestIdentity { id: id1, api_id: 7105 });
        assert_eq!(r.header.lease.id, 0);
        assert!(!r.header.policy.noreply);
        assert!(r.binary.is_empty());
        assert_eq!(r.parameter, r#"{"velocity":[0.25,-0.1,0.5],"duration":0.3}"#);
        assert_eq!(parse_set_velocity(&r.parameter).unwrap(), ([0.25, -0.1, 0.5], 0.3));
        let (bytes, id2) = c.set_velocity([f32::NAN, 0.0, f32::INFINITY], now);
        assert!(id2 > id1);
        let r = Request::decode(bytes).unwrap();
        assert_eq!(parse_set_velocity(&r.parameter).unwrap().0, [0.0; 3], "non-finite sent as 0");
    }

    #[test]
    fn responses_match_by_id_once_and_expire() {
        let mut c = SportClient::new(SportConfig::default());
        let t0 = Instant::now();
        let (_, id) = c.set_velocity([0.0; 3], t0);
        let resp = |id, code| Response {
            header: ResponseHeader { identity: RequestIdentity { id, api_id: 7105 }, status: ResponseStatus { code } },
            data: String::new(),
            binary: vec![],
        };
        let t1 = t0 + Duration::from_millis(3);
        assert_eq!(c.on_response(&resp(id, 0), t1), ResponseMatch::Ours { code: 0, latency: Duration::from_millis(3) });
        assert_eq!(c.on_response(&resp(id, 0), t1), ResponseMatch::Unmatched, "answered once");
        assert_eq!(c.on_response(&resp(12345, 0), t1), ResponseMatch::Unmatched);
        let (_, id) = c.set_velocity([0.0; 3], t0);
        assert!(matches!(c.on_response(&resp(id, 3104), t1), ResponseMatch::Ours { code: 3104, .. }));
        c.set_velocity([0.0; 3], t0);
        assert_eq!(c.expire(t0 + Duration::from_millis(500)), 0);
        assert_eq!(c.expire(t0 + Duration::from_secs(2)), 1);
    }

    #[test]
    fn bad_parameters_are_named() {
        let e = parse_set_velocity(r#"{"velocity":[1,2]}"#).unwrap_err();
        assert!(e.contains("SetVelocity parameter"), "{e}");
        assert!(
            SportConfig { velocity_duration: Duration::from_secs(5), ..SportConfig::default() }.validate().is_err()
        );
    }
}
