//! Reading recordings back: a finished file through its index (the sans-io summary and indexed
//! readers over the file, so only the needed chunks are read), a file without a footer (being
//! written, or cut off by a crash) in recovery mode, linearly up to the first damaged record.
//! Also the rewrite that turns a cut-off file into a finished, indexed one.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};
use serde::Deserialize;

use super::metrics::{Reference, RunInput, Sample};
use super::schema::{parse_compressed_image, topic};
use crate::protocol::{Event, EventKind, RunState};
use crate::stage::Stage;

/// One tick of a recorded run, merged from the per-tick channels.
#[derive(Debug, Clone, Default)]
pub struct TickRow {
    /// Seconds since the run started.
    pub t: f64,
    /// Control tick.
    pub tick: u64,
    /// Run state.
    pub state: Option<RunState>,
    /// Stage.
    pub stage: Option<Stage>,
    /// Measured body joints.
    pub q: Vec<f32>,
    /// Estimated joint torques (`tau_est`, N·m), in `q`'s order.
    pub tau: Vec<f32>,
    /// The model state the policy saw.
    pub model_state: Vec<f32>,
    /// The action.
    pub action: Vec<f32>,
    /// The camera frame the loop had at this tick (its id; the camera channel's sequence).
    pub frame_id: Option<u64>,
    /// Velocity as sent.
    pub velocity: [f32; 3],
    /// Inference latency, ms.
    pub inference_ms: f64,
    /// Tick lateness, ms.
    pub lateness_ms: f64,
    /// The stage estimator's P(S1) … P(S5), if it ran.
    pub estimate: Option<[f32; 5]>,
    /// The suggestion (suggest and auto runs).
    pub suggestion: Option<Stage>,
}

/// A run's series and events as read from its MCAP.
#[derive(Debug, Clone, Default)]
pub struct RunData {
    /// Log time of the run's start, ns since the Unix epoch.
    pub start_ns: u64,
    /// Ticks in order.
    pub ticks: Vec<TickRow>,
    /// Events in order.
    pub events: Vec<Event>,
    /// Camera frames: (seconds since start, frame id as recorded in the message sequence).
    pub frames: Vec<(f64, u64)>,
    /// Body joint names.
    pub joint_names: Vec<String>,
    /// Model state names.
    pub state_names: Vec<String>,
    /// Action names.
    pub action_names: Vec<String>,
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Whether the file had no footer and was read in recovery mode.
    pub recovery_mode: bool,
    /// In recovery mode, what stopped the read (None: the file just ended).
    pub stopped_by: Option<String>,
    samples: Vec<Sample>,
    stages: Vec<(f64, Stage)>,
}

impl RunData {
    /// What the metrics need, with the outcome and the reference.
    pub fn metrics_input<'a>(&'a self, success: Option<bool>, reference: Option<&'a Reference>) -> RunInput<'a> {
        let frames = self.frames.len() as u64;
        let gaps = self.frames.windows(2).map(|w| w[1].1.saturating_sub(w[0].1 + 1)).sum();
        RunInput {
            samples: &self.samples,
            stages_entered: &self.stages,
            success,
            duration_s: self.ticks.last().map(|t| t.t),
            frames,
            frames_dropped: gaps,
            reference,
        }
    }

    /// The running samples (what the metrics and reference trajectories use).
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    fn finish(&mut self) {
        self.samples = self
            .ticks
            .iter()
            .filter(|r| r.state == Some(RunState::Running))
            .filter_map(|r| {
                Some(Sample {
                    t: r.t,
                    stage: r.stage?,
                    state: r.model_state.clone(),
                    velocity: r.velocity,
                    inference_ms: r.inference_ms,
                    lateness_ms: r.lateness_ms,
                })
            })
            .collect();
        self.stages = super::store::stage_entries(&self.events);
    }
}

/// The JSON message shapes this reader needs (a subset of what is written).
#[derive(Deserialize)]
struct Stamp {
    tick: u64,
}
#[derive(Deserialize)]
struct Joints {
    name: Vec<String>,
    position: Vec<f32>,
    #[serde(default)]
    effort: Vec<f32>,
}
#[derive(Deserialize)]
struct Action {
    stage: Option<Stage>,
    #[serde(default)]
    frame_id: Option<u64>,
    state_names: Vec<String>,
    state: Vec<f32>,
    action_names: Vec<String>,
    action: Vec<f32>,
}
#[derive(Deserialize)]
struct Estimate {
    stage_names: Vec<String>,
    probs: [f32; 5],
    suggestion: Option<Stage>,
}
#[derive(Deserialize)]
struct Velocity {
    vx: f32,
    vy: f32,
    yaw_rate: f32,
}
#[derive(Deserialize)]
struct Timing {
    state: RunState,
    stage: Option<Stage>,
    lateness_ms: f64,
    inference_ms: f64,
}

/// The largest record or decompressed chunk a reader accepts (ours are a few MB at most): a
/// corrupt length field must not make it allocate exabytes, which aborts the process — the
/// console, mid-run — instead of failing the read.
pub const RECORD_LIMIT: usize = 256 << 20;

/// Calls `f(topic, log_time, sequence, data)` for every message in the file (optionally only `topics`),
/// through the index when there is a summary, else in recovery mode. Returns (recovery mode,
/// what stopped a recovery read).
pub fn for_each_message(
    path: &Path,
    topics: Option<&[&str]>,
    window: Option<(u64, u64)>,
    mut f: impl FnMut(&str, u64, u32, &[u8]) -> Result<(), String>,
) -> Result<(bool, Option<String>), String> {
    let mut file = fs::File::open(path).map_err(|e| format!("opening: {e}"))?;
    let size = file.metadata().map_err(|e| format!("reading its size: {e}"))?.len();
    let summary = read_summary(&mut file)?;
    match summary {
        Some(summary) if !summary.chunk_indexes.is_empty() || summary.channels.is_empty() => {
            let mut opts = IndexedReaderOptions::new().with_record_length_limit(RECORD_LIMIT);
            if let Some(t) = topics {
                opts = opts.include_topics(t.iter().copied());
            }
            if let Some((a, b)) = window {
                opts = opts.starting_at(a).ending_at(b);
            }
            let mut reader = IndexedReader::new_with_options(&summary, opts).map_err(|e| e.to_string())?;
            let mut buf = Vec::new();
            while let Some(ev) = reader.next_event() {
                match ev.map_err(|e| e.to_string())? {
                    IndexedReadEvent::ReadChunkRequest { offset, length } => {
                        if offset.saturating_add(length as u64) > size {
                            return Err(format!(
                                "the chunk index points past the end of the file ({length} bytes at {offset}, file \
                                 {size} bytes): a damaged summary"
                            ));
                        }
                        file.seek(SeekFrom::Start(offset)).map_err(|e| e.to_string())?;
                        buf.resize(length, 0);
                        file.read_exact(&mut buf).map_err(|e| format!("reading a chunk at {offset}: {e}"))?;
                        reader.insert_chunk_record_data(offset, &buf).map_err(|e| e.to_string())?;
                    }
                    IndexedReadEvent::Message { header, data } => {
                        let Some(ch) = summary.channels.get(&header.channel_id) else { continue };
                        f(&ch.topic, header.log_time, header.sequence, data)?;
                    }
                }
            }
            Ok((false, None))
        }
        _ => {
            let bytes = fs::read(path).map_err(|e| format!("reading: {e}"))?;
            let stopped = read_linear(&bytes, |ch, header, data| {
                if topics.is_some_and(|t| !t.contains(&ch.topic.as_str())) {
                    return Ok(());
                }
                if window.is_some_and(|(a, b)| header.log_time < a || header.log_time > b) {
                    return Ok(());
                }
                f(&ch.topic, header.log_time, header.sequence, data)
            })?;
            Ok((true, stopped))
        }
    }
}

/// A channel as recovery mode meets it: its own record and its schema's.
#[derive(Debug, Clone, Default)]
struct LinearChannel {
    topic: String,
    message_encoding: String,
    metadata: BTreeMap<String, String>,
    /// (name, encoding, data), if the channel has one.
    schema: Option<(String, String, Vec<u8>)>,
}

/// Recovery mode: every message in file order, chunks decompressed, without the summary; a cut
/// at the end (a crash mid-record) ends the read quietly, other damage is returned as what
/// stopped it. Records are limited to [`RECORD_LIMIT`] bytes (mcap's `MessageStream` sets no
/// limit, so a corrupt length inside a chunk would make it allocate without bound).
fn read_linear(
    bytes: &[u8],
    mut f: impl FnMut(&LinearChannel, &mcap::records::MessageHeader, &[u8]) -> Result<(), String>,
) -> Result<Option<String>, String> {
    use mcap::records::Record;
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_skip_end_magic(true).with_record_length_limit(RECORD_LIMIT),
    );
    let mut schemas: BTreeMap<u16, (String, String, Vec<u8>)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, LinearChannel> = BTreeMap::new();
    let mut at = 0usize;
    while let Some(ev) = reader.next_event() {
        let ev = match ev {
            Ok(ev) => ev,
            // A crash cuts the file mid-record: everything before is good.
            Err(mcap::McapError::UnexpectedEof) => return Ok(None),
            Err(e) => return Ok(Some(e.to_string())),
        };
        match ev {
            LinearReadEvent::ReadRequest(n) => {
                let k = n.min(bytes.len() - at);
                reader.insert(k).copy_from_slice(&bytes[at..at + k]);
                reader.notify_read(k);
                at += k;
            }
            LinearReadEvent::Record { opcode, data } => match mcap::parse_record(opcode, data) {
                Ok(Record::Schema { header, data }) => {
                    schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
                }
                Ok(Record::Channel(c)) => {
                    let schema = schemas.get(&c.schema_id).cloned();
                    channels.insert(
                        c.id,
                        LinearChannel {
                            topic: c.topic,
                            message_encoding: c.message_encoding,
                            metadata: c.metadata,
                            schema,
                        },
                    );
                }
                Ok(Record::Message { header, data }) => {
                    if let Some(ch) = channels.get(&header.channel_id) {
                        f(ch, &header, &data)?;
                    }
                }
                Ok(_) => {}
                Err(e) => return Ok(Some(format!("a damaged record (opcode {opcode:#04x}): {e}"))),
            },
        }
    }
    Ok(None)
}

fn read_summary(file: &mut fs::File) -> Result<Option<mcap::Summary>, String> {
    let size = file.metadata().map_err(|e| e.to_string())?.len();
    if size < 8 + 21 + 8 {
        return Ok(None);
    }
    let mut reader = SummaryReader::new_with_options(
        mcap::sans_io::summary_reader::SummaryReaderOptions::default().with_file_size(size),
    );
    while let Some(ev) = reader.next_event() {
        // No footer (still being written, or cut off): not an error, read in recovery mode.
        let Ok(ev) = ev else { return Ok(None) };
        match ev {
            SummaryReadEvent::ReadRequest(n) => {
                let got = file.read(reader.insert(n)).map_err(|e| e.to_string())?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to).map_err(|e| e.to_string())?;
                reader.notify_seeked(pos);
            }
        }
    }
    file.seek(SeekFrom::Start(0)).map_err(|e| e.to_string())?;
    Ok(reader.finish())
}

/// Reads a run's series and events.
pub fn run_data(path: &Path) -> Result<RunData, String> {
    let mut rows: BTreeMap<u64, TickRow> = BTreeMap::new();
    let mut d = RunData::default();
    let mut first_ns = None;
    let topics =
        [topic::JOINTS, topic::ACTION, topic::VELOCITY, topic::TIMING, topic::EVENTS, topic::CAMERA, topic::ESTIMATE];
    let mut frames_ns = Vec::new();
    let (recovery, stopped) = for_each_message(path, Some(&topics), None, |t, ns, seq, data| {
        *d.messages.entry(t.to_owned()).or_insert(0) += 1;
        if t == topic::CAMERA {
            frames_ns.push((ns, u64::from(seq)));
            return Ok(());
        }
        let bad = |e: serde_json::Error| format!("{t} at {ns} ns: {e}");
        if t == topic::EVENTS {
            let e: Event = serde_json::from_slice(data).map_err(bad)?;
            if e.kind == EventKind::RunStarted && first_ns.is_none() {
                first_ns = Some(ns);
            }
            d.events.push(e);
            return Ok(());
        }
        first_ns.get_or_insert(ns);
        let tick = serde_json::from_slice::<Stamp>(data).map_err(bad)?.tick;
        let row = rows.entry(tick).or_insert_with(|| TickRow { tick, ..TickRow::default() });
        row.t = ns as f64;
        match t {
            topic::JOINTS => {
                let j: Joints = serde_json::from_slice(data).map_err(bad)?;
                if d.joint_names.is_empty() {
                    d.joint_names = j.name;
                }
                row.q = j.position;
                row.tau = j.effort;
            }
            topic::ACTION => {
                let a: Action = serde_json::from_slice(data).map_err(bad)?;
                if d.state_names.is_empty() {
                    d.state_names = a.state_names;
                    d.action_names = a.action_names;
                }
                row.stage = a.stage.or(row.stage);
                row.model_state = a.state;
                row.action = a.action;
                row.frame_id = a.frame_id;
            }
            topic::VELOCITY => {
                let v: Velocity = serde_json::from_slice(data).map_err(bad)?;
                row.velocity = [v.vx, v.vy, v.yaw_rate];
            }
            topic::ESTIMATE => {
                let e: Estimate = serde_json::from_slice(data).map_err(bad)?;
                if e.stage_names != ["S1", "S2", "S3", "S4", "S5"] {
                    return Err(format!(
                        "{t} at {ns} ns: stage_names: expected S1…S5 in order, found {:?}",
                        e.stage_names
                    ));
                }
                row.estimate = Some(e.probs);
                row.suggestion = e.suggestion;
            }
            _ => {
                let m: Timing = serde_json::from_slice(data).map_err(bad)?;
                row.state = Some(m.state);
                row.stage = m.stage.or(row.stage);
                row.lateness_ms = m.lateness_ms;
                row.inference_ms = m.inference_ms;
            }
        }
        Ok(())
    })?;
    d.recovery_mode = recovery;
    d.stopped_by = stopped;
    d.events.sort_by(|a, b| a.t.total_cmp(&b.t));
    let start = first_ns.unwrap_or(0);
    d.start_ns = start;
    let rel = |ns: f64| (ns - start as f64) / 1e9;
    d.ticks = rows
        .into_values()
        .map(|mut r| {
            r.t = rel(r.t).max(0.0);
            r
        })
        .collect();
    d.frames = frames_ns.into_iter().map(|(ns, n)| (rel(ns as f64).max(0.0), n)).collect();
    d.finish();
    Ok(d)
}

/// The camera frame nearest `t` seconds into the run: (its time in the run, JPEG bytes).
pub fn frame_near(path: &Path, start_ns: u64, t: f64) -> Result<Option<(f64, Vec<u8>)>, String> {
    let target = start_ns.saturating_add((t.max(0.0) * 1e9) as u64);
    // Frames come at ~30 Hz: a one-second window around t always holds the nearest one unless
    // the camera stalled, in which case widen once to the whole run.
    for half in [1_000_000_000u64, u64::MAX / 4] {
        let window = (target.saturating_sub(half), target.saturating_add(half));
        let mut best: Option<(u64, Vec<u8>)> = None;
        for_each_message(path, Some(&[topic::CAMERA]), Some(window), |_, ns, _, data| {
            if best.as_ref().is_none_or(|(b, _)| ns.abs_diff(target) < b.abs_diff(target)) {
                let (_, _, jpeg) =
                    parse_compressed_image(data).map_err(|e| format!("{} at {ns} ns: {e}", topic::CAMERA))?;
                best = Some((ns, jpeg.to_vec()));
            }
            Ok(())
        })?;
        if let Some((ns, jpeg)) = best {
            return Ok(Some(((ns.saturating_sub(start_ns)) as f64 / 1e9, jpeg)));
        }
    }
    Ok(None)
}

/// What a recovery rewrite kept.
#[derive(Debug, Clone, Default)]
pub struct Recovered {
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Seconds from the first to the last message.
    pub last_t: f64,
    /// What stopped the read, if not the plain end of the file.
    pub stopped_by: Option<String>,
}

impl Recovered {
    /// All messages.
    pub fn total(&self) -> u64 {
        self.messages.values().sum()
    }
}

/// Rewrites a cut-off `path` into a finished, indexed MCAP at the same path; the original moves
/// to `kept`.
pub fn rewrite_recovered(path: &Path, kept: &Path) -> Result<Recovered, String> {
    let bytes = fs::read(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let tmp = path.with_extension("mcap.recovering");
    let out = fs::File::create(&tmp).map_err(|e| format!("creating {}: {e}", tmp.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Lz4))
        .profile("")
        .library(concat!("stageact ", env!("CARGO_PKG_VERSION"), " (recovered)"))
        .create(std::io::BufWriter::new(out))
        .map_err(|e| e.to_string())?;
    let mut r = Recovered::default();
    let (mut first, mut last) = (None, 0u64);
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(format!("{}: not an MCAP file (no magic at the start)", path.display()));
    }
    let mut by_topic: BTreeMap<String, u16> = BTreeMap::new();
    r.stopped_by = read_linear(&bytes, |ch, header, data| {
        let id = match by_topic.get(&ch.topic) {
            Some(id) => *id,
            None => {
                let schema = match &ch.schema {
                    Some((name, encoding, data)) => w.add_schema(name, encoding, data).map_err(|e| e.to_string())?,
                    None => 0,
                };
                let id =
                    w.add_channel(schema, &ch.topic, &ch.message_encoding, &ch.metadata).map_err(|e| e.to_string())?;
                by_topic.insert(ch.topic.clone(), id);
                id
            }
        };
        let header = mcap::records::MessageHeader { channel_id: id, ..*header };
        w.write_to_known_channel(&header, data).map_err(|e| e.to_string())?;
        *r.messages.entry(ch.topic.clone()).or_insert(0) += 1;
        first.get_or_insert(header.log_time);
        last = last.max(header.log_time);
        Ok(())
    })?;
    w.finish().map_err(|e| format!("finishing {}: {e}", tmp.display()))?;
    // Flush and sync the rewritten file before it replaces anything.
    let file = w.into_inner().into_inner().map_err(|e| format!("flushing {}: {}", tmp.display(), e.error()))?;
    file.sync_all().map_err(|e| format!("syncing {}: {e}", tmp.display()))?;
    r.last_t = last.saturating_sub(first.unwrap_or(last)) as f64 / 1e9;
    fs::rename(path, kept).map_err(|e| format!("keeping the original as {}: {e}", kept.display()))?;
    fs::rename(&tmp, path).map_err(|e| format!("moving {} into place: {e}", tmp.display()))?;
    Ok(r)
}
