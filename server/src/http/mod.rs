//! The HTTP side of the console (axum): the WebSocket `/ws`, REST for scripts, `/metrics`,
//! `/healthz`, the `Host` check and security headers in front of all of it, and the token check in
//! front of all of it but `/healthz`; plain HTTP, or HTTPS with `--tls-cert`/`--tls-key` (rustls).
//!
//! | module | owns |
//! | --- | --- |
//! | [`auth`] | the access token (header, `?token=`, or the cookie the page gets), constant-time comparison, the cross-site and Origin checks |
//! | [`messages`] | [`messages::ServerMessage`]: every text message the server sends, typed (and the page's fixture of them) |
//! | [`guard`] | the `Host` check against DNS rebinding, the Content-Security-Policy and the other security headers |
//! | [`runs`] | run review: list with filters, one run, series, the frame at a time, MCAP download, edits, Tables I/II |
//! | [`tls`] | the certificate and key for HTTPS (PEM files), loaded into a rustls server configuration |
//! | [`ui`] | the browser UI: the committed `static/` build, embedded in the binary |
//! | [`ws`] | one task per WebSocket client: hello, 5 Hz status, ticks, events, camera frames (latest-wins), inputs with a rate limit |
//!
//! Everything the loop publishes reaches clients through bounded broadcast channels and a
//! latest-wins camera slot, so a slow client only ever delays itself (its lost messages are
//! counted in `/metrics`), never the control loop or the other clients.
//!
//! # The protocol (v1)
//!
//! What users script against (DESIGN §10; the message types are in [`crate::protocol`]). Every
//! route but `/healthz` needs the token ([`auth`]); who may reach the console and how to serve it
//! over TLS is in `docs/security.md`.
//!
//! **`GET /ws`**, server to client:
//!
//! - `hello`: server, your id and role, model summary, `simulator` — whether a start may choose
//!   the door and seed — `state_names`, `action_names`, `stage_names`, and `models`: the models on
//!   offer, each with its contract's summary or its `error`, the running one `current`; sent again
//!   after a model switch;
//! - `status` at 5 Hz: run, control holder and `you`, viewers, loop and stream health, bridge
//!   counters;
//! - `tick` at 30 Hz: `tick`, `t`, `stage`, `q`, `action`, `velocity` as sent, `inference_ms`,
//!   `lateness_ms`;
//! - `event`s, and `error` replies;
//! - binary camera frames: byte 0 = 1, u32 LE frame id at 4, f64 LE capture time at 8, then the
//!   JPEG as received — never re-encoded.
//!
//! The text messages are one tagged type, [`messages::ServerMessage`], not JSON built by hand; a
//! test writes a sample of each into `web/src/fixtures/server-messages.json` (see [`messages`]),
//! and the Vitest suite parses that file and reads every field the page uses.
//!
//! **Client messages** (WebSocket text frames, or the body of `POST /api/commands`):
//! `acquire_control`, `release_control`, `take_control`, `heartbeat`, `start` (`stage_source`,
//! `sequence`, `stage`, `advance`, `seed`; with the simulator also `episode_seed` and `door`:
//! `latched` or `no_latch` — refused on a robot — which the live page offers as a door menu and a
//! seed field; `stage_source` is `operator`, `sequence`, `oracle` and `expert` in the simulator,
//! `constant`, `random`, and `suggest` or `auto` when the console runs a stage estimator —
//! `hello.estimator` names it), `prompt_stage`, `next_stage`, `accept_suggestion` (a `suggest`
//! run: take the suggested stage; recorded as a `stage_change` with detail `accepted`, where a
//! prompt of another stage says `override (suggested Sn)`), `pause`, `resume`, `abort`, `mark_outcome`,
//! `release`, and `select_model` (`name`, from `hello.models`; the lease holder only, while no run
//! is in progress; the model is loaded off the control thread, then swapped in with a
//! `model_changed` event and a new `hello` to every client; runs after it record the new model in
//! their summary).
//!
//! **REST**: `POST /api/commands` takes the same JSON and answers `{"ok": true}`, 400 (malformed,
//! naming the problem), 409 (refused, with the reason), 503 (the loop's input queue is full, or the
//! loop has stopped: try again) or 504 (no answer within 1 s; 30 s for `select_model`) — one error
//! type for the command path ([`crate::control::CommandError`]), whose message is also the
//! WebSocket's `error` reply; `GET /api/status`, `GET /api/model` (the running model: name, path,
//! contract), `GET /api/models` (what `hello.models` lists), `GET /metrics` (Prometheus text),
//! `GET /healthz` (no token). The run-review routes (`/api/runs…`, `/api/tables`) are listed in
//! [`runs`].
//!
//! **The control lease**: one client holds it; `take_control` takes it explicitly and is announced
//! to everyone; only the holder may start, prompt, pause, resume, mark or release. Anyone may
//! abort.
//!
//! **Limits**: client messages are limited to 16 KiB and 50 per second per connection (burst 100;
//! abort is exempt); a malformed or refused message gets an `error` reply and the connection stays
//! up. Each client has its own tasks ([`ws`]): a slow client lags its own broadcast receivers
//! (lost messages are counted in `/metrics`) and skips camera frames (latest wins), never the
//! loop. Each client is read and written by two tasks, so a client whose downlink is full — the
//! server's sends to it waiting on TCP, or a writer draining its backlog — is still heard at once:
//! its abort stops the robot in milliseconds (`tests/e2e/console.rs`,
//! `a_client_that_does_not_read_still_aborts_at_once`, which stalls a client with a 4 KiB receive
//! buffer for 12 s first). The reader never waits for the control loop either: it hands each
//! message over and reads the next, and a third task per client awaits the loop's answers in order
//! and queues the refusals as `error` replies. A client at the limit — a heartbeat for nearly every
//! message it receives, 45/s, and a prompt each second — sees every prompt take effect 1–2 ticks
//! after it is sent (`prompts_from_a_client_at_the_rate_limit_never_queue_behind_its_heartbeats`;
//! with the old reader that waited on each answer, the same test saw up to 10 ticks, and a
//! 15-second session in the field grew to 39).

pub mod auth;
pub mod guard;
pub mod messages;
pub mod runs;
pub mod tls;
pub mod ui;
pub mod ws;

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

use axum::Json;
use axum::Router;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, patch, post};
use bytes::Bytes;
use serde_json::json;
use tokio::sync::{oneshot, watch};

use crate::camera::CameraFeed;
use crate::control::{CommandError, ControlHandle, Input, Status, status};
use crate::protocol::{ClientMessage, camera_header};

/// The REST client's identity (scripts share one).
pub const REST_CLIENT: u64 = 0;

/// Server-wide counters.
#[derive(Debug, Default)]
pub struct ServerStats {
    /// WebSocket clients connected now.
    pub clients: AtomicUsize,
    /// WebSocket connections accepted.
    pub connections: AtomicU64,
    /// Tick/event messages a lagging client missed.
    pub lagged_messages: AtomicU64,
    /// Camera frames a client skipped because a newer one replaced it.
    pub camera_skipped: AtomicU64,
    /// Client messages refused (malformed, too large, rate-limited, refused by the loop).
    pub refused_inputs: AtomicU64,
    /// Requests without a valid token.
    pub unauthorized: AtomicU64,
}

/// What the handlers share.
pub struct AppState {
    /// The control loop.
    pub control: ControlHandle,
    /// Whether a `select_model` is loading a model now (one at a time).
    pub model_loading: std::sync::atomic::AtomicBool,
    /// The models an operator may switch to (`hello.models`, `select_model`); the one running is
    /// the control loop's ([`crate::control::Outputs::model`]).
    pub catalog: Arc<crate::catalog::Catalog>,
    /// The access token.
    pub token: String,
    /// The newest camera frame as a ready binary message.
    pub camera: watch::Receiver<Option<Bytes>>,
    /// Counters.
    pub stats: ServerStats,
    /// Client ids.
    pub next_client: AtomicU64,
    /// A description of the robot side (for `hello`).
    pub robot: String,
    /// Whether the robot is the built-in simulator (`hello.simulator`: the page offers the door
    /// and episode seed of a `start`).
    pub simulator: bool,
    /// The recorded runs.
    pub runs: crate::record::store::RunStore,
    /// The names this server answers to.
    pub hosts: guard::HostPolicy,
    /// Whether the console is served over TLS (the cookie is then `Secure`).
    pub tls: bool,
}

impl std::fmt::Debug for AppState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AppState").field("model", &self.control.outputs().model().path).finish_non_exhaustive()
    }
}

/// Forwards the camera feed's newest frame into the latest-wins slot, as received (never
/// re-encoded), with the binary header. Polls every 5 ms on the runtime.
pub fn forward_camera(feed: Arc<CameraFeed>) -> watch::Receiver<Option<Bytes>> {
    let (tx, rx) = watch::channel(None);
    tokio::spawn(async move {
        let mut last = None;
        let mut iv = tokio::time::interval(Duration::from_millis(5));
        iv.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        loop {
            iv.tick().await;
            if tx.is_closed() {
                return;
            }
            let Some(f) = feed.latest() else { continue };
            if last == Some(f.frame_id) {
                continue;
            }
            last = Some(f.frame_id);
            let captured = f.capture_time.unwrap_or_else(|| {
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
            });
            let mut msg = Vec::with_capacity(16 + f.jpeg.len());
            msg.extend_from_slice(&camera_header(f.frame_id as u32, captured));
            msg.extend_from_slice(&f.jpeg);
            tx.send_replace(Some(Bytes::from(msg)));
        }
    });
    rx
}

/// The router: every route but `/healthz` behind the token.
pub fn router(state: Arc<AppState>) -> Router {
    let protected = Router::new()
        .route("/", get(ui::index))
        .route("/assets/{*path}", get(ui::asset))
        .route("/ws", get(ws::upgrade))
        .route("/api/status", get(api_status))
        .route("/api/model", get(api_model))
        .route("/api/models", get(api_models))
        .route("/api/commands", post(api_commands))
        .route("/metrics", get(metrics))
        .route("/api/runs", get(runs::list))
        .route("/api/runs/{id}", get(runs::show).merge(patch(runs::edit)))
        .route("/api/runs/{id}/series", get(runs::series))
        .route("/api/runs/{id}/stages", get(runs::stages).put(runs::annotate).delete(runs::unannotate))
        .route("/api/runs/{id}/frame", get(runs::frame))
        .route("/api/runs/{id}/mcap", get(runs::mcap))
        .route("/api/tables", get(runs::tables_route))
        .layer(axum::middleware::from_fn_with_state(Arc::clone(&state), auth::require_token));
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .merge(protected)
        .layer(axum::middleware::from_fn_with_state(Arc::clone(&state), guard::check_host_and_secure))
        .with_state(state)
}

/// Serves on a bound listener (tests bind port 0 themselves) until `shutdown` resolves: plain
/// HTTP, or HTTPS when `tls` is given.
pub async fn serve_on(
    state: Arc<AppState>,
    listener: tokio::net::TcpListener,
    tls: Option<tls::TlsFiles>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = router(state);
    let Some(files) = tls else {
        return axum::serve(listener, app).with_graceful_shutdown(shutdown).await;
    };
    let config = files.server_config().map_err(std::io::Error::other)?;
    let handle = axum_server::Handle::new();
    tokio::spawn({
        let handle = handle.clone();
        async move {
            shutdown.await;
            handle.graceful_shutdown(Some(Duration::from_secs(1)));
        }
    });
    axum_server::from_tcp_rustls(listener.into_std()?, config)?.handle(handle).serve(app.into_make_service()).await
}

/// The status as JSON, with `you` for `client`.
pub fn status_message<'a>(state: &AppState, status: &'a Status, client: Option<u64>) -> messages::ServerMessage<'a> {
    messages::ServerMessage::Status(messages::StatusMessage {
        run: &status.run,
        control: messages::ControlView {
            holder: status.holder.as_ref().map(|(id, name)| messages::Holder { id: *id, name: name.clone() }),
            you: client.is_some() && status.holder.as_ref().map(|h| h.0) == client,
        },
        viewers: state.stats.clients.load(Ordering::Relaxed),
        control_loop: &status.control_loop,
        streams: &status.streams,
        bridge: &status.bridge,
        recorder: &status.recorder,
    })
}

async fn api_status(State(state): State<Arc<AppState>>) -> Response {
    let s = status(state.control.outputs());
    ([(header::CONTENT_TYPE, "application/json")], status_message(&state, &s, None).to_text()).into_response()
}

async fn api_model(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    let m = state.control.outputs().model();
    Json(json!({"name": m.name, "path": m.path, "contract": m.contract}))
}

/// The models on offer, each with its contract (or why it cannot be used) and whether it runs now.
pub fn models_json(state: &AppState) -> serde_json::Value {
    let current = state.control.outputs().model();
    let list: Vec<serde_json::Value> = state
        .catalog
        .entries()
        .iter()
        .map(|e| {
            let mut v = e.to_json();
            if let Some(o) = v.as_object_mut() {
                o.insert("current".into(), json!(e.name == current.name));
            }
            v
        })
        .collect();
    json!(list)
}

async fn api_models(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    Json(models_json(&state))
}

fn error(code: StatusCode, message: &str) -> Response {
    (code, Json(json!({"ok": false, "error": message}))).into_response()
}

/// A REST caller's display name: its `X-Client-Name` header (1–64 bytes), else `rest`.
pub fn client_name(headers: &HeaderMap) -> String {
    headers
        .get("x-client-name")
        .and_then(|v| v.to_str().ok())
        .filter(|n| !n.is_empty() && n.len() <= 64)
        .unwrap_or("rest")
        .to_owned()
}

/// Hands a message to the loop and waits (up to 1 s; 30 s for `select_model`, which loads a model
/// first) for its answer.
pub async fn submit(state: &Arc<AppState>, client: u64, name: &str, msg: ClientMessage) -> Result<(), CommandError> {
    if msg == ClientMessage::Abort {
        return state.control.abort(client, name);
    }
    let slow = matches!(msg, ClientMessage::SelectModel { .. });
    let rx = enqueue(state, client, name, msg)?;
    if slow { answer_within(rx, SELECT_MODEL_TIMEOUT).await } else { answer(rx).await }
}

/// How long a `select_model` may take: reading, checking and optimising the model, then the loop's
/// answer.
pub const SELECT_MODEL_TIMEOUT: Duration = Duration::from_secs(30);

/// The control loop's answer to a message, once it has one.
pub type Answer = oneshot::Receiver<Result<(), String>>;

/// Hands `msg` to the control loop without waiting for its answer (an error only when the loop's
/// queue is full or the loop has stopped): what a reader that must keep reading uses.
pub fn enqueue(state: &Arc<AppState>, client: u64, name: &str, msg: ClientMessage) -> Result<Answer, CommandError> {
    let (tx, rx) = oneshot::channel();
    if let ClientMessage::SelectModel { name: model } = msg {
        select_model(state, client, name, model, tx)?;
        return Ok(rx);
    }
    state.control.send(Input::Message { client, name: name.to_owned(), msg, reply: Some(tx) })?;
    Ok(rx)
}

/// `select_model`: a model not on offer is refused at once; otherwise the loop is asked first
/// whether a switch is allowed now (the lease holder, no run in progress), then the model is
/// loaded on a blocking thread (hundreds of milliseconds: more than a tick; one load at a time)
/// and handed to the loop, which swaps it in or says why not on `reply`.
fn select_model(
    state: &Arc<AppState>,
    client: u64,
    who: &str,
    model: String,
    reply: oneshot::Sender<Result<(), String>>,
) -> Result<(), CommandError> {
    state.catalog.entry(&model).map_err(|e| CommandError::Refused(format!("select_model: {e}")))?;
    let (check, allowed) = oneshot::channel();
    let msg = ClientMessage::SelectModel { name: model.clone() };
    state.control.send(Input::Message { client, name: who.to_owned(), msg, reply: Some(check) })?;
    let state = Arc::clone(state);
    let who = who.to_owned();
    tokio::spawn(async move {
        if let Err(e) = answer(allowed).await {
            let _ = reply.send(Err(e.to_string()));
            return;
        }
        if state.model_loading.swap(true, Ordering::AcqRel) {
            let _ = reply.send(Err("select_model: another model is being loaded; try again when it is in".into()));
            return;
        }
        let catalog = Arc::clone(&state.catalog);
        let loaded = tokio::task::spawn_blocking(move || catalog.load(&model)).await;
        state.model_loading.store(false, Ordering::Release);
        match loaded {
            Ok(Ok(m)) => {
                // A refused send drops the input and its `reply`: the client hears the loop stopped.
                let input = Input::SwapModel { client, name: who, model: Box::new(m), reply: Some(reply) };
                if let Err(e) = state.control.send(input) {
                    tracing::warn!("select_model: the loop did not take the model: {e}");
                }
            }
            Ok(Err(e)) => {
                let _ = reply.send(Err(format!("select_model: {e:#}")));
            }
            Err(e) => {
                let _ = reply.send(Err(format!("select_model: loading failed: {e}")));
            }
        }
    });
    Ok(())
}

/// Waits (1 s at most) for the answer of an [`enqueue`]d message.
pub async fn answer(rx: Answer) -> Result<(), CommandError> {
    answer_within(rx, Duration::from_secs(1)).await
}

/// Waits up to `limit` for the answer of an [`enqueue`]d message.
pub async fn answer_within(rx: Answer, limit: Duration) -> Result<(), CommandError> {
    match tokio::time::timeout(limit, rx).await {
        Ok(Ok(r)) => r.map_err(CommandError::Refused),
        Ok(Err(_)) => Err(CommandError::Stopped),
        Err(_) => Err(CommandError::Timeout),
    }
}

async fn api_commands(State(state): State<Arc<AppState>>, headers: HeaderMap, body: Bytes) -> Response {
    if body.len() > ws::MAX_MESSAGE {
        state.stats.refused_inputs.fetch_add(1, Ordering::Relaxed);
        return error(
            StatusCode::PAYLOAD_TOO_LARGE,
            &format!("body: expected at most {} bytes, found {}", ws::MAX_MESSAGE, body.len()),
        );
    }
    let msg: ClientMessage = match serde_json::from_slice(&body) {
        Ok(m) => m,
        Err(e) => {
            state.stats.refused_inputs.fetch_add(1, Ordering::Relaxed);
            return error(
                StatusCode::BAD_REQUEST,
                &format!("body: expected a client message like {{\"type\": \"abort\"}}: {e}"),
            );
        }
    };
    let name = client_name(&headers);
    match submit(&state, REST_CLIENT, &name, msg).await {
        Ok(()) => Json(json!({"ok": true})).into_response(),
        Err(e) => {
            state.stats.refused_inputs.fetch_add(1, Ordering::Relaxed);
            error(StatusCode::from_u16(e.http_status()).unwrap_or(StatusCode::CONFLICT), &e.to_string())
        }
    }
}

async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    let s = status(state.control.outputs());
    let l = s.control_loop;
    let st = &state.stats;
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
        out.push_str(&format!(
            "# HELP stageact_{name} {help}\n# TYPE stageact_{name} {kind}\nstageact_{name} {value}\n"
        ));
    };
    metric("ticks_total", "counter", "Control ticks run.", l.ticks as f64);
    metric(
        "tick_overruns_total",
        "counter",
        "Control ticks skipped because the loop woke a period late.",
        l.overruns as f64,
    );
    metric("tick_work_ms", "gauge", "Work in the last control tick, ms.", l.tick_ms);
    metric("tick_work_max_ms", "gauge", "Largest work in a control tick so far, ms.", l.max_tick_ms);
    metric("tick_work_p50_ms", "gauge", "Median control tick work over the last 1024 ticks, ms.", l.tick_p50_ms);
    metric(
        "tick_work_p99_ms",
        "gauge",
        "99th percentile of control tick work over the last 1024 ticks, ms.",
        l.tick_p99_ms,
    );
    metric(
        "tick_cpu_p99_ms",
        "gauge",
        "99th percentile of the control thread's CPU time per tick over the last 1024 ticks, ms.",
        l.tick_cpu_p99_ms,
    );
    metric("tick_lateness_max_ms", "gauge", "Largest tick start lateness so far, ms.", l.max_lateness_ms);
    metric("inference_ms", "gauge", "Last inference duration, ms.", l.inference_ms);
    metric("scheduler_starved_total", "counter", "Running ticks without an action.", l.starved as f64);
    metric("chunks_refused_total", "counter", "Chunks refused as stale or for another stage.", l.chunks_refused as f64);
    metric(
        "stale_results_dropped_total",
        "counter",
        "Inference results dropped because their observation was of an earlier run.",
        l.stale_results_dropped as f64,
    );
    metric(
        "inputs_dropped_total",
        "counter",
        "Client inputs refused because the loop's queue was full.",
        l.inputs_dropped as f64,
    );
    metric(
        "lowstate_age_ms",
        "gauge",
        "Age of the robot state, ms (-1: none).",
        s.streams.lowstate_age_ms.unwrap_or(-1.0),
    );
    metric(
        "camera_age_ms",
        "gauge",
        "Age of the camera frame, ms (-1: none).",
        s.streams.camera_age_ms.unwrap_or(-1.0),
    );
    metric("ws_clients", "gauge", "WebSocket clients connected.", st.clients.load(Ordering::Relaxed) as f64);
    metric(
        "ws_connections_total",
        "counter",
        "WebSocket connections accepted.",
        st.connections.load(Ordering::Relaxed) as f64,
    );
    metric(
        "ws_lagged_messages_total",
        "counter",
        "Tick/event messages lagging clients missed.",
        st.lagged_messages.load(Ordering::Relaxed) as f64,
    );
    metric(
        "ws_camera_skipped_total",
        "counter",
        "Camera frames clients skipped (latest wins).",
        st.camera_skipped.load(Ordering::Relaxed) as f64,
    );
    metric(
        "refused_inputs_total",
        "counter",
        "Client messages refused.",
        st.refused_inputs.load(Ordering::Relaxed) as f64,
    );
    metric(
        "unauthorized_total",
        "counter",
        "Requests refused: no valid token, cross-site, or a Host this console does not answer to.",
        st.unauthorized.load(Ordering::Relaxed) as f64,
    );
    if let Some(r) = &s.recorder {
        metric(
            "recorder_dropped_total",
            "counter",
            "Records the loop could not queue for the recorder.",
            r.dropped as f64,
        );
        metric("recorder_runs_total", "counter", "Runs recorded since start.", r.runs as f64);
        metric("recorder_bytes", "gauge", "Bytes written to the current or last run's file.", r.bytes as f64);
        metric(
            "recorder_fault",
            "gauge",
            "1 while the last recording stopped on a write error.",
            f64::from(u8::from(r.error.is_some())),
        );
    }
    let b = s.bridge;
    metric("bridge_arm_sdk_sent_total", "counter", "rt/arm_sdk samples published.", b.arm_sdk_sent as f64);
    metric("bridge_velocity_sent_total", "counter", "SetVelocity requests published.", b.velocity_sent as f64);
    metric("bridge_stop_sent_total", "counter", "StopMove requests published.", b.stop_sent as f64);
    metric("bridge_remote_stops_total", "counter", "Stops by the remote's L2+B chord.", b.remote_stops as f64);
    metric(
        "bridge_lowstate_crc_errors_total",
        "counter",
        "LowState_ samples with a bad CRC.",
        b.lowstate.crc_errors as f64,
    );
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loop's answers become the command path's one error type, and REST's status codes.
    #[test]
    fn answers_map_to_typed_errors_and_status_codes() {
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap();
        let (tx, rx) = oneshot::channel();
        tx.send(Err("not the holder".into())).unwrap();
        let refused = rt.block_on(answer(rx)).unwrap_err();
        assert_eq!(refused, CommandError::Refused("not the holder".into()));
        let (tx, rx) = oneshot::channel::<Result<(), String>>();
        drop(tx);
        assert_eq!(rt.block_on(answer(rx)).unwrap_err(), CommandError::Stopped);
        let (_tx, rx) = oneshot::channel::<Result<(), String>>();
        assert_eq!(rt.block_on(answer(rx)).unwrap_err(), CommandError::Timeout);
        let codes: Vec<u16> = [CommandError::QueueFull, CommandError::Stopped, CommandError::Timeout, refused]
            .iter()
            .map(CommandError::http_status)
            .collect();
        assert_eq!(codes, [503, 503, 504, 409]);
    }
}
