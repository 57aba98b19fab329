//! Everything the server sends a WebSocket client as text, as one tagged type ([`ServerMessage`],
//! `"type"`: `hello`, `status`, `tick`, `event`, `error`) instead of JSON built by hand, so that a
//! field cannot be renamed in one place and not another. The page's TypeScript types
//! (`web/src/protocol.ts`) are checked against these: a test here writes one sample of each into
//! `web/src/fixtures/server-messages.json` (and fails if the committed file differs), and the
//! Vitest suite parses that file and reads every field the page uses. When the committed file is
//! stale, regenerate it with `STAGEACT_UPDATE_FIXTURES=1 cargo test --workspace --lib
//! server_messages`. What each message carries is listed in the [protocol](super#the-protocol-v1).

use serde::Serialize;

use crate::bridge::BridgeStats;
use crate::control::{LoopHealth, RunStatus, StreamHealth, Tick};
use crate::protocol::Event;
use crate::record::recorder::RecorderStatus;

/// A server → client text message, tagged by `type`.
#[derive(Debug, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage<'a> {
    /// On connecting, and again after the model changed.
    Hello(Box<Hello>),
    /// At 5 Hz.
    Status(StatusMessage<'a>),
    /// Every control tick.
    Tick(&'a Tick),
    /// Every event.
    Event(&'a Event),
    /// A refused or malformed client message.
    Error {
        /// Why.
        message: &'a str,
    },
}

impl ServerMessage<'_> {
    /// The JSON text.
    pub fn to_text(&self) -> String {
        // Every field serialises (no maps with non-string keys, no failing Serialize impls).
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"type\":\"error\",\"message\":\"{e}\"}}"))
    }
}

/// The server's name and version.
#[derive(Debug, Clone, Serialize)]
pub struct ServerInfo {
    /// `stageact`.
    pub name: &'static str,
    /// The crate version.
    pub version: &'static str,
}

/// `hello.model`: the running model in brief.
#[derive(Debug, Clone, Serialize)]
pub struct HelloModel {
    /// Its catalogue name.
    pub name: String,
    /// Where it came from.
    pub path: String,
    /// Actions per chunk.
    pub chunk_size: usize,
    /// `qpos` size.
    pub state_dim: usize,
    /// Action size.
    pub action_dim: usize,
    /// Stages it takes (0: a baseline).
    pub num_stages: usize,
    /// Its control rate.
    pub control_hz: f64,
    /// Its image input.
    pub image: ImageSize,
}

/// An image size.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ImageSize {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// `hello`.
#[derive(Debug, Clone, Serialize)]
pub struct Hello {
    /// The server.
    pub server: ServerInfo,
    /// This connection's id.
    pub client_id: u64,
    /// Its display name.
    pub name: String,
    /// `controller` if it holds the lease, else `viewer`.
    pub role: &'static str,
    /// The robot side, described.
    pub robot: String,
    /// Whether the robot is the built-in simulator.
    pub simulator: bool,
    /// The running model.
    pub model: HelloModel,
    /// The stage estimator beside it (its file), if the console has one: `suggest` and `auto`
    /// runs need it.
    pub estimator: Option<String>,
    /// `qpos` names.
    pub state_names: Vec<String>,
    /// The names of `tick.q` (the 29 body joints in slot order).
    pub joint_names: Vec<&'static str>,
    /// Action names.
    pub action_names: Vec<String>,
    /// Stage names (S1…S5 for a baseline too: the run's stages).
    pub stage_names: Vec<String>,
    /// The models on offer ([`crate::catalog::Entry::to_json`] plus `current`).
    pub models: Vec<serde_json::Value>,
}

/// `status.control.holder`.
#[derive(Debug, Clone, Serialize)]
pub struct Holder {
    /// Client id.
    pub id: u64,
    /// Display name.
    pub name: String,
}

/// `status.control`.
#[derive(Debug, Clone, Serialize)]
pub struct ControlView {
    /// Who holds the lease.
    pub holder: Option<Holder>,
    /// Whether it is the client this status goes to.
    pub you: bool,
}

/// `status` (also `GET /api/status`).
#[derive(Debug, Serialize)]
pub struct StatusMessage<'a> {
    /// The current or last run.
    pub run: &'a Option<RunStatus>,
    /// The lease.
    pub control: ControlView,
    /// WebSocket clients connected.
    pub viewers: usize,
    /// The loop.
    #[serde(rename = "loop")]
    pub control_loop: &'a LoopHealth,
    /// The streams.
    pub streams: &'a StreamHealth,
    /// The bridge's counters.
    pub bridge: &'a BridgeStats,
    /// The recorder.
    pub recorder: &'a Option<RecorderStatus>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{EventKind, RunEnd, RunState, StageSourceKind};
    use crate::stage::Stage;

    /// One of each message, with every optional field filled where the page reads it.
    fn samples() -> serde_json::Value {
        let hello = Hello {
            server: ServerInfo { name: "stageact", version: "0.0.0" },
            client_id: 3,
            name: "alice".into(),
            role: "controller",
            robot: "simulator (seed 0, Mixed) on tcp/127.0.0.1:7447; camera zenoh:rt/camera/head".into(),
            simulator: true,
            estimator: Some("bundled:stage_estimator.onnx".into()),
            model: HelloModel {
                name: "stageact_door".into(),
                path: "bundled:stageact_door.onnx".into(),
                chunk_size: 100,
                state_dim: 29,
                action_dim: 32,
                num_stages: 5,
                control_hz: 30.0,
                image: ImageSize { height: 60, width: 80 },
            },
            state_names: vec!["left_shoulder_pitch".into()],
            joint_names: vec!["left_hip_pitch"],
            action_names: vec!["left_shoulder_pitch".into(), "base_vx".into()],
            stage_names: Stage::ALL.iter().map(|s| s.name().to_owned()).collect(),
            models: vec![serde_json::json!({
                "name": "stageact_door", "path": "bundled:stageact_door.onnx", "current": true, "num_stages": 5,
                "stage_names": ["S1", "S2", "S3", "S4", "S5"], "chunk_size": 100, "history": 1, "image": "60x80",
                "views": ["head"], "control_hz": 30.0, "source": "stageact-console"
            })],
        };
        let run = Some(RunStatus {
            id: 7,
            state: RunState::Finished,
            stage: Stage::S4,
            elapsed_s: 12.5,
            stage_source: StageSourceKind::Sequence,
            end: Some(RunEnd::Aborted { reason: "aborted by alice".into() }),
            outcome: None,
            episode_seed: Some(7),
            truth: Some(serde_json::json!({"variant": "no_latch"})),
        });
        let streams = StreamHealth {
            lowstate_age_ms: Some(2.0),
            camera_age_ms: Some(30.0),
            camera_size: Some([640, 480]),
            camera_source_size: Some([640, 480]),
            fsm_id: Some(500),
            fsm_mode: Some(0),
            sport_state_age_ms: Some(40.0),
            ..StreamHealth::default()
        };
        let recorder = Some(RecorderStatus::default());
        let status = StatusMessage {
            run: &run,
            control: ControlView { holder: Some(Holder { id: 3, name: "alice".into() }), you: true },
            viewers: 2,
            control_loop: &LoopHealth { hz: 30.0, ..LoopHealth::default() },
            streams: &streams,
            bridge: &BridgeStats::default(),
            recorder: &recorder,
        };
        let mut tick = Tick {
            tick: 120,
            t: 4.0,
            run: Some(7),
            state: RunState::Running,
            stage: Some(Stage::S1),
            q: [0.0; crate::robot::joints::BODY_JOINTS],
            action: [0.0; crate::control::MAX_ACTION],
            action_len: 32,
            frame: Some(41),
            velocity: [0.1, 0.0, -0.2],
            inference_ms: 6.5,
            lateness_ms: 0.4,
            estimate: Some([0.9, 0.06, 0.0, 0.04, 0.0]),
            suggestion: Some(Stage::S1),
        };
        tick.action[31] = 0.25;
        let event = Event {
            kind: EventKind::StageChange,
            t: 4.0,
            tick: 120,
            run: Some(7),
            stage: Some(Stage::S4),
            previous: Some(Stage::S1),
            source: "operator:alice".into(),
            detail: String::new(),
        };
        let messages = [
            ServerMessage::Hello(Box::new(hello)),
            ServerMessage::Status(status),
            ServerMessage::Tick(&tick),
            ServerMessage::Event(&event),
            ServerMessage::Error { message: "prompt_stage: alice holds control; send take_control first" },
        ];
        serde_json::Value::Array(
            messages.iter().map(|m| serde_json::from_str(&m.to_text()).unwrap_or_default()).collect(),
        )
    }

    /// The page's fixture is what these types serialise to: regenerate it with
    /// `STAGEACT_UPDATE_FIXTURES=1 cargo test --workspace --lib server_messages` after changing a
    /// message, then make `web/src/protocol.ts` agree (the Vitest suite reads the file).
    #[test]
    fn server_messages_match_the_page_s_fixture() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../web/src/fixtures/server-messages.json");
        let text = serde_json::to_string_pretty(&samples()).unwrap() + "\n";
        if std::env::var_os("STAGEACT_UPDATE_FIXTURES").is_some() {
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, &text).unwrap();
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == text,
            "{} differs from what the server sends; regenerate it with STAGEACT_UPDATE_FIXTURES=1 \
             (and update web/src/protocol.ts):\n{text}",
            path.display()
        );
        // Each message carries its tag once.
        for m in samples().as_array().unwrap() {
            assert!(m["type"].is_string(), "{m}");
        }
    }
}
