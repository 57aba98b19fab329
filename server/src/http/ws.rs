//! Two tasks per WebSocket client, one reading and one writing, so that a client whose downlink is
//! full (the server's sends to it wait) is still heard at once. The writer sends `hello`, then
//! `status` at 5 Hz (a new `hello` in its place after the model changed), every `tick` and `event`, and camera frames as binary messages (latest wins:
//! a frame replaced before this client could take it is skipped and counted). The reader takes
//! client messages, refusing malformed, oversized or too frequent ones with an `error` reply
//! (queued for the writer) while the connection stays up. Abort is never
//! rate-limited and stops the robot from the reader at once. The reader never waits for the
//! control loop: it hands each message over and goes on reading, and a third task waits for the
//! loop's answers in order and queues the refusals for the writer — so a client at its full rate
//! (50 messages/s, heartbeats included) never builds a backlog in front of its next prompt.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use tokio::sync::broadcast::error::RecvError;

use super::auth::origin_allowed;
use super::messages::{self, ServerMessage};
use super::{Answer, AppState, answer, enqueue, status_message};
use crate::control::{Input, status};
use crate::protocol::ClientMessage;
use crate::stage::Stage;

/// Largest client message, bytes.
pub const MAX_MESSAGE: usize = 16 * 1024;
/// Client messages per second a connection may send (bucket refill), and the burst.
pub const RATE: f64 = 50.0;
/// Burst size.
pub const BURST: f64 = 100.0;

/// Query parameters of `/ws`.
#[derive(Debug, serde::Deserialize)]
pub struct WsQuery {
    /// Display name (default `client-<id>`).
    pub name: Option<String>,
}

/// `GET /ws`: checks the Origin, then upgrades.
pub async fn upgrade(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    Query(q): Query<WsQuery>,
    ws: WebSocketUpgrade,
) -> Response {
    if let Err(e) = origin_allowed(&headers) {
        return (StatusCode::FORBIDDEN, format!("403: {e}\n")).into_response();
    }
    let id = state.next_client.fetch_add(1, Ordering::Relaxed);
    let name = q
        .name
        .filter(|n| !n.is_empty() && n.len() <= 64 && n.chars().all(|c| c.is_alphanumeric() || "-_. @".contains(c)))
        .unwrap_or_else(|| format!("client-{id}"));
    ws.max_message_size(MAX_MESSAGE)
        .max_frame_size(MAX_MESSAGE)
        .on_upgrade(move |socket| client(socket, state, id, name))
}

fn text(s: String) -> Message {
    Message::Text(Utf8Bytes::from(s))
}

async fn client(socket: WebSocket, state: Arc<AppState>, id: u64, name: String) {
    state.stats.clients.fetch_add(1, Ordering::Relaxed);
    state.stats.connections.fetch_add(1, Ordering::Relaxed);
    let (tx, rx) = socket.split();
    let (replies, reply_rx) = tokio::sync::mpsc::channel(REPLY_QUEUE);
    // Writing is a task of its own, reading stays on this one: a send that waits on a full
    // downlink, or a writer draining a backlog, never keeps the next client message (an abort
    // above all) from being read.
    let mut writer = tokio::spawn(write_messages(tx, Arc::clone(&state), id, name.clone(), reply_rx));
    let (pending, pending_rx) = tokio::sync::mpsc::channel(PENDING);
    let answers = tokio::spawn(forward_answers(pending_rx, Arc::clone(&state), replies));
    tokio::select! {
        () = read_messages(rx, &state, id, &name, pending) => {}
        _ = &mut writer => {}
    }
    writer.abort();
    answers.abort();
    let _ = state.control.send(Input::Disconnected(id));
    state.stats.clients.fetch_sub(1, Ordering::Relaxed);
}

/// Error replies waiting for the writer; past this, a reply to a client that does not read is
/// dropped and counted as lagged.
const REPLY_QUEUE: usize = 16;

/// Messages handed to the loop whose answers are awaited (the reader's side of the answer
/// forwarder); at 50 messages/s and one tick per answer, a handful are ever in flight.
const PENDING: usize = 256;

/// What the reader passes on, in the order of the client's messages.
enum Pending {
    /// Refused by the reader itself (malformed, rate-limited, the loop's queue full).
    Refused(String),
    /// Handed to the loop; its answer is awaited.
    Sent(Answer),
}

/// Waits for the loop's answers in message order and queues each refusal as an `error` reply.
async fn forward_answers(
    mut pending: tokio::sync::mpsc::Receiver<Pending>,
    state: Arc<AppState>,
    replies: tokio::sync::mpsc::Sender<Message>,
) {
    while let Some(p) = pending.recv().await {
        let refused = match p {
            Pending::Refused(message) => Some(message),
            Pending::Sent(rx) => answer(rx).await.err().map(|e| e.to_string()),
        };
        if let Some(message) = refused {
            state.stats.refused_inputs.fetch_add(1, Ordering::Relaxed);
            if replies.try_send(text(ServerMessage::Error { message: &message }.to_text())).is_err() {
                state.stats.lagged_messages.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Reads the client's messages until it closes: an abort stops the robot at once, other messages
/// are rate-limited and handed to the loop without waiting; refusals and answers go to the
/// answer forwarder in order.
async fn read_messages(
    mut rx: futures_util::stream::SplitStream<WebSocket>,
    state: &Arc<AppState>,
    id: u64,
    name: &str,
    pending: tokio::sync::mpsc::Sender<Pending>,
) {
    let mut bucket = BURST;
    let mut refilled = Instant::now();
    while let Some(Ok(msg)) = rx.next().await {
        let next = match msg {
            Message::Text(body) => match serde_json::from_str::<ClientMessage>(body.as_str()) {
                Ok(ClientMessage::Abort) => {
                    state.control.abort(id, name).err().map(|e| Pending::Refused(e.to_string()))
                }
                Ok(m) => {
                    let now = Instant::now();
                    bucket = (bucket + now.duration_since(refilled).as_secs_f64() * RATE).min(BURST);
                    refilled = now;
                    if bucket < 1.0 {
                        Some(Pending::Refused(format!("{}: rate limited ({RATE:.0} messages/s); dropped", m.kind())))
                    } else {
                        bucket -= 1.0;
                        Some(match enqueue(state, id, name, m) {
                            Ok(rx) => Pending::Sent(rx),
                            Err(e) => Pending::Refused(e.to_string()),
                        })
                    }
                }
                Err(e) => {
                    Some(Pending::Refused(format!("expected a client message like {{\"type\": \"heartbeat\"}}: {e}")))
                }
            },
            Message::Close(_) => return,
            Message::Binary(_) => Some(Pending::Refused("binary messages are not accepted; send JSON text".to_owned())),
            _ => None,
        };
        // The forwarder keeps up with the loop (one answer per message, within a tick); if it
        // ever fell 256 behind, the reply is dropped and counted rather than the reader waiting.
        if let Some(p) = next
            && pending.try_send(p).is_err()
        {
            state.stats.lagged_messages.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Sends `hello`, then ticks, events, camera frames, `status` at 5 Hz and the reader's replies,
/// until a send fails.
async fn write_messages(
    mut tx: futures_util::stream::SplitSink<WebSocket, Message>,
    state: Arc<AppState>,
    id: u64,
    name: String,
    mut replies: tokio::sync::mpsc::Receiver<Message>,
) {
    let outputs = Arc::clone(state.control.outputs());
    let mut ticks = outputs.ticks.subscribe();
    let mut events = outputs.events.subscribe();
    let mut camera = state.camera.clone();
    camera.mark_unchanged();
    let mut status_every = tokio::time::interval(Duration::from_millis(200));
    status_every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let hello_for = |model: &crate::control::CurrentModel| hello(&state, &outputs, model, id, &name);
    let mut model = outputs.model();
    if tx.send(text(hello_for(&model))).await.is_err() {
        return;
    }
    let mut last_frame_version = 0u64;
    loop {
        let msg = tokio::select! {
            reply = replies.recv() => match reply {
                Some(m) => m,
                None => return,
            },
            t = ticks.recv() => match t {
                Ok(t) => text(ServerMessage::Tick(&t).to_text()),
                Err(RecvError::Lagged(n)) => {
                    state.stats.lagged_messages.fetch_add(n, Ordering::Relaxed);
                    continue;
                }
                Err(RecvError::Closed) => return,
            },
            e = events.recv() => match e {
                Ok(e) => text(ServerMessage::Event(&e).to_text()),
                Err(RecvError::Lagged(n)) => {
                    state.stats.lagged_messages.fetch_add(n, Ordering::Relaxed);
                    continue;
                }
                Err(RecvError::Closed) => return,
            },
            changed = camera.changed() => {
                if changed.is_err() { return }
                let Some(bytes) = camera.borrow_and_update().clone() else { continue };
                let version = u64::from(u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]));
                if last_frame_version != 0 && version > last_frame_version + 1 {
                    state.stats.camera_skipped.fetch_add(version - last_frame_version - 1, Ordering::Relaxed);
                }
                last_frame_version = version;
                Message::Binary(bytes)
            }
            _ = status_every.tick() => {
                // After a `select_model`, a new `hello` (the model, its names) before the status.
                let now = outputs.model();
                if now.version == model.version {
                    text(status_message(&state, &status(&outputs), Some(id)).to_text())
                } else {
                    model = now;
                    text(hello_for(&model))
                }
            }
        };
        if tx.send(msg).await.is_err() {
            return;
        }
    }
}

/// The `hello` a client gets on connecting, and again whenever the model changes.
fn hello(
    state: &AppState,
    outputs: &crate::control::Outputs,
    model: &crate::control::CurrentModel,
    id: u64,
    name: &str,
) -> String {
    let c = &model.contract;
    let holder = status(outputs).holder;
    let stage_names = if c.stage_names.is_empty() {
        Stage::ALL.iter().map(|s| s.name().to_owned()).collect()
    } else {
        c.stage_names.clone()
    };
    let models = match super::models_json(state) {
        serde_json::Value::Array(list) => list,
        _ => Vec::new(),
    };
    ServerMessage::Hello(Box::new(messages::Hello {
        server: messages::ServerInfo { name: "stageact", version: env!("CARGO_PKG_VERSION") },
        client_id: id,
        name: name.to_owned(),
        role: if holder.as_ref().is_some_and(|h| h.0 == id) { "controller" } else { "viewer" },
        robot: state.robot.clone(),
        simulator: state.simulator,
        estimator: state.control.outputs().estimator.clone(),
        model: messages::HelloModel {
            name: model.name.clone(),
            path: model.path.clone(),
            chunk_size: c.chunk_size,
            state_dim: c.state_dim,
            action_dim: c.action_dim,
            num_stages: c.num_stages,
            control_hz: c.control_hz,
            image: messages::ImageSize { height: c.image.height, width: c.image.width },
        },
        state_names: c.state_names.clone(),
        joint_names: crate::robot::joints::BODY.iter().map(|j| j.name).collect(),
        action_names: c.action_names.clone(),
        stage_names,
        models,
    }))
    .to_text()
}
