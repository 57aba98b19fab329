//! The run directory on disk: `<data-dir>/runs/<id>/run.mcap` and `summary.json`, written
//! atomically; listing and filtering runs, validated ids, edits (outcome, notes, tags), and the
//! crash recovery that runs when the server starts.
//!
//! A summary whose `status` is still `recording` when the server starts was left by a process
//! that died mid-run. Its MCAP has no footer; [`RunStore::recover_unfinished`] reads it in recovery mode (up to
//! the last complete chunk, i.e. the last flush), rewrites what it holds into a finished, indexed
//! `run.mcap` (the original is kept as `run.truncated.mcap`), recomputes the metrics and marks
//! the run `interrupted`.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::metrics::RunMetrics;
use super::read::{self, RunData};
use crate::protocol::Outcome;
use crate::protocol::{Event, RunEnd, StageSourceKind};
use crate::stage::Stage;

/// The summary file's format version.
pub const SUMMARY_FORMAT: u32 = 1;
/// The recording inside a run directory.
pub const MCAP_FILE: &str = "run.mcap";
/// The summary beside it.
pub const SUMMARY_FILE: &str = "summary.json";
/// What recovery keeps the cut-off original as.
pub const TRUNCATED_FILE: &str = "run.truncated.mcap";

/// Errors of the run store, naming the run, the file and what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Not a run id.
    #[error("run id {0:?}: expected a positive decimal number")]
    BadId(String),
    /// No such run.
    #[error("run {0}: no such run")]
    NotFound(u64),
    /// A file could not be read or written.
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// Why it failed.
        source: std::io::Error,
    },
    /// A summary that does not parse.
    #[error("summary {path}: {message}")]
    BadSummary {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A stage annotation that does not parse.
    #[error("stage annotation {path}: {message}")]
    BadAnnotation {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// The MCAP could not be read.
    #[error("recording {path}: {message}")]
    BadRecording {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
}

fn io<'a>(what: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> StoreError + 'a {
    move |source| StoreError::Io { what, path: path.to_owned(), source }
}

/// Where a run's recording stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordingStatus {
    /// Being written now (or the server died while it was).
    Recording,
    /// Finished and closed.
    Complete,
    /// The server died mid-run; recovered up to the last flush.
    Interrupted,
    /// A write error stopped the recording; the file holds what was flushed before it.
    Failed,
}

/// The model a run used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// The file (or `bundled:…`).
    pub path: String,
    /// SHA-256 of the ONNX bytes, hex.
    pub sha256: String,
    /// The model's name from its metadata.
    pub name: String,
    /// Control rate, Hz.
    pub control_hz: f64,
    /// Actions per chunk.
    pub chunk_size: usize,
    /// Stage names, in one-hot order.
    pub stage_names: Vec<String>,
    /// State names (the model's order).
    pub state_names: Vec<String>,
    /// Action names (the model's order).
    pub action_names: Vec<String>,
}

/// What the recording holds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordingInfo {
    /// The MCAP file name in the run directory.
    pub file: String,
    /// Its size, bytes.
    pub bytes: u64,
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Records the control loop could not hand to the recorder (queue full).
    pub dropped: u64,
    /// Camera frames the recorder never saw (gaps in frame ids).
    pub frames_missed: u64,
    /// The write error that stopped the recording, if one did.
    pub error: Option<String>,
    /// How the file was recovered after a crash, if it was.
    pub recovered: Option<String>,
}

/// `summary.json`: everything about a run but its time series.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Run id (also the directory name).
    pub id: u64,
    /// Format version of this file.
    pub format: u32,
    /// Where the recording stands.
    pub status: RecordingStatus,
    /// Wall-clock start, RFC 3339 UTC.
    pub started_at: String,
    /// Wall-clock start, seconds since the Unix epoch.
    pub started_unix: f64,
    /// Wall-clock end, RFC 3339 UTC.
    pub ended_at: Option<String>,
    /// Seconds from start to end.
    pub duration_s: Option<f64>,
    /// The model.
    pub model: ModelInfo,
    /// The robot side (simulator seed and variant, or the Zenoh endpoint).
    pub robot: String,
    /// The stage source.
    pub stage_source: StageSourceKind,
    /// For sequences: the stages in order.
    pub sequence: Option<Vec<Stage>>,
    /// Simulator only: the episode seed.
    pub episode_seed: Option<u64>,
    /// How the run ended (None: interrupted).
    pub end: Option<RunEnd>,
    /// The operator's mark.
    pub outcome: Option<Outcome>,
    /// Simulator only: the ground truth beside the mark.
    pub truth: Option<serde_json::Value>,
    /// Every event of the run (the MCAP's `/run/events`, plus marks made after it closed).
    pub events: Vec<Event>,
    /// The paper's metrics.
    pub metrics: Option<RunMetrics>,
    /// Free tags (filters in the runs list).
    pub tags: Vec<String>,
    /// Free notes.
    pub notes: String,
    /// The recording.
    pub recording: RecordingInfo,
}

impl RunSummary {
    /// Success as the tables count it: the operator's mark, else the simulator's truth, else
    /// unknown.
    pub fn success(&self) -> Option<bool> {
        if let Some(o) = &self.outcome {
            return Some(o.success);
        }
        if let Some(RunEnd::Marked { success, .. }) = &self.end {
            return Some(*success);
        }
        self.truth.as_ref().and_then(|t| t.get("success")).and_then(serde_json::Value::as_bool)
    }

    /// Sets the operator's mark and brings the metrics that depend on it up to date (success,
    /// completion time, the per-stage results).
    pub fn set_outcome(&mut self, outcome: Outcome) {
        self.outcome = Some(outcome);
        let success = self.success();
        let entries = stage_entries(&self.events);
        if let Some(m) = self.metrics.as_mut() {
            m.success = success;
            m.completion_s = if success == Some(true) { self.duration_s } else { None };
            m.stages = super::metrics::stage_results(&entries, success);
        }
    }

    /// The outcome as a filter word: `success`, `failed`, `aborted`, `faulted`, `interrupted`,
    /// `unmarked`.
    pub fn outcome_word(&self) -> &'static str {
        match (self.success(), &self.end, self.status) {
            (Some(true), _, _) => "success",
            (Some(false), _, _) => "failed",
            (None, Some(RunEnd::Aborted { .. }), _) => "aborted",
            (None, Some(RunEnd::Faulted { .. }), _) => "faulted",
            (None, _, RecordingStatus::Interrupted) => "interrupted",
            _ => "unmarked",
        }
    }
}

/// A filter over the runs list (all given conditions must hold).
#[derive(Debug, Clone, Default, Deserialize)]
pub struct RunFilter {
    /// Model path, name or hash prefix contains this.
    pub model: Option<String>,
    /// `success`, `failed`, `aborted`, `faulted`, `interrupted`, `unmarked`.
    pub outcome: Option<String>,
    /// Started on or after this date/time (RFC 3339 prefix, e.g. `2026-12-13`).
    pub since: Option<String>,
    /// Started before this date/time (RFC 3339 prefix).
    pub until: Option<String>,
    /// Has this tag.
    pub tag: Option<String>,
}

impl RunFilter {
    /// Whether `s` passes.
    pub fn matches(&self, s: &RunSummary) -> bool {
        let m = &s.model;
        self.model.as_ref().is_none_or(|q| {
            m.path.contains(q.as_str()) || m.name.contains(q.as_str()) || m.sha256.starts_with(q.as_str())
        }) && self.outcome.as_ref().is_none_or(|o| s.outcome_word() == o)
            && self.since.as_ref().is_none_or(|d| s.started_at.as_str() >= d.as_str())
            && self.until.as_ref().is_none_or(|d| s.started_at.as_str() < d.as_str())
            && self.tag.as_ref().is_none_or(|t| s.tags.iter().any(|x| x == t))
    }
}

/// An edit from `PATCH /api/runs/{id}`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunEdit {
    /// Replace the operator's mark.
    pub outcome: Option<OutcomeEdit>,
    /// Replace the notes.
    pub notes: Option<String>,
    /// Replace the tags.
    pub tags: Option<Vec<String>>,
}

/// The outcome part of an edit.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutcomeEdit {
    /// Success.
    pub success: bool,
    /// Failed at this stage.
    #[serde(default)]
    pub failed_stage: Option<Stage>,
    /// Note.
    #[serde(default)]
    pub note: String,
}

/// Parses a run id from a URL or the command line (digits only: no path can sneak in).
pub fn parse_id(s: &str) -> Result<u64, StoreError> {
    if s.is_empty() || s.len() > 19 || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(StoreError::BadId(s.to_owned()));
    }
    match s.parse::<u64>() {
        Ok(0) | Err(_) => Err(StoreError::BadId(s.to_owned())),
        Ok(id) => Ok(id),
    }
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory (named for this
/// process and write, so concurrent writers never share one), synced, then renamed over the
/// target.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("json.tmp-{}-{n}", std::process::id()));
    let mut f = fs::File::create(&tmp).map_err(io("creating", &tmp))?;
    if let Err(e) = f.write_all(bytes).and_then(|()| f.sync_all()) {
        let _ = fs::remove_file(&tmp);
        return Err(StoreError::Io { what: "writing", path: tmp, source: e });
    }
    fs::rename(&tmp, path).map_err(io("renaming into place", path))
}

/// The runs under a data directory. Clones share one lock, held around every read-modify-write
/// of a summary (the recorder's late updates and the review API's edits), so neither loses the
/// other's change.
#[derive(Debug, Clone)]
pub struct RunStore {
    runs: PathBuf,
    edits: std::sync::Arc<std::sync::Mutex<()>>,
}

impl RunStore {
    /// Opens (creating) `<data_dir>/runs`.
    pub fn open(data_dir: &Path) -> Result<RunStore, StoreError> {
        let runs = data_dir.join("runs");
        fs::create_dir_all(&runs).map_err(io("creating the runs directory", &runs))?;
        Ok(RunStore { runs, edits: std::sync::Arc::default() })
    }

    /// Reads run `id`'s summary from disk, applies `f` and saves it, under the edit lock.
    pub fn update(&self, id: u64, f: impl FnOnce(&mut RunSummary)) -> Result<RunSummary, StoreError> {
        let _guard = crate::sync::lock(&self.edits);
        let mut s = self.summary(id)?;
        f(&mut s);
        self.save(&s)?;
        Ok(s)
    }

    /// Recovers the runs a crash left unfinished (`status: recording`) and says what it did, one
    /// line per run. Only the server calls this, at start, before it records anything: another
    /// process's live recording would look the same.
    pub fn recover_unfinished(&self) -> Result<Vec<String>, StoreError> {
        let mut notes = Vec::new();
        for id in self.ids()? {
            let Ok(s) = self.summary(id) else { continue };
            if s.status == RecordingStatus::Recording {
                notes.push(match self.recover(s) {
                    Ok(line) => format!("run {id}: {line}"),
                    Err(e) => format!("run {id}: recovery failed: {e}"),
                });
            }
        }
        Ok(notes)
    }

    /// The runs directory.
    pub fn dir(&self) -> &Path {
        &self.runs
    }

    /// A run's directory.
    pub fn run_dir(&self, id: u64) -> PathBuf {
        self.runs.join(id.to_string())
    }

    /// Run ids on disk, ascending (directories whose name is an id).
    pub fn ids(&self) -> Result<Vec<u64>, StoreError> {
        let mut ids: Vec<u64> = fs::read_dir(&self.runs)
            .map_err(io("listing", &self.runs))?
            .filter_map(|e| e.ok())
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .filter_map(|e| parse_id(e.file_name().to_str()?).ok())
            .collect();
        ids.sort_unstable();
        Ok(ids)
    }

    /// The id the next run gets.
    pub fn next_id(&self) -> Result<u64, StoreError> {
        Ok(self.ids()?.last().map_or(1, |l| l + 1))
    }

    /// One run's summary.
    pub fn summary(&self, id: u64) -> Result<RunSummary, StoreError> {
        let path = self.run_dir(id).join(SUMMARY_FILE);
        let text = match fs::read_to_string(&path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(StoreError::NotFound(id)),
            r => r.map_err(io("reading", &path))?,
        };
        serde_json::from_str(&text).map_err(|e| StoreError::BadSummary { path, message: e.to_string() })
    }

    /// Writes a run's summary atomically.
    pub fn save(&self, s: &RunSummary) -> Result<(), StoreError> {
        let dir = self.run_dir(s.id);
        fs::create_dir_all(&dir).map_err(io("creating", &dir))?;
        let bytes = serde_json::to_vec_pretty(s)
            .map_err(|e| StoreError::BadSummary { path: dir.join(SUMMARY_FILE), message: e.to_string() })?;
        write_atomic(&dir.join(SUMMARY_FILE), &bytes)
    }

    /// Summaries passing `filter`, newest first; unreadable summaries are reported, not skipped
    /// silently.
    pub fn list(&self, filter: &RunFilter) -> Result<(Vec<RunSummary>, Vec<String>), StoreError> {
        let mut out = Vec::new();
        let mut problems = Vec::new();
        for id in self.ids()?.into_iter().rev() {
            match self.summary(id) {
                Ok(s) if filter.matches(&s) => out.push(s),
                Ok(_) | Err(StoreError::NotFound(_)) => {}
                Err(e) => problems.push(e.to_string()),
            }
        }
        Ok((out, problems))
    }

    /// The recording's path.
    pub fn mcap_path(&self, id: u64) -> PathBuf {
        self.run_dir(id).join(MCAP_FILE)
    }

    /// Applies an edit and saves; a new outcome is also appended as an `outcome` event.
    pub fn edit(&self, id: u64, edit: RunEdit, by: &str) -> Result<RunSummary, StoreError> {
        let _guard = crate::sync::lock(&self.edits);
        let mut s = self.summary(id)?;
        if let Some(o) = edit.outcome {
            let outcome = Outcome { success: o.success, failed_stage: o.failed_stage, note: o.note, by: by.to_owned() };
            let last = s.events.last();
            let event = Event {
                kind: crate::protocol::EventKind::Outcome,
                t: last.map_or(0.0, |e| e.t),
                tick: last.map_or(0, |e| e.tick),
                run: Some(id),
                stage: o.failed_stage,
                previous: None,
                source: format!("review:{by}"),
                detail: outcome.detail(),
            };
            s.events.push(event);
            s.set_outcome(outcome);
        }
        if let Some(n) = edit.notes {
            s.notes = n;
        }
        if let Some(t) = edit.tags {
            s.tags = t;
        }
        self.save(&s)?;
        Ok(s)
    }

    /// Reads a run's time series (the index when the file is finished, recovery mode when not).
    pub fn data(&self, id: u64) -> Result<RunData, StoreError> {
        if !self.run_dir(id).is_dir() {
            return Err(StoreError::NotFound(id));
        }
        let path = self.mcap_path(id);
        read::run_data(&path).map_err(|message| StoreError::BadRecording { path, message })
    }

    /// Brings a recording made elsewhere into the store as a new run, so it can be reviewed,
    /// annotated and exported: the file is checked (readable, with the acting ticks of
    /// `/policy/action` and the camera frames of `/camera/head` that review and export need),
    /// copied unchanged as the run's `run.mcap`, and given a summary read from it (start, length,
    /// events, stages, the model's names, metrics; `robot` names the file, `tags` get `imported`).
    pub fn import_mcap(&self, file: &Path, tags: &[String]) -> Result<RunSummary, StoreError> {
        let bad = |message: String| StoreError::BadRecording { path: file.to_owned(), message };
        let data = read::run_data(file).map_err(bad)?;
        for topic in [super::schema::topic::ACTION, super::schema::topic::CAMERA] {
            if data.messages.get(topic).copied().unwrap_or(0) == 0 {
                return Err(bad(format!(
                    "no {topic} messages (found: {}); an imported recording needs the console's channels, see `stageact runs import-mcap --help`",
                    data.messages.keys().cloned().collect::<Vec<_>>().join(", ")
                )));
            }
        }
        if data.ticks.iter().all(|r| r.action.is_empty()) {
            return Err(bad(format!("{} carries no action on any tick", super::schema::topic::ACTION)));
        }
        if data.recovery_mode {
            return Err(bad(format!(
                "no footer (cut off, or still being written){}; finish or recover it first",
                data.stopped_by.as_ref().map_or(String::new(), |e| format!(", reading stopped at: {e}"))
            )));
        }
        let _guard = crate::sync::lock(&self.edits);
        // A new directory of its own: `create_dir` fails on one a live server just made.
        let mut id = self.next_id()?;
        let dir = loop {
            let dir = self.run_dir(id);
            match fs::create_dir(&dir) {
                Ok(()) => break dir,
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => id += 1,
                Err(source) => return Err(StoreError::Io { what: "creating", path: dir, source }),
            }
        };
        let dest = dir.join(MCAP_FILE);
        let tmp = dir.join(format!("{MCAP_FILE}.importing"));
        fs::copy(file, &tmp).map_err(io("copying the recording into the store", file))?;
        fs::rename(&tmp, &dest).map_err(io("renaming into place", &dest))?;
        let started_unix = data.start_ns as f64 / 1e9;
        let duration = data.ticks.last().map(|t| t.t);
        let mut tags_out = vec!["imported".to_owned()];
        tags_out.extend(tags.iter().filter(|t| t.as_str() != "imported").cloned());
        let mut s = RunSummary {
            id,
            format: SUMMARY_FORMAT,
            status: RecordingStatus::Complete,
            started_at: rfc3339(started_unix),
            started_unix,
            ended_at: duration.map(|d| rfc3339(started_unix + d)),
            duration_s: duration,
            model: ModelInfo {
                path: file.display().to_string(),
                sha256: String::new(),
                name: "imported".to_owned(),
                control_hz: 30.0,
                chunk_size: 0,
                stage_names: Stage::ALL.iter().map(|s| s.name().to_owned()).collect(),
                state_names: data.state_names.clone(),
                action_names: data.action_names.clone(),
            },
            robot: format!("imported from {}", file.display()),
            stage_source: StageSourceKind::Operator,
            sequence: None,
            episode_seed: None,
            end: None,
            outcome: None,
            truth: None,
            events: data.events.clone(),
            metrics: None,
            tags: tags_out,
            notes: String::new(),
            recording: RecordingInfo {
                file: MCAP_FILE.to_owned(),
                bytes: fs::metadata(&dest).map_or(0, |m| m.len()),
                messages: data.messages.clone(),
                ..RecordingInfo::default()
            },
        };
        s.metrics = Some(super::metrics::run_metrics(&data.metrics_input(None, None)));
        self.save(&s)?;
        Ok(s)
    }

    fn recover(&self, mut s: RunSummary) -> Result<String, StoreError> {
        let dir = self.run_dir(s.id);
        let path = dir.join(MCAP_FILE);
        let kept = dir.join(TRUNCATED_FILE);
        let line = match read::rewrite_recovered(&path, &kept) {
            Ok(r) => {
                s.recording.messages = r.messages.clone();
                s.recording.bytes = fs::metadata(&path).map_or(0, |m| m.len());
                s.recording.recovered = Some(format!(
                    "the server stopped mid-run; {} messages recovered up to {:.1} s (original kept as {TRUNCATED_FILE}){}",
                    r.total(),
                    r.last_t,
                    r.stopped_by.as_ref().map_or(String::new(), |e| format!("; reading stopped at: {e}"))
                ));
                format!("interrupted; recovered {} messages ({:.1} s)", r.total(), r.last_t)
            }
            Err(e) => {
                s.recording.recovered = Some(format!("nothing recoverable: {e}"));
                format!("interrupted; nothing recoverable ({e})")
            }
        };
        s.status = RecordingStatus::Interrupted;
        if let Ok(data) = read::run_data(&path) {
            s.duration_s = data.ticks.last().map(|t| t.t);
            s.ended_at = s.duration_s.map(|d| rfc3339(s.started_unix + d));
            s.events = data.events.clone();
            s.metrics = Some(super::metrics::run_metrics(&data.metrics_input(s.success(), None)));
        }
        self.save(&s)?;
        Ok(line)
    }
}

/// Stage entries (time, stage) from a run's events: the initial stage and every change.
pub fn stage_entries(events: &[Event]) -> Vec<(f64, Stage)> {
    use crate::protocol::EventKind;
    let start = events.iter().find(|e| e.kind == EventKind::RunStarted).map_or(0.0, |e| e.t);
    events
        .iter()
        .filter(|e| matches!(e.kind, EventKind::RunStarted | EventKind::StageChange))
        .filter_map(|e| Some((e.t - start, e.stage?)))
        .collect()
}

/// Seconds since the Unix epoch as RFC 3339 UTC with milliseconds (`2026-12-13T18:30:00.123Z`).
pub fn rfc3339(unix: f64) -> String {
    let ms = (unix * 1e3).round() as i64;
    let (secs, ms) = (ms.div_euclid(1000), ms.rem_euclid(1000));
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{ms:03}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// Now, seconds since the Unix epoch.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_digits_only() {
        assert_eq!(parse_id("42").unwrap(), 42);
        for bad in ["", "0", "../1", "1/..", "-1", "1e3", " 1", "99999999999999999999", "%2e%2e"] {
            assert!(matches!(parse_id(bad), Err(StoreError::BadId(_))), "{bad:?}");
        }
    }

    #[test]
    fn rfc3339_matches_known_dates() {
        assert_eq!(rfc3339(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400.5), "2000-02-29T00:00:00.500Z");
        assert_eq!(rfc3339(1_797_186_600.123), "2026-12-13T18:30:00.123Z");
    }
}
