//! One task per WebSocket client. It sends `hello`, then `status` at 5 Hz, every `tick` and
//! `event`, and camera frames as binary messages (latest wins: a frame replaced before this client
//! could take it is skipped and counted); it reads client messages, refusing malformed, oversized
//! or too frequent ones with an `error` reply while the connection stays up. Abort is never
//! rate-limited and stops the robot from this task at once.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use serde_json::json;
use tokio::sync::broadcast::error::RecvError;

use super::auth::origin_allowed;
use super::{AppState, status_json, submit};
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

fn text(v: &serde_json::Value) -> Message {
    Message::Text(Utf8Bytes::from(v.to_string()))
}

async fn client(socket: WebSocket, state: Arc<AppState>, id: u64, name: String) {
    state.stats.clients.fetch_add(1, Ordering::Relaxed);
    state.stats.connections.fetch_add(1, Ordering::Relaxed);
    let (mut tx, mut rx) = socket.split();
    let outputs = Arc::clone(state.control.outputs());
    let mut ticks = outputs.ticks.subscribe();
    let mut events = outputs.events.subscribe();
    let mut camera = state.camera.clone();
    camera.mark_unchanged();
    let mut status_every = tokio::time::interval(Duration::from_millis(200));
    status_every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let c = &state.contract;
    let holder = status(&outputs).holder;
    let hello = json!({
        "type": "hello",
        "server": {"name": "stageact", "version": env!("CARGO_PKG_VERSION")},
        "client_id": id,
        "name": name,
        "role": if holder.as_ref().is_some_and(|h| h.0 == id) { "controller" } else { "viewer" },
        "robot": state.robot,
        "model": {
            "path": state.model_path,
            "chunk_size": c.chunk_size,
            "state_dim": c.state_dim,
            "action_dim": c.action_dim,
            "num_stages": c.num_stages,
            "control_hz": c.control_hz,
            "image": {"height": c.image.height, "width": c.image.width},
        },
        "state_names": c.state_names,
        // The names of `tick.q` (the 29 body joints in slot order).
        "joint_names": crate::robot::joints::BODY.iter().map(|j| j.name).collect::<Vec<_>>(),
        "action_names": c.action_names,
        "stage_names": if c.stage_names.is_empty() { Stage::ALL.iter().map(|s| s.name().to_owned()).collect() } else { c.stage_names.clone() },
    });
    let mut bucket = BURST;
    let mut refilled = Instant::now();
    let mut last_frame_version = 0u64;
    if tx.send(text(&hello)).await.is_ok() {
        loop {
            tokio::select! {
                incoming = rx.next() => {
                    let Some(Ok(msg)) = incoming else { break };
                    let body = match msg {
                        Message::Text(t) => t,
                        Message::Close(_) => break,
                        Message::Binary(_) => {
                            state.stats.refused_inputs.fetch_add(1, Ordering::Relaxed);
                            if tx.send(text(&json!({"type": "error", "message": "binary messages are not accepted; send JSON text"}))).await.is_err() { break }
                            continue;
                        }
                        _ => continue,
                    };
                    let parsed = serde_json::from_str::<ClientMessage>(body.as_str());
                    let reply = match parsed {
                        Ok(ClientMessage::Abort) => state.control.abort(id, &name).err(),
                        Ok(m) => {
                            let now = Instant::now();
                            bucket = (bucket + now.duration_since(refilled).as_secs_f64() * RATE).min(BURST);
                            refilled = now;
                            if bucket < 1.0 {
                                Some(format!("{}: rate limited ({RATE:.0} messages/s); dropped", m.kind()))
                            } else {
                                bucket -= 1.0;
                                submit(&state, id, &name, m).await.err()
                            }
                        }
                        Err(e) => Some(format!("expected a client message like {{\"type\": \"heartbeat\"}}: {e}")),
                    };
                    if let Some(message) = reply {
                        state.stats.refused_inputs.fetch_add(1, Ordering::Relaxed);
                        if tx.send(text(&json!({"type": "error", "message": message}))).await.is_err() { break }
                    }
                }
                t = ticks.recv() => match t {
                    Ok(t) => {
                        let Ok(s) = serde_json::to_string(&t) else { continue };
                        if tx.send(Message::Text(Utf8Bytes::from(s))).await.is_err() { break }
                    }
                    Err(RecvError::Lagged(n)) => { state.stats.lagged_messages.fetch_add(n, Ordering::Relaxed); }
                    Err(RecvError::Closed) => break,
                },
                e = events.recv() => match e {
                    Ok(e) => {
                        let mut v = serde_json::to_value(&e).unwrap_or_default();
                        if let Some(o) = v.as_object_mut() { o.insert("type".into(), "event".into()); }
                        if tx.send(text(&v)).await.is_err() { break }
                    }
                    Err(RecvError::Lagged(n)) => { state.stats.lagged_messages.fetch_add(n, Ordering::Relaxed); }
                    Err(RecvError::Closed) => break,
                },
                changed = camera.changed() => {
                    if changed.is_err() { break }
                    let frame = camera.borrow_and_update().clone();
                    if let Some(bytes) = frame {
                        let version = u64::from(u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]));
                        if last_frame_version != 0 && version > last_frame_version + 1 {
                            state.stats.camera_skipped.fetch_add(version - last_frame_version - 1, Ordering::Relaxed);
                        }
                        last_frame_version = version;
                        if tx.send(Message::Binary(bytes)).await.is_err() { break }
                    }
                }
                _ = status_every.tick() => {
                    let s = status(&outputs);
                    if tx.send(text(&status_json(&state, &s, Some(id)))).await.is_err() { break }
                }
            }
        }
    }
    let _ = state.control.send(Input::Disconnected(id));
    state.stats.clients.fetch_sub(1, Ordering::Relaxed);
}
