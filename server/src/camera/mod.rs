//! Camera input: JPEG frames from the Unitree image server (ZeroMQ) or from a Zenoh key, decoded
//! off the control thread into the latest [`CameraFrame`], with the original JPEG bytes kept so
//! they can be forwarded to browsers and recorders without re-encoding.
//!
//! | module | owns |
//! | --- | --- |
//! | [`decode`] | JPEG → RGB with zune-jpeg into reused buffers, the optional 12-byte header, binocular/composite cropping |
//! | [`zmq_source`] | the ZeroMQ SUB receiver for the image server (`tcp://HOST:5555`) |
//! | [`zenoh_source`] | a Zenoh subscriber carrying one JPEG per sample |
//!
//! Data flow: a source thread (or Zenoh callback) drops the newest payload into a one-slot
//! mailbox — an older undecoded payload is replaced and counted, so a slow decoder shows the
//! newest frame rather than building a queue — and the `camera-decode` thread decodes it and
//! publishes an `Arc<CameraFrame>` the control loop picks up with [`CameraFeed::latest`].
//!
//! Sources: `--camera zmq://HOST:5555` subscribes to the Unitree image server (ZeroMQ PUB, one JPEG
//! per message, optional 12-byte `dI` header of capture time and frame id); `--camera zenoh:KEY`
//! takes one JPEG per Zenoh sample (same optional header; the simulator publishes its head camera
//! on `rt/camera/head` this way). Frames are decoded with zune-jpeg to **RGB** (a JPEG stores
//! colours; the image server's BGR arrays are encoded as true colours, so a model trained on RGB
//! needs no swap, and a contract that says `BGR` gets its swap in pre-processing). A composite
//! frame keeps the head columns (`head_columns`, default all), and a binocular head (wider than
//! 2:1, like the image server's 480×1280) keeps one eye (left by default; `--eye right|both` for
//! the others, and a model with both eyes as views gets the whole head). The original JPEG bytes
//! are kept for forwarding to browsers and recordings without re-encoding. A slow decoder drops old
//! frames (counted), never queues them.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::Bytes;
use serde::Serialize;
use stageact_policy::{ColorOrder, Frame};

use crate::sync::lock;

pub mod decode;
pub mod zenoh_source;
pub mod zmq_source;

pub use decode::{CameraLayout, Eye, FrameDecoder, eye_for_model, simulator_refusal, split_header};

/// One decoded camera frame.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    /// Sequence number: the image server's frame id when its header is present, else counted here.
    pub frame_id: u64,
    /// Capture time (seconds, the sender's clock: Unix time for the image server) when the sender
    /// stamped the frame.
    pub capture_time: Option<f64>,
    /// When the payload arrived here.
    pub received: Instant,
    /// Decode time, this frame.
    pub decode_time: Duration,
    /// Pixels per row of [`rgb`](Self::rgb) (after cropping).
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Packed `height·width·3` pixels in [`color`](Self::color) order.
    pub rgb: Vec<u8>,
    /// Channel order of [`rgb`](Self::rgb): always RGB (a JPEG stores colours, not channel order;
    /// the image server's BGR arrays are encoded as true colours by OpenCV).
    pub color: ColorOrder,
    /// The JPEG exactly as received (header stripped), for forwarding.
    pub jpeg: Bytes,
    /// Width and height of the whole JPEG before cropping.
    pub source_size: (usize, usize),
}

impl CameraFrame {
    /// The pixels as the policy's pre-processor takes them.
    pub fn as_frame(&self) -> Frame<'_> {
        Frame { data: &self.rgb, width: self.width, height: self.height, order: self.color }
    }
}

/// Camera counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CameraStats {
    /// Payloads received from the source.
    pub received: u64,
    /// Frames decoded and published.
    pub decoded: u64,
    /// Payloads that were not a decodable JPEG (or were of the wrong size for the layout).
    pub decode_errors: u64,
    /// Payloads replaced in the mailbox before the decoder got to them.
    pub dropped: u64,
    /// Times the source (re)connected.
    pub connects: u64,
}

#[derive(Debug, Default)]
struct Counters {
    received: AtomicU64,
    decoded: AtomicU64,
    decode_errors: AtomicU64,
    dropped: AtomicU64,
    connects: AtomicU64,
}

struct Raw {
    payload: Bytes,
    received: Instant,
}

/// The shared end of a camera: the mailbox the source fills, the latest decoded frame, counters.
pub struct CameraFeed {
    name: String,
    mailbox: Mutex<Option<Raw>>,
    wake: Condvar,
    latest: Mutex<Option<Arc<CameraFrame>>>,
    last_error: Mutex<Option<String>>,
    counters: Counters,
    shutdown: AtomicBool,
}

impl std::fmt::Debug for CameraFeed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraFeed").field("name", &self.name).field("stats", &self.stats()).finish_non_exhaustive()
    }
}

impl CameraFeed {
    fn new(name: String) -> Self {
        CameraFeed {
            name,
            mailbox: Mutex::new(None),
            wake: Condvar::new(),
            latest: Mutex::new(None),
            last_error: Mutex::new(None),
            counters: Counters::default(),
            shutdown: AtomicBool::new(false),
        }
    }

    /// A feed filled in-process (the lockstep simulator renders straight into it).
    pub fn local(name: &str) -> Arc<CameraFeed> {
        Arc::new(CameraFeed::new(name.to_owned()))
    }

    /// Publishes an already decoded frame as the newest (in-process sources).
    pub fn publish(&self, frame: Arc<CameraFrame>) {
        self.counters.received.fetch_add(1, Ordering::Relaxed);
        self.counters.decoded.fetch_add(1, Ordering::Relaxed);
        drop(lock(&self.latest).replace(frame));
    }

    /// What the source is, e.g. `zmq tcp://192.168.123.164:5555`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Hands a received payload to the decoder (latest wins). Called by the sources.
    pub fn push(&self, payload: Bytes) {
        self.counters.received.fetch_add(1, Ordering::Relaxed);
        let old = lock(&self.mailbox).replace(Raw { payload, received: Instant::now() });
        if old.is_some() {
            self.counters.dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.wake.notify_one();
    }

    /// The newest decoded frame, if any (a cheap `Arc` clone).
    pub fn latest(&self) -> Option<Arc<CameraFrame>> {
        lock(&self.latest).clone()
    }

    /// Age of the newest frame at `now` (since it was received; zero for a frame received after
    /// `now`). The control loop passes its tick's time; [`age`](Self::age) is the wall clock's.
    pub fn age_at(&self, now: Instant) -> Option<Duration> {
        lock(&self.latest).as_ref().map(|f| now.saturating_duration_since(f.received))
    }

    /// Age of the newest frame now, on the wall clock (for tools that report it).
    pub fn age(&self) -> Option<Duration> {
        self.age_at(Instant::now())
    }

    /// The counters.
    pub fn stats(&self) -> CameraStats {
        let c = &self.counters;
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        CameraStats {
            received: l(&c.received),
            decoded: l(&c.decoded),
            decode_errors: l(&c.decode_errors),
            dropped: l(&c.dropped),
            connects: l(&c.connects),
        }
    }

    /// The last decode or connection error, for status displays.
    pub fn last_error(&self) -> Option<String> {
        lock(&self.last_error).clone()
    }

    fn note_connect(&self) {
        self.counters.connects.fetch_add(1, Ordering::Relaxed);
    }

    fn set_error(&self, e: String) {
        *lock(&self.last_error) = Some(e);
    }

    fn is_shutdown(&self) -> bool {
        self.shutdown.load(Ordering::Acquire)
    }

    /// Waits for the next payload (or shutdown).
    fn take(&self) -> Option<Raw> {
        let mut slot = lock(&self.mailbox);
        loop {
            if self.is_shutdown() {
                return None;
            }
            if let Some(raw) = slot.take() {
                return Some(raw);
            }
            slot = self.wake.wait_timeout(slot, Duration::from_millis(200)).unwrap_or_else(PoisonError::into_inner).0;
        }
    }
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraSpec {
    /// The Unitree image server: ZeroMQ SUB to this endpoint, e.g. `tcp://192.168.123.164:5555`.
    Zmq(String),
    /// A Zenoh key carrying one JPEG per sample.
    Zenoh(String),
}

impl std::str::FromStr for CameraSpec {
    type Err = String;

    /// `zmq://HOST:PORT` (or `tcp://HOST:PORT`) for the image server, `zenoh:KEY` for a Zenoh key.
    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(rest) = s.strip_prefix("zmq://").or_else(|| s.strip_prefix("tcp://")) {
            let (host, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| format!("camera {s:?}: expected zmq://HOST:PORT, e.g. zmq://192.168.123.164:5555"))?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(format!("camera {s:?}: expected zmq://HOST:PORT with a port number, found {rest:?}"));
            }
            return Ok(CameraSpec::Zmq(format!("tcp://{host}:{port}")));
        }
        if let Some(key) = s.strip_prefix("zenoh:") {
            if key.is_empty() || key.contains(['*', '$', '#', '?']) {
                return Err(format!("camera {s:?}: expected zenoh:KEY with a plain key such as zenoh:rt/camera/head"));
            }
            return Ok(CameraSpec::Zenoh(key.trim_matches('/').to_owned()));
        }
        Err(format!("camera {s:?}: expected zmq://HOST:PORT (Unitree image server) or zenoh:KEY"))
    }
}

impl std::fmt::Display for CameraSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CameraSpec::Zmq(endpoint) => write!(f, "zmq {endpoint}"),
            CameraSpec::Zenoh(key) => write!(f, "zenoh {key}"),
        }
    }
}

/// A running camera: the source, the decoder thread and the [`CameraFeed`] they fill. Dropping it
/// stops both.
pub struct Camera {
    feed: Arc<CameraFeed>,
    threads: Vec<JoinHandle<()>>,
    _zenoh: Option<zenoh::pubsub::Subscriber<()>>,
}

impl std::fmt::Debug for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Camera").field("feed", &self.feed).finish_non_exhaustive()
    }
}

/// Why a camera could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CameraError {
    /// A thread could not be started.
    #[error("starting the {name} thread: {source}")]
    Thread {
        /// The thread's name.
        name: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The Zenoh subscriber could not be declared.
    #[error("camera: declaring the zenoh subscriber {key}: {source}")]
    Zenoh {
        /// The key.
        key: String,
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
}

impl Camera {
    /// Starts receiving from `spec` (a Zenoh spec needs `session`) and decoding with `layout`.
    pub fn start(
        spec: &CameraSpec,
        layout: CameraLayout,
        session: Option<&zenoh::Session>,
    ) -> Result<Camera, CameraError> {
        let feed = Arc::new(CameraFeed::new(spec.to_string()));
        let mut threads = Vec::new();
        let decoder_feed = Arc::clone(&feed);
        threads.push(
            std::thread::Builder::new()
                .name("camera-decode".into())
                .spawn(move || decode_loop(&decoder_feed, layout))
                .map_err(|source| CameraError::Thread { name: "camera-decode", source })?,
        );
        let mut subscriber = None;
        match spec {
            CameraSpec::Zmq(endpoint) => threads.push(zmq_source::spawn(endpoint.clone(), Arc::clone(&feed))?),
            CameraSpec::Zenoh(key) => match session {
                Some(session) => subscriber = Some(zenoh_source::subscribe(session, key, Arc::clone(&feed))?),
                None => {
                    return Err(CameraError::Zenoh {
                        key: key.clone(),
                        source: "a zenoh camera needs the bridge's zenoh session".into(),
                    });
                }
            },
        }
        Ok(Camera { feed, threads, _zenoh: subscriber })
    }

    /// The shared feed (clone the `Arc` to hand it to the control loop).
    pub fn feed(&self) -> &Arc<CameraFeed> {
        &self.feed
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        self.feed.shutdown.store(true, Ordering::Release);
        self.feed.wake.notify_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn decode_loop(feed: &CameraFeed, layout: CameraLayout) {
    let mut decoder = FrameDecoder::new(layout);
    // Frames are recycled once nobody holds them any more, so steady state allocates nothing.
    let mut pool: Vec<Arc<CameraFrame>> = Vec::new();
    let mut counted_id = 0u64;
    while let Some(raw) = feed.take() {
        let start = Instant::now();
        let (header, jpeg) = split_header(&raw.payload);
        let jpeg = raw.payload.slice_ref(jpeg);
        let mut frame = match pool.iter().position(|f| Arc::strong_count(f) == 1) {
            Some(i) => pool.swap_remove(i),
            None => Arc::new(CameraFrame {
                frame_id: 0,
                capture_time: None,
                received: raw.received,
                decode_time: Duration::ZERO,
                width: 0,
                height: 0,
                rgb: Vec::new(),
                color: ColorOrder::Rgb,
                jpeg: Bytes::new(),
                source_size: (0, 0),
            }),
        };
        let Some(f) = Arc::get_mut(&mut frame) else { continue };
        match decoder.decode(&jpeg, &mut f.rgb) {
            Ok(d) => {
                counted_id += 1;
                f.frame_id = header.map_or(counted_id, |h| u64::from(h.frame_id));
                f.capture_time = header.map(|h| h.timestamp);
                f.received = raw.received;
                f.decode_time = start.elapsed();
                (f.width, f.height) = (d.width, d.height);
                f.source_size = d.source_size;
                f.jpeg = jpeg;
                // The pool keeps one handle per frame; the one replaced here is in it already.
                drop(lock(&feed.latest).replace(Arc::clone(&frame)));
                pool.push(frame);
                if pool.len() > 4 {
                    pool.remove(0);
                }
                feed.counters.decoded.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                feed.counters.decode_errors.fetch_add(1, Ordering::Relaxed);
                feed.set_error(e);
                pool.push(frame);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_errors_name_the_form() {
        assert_eq!("zmq://192.168.123.164:5555".parse(), Ok(CameraSpec::Zmq("tcp://192.168.123.164:5555".into())));
        assert_eq!("tcp://localhost:5555".parse(), Ok(CameraSpec::Zmq("tcp://localhost:5555".into())));
        assert_eq!("zenoh:rt/camera/head".parse(), Ok(CameraSpec::Zenoh("rt/camera/head".into())));
        for bad in ["zmq://host", "zmq://:5555", "zmq://h:99999", "zenoh:", "zenoh:a/*", "rtsp://x"] {
            let e = bad.parse::<CameraSpec>().unwrap_err();
            assert!(e.contains("expected"), "{bad}: {e}");
        }
    }
}
