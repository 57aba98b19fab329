//! The recorder: its own `recorder` thread, fed by a bounded channel the control loop only ever
//! `try_send`s into (a full queue drops the record and counts it; the loop never waits). It
//! polls the camera feed itself, so every frame is recorded as received (original JPEG bytes),
//! whatever the loop's tick phase.
//!
//! Per run it writes `runs/<id>/run.mcap` (lz4 chunks, closed and synced to disk at least every
//! `flush_every`) and `summary.json` (atomically, at the start with `status: recording` and at the
//! end). A write error stops that run's recording (the writer is dropped, never finished over a
//! bad file), is shown in the status and as a `recording_fault` event, and the run goes on; the
//! robot side never depends on the disk.

use std::collections::BTreeMap;
use std::fs;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::metrics::{self, Reference};
use super::schema::{self, IMAGE_SCHEMA, Proto, topic};
use super::store::{ModelInfo, RecordingInfo, RecordingStatus, RunStore, RunSummary, rfc3339};
use crate::camera::CameraFeed;
use crate::protocol::{Event, RunEnd, StageSourceKind};
use crate::protocol::{MAX_ACTION, Outcome, Tick};
use crate::robot::joints::{BODY, BODY_JOINTS, HAND_JOINTS, HAND_SLOT_NAMES};
use crate::stage::Stage;
use crate::sync::lock;

/// How the recorder runs.
#[derive(Debug, Clone)]
pub struct RecorderConfig {
    /// Where runs go.
    pub store: RunStore,
    /// The model every run uses.
    pub model: ModelInfo,
    /// The robot side, in words.
    pub robot: String,
    /// Longest time between flushes (chunk closed, file synced).
    pub flush_every: Duration,
    /// Target uncompressed chunk size, bytes.
    pub chunk_size: u64,
    /// Queue capacity, records (a full queue drops records, counted).
    pub queue: usize,
    /// The reference trajectory for E_upper/E_root, if configured.
    pub reference: Option<Arc<Reference>>,
    /// Tests: fail every write once this many bytes have been written to a run's file.
    pub fail_after_bytes: Option<u64>,
}

impl RecorderConfig {
    /// Defaults: flush every second, 256 KiB chunks, a 4096-record queue (over two minutes of
    /// ticks).
    pub fn new(store: RunStore, model: ModelInfo, robot: String) -> RecorderConfig {
        RecorderConfig {
            store,
            model,
            robot,
            flush_every: Duration::from_secs(1),
            chunk_size: 256 * 1024,
            queue: 4096,
            reference: None,
            fail_after_bytes: None,
        }
    }
}

/// A run's start, as the loop knows it.
#[derive(Debug, Clone)]
pub struct RunStart {
    /// Run id.
    pub id: u64,
    /// Stage source.
    pub stage_source: StageSourceKind,
    /// Sequence, for sequence runs.
    pub sequence: Option<Vec<Stage>>,
    /// Simulator episode seed.
    pub episode_seed: Option<u64>,
    /// The loop's time origin (ticks' and events' `t` count from here).
    pub epoch: Instant,
    /// The same moment on the wall clock, seconds since the Unix epoch.
    pub epoch_unix: f64,
    /// When the run started, seconds since `epoch` (the loop's clock, virtual in lockstep).
    pub t: f64,
    /// The model, when the operator has switched from the one in the recorder's configuration
    /// (kept for the runs after).
    pub model: Option<ModelInfo>,
}

/// One tick as recorded: the telemetry tick plus what only the recording keeps.
#[derive(Debug, Clone, Copy)]
pub struct TickRecord {
    /// The tick as broadcast.
    pub tick: Tick,
    /// The model state the policy was given (its order), `state_len` values.
    pub state: [f32; MAX_ACTION],
    /// How many of `state` are used.
    pub state_len: usize,
    /// Body joint velocities.
    pub dq: [f32; BODY_JOINTS],
    /// Body joint torques.
    pub tau: [f32; BODY_JOINTS],
    /// Dex-3 joint positions, left then right.
    pub hand_q: [[f32; HAND_JOINTS]; 2],
    /// The simulator's oracle stage at this tick (none on a robot): the ground-truth label a
    /// stage estimator can be trained against on runs whose stage came from elsewhere.
    pub oracle: Option<Stage>,
}

/// What the loop sends. `Tick` is large (~1 kB) on purpose: boxing it would allocate on the
/// control thread every tick; the queue's slots are preallocated at this size instead.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Record {
    /// A run started.
    Start(Box<RunStart>),
    /// One tick of the running run.
    Tick(TickRecord),
    /// A chunk came back from the inference thread.
    Chunk {
        /// When (control tick).
        tick: u64,
        /// When, seconds since the loop's epoch.
        t: f64,
        /// The observation's tick.
        obs_tick: u64,
        /// How long the inference took, ms.
        inference_ms: f64,
        /// `used`, `stale`, `other_stage`, or the error.
        result: &'static str,
    },
    /// An event.
    Event(Event),
    /// A camera frame, handed over by a lockstep loop (a real-time recorder polls its camera
    /// itself).
    Frame(Arc<crate::camera::CameraFrame>),
    /// The run ended: close the recording.
    Finish {
        /// How.
        end: RunEnd,
        /// The operator's mark, if given.
        outcome: Option<Outcome>,
        /// Simulator: the ground truth.
        truth: Option<serde_json::Value>,
    },
    /// An outcome marked after the run closed.
    Outcome {
        /// Which run.
        id: u64,
        /// The mark.
        outcome: Outcome,
        /// Simulator: the ground truth now.
        truth: Option<serde_json::Value>,
    },
}

/// What the recorder is doing, for the status and `/metrics`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RecorderStatus {
    /// The run being recorded now.
    pub recording: Option<u64>,
    /// The last write error (cleared when the next run starts recording).
    pub error: Option<String>,
    /// Bytes written to the current or last run's file.
    pub bytes: u64,
    /// Records dropped because the queue was full, since start.
    pub dropped: u64,
    /// Runs recorded since start.
    pub runs: u64,
    /// The runs directory.
    pub dir: String,
}

#[derive(Debug, Default)]
struct Shared {
    status: Mutex<RecorderStatus>,
    dropped: AtomicU64,
    /// Set by the recorder on a write error; the loop takes it and emits the event.
    fault: Mutex<Option<String>>,
    fault_flag: AtomicBool,
    /// Set when the recorder is dropped: finish and exit even if a sender is still alive.
    stop: AtomicBool,
}

/// The loop's end of the recorder.
#[derive(Debug, Clone)]
pub struct RecorderTx {
    tx: SyncSender<Record>,
    shared: Arc<Shared>,
}

impl RecorderTx {
    /// Hands a record over without waiting; a full queue drops it (counted).
    pub fn send(&self, r: Record) {
        if self.try_send(r).is_some() {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Hands a record over, waiting for room in the queue: for a loop on a virtual clock
    /// (lockstep), which must lose nothing and has no deadline.
    pub fn send_wait(&self, r: Record) {
        let _ = self.tx.send(r);
    }

    /// Hands a record over without waiting; gives it back when the queue is full (the loop keeps
    /// run starts, ends and marks and retries them; nothing else is worth a retry).
    pub fn try_send(&self, r: Record) -> Option<Record> {
        match self.tx.try_send(r) {
            Ok(()) => None,
            Err(TrySendError::Full(r)) => Some(r),
            Err(TrySendError::Disconnected(_)) => None,
        }
    }

    /// A write error the recorder reported since the last call (one atomic load when none).
    pub fn take_fault(&self) -> Option<String> {
        if !self.shared.fault_flag.swap(false, Ordering::AcqRel) {
            return None;
        }
        lock(&self.shared.fault).take()
    }

    /// The recorder's status (never waits: a busy lock gives the last copy the caller had).
    pub fn status(&self) -> Option<RecorderStatus> {
        let mut s = self.shared.status.try_lock().ok()?.clone();
        s.dropped = self.shared.dropped.load(Ordering::Relaxed);
        Some(s)
    }
}

/// The recorder thread.
#[derive(Debug)]
pub struct Recorder {
    tx: Option<RecorderTx>,
    thread: Option<JoinHandle<()>>,
}

impl Recorder {
    /// Starts the `recorder` thread.
    pub fn start(cfg: RecorderConfig, camera: Option<Arc<CameraFeed>>) -> std::io::Result<Recorder> {
        let (tx, rx) = std::sync::mpsc::sync_channel(cfg.queue);
        let shared = Arc::new(Shared::default());
        lock(&shared.status).dir = cfg.store.dir().display().to_string();
        let worker = Worker {
            cfg,
            camera,
            rx,
            shared: Arc::clone(&shared),
            open: None,
            last: None,
            late_reported: None,
            proto: Proto::default(),
            buf: Vec::new(),
        };
        let thread = std::thread::Builder::new().name("recorder".into()).spawn(move || worker.run())?;
        Ok(Recorder { tx: Some(RecorderTx { tx, shared }), thread: Some(thread) })
    }

    /// The sender the loop holds.
    pub fn sender(&self) -> Option<RecorderTx> {
        self.tx.clone()
    }
}

impl Drop for Recorder {
    /// Stops the thread (it drains what is queued, finishes an open recording as interrupted by
    /// the shutdown) and waits for it.
    fn drop(&mut self) {
        if let Some(tx) = self.tx.take() {
            tx.shared.stop.store(true, Ordering::Release);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The run file: buffered, synced to disk on every flush, with an optional injected failure.
/// After any error every later write fails too, so the writer's `Drop` (which tries `finish`)
/// cannot append a summary over a half-written chunk.
struct Sink {
    file: BufWriter<fs::File>,
    failed: bool,
    written: u64,
    fail_after: Option<u64>,
    /// Bytes handed to the file, shared with the worker for the status.
    bytes: Arc<AtomicU64>,
}

impl Sink {
    fn poison<T>(&mut self, r: std::io::Result<T>) -> std::io::Result<T> {
        if r.is_err() {
            self.failed = true;
        }
        r
    }
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.failed {
            return Err(std::io::Error::other("an earlier write to this file failed"));
        }
        if self.fail_after.is_some_and(|limit| self.written + buf.len() as u64 > limit) {
            self.failed = true;
            return Err(std::io::Error::new(std::io::ErrorKind::StorageFull, "no space left on device (injected)"));
        }
        let r = self.file.write(buf);
        let n = self.poison(r)?;
        self.written += n as u64;
        self.bytes.store(self.written, Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        if self.failed {
            return Err(std::io::Error::other("an earlier write to this file failed"));
        }
        let r = self.file.flush().and_then(|()| self.file.get_ref().sync_data());
        self.poison(r)
    }
}

impl Seek for Sink {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

#[derive(Debug, Clone, Copy)]
struct Channels {
    camera: u16,
    joints: u16,
    action: u16,
    chunk: u16,
    velocity: u16,
    stage: u16,
    events: u16,
    timing: u16,
    estimate: u16,
}

struct Open {
    summary: RunSummary,
    writer: Option<mcap::Writer<Sink>>,
    ch: Channels,
    seq: BTreeMap<u16, u32>,
    last_flush: Instant,
    last_frame: Option<u64>,
    epoch: Instant,
    epoch_unix: f64,
    stage: Option<Stage>,
    bytes: Arc<AtomicU64>,
    /// The process-wide drop count when the run began (the summary gets this run's share).
    dropped_at_start: u64,
}

struct Worker {
    cfg: RecorderConfig,
    camera: Option<Arc<CameraFeed>>,
    rx: Receiver<Record>,
    shared: Arc<Shared>,
    open: Option<Open>,
    /// The last closed run (late outcome marks and events go to its summary on disk).
    last: Option<u64>,
    /// The last late-save error reported (each is reported once, not on every retry).
    late_reported: Option<String>,
    proto: Proto,
    buf: Vec<u8>,
}

#[derive(Serialize)]
struct Stamp {
    sec: u64,
    nsec: u32,
}

fn stamp(ns: u64) -> Stamp {
    Stamp { sec: ns / 1_000_000_000, nsec: (ns % 1_000_000_000) as u32 }
}

fn unix_ns(unix: f64) -> u64 {
    (unix.max(0.0) * 1e9) as u64
}

impl Worker {
    fn run(mut self) {
        // Poll every 5 ms rather than block on the channel: a blocked receiver makes every
        // `try_send` on the control thread wake it (a syscall, and on a busy machine the woken
        // recorder can take the sender's core mid-tick). Polling keeps the send a plain enqueue.
        'outer: loop {
            std::thread::sleep(Duration::from_millis(5));
            // Camera frames are polled between batches, so a burst of records cannot starve them.
            let mut batch = 0;
            loop {
                match self.rx.try_recv() {
                    Ok(r) => self.handle(r),
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => break 'outer,
                }
                batch += 1;
                if batch % 64 == 0 {
                    self.poll_camera();
                }
            }
            self.poll_camera();
            self.maybe_flush();
            if self.shared.stop.load(Ordering::Acquire) {
                while let Ok(r) = self.rx.try_recv() {
                    self.handle(r);
                }
                break;
            }
        }
        if self.open.is_some() {
            self.close(None, None, None, Some("the server stopped before the run ended"));
        }
    }

    fn fault(&mut self, what: &str, e: &dyn std::error::Error) {
        let Some(open) = self.open.as_mut() else { return };
        if open.summary.status == RecordingStatus::Failed {
            return;
        }
        let path = self.cfg.store.mcap_path(open.summary.id);
        let msg = format!("recording stopped: {what} {}: {}", path.display(), chain(e));
        // Dropping the writer without `finish`: the file keeps what was flushed, readable in
        // recovery mode; finishing over a failing disk would only fail again.
        open.writer = None;
        open.summary.status = RecordingStatus::Failed;
        open.summary.recording.error = Some(msg.clone());
        lock(&self.shared.status).error = Some(msg.clone());
        *lock(&self.shared.fault) = Some(msg);
        self.shared.fault_flag.store(true, Ordering::Release);
    }
}

/// Writes one message on an open run's channel `ch`; the sequence is the channel's own count
/// unless given (the camera's is its frame id).
fn put(
    open: &mut Open,
    ch: u16,
    log_ns: u64,
    publish_ns: u64,
    seq: Option<u32>,
    data: &[u8],
) -> Result<(), mcap::McapError> {
    let Some(w) = open.writer.as_mut() else { return Ok(()) };
    let n = open.seq.entry(ch).or_insert(0);
    *n = n.wrapping_add(1);
    let header = mcap::records::MessageHeader {
        channel_id: ch,
        sequence: seq.unwrap_or(*n),
        log_time: log_ns,
        publish_time: publish_ns,
    };
    w.write_to_known_channel(&header, data)?;
    let topic = topic_of(&open.ch, ch);
    match open.summary.recording.messages.get_mut(topic) {
        Some(n) => *n += 1,
        None => {
            open.summary.recording.messages.insert(topic.to_owned(), 1);
        }
    }
    Ok(())
}

fn topic_of(c: &Channels, id: u16) -> &'static str {
    match id {
        _ if id == c.camera => topic::CAMERA,
        _ if id == c.joints => topic::JOINTS,
        _ if id == c.action => topic::ACTION,
        _ if id == c.chunk => topic::CHUNK,
        _ if id == c.velocity => topic::VELOCITY,
        _ if id == c.stage => topic::STAGE,
        _ if id == c.events => topic::EVENTS,
        _ if id == c.estimate => topic::ESTIMATE,
        _ => topic::TIMING,
    }
}

fn open_writer(
    path: &std::path::Path,
    cfg: &RecorderConfig,
    bytes: &Arc<AtomicU64>,
) -> Result<(mcap::Writer<Sink>, Channels), mcap::McapError> {
    let file = fs::File::create(path)?;
    let sink = Sink {
        file: BufWriter::with_capacity(256 * 1024, file),
        failed: false,
        written: 0,
        fail_after: cfg.fail_after_bytes,
        bytes: Arc::clone(bytes),
    };
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Lz4))
        .chunk_size(Some(cfg.chunk_size))
        .profile("")
        .library(concat!("stageact ", env!("CARGO_PKG_VERSION")))
        .create(sink)?;
    let none = BTreeMap::new();
    let image = w.add_schema(IMAGE_SCHEMA, "protobuf", &schema::compressed_image_descriptor())?;
    let camera = w.add_channel(image, topic::CAMERA, "protobuf", &none)?;
    let mut json = |t: &str| -> Result<u16, mcap::McapError> {
        let s = schema::json_schema(t);
        let title = s["title"].as_str().unwrap_or("stageact").to_owned();
        let id = w.add_schema(&title, "jsonschema", s.to_string().as_bytes())?;
        w.add_channel(id, t, "json", &none)
    };
    let ch = Channels {
        camera,
        joints: json(topic::JOINTS)?,
        action: json(topic::ACTION)?,
        chunk: json(topic::CHUNK)?,
        velocity: json(topic::VELOCITY)?,
        stage: json(topic::STAGE)?,
        events: json(topic::EVENTS)?,
        timing: json(topic::TIMING)?,
        estimate: json(topic::ESTIMATE)?,
    };
    Ok((w, ch))
}

#[derive(Serialize)]
struct JointsMsg<'a> {
    timestamp: Stamp,
    tick: u64,
    name: &'a [&'static str],
    position: &'a [f32],
    velocity: &'a [f32],
    effort: &'a [f32],
    hand_name: &'a [String],
    hand_position: [f32; 2 * HAND_JOINTS],
}

#[derive(Serialize)]
struct ActionMsg<'a> {
    timestamp: Stamp,
    tick: u64,
    stage: Option<Stage>,
    /// The simulator's oracle stage (omitted on a robot).
    #[serde(skip_serializing_if = "Option::is_none")]
    oracle: Option<Stage>,
    /// The camera frame the loop had at this tick (its id: the camera channel's sequence).
    frame_id: Option<u64>,
    state_names: &'a [String],
    state: &'a [f32],
    action_names: &'a [String],
    action: &'a [f32],
}

#[derive(Serialize)]
struct EstimateMsg {
    timestamp: Stamp,
    tick: u64,
    stage_names: [&'static str; 5],
    probs: [f32; 5],
    suggestion: Option<Stage>,
}

#[derive(Serialize)]
struct VelocityMsg {
    timestamp: Stamp,
    tick: u64,
    vx: f32,
    vy: f32,
    yaw_rate: f32,
}

#[derive(Serialize)]
struct TimingMsg {
    timestamp: Stamp,
    tick: u64,
    state: crate::protocol::RunState,
    stage: Option<Stage>,
    lateness_ms: f64,
    inference_ms: f64,
}

#[derive(Serialize)]
struct StageMsg<'a> {
    timestamp: Stamp,
    stage: Stage,
    index: usize,
    source: &'a str,
}

#[derive(Serialize)]
struct ChunkMsg {
    timestamp: Stamp,
    tick: u64,
    obs_tick: u64,
    inference_ms: f64,
    result: &'static str,
}

#[derive(Serialize)]
struct EventMsg<'a> {
    timestamp: Stamp,
    #[serde(flatten)]
    event: &'a Event,
}

static JOINT_NAMES: std::sync::LazyLock<Vec<&'static str>> =
    std::sync::LazyLock::new(|| BODY.iter().map(|j| j.name).collect());
static HAND_NAMES: std::sync::LazyLock<Vec<String>> = std::sync::LazyLock::new(|| {
    ["left", "right"].iter().flat_map(|s| HAND_SLOT_NAMES.iter().map(move |n| format!("{s}_hand_{n}"))).collect()
});

impl Worker {
    fn handle(&mut self, r: Record) {
        match r {
            Record::Start(s) => self.begin(*s),
            Record::Tick(t) => self.tick(&t),
            Record::Chunk { tick, t, obs_tick, inference_ms, result } => {
                let Some(open) = self.open.as_mut() else { return };
                let ns = unix_ns(open.epoch_unix + t);
                self.buf.clear();
                let m = ChunkMsg { timestamp: stamp(ns), tick, obs_tick, inference_ms, result };
                if serde_json::to_writer(&mut self.buf, &m).is_ok() {
                    let ch = open.ch.chunk;
                    if let Err(e) = put(open, ch, ns, ns, None, &self.buf) {
                        self.fault("writing", &e);
                    }
                }
            }
            Record::Event(e) => self.event(e),
            Record::Frame(f) => self.frame(&f),
            Record::Finish { end, outcome, truth } => self.close(Some(end), outcome, truth, None),
            Record::Outcome { id, outcome, truth } => {
                if self.last != Some(id) {
                    return;
                }
                // From disk, under the store's lock: a review edit made meanwhile stays.
                let r = self.cfg.store.update(id, |s| {
                    if truth.is_some() {
                        s.truth = truth;
                    }
                    s.set_outcome(outcome);
                });
                if let Err(e) = r {
                    self.report_late(&e);
                }
            }
        }
    }

    fn report_late(&mut self, e: &dyn std::error::Error) {
        let msg = format!("saving a run summary: {}", chain(e));
        if self.late_reported.as_ref() == Some(&msg) {
            return;
        }
        self.late_reported = Some(msg.clone());
        lock(&self.shared.status).error = Some(msg.clone());
        *lock(&self.shared.fault) = Some(msg);
        self.shared.fault_flag.store(true, Ordering::Release);
    }

    fn begin(&mut self, s: RunStart) {
        if self.open.is_some() {
            self.close(None, None, None, Some("a new run started before this one closed"));
        }
        if let Some(m) = s.model {
            self.cfg.model = m;
        }
        let started_unix = s.epoch_unix + s.t;
        let dir = self.cfg.store.run_dir(s.id);
        // A run directory that already holds a summary was written by another process since this
        // console counted its runs (`runs import-mcap`, `demos` or `eval --record` into the same
        // data directory): it is never overwritten. This run goes unrecorded and the fault says
        // why; later updates for the id are ignored (they follow the last run this recorder closed).
        if dir.join(super::store::SUMMARY_FILE).exists() {
            let msg = format!(
                "recording refused for run {}: {} already holds a run, written by another process since this \
                 console started (an import, demos or eval into the same data directory); it is left as it \
                 was and this run is not recorded",
                s.id,
                dir.display()
            );
            {
                let mut st = lock(&self.shared.status);
                st.recording = None;
                st.error = Some(msg.clone());
            }
            *lock(&self.shared.fault) = Some(msg);
            self.shared.fault_flag.store(true, Ordering::Release);
            return;
        }
        let summary = RunSummary {
            id: s.id,
            format: super::store::SUMMARY_FORMAT,
            status: RecordingStatus::Recording,
            started_at: rfc3339(started_unix),
            started_unix,
            ended_at: None,
            duration_s: None,
            model: self.cfg.model.clone(),
            robot: self.cfg.robot.clone(),
            stage_source: s.stage_source,
            sequence: s.sequence,
            episode_seed: s.episode_seed,
            end: None,
            outcome: None,
            truth: None,
            events: Vec::new(),
            metrics: None,
            tags: Vec::new(),
            notes: String::new(),
            recording: RecordingInfo { file: super::store::MCAP_FILE.into(), ..RecordingInfo::default() },
        };
        {
            let mut st = lock(&self.shared.status);
            st.recording = Some(s.id);
            st.error = None;
            st.bytes = 0;
            st.runs += 1;
        }
        let mut open = Open {
            summary,
            writer: None,
            ch: Channels {
                camera: 0,
                joints: 0,
                action: 0,
                chunk: 0,
                velocity: 0,
                stage: 0,
                events: 0,
                timing: 0,
                estimate: 0,
            },
            seq: BTreeMap::new(),
            last_flush: Instant::now(),
            last_frame: None,
            epoch: s.epoch,
            epoch_unix: s.epoch_unix,
            stage: None,
            bytes: Arc::new(AtomicU64::new(0)),
            dropped_at_start: self.shared.dropped.load(Ordering::Relaxed),
        };
        let result = fs::create_dir_all(&dir)
            .map_err(mcap::McapError::from)
            .and_then(|()| open_writer(&dir.join(super::store::MCAP_FILE), &self.cfg, &open.bytes));
        let failed = match result {
            Ok((w, ch)) => {
                open.writer = Some(w);
                open.ch = ch;
                None
            }
            Err(e) => Some(e),
        };
        if let Err(e) = self.cfg.store.save(&open.summary) {
            self.open = Some(open);
            self.fault("writing the summary of", &e);
            return;
        }
        // Writer set only on success: a failure here faults like any later write error.
        self.open = Some(open);
        if let Some(e) = failed {
            self.fault("creating", &e);
        }
    }

    fn tick(&mut self, r: &TickRecord) {
        let Some(open) = self.open.as_mut() else { return };
        // A tick of another run (its start was lost, or it is the next run's) is not this one's.
        if open.writer.is_none() || r.tick.run != Some(open.summary.id) {
            return;
        }
        let t = &r.tick;
        let ns = unix_ns(open.epoch_unix + t.t);
        let mut result = Ok(());
        let buf = &mut self.buf;
        let mut emit = |open: &mut Open, ch: u16, value: &dyn erased::Json| {
            if result.is_err() {
                return;
            }
            buf.clear();
            if value.write(buf).is_ok() {
                result = put(open, ch, ns, ns, None, buf);
            }
        };
        let mut hand = [0.0f32; 2 * HAND_JOINTS];
        hand[..HAND_JOINTS].copy_from_slice(&r.hand_q[0]);
        hand[HAND_JOINTS..].copy_from_slice(&r.hand_q[1]);
        let ch = open.ch;
        emit(
            open,
            ch.joints,
            &JointsMsg {
                timestamp: stamp(ns),
                tick: t.tick,
                name: &JOINT_NAMES,
                position: &t.q,
                velocity: &r.dq,
                effort: &r.tau,
                hand_name: &HAND_NAMES,
                hand_position: hand,
            },
        );
        emit(
            open,
            ch.action,
            &ActionMsg {
                timestamp: stamp(ns),
                tick: t.tick,
                stage: t.stage,
                oracle: r.oracle,
                frame_id: t.frame,
                state_names: &self.cfg.model.state_names,
                state: &r.state[..r.state_len.min(MAX_ACTION)],
                action_names: &self.cfg.model.action_names,
                action: &t.action[..t.action_len.min(MAX_ACTION)],
            },
        );
        emit(
            open,
            ch.velocity,
            &VelocityMsg {
                timestamp: stamp(ns),
                tick: t.tick,
                vx: t.velocity[0],
                vy: t.velocity[1],
                yaw_rate: t.velocity[2],
            },
        );
        emit(
            open,
            ch.timing,
            &TimingMsg {
                timestamp: stamp(ns),
                tick: t.tick,
                state: t.state,
                stage: t.stage,
                lateness_ms: t.lateness_ms,
                inference_ms: t.inference_ms,
            },
        );
        if let Some(probs) = t.estimate {
            emit(
                open,
                ch.estimate,
                &EstimateMsg {
                    timestamp: stamp(ns),
                    tick: t.tick,
                    stage_names: ["S1", "S2", "S3", "S4", "S5"],
                    probs,
                    suggestion: t.suggestion,
                },
            );
        }
        if let Err(e) = result {
            self.fault("writing", &e);
        }
    }

    fn event(&mut self, e: Event) {
        let Some(open) = self.open.as_mut() else {
            // After the run closed: a late event for it goes into its summary (from disk, under
            // the store's lock). The recorder's own faults are not added: a disk that refuses the
            // save would otherwise fault again on every retry.
            if let Some(id) = self.last.filter(|id| e.run == Some(*id))
                && !(e.kind == crate::protocol::EventKind::RecordingFault && e.source == "recorder")
                && let Err(err) = self.cfg.store.update(id, |s| s.events.push(e))
            {
                self.report_late(&err);
            }
            return;
        };
        let ns = unix_ns(open.epoch_unix + e.t);
        self.buf.clear();
        let mut result = Ok(());
        if serde_json::to_writer(&mut self.buf, &EventMsg { timestamp: stamp(ns), event: &e }).is_ok() {
            let ch = open.ch.events;
            result = put(open, ch, ns, ns, None, &self.buf);
        }
        // The stage channel: the initial stage at the start, then every change.
        if result.is_ok()
            && let Some(stage) = e.stage.filter(|s| open.stage != Some(*s))
            && matches!(e.kind, crate::protocol::EventKind::RunStarted | crate::protocol::EventKind::StageChange)
        {
            open.stage = Some(stage);
            self.buf.clear();
            let m = StageMsg { timestamp: stamp(ns), stage, index: stage.index() + 1, source: &e.source };
            if serde_json::to_writer(&mut self.buf, &m).is_ok() {
                let ch = open.ch.stage;
                result = put(open, ch, ns, ns, None, &self.buf);
            }
        }
        open.summary.events.push(e);
        if let Err(err) = result {
            self.fault("writing", &err);
        }
    }

    fn poll_camera(&mut self) {
        let Some(f) = self.camera.as_ref().and_then(|c| c.latest()) else { return };
        self.frame(&f);
    }

    /// Records a frame unless it is the last one recorded.
    fn frame(&mut self, f: &crate::camera::CameraFrame) {
        let Some(open) = self.open.as_mut() else { return };
        if open.writer.is_none() {
            return;
        }
        if open.last_frame == Some(f.frame_id) {
            return;
        }
        if let Some(prev) = open.last_frame
            && f.frame_id > prev + 1
        {
            open.summary.recording.frames_missed += f.frame_id - prev - 1;
        }
        open.last_frame = Some(f.frame_id);
        let log_ns = unix_ns(open.epoch_unix + f.received.saturating_duration_since(open.epoch).as_secs_f64());
        let publish_ns = f.capture_time.map_or(log_ns, unix_ns);
        let data = self.proto.compressed_image(publish_ns, "head_camera", &f.jpeg, "jpeg");
        let ch = open.ch.camera;
        if let Err(e) = put(open, ch, log_ns, publish_ns, Some(f.frame_id as u32), data) {
            self.fault("writing", &e);
        }
    }

    fn maybe_flush(&mut self) {
        let Some(open) = self.open.as_mut() else { return };
        let Some(w) = open.writer.as_mut() else { return };
        if open.last_flush.elapsed() < self.cfg.flush_every {
            return;
        }
        open.last_flush = Instant::now();
        let result = w.flush();
        lock(&self.shared.status).bytes = open.bytes.load(Ordering::Relaxed);
        if let Err(e) = result {
            self.fault("flushing", &e);
        }
    }

    /// Ends the open run's recording: finish the MCAP (unless a write error stopped it), read it
    /// back for the metrics, save the summary.
    fn close(
        &mut self,
        end: Option<RunEnd>,
        outcome: Option<Outcome>,
        truth: Option<serde_json::Value>,
        cut: Option<&str>,
    ) {
        let Some(mut open) = self.open.take() else { return };
        let id = open.summary.id;
        let path = self.cfg.store.mcap_path(id);
        if let Some(mut w) = open.writer.take() {
            // Finish (summary and footer), then flush the buffer and sync the file: only then is
            // the run `complete`.
            let result = w.finish().map(|_| ()).and_then(|()| w.into_inner().flush().map_err(mcap::McapError::from));
            if let Err(e) = result {
                self.open = Some(open);
                self.fault("finishing", &e);
                let Some(o) = self.open.take() else { return };
                open = o;
            }
        }
        let s = &mut open.summary;
        s.end = end;
        s.outcome = outcome;
        s.truth = truth;
        if s.status == RecordingStatus::Recording {
            s.status = if s.end.is_some() { RecordingStatus::Complete } else { RecordingStatus::Interrupted };
        }
        if let Some(why) = cut {
            s.recording.recovered = Some(why.to_owned());
        }
        s.recording.bytes = fs::metadata(&path).map_or(0, |m| m.len());
        s.recording.dropped = self.shared.dropped.load(Ordering::Relaxed).saturating_sub(open.dropped_at_start);
        match super::read::run_data(&path) {
            Ok(data) => {
                s.duration_s = data.ticks.last().map(|t| t.t);
                let success = s.success();
                s.metrics = Some(metrics::run_metrics(&data.metrics_input(success, self.cfg.reference.as_deref())));
            }
            Err(e) => {
                s.recording.error.get_or_insert(format!("reading the recording back: {e}"));
            }
        }
        let ended = s.started_unix + s.duration_s.unwrap_or(0.0);
        s.ended_at = Some(rfc3339(ended));
        {
            let mut st = lock(&self.shared.status);
            st.recording = None;
            st.bytes = s.recording.bytes;
        }
        let summary = open.summary.clone();
        let saved = match self.cfg.store.update(id, |d| *d = summary) {
            // The start's save failed (the fault said so): write it whole now.
            Err(super::store::StoreError::NotFound(_)) => self.cfg.store.save(&open.summary),
            r => r.map(|_| ()),
        };
        if let Err(e) = saved {
            self.report_late(&e);
        }
        self.last = Some(id);
    }
}

/// An error with its sources, `outer: inner: …` (mcap's I/O error hides the OS's message in its
/// source).
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let c_s = c.to_string();
        if !s.contains(&c_s) {
            s.push_str(": ");
            s.push_str(&c_s);
        }
        cur = c.source();
    }
    s
}

/// Serialising the per-tick messages through one closure without naming each type.
mod erased {
    /// A value that writes itself as JSON.
    pub trait Json {
        fn write(&self, out: &mut Vec<u8>) -> serde_json::Result<()>;
    }
    impl<T: serde::Serialize> Json for T {
        fn write(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
            serde_json::to_writer(out, self)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::store::{MCAP_FILE, SUMMARY_FILE, unix_now};

    #[test]
    fn a_run_directory_another_process_wrote_is_never_overwritten() {
        let data = std::env::temp_dir().join(format!("stageact-recorder-foreign-{}", std::process::id()));
        let _ = fs::remove_dir_all(&data);
        let store = RunStore::open(&data).unwrap();
        // Run 1 appeared after the console counted its runs (say, `runs import-mcap`).
        let theirs = store.run_dir(1);
        fs::create_dir_all(&theirs).unwrap();
        fs::write(theirs.join(SUMMARY_FILE), br#"{"imported": true}"#).unwrap();
        fs::write(theirs.join(MCAP_FILE), b"their recording").unwrap();
        let model = ModelInfo {
            path: "m.onnx".into(),
            sha256: String::new(),
            name: "m".into(),
            control_hz: 30.0,
            chunk_size: 1,
            stage_names: Vec::new(),
            state_names: Vec::new(),
            action_names: Vec::new(),
        };
        let rec = Recorder::start(RecorderConfig::new(store, model, "test".into()), None).unwrap();
        let tx = rec.sender().unwrap();
        tx.send_wait(Record::Start(Box::new(RunStart {
            id: 1,
            stage_source: StageSourceKind::Operator,
            sequence: None,
            episode_seed: None,
            epoch: Instant::now(),
            epoch_unix: unix_now(),
            t: 0.0,
            model: None,
        })));
        let until = Instant::now() + Duration::from_secs(5);
        let fault = loop {
            if let Some(f) = tx.take_fault() {
                break f;
            }
            assert!(Instant::now() < until, "no fault for a run directory that was already there");
            std::thread::sleep(Duration::from_millis(10));
        };
        assert!(fault.contains("recording refused for run 1") && fault.contains("already holds a run"), "{fault}");
        drop(tx);
        drop(rec);
        assert_eq!(fs::read(theirs.join(SUMMARY_FILE)).unwrap(), br#"{"imported": true}"#);
        assert_eq!(fs::read(theirs.join(MCAP_FILE)).unwrap(), b"their recording");
        let _ = fs::remove_dir_all(&data);
    }
}
