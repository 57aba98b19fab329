//! The v1 wire protocol users script against (DESIGN §10): client messages (WebSocket text frames
//! and `POST /api/commands` bodies), and what the server sends back — `hello`, `status`, `tick`,
//! `event`, `error`, and binary camera frames. Names here are product API: extend, never rename.
//! The protocol as a whole — routes, fields, replies, limits — is documented in the `http` module
//! (above this one: it is not linked from here, so that the layering holds in the docs too).

use serde::{Deserialize, Serialize};

use crate::stage::Stage;

/// A client → server message, tagged by `type`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientMessage {
    /// Take the control lease if nobody holds it.
    AcquireControl,
    /// Give the lease back.
    ReleaseControl,
    /// Take the lease from whoever holds it (announced to everyone).
    TakeControl,
    /// The controlling operator is still there.
    Heartbeat,
    /// Start a run.
    Start {
        /// Where stages come from.
        #[serde(default)]
        stage_source: StageSourceKind,
        /// For `sequence`: the stages in order (default: the canonical S1…S5).
        #[serde(default)]
        sequence: Option<Vec<Stage>>,
        /// Initial stage (default `S1`; for `constant`, the stage).
        #[serde(default)]
        stage: Option<Stage>,
        /// For `sequence`: advance on the operator's `next_stage` (default) or on the oracle.
        #[serde(default)]
        advance: Advance,
        /// For `random`: the seed and the mean dwell time per stage, s.
        #[serde(default)]
        seed: Option<u64>,
        /// Simulator only: the episode's seed (default: the next, base + k − 1 for the k-th run).
        #[serde(default)]
        episode_seed: Option<u64>,
        /// Simulator only: the door (default: the one `serve --variant` chose, or the seed's in a
        /// mix).
        #[serde(default)]
        door: Option<Door>,
    },
    /// Set the stage now.
    PromptStage {
        /// `S1` … `S5`.
        stage: Stage,
    },
    /// Go to the next stage (of the sequence, or S(n+1)).
    NextStage,
    /// `suggest` runs: take the stage the estimator suggests (the live page's Enter or N).
    AcceptSuggestion,
    /// Hold (velocity 0, arms at their last target) until `resume`.
    Pause,
    /// Continue after a pause.
    Resume,
    /// Stop now: velocity 0 + StopMove, arms hold their measured position, the run ends aborted.
    Abort,
    /// Record the outcome (ends a running run).
    MarkOutcome {
        /// Did the robot open the door and go through?
        success: bool,
        /// Where it failed, if it did.
        #[serde(default)]
        failed_stage: Option<Stage>,
        /// Free text.
        #[serde(default)]
        note: String,
    },
    /// After a run has finished: ramp the arm_sdk weight down and give the arms back to Unitree's
    /// controller.
    Release,
    /// Switch to another of the models the server offers (`hello.models`), while no run is in
    /// progress; the lease holder only. Every client then gets a new `hello` for the new model.
    SelectModel {
        /// The model's name in `hello.models`.
        name: String,
    },
}

impl ClientMessage {
    /// The `type` tag.
    pub fn kind(&self) -> &'static str {
        match self {
            ClientMessage::AcquireControl => "acquire_control",
            ClientMessage::ReleaseControl => "release_control",
            ClientMessage::TakeControl => "take_control",
            ClientMessage::Heartbeat => "heartbeat",
            ClientMessage::Start { .. } => "start",
            ClientMessage::PromptStage { .. } => "prompt_stage",
            ClientMessage::NextStage => "next_stage",
            ClientMessage::AcceptSuggestion => "accept_suggestion",
            ClientMessage::Pause => "pause",
            ClientMessage::Resume => "resume",
            ClientMessage::Abort => "abort",
            ClientMessage::MarkOutcome { .. } => "mark_outcome",
            ClientMessage::Release => "release",
            ClientMessage::SelectModel { .. } => "select_model",
        }
    }

    /// Whether only the lease holder may send it (viewers may abort, heartbeat and take control).
    pub fn needs_lease(&self) -> bool {
        !matches!(
            self,
            ClientMessage::AcquireControl
                | ClientMessage::ReleaseControl
                | ClientMessage::TakeControl
                | ClientMessage::Heartbeat
                | ClientMessage::Abort
        )
    }
}

/// Where a run's stages come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageSourceKind {
    /// The operator prompts every change.
    #[default]
    Operator,
    /// A list of stages, advanced on `next_stage` or by the oracle.
    Sequence,
    /// The simulator's privileged oracle (simulator only).
    Oracle,
    /// One stage throughout (ablation).
    Constant,
    /// Random stages with random dwell times (ablation).
    Random,
    /// A demonstrator's own stage labels: the simulator's scripted expert drives the robot and
    /// labels its stages (`stageact demos`; lockstep only).
    Expert,
    /// The stage estimator suggests, the operator accepts (`accept_suggestion`) or prompts
    /// another stage; nothing changes by itself. Needs a stage estimator.
    Suggest,
    /// The stage follows the stage estimator with hysteresis (`stageact_task::follow`); the
    /// operator can still prompt any stage. Needs a stage estimator.
    Auto,
}

impl StageSourceKind {
    /// Whether runs with this source need the stage estimator.
    pub fn needs_estimator(self) -> bool {
        matches!(self, StageSourceKind::Suggest | StageSourceKind::Auto)
    }
}

/// What advances a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Advance {
    /// The operator's `next_stage`.
    #[default]
    Operator,
    /// The simulator oracle reaching the next stage of the list.
    Oracle,
}

/// Run states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// No run.
    Idle,
    /// Weight ramping up before the policy acts.
    Arming,
    /// The policy acts.
    Running,
    /// Holding on the operator's or the watchdog's request.
    Paused,
    /// Ended (see the outcome); the arms hold until `release`.
    Finished,
    /// Weight ramping down.
    Releasing,
}

impl RunState {
    /// Arming, running or paused: the run holds the robot and can still end (abort, fault, mark).
    pub fn in_progress(self) -> bool {
        matches!(self, RunState::Arming | RunState::Running | RunState::Paused)
    }
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "result", rename_all = "snake_case")]
pub enum RunEnd {
    /// Marked by the operator.
    Marked {
        /// Success as marked.
        success: bool,
        /// Failed stage as marked.
        failed_stage: Option<Stage>,
    },
    /// Aborted by a client or the safety filter.
    Aborted {
        /// Why.
        reason: String,
    },
    /// Faulted by a watchdog.
    Faulted {
        /// Why.
        reason: String,
    },
}

/// Kinds of events.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// A run started.
    RunStarted,
    /// The stage changed.
    StageChange,
    /// Paused.
    Pause,
    /// Resumed.
    Resume,
    /// Aborted.
    Abort,
    /// A watchdog faulted the run.
    Fault,
    /// The operator marked the outcome.
    Outcome,
    /// The run finished.
    RunFinished,
    /// The control lease changed hands.
    Control,
    /// The arms were released to Unitree's controller.
    Released,
    /// A write error stopped the run's recording (the run goes on).
    RecordingFault,
    /// The operator switched the model (`select_model`).
    ModelChanged,
    /// `suggest` runs: the estimator's suggestion changed (the detail gives the stage and its
    /// probability); the operator's answer is the next `stage_change` (detail `accepted` or
    /// `override`).
    Suggestion,
}

/// A simulated door, as a `start` may ask for it (and `stageact sim --variant` takes it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Door {
    /// Spring-latched: S1→S2→S3→S4→S5.
    Latched,
    /// Latch disabled: S1→S4→S5.
    NoLatch,
}

/// One event, as sent (`type: "event"`) and recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// What happened.
    pub kind: EventKind,
    /// Seconds since the server started.
    pub t: f64,
    /// Control tick.
    pub tick: u64,
    /// The run it belongs to, if any.
    pub run: Option<u64>,
    /// The stage after the event.
    pub stage: Option<Stage>,
    /// The stage before (stage changes).
    pub previous: Option<Stage>,
    /// Who caused it: `operator:<client>`, `sequence`, `oracle`, `random`, `watchdog`, `safety`, …
    pub source: String,
    /// Free text.
    pub detail: String,
}

/// Binary frame kind: a camera JPEG.
pub const BINARY_CAMERA: u8 = 1;
/// Bytes before the JPEG in a binary camera frame.
pub const CAMERA_HEADER_LEN: usize = 16;

/// The binary camera frame header: kind, three zero bytes, u32 LE frame id, f64 LE capture time.
pub fn camera_header(frame_id: u32, capture_time: f64) -> [u8; CAMERA_HEADER_LEN] {
    let mut h = [0u8; CAMERA_HEADER_LEN];
    h[0] = BINARY_CAMERA;
    h[4..8].copy_from_slice(&frame_id.to_le_bytes());
    h[8..16].copy_from_slice(&capture_time.to_le_bytes());
    h
}

/// The most action dimensions telemetry carries.
pub const MAX_ACTION: usize = 64;

/// Per-tick telemetry (`type: "tick"`). `Copy`, so broadcasting it never allocates.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    /// Control tick.
    pub tick: u64,
    /// Seconds since the server started.
    pub t: f64,
    /// The run, if any.
    pub run: Option<u64>,
    /// Run state.
    pub state: RunState,
    /// Current stage, while a run is active.
    pub stage: Option<Stage>,
    /// Measured body joints (slot order).
    pub q: [f32; crate::robot::joints::BODY_JOINTS],
    /// The scheduler's action this tick (the model's order), `action_len` values.
    pub action: [f32; MAX_ACTION],
    /// How many of `action` are used (0: no action this tick).
    pub action_len: usize,
    /// The camera frame (its id) the loop had at this tick: what a policy saw.
    pub frame: Option<u64>,
    /// Velocity sent after the safety filter.
    pub velocity: [f32; 3],
    /// The last inference's duration, ms.
    pub inference_ms: f64,
    /// How late this tick started, ms.
    pub lateness_ms: f64,
    /// The stage estimator's latest P(S1) … P(S5) in this run (none without an estimator).
    pub estimate: Option<[f32; 5]>,
    /// What the estimate, followed with hysteresis, says the stage is: the suggestion of a
    /// `suggest` run, the stage an `auto` run follows (none for other sources).
    pub suggestion: Option<Stage>,
}

impl Serialize for Tick {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        // The `"type": "tick"` tag is added by `http::messages::ServerMessage`.
        let mut m = s.serialize_struct("Tick", 12)?;
        m.serialize_field("tick", &self.tick)?;
        m.serialize_field("t", &self.t)?;
        m.serialize_field("run", &self.run)?;
        m.serialize_field("state", &self.state)?;
        m.serialize_field("stage", &self.stage)?;
        m.serialize_field("q", &self.q[..])?;
        m.serialize_field("action", &self.action[..self.action_len])?;
        m.serialize_field("velocity", &self.velocity)?;
        m.serialize_field("inference_ms", &self.inference_ms)?;
        m.serialize_field("lateness_ms", &self.lateness_ms)?;
        m.serialize_field("estimate", &self.estimate)?;
        m.serialize_field("suggestion", &self.suggestion)?;
        m.end()
    }
}

/// The operator's mark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// Success as marked.
    pub success: bool,
    /// Failed stage as marked.
    pub failed_stage: Option<Stage>,
    /// Note.
    pub note: String,
    /// Who marked it.
    pub by: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_messages_use_the_documented_names() {
        let m: ClientMessage = serde_json::from_str(r#"{"type":"prompt_stage","stage":"S4"}"#).unwrap();
        assert_eq!(m, ClientMessage::PromptStage { stage: Stage::S4 });
        let m: ClientMessage =
            serde_json::from_str(r#"{"type":"start","stage_source":"sequence","sequence":["S1","S4","S5"]}"#).unwrap();
        assert!(
            matches!(m, ClientMessage::Start { stage_source: StageSourceKind::Sequence, sequence: Some(ref s), .. } if s.len() == 3)
        );
        let m: ClientMessage =
            serde_json::from_str(r#"{"type":"mark_outcome","success":false,"failed_stage":"S3","note":"slipped"}"#)
                .unwrap();
        assert_eq!(m.kind(), "mark_outcome");
        for t in [
            "acquire_control",
            "release_control",
            "take_control",
            "heartbeat",
            "next_stage",
            "pause",
            "resume",
            "abort",
        ] {
            let m: ClientMessage = serde_json::from_str(&format!(r#"{{"type":"{t}"}}"#)).unwrap();
            assert_eq!(m.kind(), t);
        }
        assert!(serde_json::from_str::<ClientMessage>(r#"{"type":"prompt_stage","stage":"S9"}"#).is_err());
        assert!(serde_json::from_str::<ClientMessage>(r#"{"type":"launch"}"#).is_err());
    }

    #[test]
    fn viewers_may_abort_but_not_start() {
        assert!(!ClientMessage::Abort.needs_lease());
        assert!(ClientMessage::NextStage.needs_lease());
        assert!(ClientMessage::PromptStage { stage: Stage::S1 }.needs_lease());
    }

    #[test]
    fn camera_header_layout() {
        let h = camera_header(7, 1.5);
        assert_eq!(h[0], 1);
        assert_eq!(&h[1..4], &[0, 0, 0]);
        assert_eq!(u32::from_le_bytes(h[4..8].try_into().unwrap()), 7);
        assert_eq!(f64::from_le_bytes(h[8..16].try_into().unwrap()), 1.5);
    }
}
