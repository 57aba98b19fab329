//! The run-review REST API: the runs list with filters, one run (summary, events, metrics), its
//! series decimated for plots, the camera frame nearest a time, the MCAP download, edits
//! (outcome, notes, tags), and the paper's Tables I/II over a selection.
//!
//! Every handler does its file work on tokio's blocking pool; ids are digits only
//! ([`store::parse_id`]), so no request names a path.
//!
//! The routes (same token as the rest):
//!
//! | route | answers |
//! | --- | --- |
//! | `GET /api/runs?model=&outcome=&since=&until=&tag=` | summaries, newest first (without events; `result` is `success`, `failed`, `aborted`, `faulted`, `interrupted` or `unmarked`) |
//! | `GET /api/runs/{id}` | the whole summary: events, metrics, recording info |
//! | `GET /api/runs/{id}/series?width=N` | columnar series (t, tick, stage, state, lateness, inference, velocity, q per joint, model state and action per name, the stage estimate per stage and the suggestion), every k-th tick so at most N remain; events and frame times |
//! | `GET /api/runs/{id}/frame?t=S` | the camera JPEG nearest S seconds into the run (`x-frame-time` says which) |
//! | `GET /api/runs/{id}/mcap` | the recording, streamed as a download (with `Content-Disposition`) |
//! | `GET /api/runs/{id}/stages` | `{"annotation": {...} \| null, "recorded": [{"stage", "t"}]}`: the operator's stage annotation ([`crate::record::annotation`]) and the stages as recorded |
//! | `PUT /api/runs/{id}/stages` | `{"segments": [{"stage": "S1", "t": 0.0}, …]}`: saves the annotation beside the recording (the MCAP is never rewritten; 400 naming the bad segment, 409 while recording) |
//! | `DELETE /api/runs/{id}/stages` | removes it (`{"ok": true, "removed": bool}`) |
//! | `PATCH /api/runs/{id}` | `{"outcome": {"success", "failed_stage", "note"}, "notes", "tags"}`; a new outcome is also added as an event and the metrics follow it (409 while the run is still recording) |
//! | `GET /api/tables?runs=1,2,3&group=model` | Tables I/II as JSON and Markdown (default: every run the list filters pass) |
//!
//! Finished files are read through their index (only the chunks needed: frames near `t`, not the
//! whole file); a file without a footer (being written, cut off) is read linearly in recovery mode
//! up to the first damaged record ([`crate::record::read`]). What a recording holds is documented
//! in [`crate::record`].

use std::sync::Arc;

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::json;

use super::AppState;
use crate::record::annotation;
use crate::record::metrics::{self, RunMetrics, TableRow};
use crate::record::read;
use crate::record::store::{self, RecordingStatus, RunEdit, RunFilter, RunStore, RunSummary, StoreError};

/// The review API's errors: client mistakes are 4xx with the message; the rest are 500 with the
/// message too (they name a file on the operator's own machine, which is what they need).
#[derive(Debug)]
pub enum ReviewError {
    /// 400.
    Bad(String),
    /// 404.
    NotFound(String),
    /// 409.
    Conflict(String),
    /// 500: logged with its detail, answered with a reference to the log line only.
    Internal(String),
}

impl From<StoreError> for ReviewError {
    fn from(e: StoreError) -> ReviewError {
        match e {
            StoreError::BadId(_) => ReviewError::Bad(e.to_string()),
            StoreError::NotFound(_) => ReviewError::NotFound(e.to_string()),
            _ => ReviewError::Internal(e.to_string()),
        }
    }
}

impl std::fmt::Display for ReviewError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReviewError::Bad(m) | ReviewError::NotFound(m) | ReviewError::Conflict(m) | ReviewError::Internal(m) => {
                f.write_str(m)
            }
        }
    }
}

impl IntoResponse for ReviewError {
    fn into_response(self) -> Response {
        let (code, msg) = match self {
            ReviewError::Bad(m) => (StatusCode::BAD_REQUEST, m),
            ReviewError::NotFound(m) => (StatusCode::NOT_FOUND, m),
            ReviewError::Conflict(m) => (StatusCode::CONFLICT, m),
            ReviewError::Internal(m) => {
                // The detail (paths, OS errors) goes to the log, not to the client.
                static REF: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
                let r = REF.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                tracing::error!(reference = r, "review API: {m}");
                (StatusCode::INTERNAL_SERVER_ERROR, format!("internal error (reference {r} in the console's log)"))
            }
        };
        (code, Json(json!({"ok": false, "error": msg}))).into_response()
    }
}

type Result<T> = std::result::Result<T, ReviewError>;

async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T> + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f).await.map_err(|e| ReviewError::Internal(format!("review task failed: {e}")))?
}

fn store_of(state: &AppState) -> RunStore {
    state.runs.clone()
}

/// A summary without its events (the list's shape).
fn brief(s: &RunSummary) -> serde_json::Value {
    let mut v = serde_json::to_value(s).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.remove("events");
        o.insert("result".into(), json!(s.outcome_word()));
    }
    v
}

/// `GET /api/runs?model=&outcome=&since=&until=&tag=`: newest first; a summary that cannot be read
/// is listed as `{"id", "error"}`.
pub async fn list(
    State(state): State<Arc<AppState>>,
    Query(filter): Query<RunFilter>,
) -> Result<Json<serde_json::Value>> {
    let store = store_of(&state);
    blocking(move || {
        let (runs, problems) = store.list(&filter)?;
        let mut out: Vec<serde_json::Value> = runs.iter().map(brief).collect();
        out.extend(problems.into_iter().map(|p| json!({"id": null, "error": p})));
        Ok(Json(serde_json::Value::Array(out)))
    })
    .await
}

/// `GET /api/runs/{id}`: the summary with events and metrics.
pub async fn show(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Result<Json<RunSummary>> {
    let store = store_of(&state);
    blocking(move || Ok(Json(store.summary(store::parse_id(&id)?)?))).await
}

/// `?width=` for the series.
#[derive(Debug, Deserialize)]
pub struct SeriesQuery {
    /// At most this many points per series (default 1000, at most 100 000).
    pub width: Option<usize>,
}

/// `GET /api/runs/{id}/series?width=N`: columnar series (t, stage, state, lateness, inference,
/// velocity, q per joint, action per dimension), every k-th tick so that at most `width` remain,
/// and the events and camera frame times.
pub async fn series(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    Query(q): Query<SeriesQuery>,
) -> Result<Json<serde_json::Value>> {
    let store = store_of(&state);
    let width = q.width.unwrap_or(1000);
    if !(2..=100_000).contains(&width) {
        return Err(ReviewError::Bad(format!("width: expected 2 to 100000, found {width}")));
    }
    blocking(move || {
        let id = store::parse_id(&id)?;
        let d = store.data(id)?;
        Ok(Json(series_json(&d, width)))
    })
    .await
}

/// Whether a body joint is an arm's (shoulder, elbow, wrist).
fn is_arm(name: &str) -> bool {
    ["shoulder", "elbow", "wrist"].iter().any(|k| name.contains(k))
}

/// The series as JSON columns, decimated to at most `width` rows.
pub fn series_json(d: &read::RunData, width: usize) -> serde_json::Value {
    let n = d.ticks.len();
    let step = n.div_ceil(width).max(1);
    let rows: Vec<&read::TickRow> = d.ticks.iter().step_by(step).collect();
    let col = |f: &dyn Fn(&read::TickRow) -> serde_json::Value| rows.iter().map(|r| f(r)).collect::<Vec<_>>();
    let started = d.events.iter().find(|e| e.kind == crate::protocol::EventKind::RunStarted).map_or(0.0, |s| s.t);
    let per = |names: &[String], f: &dyn Fn(&read::TickRow) -> &[f32]| {
        names
            .iter()
            .enumerate()
            .map(|(i, name)| (name.clone(), json!(rows.iter().map(|r| f(r).get(i).copied()).collect::<Vec<_>>())))
            .collect::<serde_json::Map<_, _>>()
    };
    json!({
        "ticks": n,
        "step": step,
        "t": col(&|r| json!(r.t)),
        "tick": col(&|r| json!(r.tick)),
        "stage": col(&|r| json!(r.stage)),
        "state": col(&|r| json!(r.state)),
        "lateness_ms": col(&|r| json!(r.lateness_ms)),
        "inference_ms": col(&|r| json!(r.inference_ms)),
        "velocity": {
            "vx": col(&|r| json!(r.velocity[0])),
            "vy": col(&|r| json!(r.velocity[1])),
            "yaw_rate": col(&|r| json!(r.velocity[2])),
        },
        "q": per(&d.joint_names, &|r| &r.q),
        // The arm joints' estimated torque: the annotator's cue for contact (the paper's torque spikes).
        "tau": per(&d.joint_names, &|r| &r.tau).into_iter().filter(|(name, _)| is_arm(name)).collect::<serde_json::Map<_, _>>(),
        "model_state": per(&d.state_names, &|r| &r.model_state),
        "action": per(&d.action_names, &|r| &r.action),
        // The stage estimator's probabilities per stage (null on ticks without an estimate), and
        // the suggestion: the viewer's band under the stage timeline.
        "estimate": crate::stage::Stage::ALL.iter().map(|s| {
            (s.name().to_owned(), json!(rows.iter().map(|r| r.estimate.map(|p| p[s.index()])).collect::<Vec<_>>()))
        }).collect::<serde_json::Map<_, _>>(),
        "suggestion": col(&|r| json!(r.suggestion)),
        // Event times as seconds into the run, like `t` (recorded events count from server start).
        "events": d.events.iter().map(|e| {
            let mut v = serde_json::to_value(e).unwrap_or_default();
            v["t"] = json!(e.t - started);
            v
        }).collect::<Vec<_>>(),
        "frames": d.frames.iter().map(|f| f.0).collect::<Vec<_>>(),
        "recovery_mode": d.recovery_mode,
    })
}

/// `?t=` for a frame.
#[derive(Debug, Deserialize)]
pub struct FrameQuery {
    /// Seconds since the run started.
    pub t: f64,
}

/// `GET /api/runs/{id}/frame?t=`: the camera JPEG nearest `t` (`X-Frame-Time` says its time).
pub async fn frame(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    Query(q): Query<FrameQuery>,
) -> Result<Response> {
    if !q.t.is_finite() {
        return Err(ReviewError::Bad(format!("t: expected seconds since the run started, found {}", q.t)));
    }
    let store = store_of(&state);
    blocking(move || {
        let id = store::parse_id(&id)?;
        let s = store.summary(id)?;
        let path = store.mcap_path(id);
        // The run's time origin, as the series count it: the `run_started` event is logged at
        // exactly the summary's start (both come from the loop's clock at that tick).
        let start_ns = (s.started_unix * 1e9) as u64;
        match read::frame_near(&path, start_ns, q.t) {
            Ok(Some((t, jpeg))) => Ok((
                [(header::CONTENT_TYPE, "image/jpeg".to_owned()), (header::CACHE_CONTROL, "no-cache".to_owned())],
                [("x-frame-time", format!("{t:.3}"))],
                jpeg,
            )
                .into_response()),
            Ok(None) => Err(ReviewError::NotFound(format!("run {id}: no camera frames recorded"))),
            Err(e) => Err(ReviewError::Internal(format!("run {id} {}: {e}", path.display()))),
        }
    })
    .await
}

/// `GET /api/runs/{id}/mcap`: the recording, streamed.
pub async fn mcap(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Result<Response> {
    let id = store::parse_id(&id)?;
    let path = state.runs.mcap_path(id);
    let file = match tokio::fs::File::open(&path).await {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ReviewError::NotFound(format!("run {id}: no recording")));
        }
        Err(e) => return Err(ReviewError::Internal(format!("opening {}: {e}", path.display()))),
    };
    let len = file.metadata().await.map(|m| m.len()).ok();
    // The run may still be recording: send the bytes there were when the request came, exactly
    // as many as Content-Length says.
    let file = tokio::io::AsyncReadExt::take(file, len.unwrap_or(u64::MAX));
    let stream = futures_util::stream::unfold(file, |mut f| async move {
        use tokio::io::AsyncReadExt;
        let mut buf = vec![0u8; 256 * 1024];
        match f.read(&mut buf).await {
            Ok(0) => None,
            Ok(n) => {
                buf.truncate(n);
                Some((Ok::<_, std::io::Error>(bytes::Bytes::from(buf)), f))
            }
            Err(e) => Some((Err(e), f)),
        }
    });
    let mut headers = HeaderMap::new();
    headers.insert(header::CONTENT_TYPE, header::HeaderValue::from_static("application/octet-stream"));
    if let Ok(v) = header::HeaderValue::from_str(&format!("attachment; filename=\"stageact-run-{id}.mcap\"")) {
        headers.insert(header::CONTENT_DISPOSITION, v);
    }
    if let Some(len) = len {
        headers.insert(header::CONTENT_LENGTH, header::HeaderValue::from(len));
    }
    Ok((headers, Body::from_stream(stream)).into_response())
}

/// `PATCH /api/runs/{id}` with `{"outcome": {...}, "notes": "...", "tags": [...]}`.
pub async fn edit(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: bytes::Bytes,
) -> Result<Json<RunSummary>> {
    let edit: RunEdit = serde_json::from_slice(&body).map_err(|e| {
        ReviewError::Bad(format!("body: expected {{\"outcome\": {{\"success\": bool, \"failed_stage\": \"S3\"|null, \"note\": \"\"}}, \"notes\": \"\", \"tags\": []}}: {e}"))
    })?;
    let by = super::client_name(&headers);
    let store = store_of(&state);
    blocking(move || {
        let id = finished_run(&store, &id, "mark its outcome with mark_outcome, or edit it once it has finished")?;
        Ok(Json(store.edit(id, edit, &by)?))
    })
    .await
}

/// The id in `id` of a run that has finished recording; a run still being recorded is a conflict
/// whose message ends with `instead` (what to do).
fn finished_run(store: &RunStore, id: &str, instead: &str) -> std::result::Result<u64, ReviewError> {
    let id = store::parse_id(id)?;
    if store.summary(id)?.status == RecordingStatus::Recording {
        return Err(ReviewError::Conflict(format!("run {id} is still being recorded; {instead}")));
    }
    Ok(id)
}

/// The stages as recorded: the first of each run of equal stages in the ticks, as segments.
fn recorded_segments(d: &read::RunData) -> Vec<serde_json::Value> {
    let mut out = Vec::new();
    let mut last = None;
    for r in &d.ticks {
        if r.stage.is_some() && r.stage != last {
            out.push(json!({"stage": r.stage, "t": if out.is_empty() { 0.0 } else { r.t }, "tick": r.tick}));
            last = r.stage;
        }
    }
    out
}

/// `GET /api/runs/{id}/stages`: the annotation (null when the run has none) and the recorded stages.
pub async fn stages(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Result<Json<serde_json::Value>> {
    let store = store_of(&state);
    blocking(move || {
        let id = store::parse_id(&id)?;
        let d = store.data(id)?;
        let a = annotation::read(&store.run_dir(id))?;
        Ok(Json(json!({"annotation": a, "recorded": recorded_segments(&d)})))
    })
    .await
}

/// The body of `PUT /api/runs/{id}/stages`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AnnotationBody {
    segments: Vec<annotation::Segment>,
}

/// `PUT /api/runs/{id}/stages` with `{"segments": [{"stage", "t"}, …]}`: checked against the run
/// and saved beside it.
pub async fn annotate(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: bytes::Bytes,
) -> Result<Json<serde_json::Value>> {
    let b: AnnotationBody = serde_json::from_slice(&body).map_err(|e| {
        ReviewError::Bad(format!("body: expected {{\"segments\": [{{\"stage\": \"S1\", \"t\": 0.0}}, …]}}: {e}"))
    })?;
    let by = super::client_name(&headers);
    let store = store_of(&state);
    blocking(move || {
        let id = finished_run(&store, &id, "annotate it once it has finished")?;
        let d = store.data(id)?;
        let a = annotation::annotate(&d, b.segments, &by).map_err(|m| ReviewError::Bad(format!("run {id}: {m}")))?;
        annotation::write(&store.run_dir(id), &a)?;
        Ok(Json(json!({"ok": true, "annotation": a})))
    })
    .await
}

/// `DELETE /api/runs/{id}/stages`.
pub async fn unannotate(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Result<Json<serde_json::Value>> {
    let store = store_of(&state);
    blocking(move || {
        let id = store::parse_id(&id)?;
        store.summary(id)?;
        let removed = annotation::remove(&store.run_dir(id))?;
        Ok(Json(json!({"ok": true, "removed": removed})))
    })
    .await
}

/// `?runs=1,2,3&group=model` for the tables (plus the list filters).
#[derive(Debug, Deserialize)]
pub struct TablesQuery {
    /// Comma-separated run ids (default: every run that passes the filters).
    pub runs: Option<String>,
    /// How rows are formed: `model` (default), `stage_source`, or `all`.
    pub group: Option<String>,
    #[serde(flatten)]
    filter: RunFilter,
}

/// Tables I and II over `summaries`, one row per group.
pub fn tables(summaries: &[RunSummary], group: &str) -> std::result::Result<serde_json::Value, String> {
    let key = |s: &RunSummary| -> String {
        match group {
            "stage_source" => serde_json::to_value(s.stage_source)
                .ok()
                .and_then(|v| v.as_str().map(str::to_owned))
                .unwrap_or_default(),
            "all" => "all runs".into(),
            _ => s.model.name.clone(),
        }
    };
    if !matches!(group, "model" | "stage_source" | "all") {
        return Err(format!("group: expected model, stage_source or all, found {group:?}"));
    }
    let mut groups: Vec<(String, Vec<&RunMetrics>)> = Vec::new();
    for s in summaries {
        let Some(m) = &s.metrics else { continue };
        let k = key(s);
        match groups.iter_mut().find(|g| g.0 == k) {
            Some(g) => g.1.push(m),
            None => groups.push((k, vec![m])),
        }
    }
    let rows: Vec<TableRow<'_>> = groups.iter().map(|(label, m)| TableRow { label, metrics: m }).collect();
    let one = metrics::table_one(&rows);
    let two = metrics::table_two(&rows);
    Ok(json!({
        "runs": summaries.iter().filter(|s| s.metrics.is_some()).map(|s| s.id).collect::<Vec<_>>(),
        "table_one": one,
        "table_two": two,
        "markdown": format!("{}\n{}", one.markdown(), two.markdown()),
    }))
}

/// Selects the runs a tables request names.
pub fn select(
    store: &RunStore,
    runs: Option<&str>,
    filter: &RunFilter,
) -> std::result::Result<Vec<RunSummary>, ReviewError> {
    match runs.filter(|r| !r.trim().is_empty()) {
        Some(list) => {
            list.split(',').map(|id| Ok(store.summary(store::parse_id(id.trim())?)?)).collect::<Result<Vec<_>>>()
        }
        None => Ok(store.list(filter)?.0),
    }
}

/// `GET /api/tables?runs=1,2,3&group=model` (or the list filters): Tables I/II as JSON and
/// Markdown.
pub async fn tables_route(
    State(state): State<Arc<AppState>>,
    Query(q): Query<TablesQuery>,
) -> Result<Json<serde_json::Value>> {
    let store = store_of(&state);
    blocking(move || {
        let selected = select(&store, q.runs.as_deref(), &q.filter)?;
        tables(&selected, q.group.as_deref().unwrap_or("model")).map(Json).map_err(ReviewError::Bad)
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 500 says where to look, not what the server's paths and OS errors are.
    #[test]
    fn internal_errors_are_answered_without_internals() {
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        let r = ReviewError::Internal("reading /srv/stageact-data/runs/7/summary.json: EIO".into()).into_response();
        assert_eq!(r.status(), StatusCode::INTERNAL_SERVER_ERROR);
        let body = rt.block_on(axum::body::to_bytes(r.into_body(), 4096)).unwrap();
        let text = String::from_utf8_lossy(&body);
        assert!(
            text.contains("internal error (reference ") && !text.contains("/srv") && !text.contains("EIO"),
            "{text}"
        );
        let r = ReviewError::NotFound("run 9: no such run".into()).into_response();
        let body = rt.block_on(axum::body::to_bytes(r.into_body(), 4096)).unwrap();
        assert!(String::from_utf8_lossy(&body).contains("run 9: no such run"), "refusals keep their reason");
    }
}
