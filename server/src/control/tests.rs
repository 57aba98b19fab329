//! The run controller's state machine, stepped deterministically through [`Lockstep`] (a virtual
//! clock: no wall-clock bound anywhere): the lease rules, a run's states from start to idle, and
//! each watchdog — over a robot whose streams a test sets tick by tick and a camera frame
//! published before every tick.

use std::sync::atomic::AtomicU32;

use serde_json::json;
use stageact_policy::LoadOptions;

use super::*;
use crate::bridge::BridgeError;
use crate::camera::CameraFrame;

/// A robot whose state the test controls: fresh unless told otherwise, arms engaged on request.
#[derive(Debug, Default)]
struct FakeRobot {
    /// `rt/lowstate` age the loop sees (None: never received).
    state_age: Mutex<Option<Duration>>,
    phase: Mutex<ArmPhase>,
    /// L2+B presses seen on the remote.
    remote_stops: AtomicU64,
    /// Every command sent, in order.
    sent: Mutex<Vec<Command>>,
    stops: AtomicU64,
    engages: AtomicU32,
}

impl Robot for FakeRobot {
    fn observe(&self, _now: Instant, out: &mut Observation) {
        out.lowstate_age = *lock(&self.state_age);
        out.hand_age = [Some(Duration::ZERO); 2];
        out.fsm = Some((500, 0));
        out.sport_state_age = Some(Duration::ZERO);
        out.remote_stops = self.remote_stops.load(Ordering::Relaxed);
        out.arm_phase = *lock(&self.phase);
        out.arm_weight = if out.arm_phase == ArmPhase::Engaged { 1.0 } else { 0.0 };
    }

    fn command(&self, cmd: &Command) {
        lock(&self.sent).push(*cmd);
    }

    fn engage(&self) -> Result<(), BridgeError> {
        self.engages.fetch_add(1, Ordering::Relaxed);
        *lock(&self.phase) = ArmPhase::Engaged;
        Ok(())
    }

    fn release(&self) {
        *lock(&self.phase) = ArmPhase::Released;
    }

    fn stop(&self) {
        self.stops.fetch_add(1, Ordering::Relaxed);
    }

    fn stats(&self) -> BridgeStats {
        BridgeStats::default()
    }
}

struct Harness {
    ls: Lockstep,
    robot: Arc<FakeRobot>,
    feed: Arc<CameraFeed>,
    events: broadcast::Receiver<Event>,
    /// Publish a camera frame before each tick.
    camera_on: bool,
    frames: u64,
    /// Every pixel of the published frames (the scripted estimator reads it as the stage).
    brightness: u8,
}

const ALICE: ClientId = 1;
const BOB: ClientId = 2;

fn harness() -> Harness {
    harness_with("stageact_tiny.onnx")
}

/// A harness over one of the policy crate's fixtures.
fn harness_with(fixture: &str) -> Harness {
    harness_estimating(fixture, None)
}

/// A harness with a stage estimator (a fixture of the policy crate) beside the policy.
fn harness_estimating(fixture: &str, estimator: Option<&str>) -> Harness {
    let path = stageact_policy::fixtures_dir().join(fixture);
    let policy = Policy::load(&path, &LoadOptions::default()).unwrap();
    let mut cfg = LoopConfig::for_contract(policy.contract());
    cfg.estimator = estimator.map(|f| {
        let path = stageact_policy::fixtures_dir().join(f);
        EstimatorFile { name: path.display().to_string(), bytes: std::fs::read(&path).unwrap().into() }
    });
    let robot = Arc::new(FakeRobot { state_age: Mutex::new(Some(Duration::ZERO)), ..FakeRobot::default() });
    let feed = CameraFeed::local("test camera");
    let robot_dyn: Arc<dyn Robot> = robot.clone();
    let ls = lockstep(cfg, policy, robot_dyn, Some(Arc::clone(&feed)), None).unwrap();
    let events = ls.outputs().events.subscribe();
    let mut h = Harness { ls, robot, feed, events, camera_on: true, frames: 0, brightness: 90 };
    // The driver's own lease goes: the tests play the operators.
    h.ls.message(ClientMessage::ReleaseControl).unwrap();
    h.ls.keep_heartbeat(false);
    h.step(1);
    h
}

fn msg(v: serde_json::Value) -> ClientMessage {
    serde_json::from_value(v).unwrap()
}

impl Harness {
    fn step(&mut self, n: usize) {
        for _ in 0..n {
            if self.camera_on {
                self.frames += 1;
                self.feed.publish(Arc::new(CameraFrame {
                    frame_id: self.frames,
                    capture_time: None,
                    received: self.ls.now(),
                    decode_time: Duration::ZERO,
                    width: 64,
                    height: 48,
                    rgb: vec![self.brightness; 64 * 48 * 3],
                    color: stageact_policy::ColorOrder::Rgb,
                    jpeg: bytes::Bytes::new(),
                    source_size: (64, 48),
                }));
            }
            self.ls.step();
        }
    }

    /// Steps while `client` heartbeats once a tick (a live page sends a few per second).
    fn step_heartbeating(&mut self, client: ClientId, name: &str, n: usize) {
        for _ in 0..n {
            self.send(client, name, json!({"type": "heartbeat"})).unwrap();
            self.step(1);
        }
    }

    fn send(&mut self, client: ClientId, name: &str, v: serde_json::Value) -> Result<(), String> {
        self.ls.message_from(client, name, msg(v))
    }

    fn run(&mut self) -> RunStatus {
        self.ls.status().run.expect("a run")
    }

    fn holder(&mut self) -> Option<String> {
        self.ls.status().holder.map(|h| h.1)
    }

    fn events(&mut self) -> Vec<Event> {
        let mut out = Vec::new();
        while let Ok(e) = self.events.try_recv() {
            out.push(e);
        }
        out
    }

    /// Alice takes the lease and starts an operator run; returns once it runs.
    fn running(&mut self) -> u64 {
        self.send(ALICE, "alice", json!({"type": "acquire_control"})).unwrap();
        self.send(ALICE, "alice", json!({"type": "start", "stage_source": "operator"})).unwrap();
        assert_eq!(self.run().state, RunState::Arming);
        self.step_heartbeating(ALICE, "alice", 2);
        let run = self.run();
        assert_eq!(run.state, RunState::Running, "engaged arms: running on the next tick");
        run.id
    }
}

/// The commands of an operator run of `fixture`, 60 ticks, with `prompts` (tick, stage) given.
fn commands_with_prompts(fixture: &str, prompts: &[(usize, &str)]) -> Vec<Command> {
    let mut h = harness_with(fixture);
    h.running();
    lock(&h.robot.sent).clear();
    for tick in 0..60 {
        for (_, stage) in prompts.iter().filter(|(t, _)| *t == tick) {
            h.send(ALICE, "alice", json!({"type": "prompt_stage", "stage": stage})).unwrap();
        }
        h.step_heartbeating(ALICE, "alice", 1);
    }
    let sent = lock(&h.robot.sent).clone();
    assert!(sent.len() >= 55, "commanded every tick: {}", sent.len());
    sent
}

#[test]
fn stage_prompts_change_nothing_a_model_without_a_stage_input_does() {
    // A baseline cannot see the stage: a prompt relabels the run and must not touch its actions
    // (no flush of its ensemble), or the comparison with a stage-conditioned model is unfair.
    let prompts = [(10, "S2"), (25, "S4"), (26, "S2"), (40, "S5")];
    let plain = commands_with_prompts("act_tiny.onnx", &[]);
    let prompted = commands_with_prompts("act_tiny.onnx", &prompts);
    assert_eq!(plain.len(), prompted.len());
    let first = plain.iter().zip(&prompted).position(|(a, b)| a != b);
    assert_eq!(first, None, "ACT's commands differ from tick {first:?} on, with prompts at {prompts:?}");
    // The same comparison sees a stage-conditioned model change (its stage input and its flush).
    let plain = commands_with_prompts("stageact_tiny.onnx", &[]);
    let prompted = commands_with_prompts("stageact_tiny.onnx", &prompts);
    assert!(plain.iter().zip(&prompted).any(|(a, b)| a != b), "StageACT's commands ignore the prompts");
}

#[test]
fn the_lease_decides_who_may_start_prompt_and_end_and_anyone_may_abort() {
    let mut h = harness();
    let e = h.send(BOB, "bob", json!({"type": "start"})).unwrap_err();
    assert_eq!(e, "start: acquire control first (acquire_control)");
    h.send(ALICE, "alice", json!({"type": "acquire_control"})).unwrap();
    assert_eq!(h.holder().as_deref(), Some("alice"));
    let e = h.send(BOB, "bob", json!({"type": "acquire_control"})).unwrap_err();
    assert_eq!(e, "acquire_control: alice holds control; take_control takes it");
    let e = h.send(BOB, "bob", json!({"type": "start"})).unwrap_err();
    assert_eq!(e, "start: alice holds control; send take_control first");
    let id = h.running();
    for refused in [
        json!({"type": "prompt_stage", "stage": "S3"}),
        json!({"type": "pause"}),
        json!({"type": "mark_outcome", "success": true}),
        json!({"type": "release"}),
    ] {
        let e = h.send(BOB, "bob", refused.clone()).unwrap_err();
        assert!(e.contains("alice holds control"), "{refused}: {e}");
    }
    assert_eq!(h.run().state, RunState::Running, "nothing a viewer sent changed the run");
    // A heartbeat from someone else does not keep the holder's lease alive (and is not an error).
    h.send(BOB, "bob", json!({"type": "heartbeat"})).unwrap();

    // take_control moves the lease; the old holder is refused from then on.
    h.send(BOB, "bob", json!({"type": "take_control"})).unwrap();
    assert_eq!(h.holder().as_deref(), Some("bob"));
    assert!(h.send(ALICE, "alice", json!({"type": "prompt_stage", "stage": "S2"})).is_err());
    h.send(BOB, "bob", json!({"type": "prompt_stage", "stage": "S2"})).unwrap();
    h.step_heartbeating(BOB, "bob", 1);
    assert_eq!(h.run().stage, Stage::S2);

    // Abort needs no lease: alice (no longer the holder) ends the run, and the robot is stopped
    // from the message itself, before any tick.
    let stops = h.robot.stops.load(Ordering::Relaxed);
    h.send(ALICE, "alice", json!({"type": "abort"})).unwrap();
    assert!(h.robot.stops.load(Ordering::Relaxed) > stops, "stopped before the next tick");
    let run = h.run();
    assert_eq!((run.id, run.state), (id, RunState::Finished));
    assert_eq!(run.end, Some(RunEnd::Aborted { reason: "aborted by alice".into() }));
    let kinds: Vec<EventKind> = h.events().iter().map(|e| e.kind).collect();
    assert!(kinds.contains(&EventKind::Abort), "{kinds:?}");

    // The holder's connection goes: the lease is free, with an event saying so.
    h.ls.input(Input::Disconnected(BOB));
    assert_eq!(h.holder(), None);
    let released = h.events().into_iter().find(|e| e.kind == EventKind::Control).expect("a control event");
    assert_eq!(released.detail, "bob disconnected; control released");
}

#[test]
fn a_run_goes_from_arming_to_running_paused_marked_released_and_idle() {
    let mut h = harness();
    let id = h.running();
    assert_eq!(h.robot.engages.load(Ordering::Relaxed), 1, "start engaged the arms once");
    let e = h.send(ALICE, "alice", json!({"type": "start"})).unwrap_err();
    assert_eq!(e, "start: a run is Running; abort or finish it first");

    h.send(ALICE, "alice", json!({"type": "prompt_stage", "stage": "S3"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 1);
    assert_eq!(h.run().stage, Stage::S3);

    // Paused: the robot is held (commands keep coming, as holds) and the run clock goes on.
    h.send(ALICE, "alice", json!({"type": "pause"})).unwrap();
    let commands = lock(&h.robot.sent).len();
    h.step_heartbeating(ALICE, "alice", 5);
    assert_eq!(h.run().state, RunState::Paused);
    assert_eq!(lock(&h.robot.sent).len(), commands + 5, "a hold every tick while paused");
    h.send(ALICE, "alice", json!({"type": "resume"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 1);
    assert_eq!(h.run().state, RunState::Running);

    // The operator's mark ends it; the clock stops there.
    h.send(ALICE, "alice", json!({"type": "mark_outcome", "success": false, "failed_stage": "S3", "note": "slipped"}))
        .unwrap();
    let run = h.run();
    assert_eq!((run.id, run.state), (id, RunState::Finished));
    assert_eq!(run.end, Some(RunEnd::Marked { success: false, failed_stage: Some(Stage::S3) }));
    let elapsed = run.elapsed_s;
    h.step_heartbeating(ALICE, "alice", 10);
    assert_eq!(h.run().elapsed_s, elapsed, "a finished run's clock is stopped");
    let e = h.send(ALICE, "alice", json!({"type": "pause"})).unwrap_err();
    assert_eq!(e, "pause: the run is Finished");

    // Release hands the arms back; idle once the bridge says they are.
    h.send(ALICE, "alice", json!({"type": "release"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 2);
    assert_eq!(h.run().state, RunState::Idle);
    let kinds: Vec<EventKind> = h.events().iter().map(|e| e.kind).collect();
    for k in [
        EventKind::RunStarted,
        EventKind::StageChange,
        EventKind::Pause,
        EventKind::Resume,
        EventKind::Outcome,
        EventKind::Released,
    ] {
        assert!(kinds.contains(&k), "{k:?} in {kinds:?}");
    }
    // A new run can start from idle.
    h.send(ALICE, "alice", json!({"type": "start"})).unwrap();
    assert_eq!(h.run().id, id + 1);
}

#[test]
fn each_watchdog_ends_or_pauses_the_run_at_its_limit_and_no_sooner() {
    // The operator's heartbeat: 1 s, i.e. the 31st tick without one at 30 Hz.
    let mut h = harness();
    h.running();
    assert_eq!(SafetyConfig::default().heartbeat_timeout, Duration::from_secs(1));
    // A viewer's heartbeats (bob's, every tick) do not count: only the holder's.
    h.send(ALICE, "alice", json!({"type": "heartbeat"})).unwrap();
    h.step_heartbeating(BOB, "bob", 30);
    assert_eq!(h.run().state, RunState::Running, "1.0 s without a heartbeat is not past the limit");
    h.step_heartbeating(BOB, "bob", 1);
    assert_eq!(h.run().state, RunState::Paused, "past it");
    let pause = h.events().into_iter().find(|e| e.kind == EventKind::Pause).expect("a pause event");
    assert_eq!((pause.source.as_str(), pause.detail.as_str()), ("watchdog", "operator heartbeat lost: alice (1)"));
    h.send(ALICE, "alice", json!({"type": "resume"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 1);
    assert_eq!(h.run().state, RunState::Running);

    // Robot state older than 100 ms: faulted at once, naming the age.
    *lock(&h.robot.state_age) = Some(Duration::from_millis(101));
    h.step_heartbeating(ALICE, "alice", 1);
    let run = h.run();
    assert_eq!(run.state, RunState::Finished);
    match run.end {
        Some(RunEnd::Faulted { reason }) => assert!(reason.contains("101 ms old (limit 100 ms)"), "{reason}"),
        other => panic!("expected a fault, got {other:?}"),
    }
    // … and no new run while it stays stale.
    h.send(ALICE, "alice", json!({"type": "release"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 2);
    let e = h.send(ALICE, "alice", json!({"type": "start"})).unwrap_err();
    assert!(e.starts_with("start: robot state is 101 ms old"), "{e}");
    *lock(&h.robot.state_age) = Some(Duration::ZERO);

    // The camera: frames stop; the run faults once the last is older than 200 ms (the 7th tick
    // after it was received: 233 ms), not before.
    h.step_heartbeating(ALICE, "alice", 1);
    h.send(ALICE, "alice", json!({"type": "start"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 2);
    assert_eq!(h.run().state, RunState::Running);
    h.camera_on = false;
    h.step_heartbeating(ALICE, "alice", 4);
    assert_eq!(h.run().state, RunState::Running, "a frame 167 ms old is within the limit");
    h.step_heartbeating(ALICE, "alice", 2);
    match h.run().end {
        Some(RunEnd::Faulted { reason }) => assert!(reason.starts_with("camera frame is 2"), "{reason}"),
        other => panic!("expected a camera fault, got {other:?}"),
    }
    h.camera_on = true;

    // L2+B on the remote: aborted by `remote` on the next tick.
    h.send(ALICE, "alice", json!({"type": "release"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 2);
    h.send(ALICE, "alice", json!({"type": "start"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 2);
    h.robot.remote_stops.fetch_add(1, Ordering::Relaxed);
    h.step_heartbeating(ALICE, "alice", 1);
    assert_eq!(h.run().end, Some(RunEnd::Aborted { reason: "L2+B pressed on the Unitree remote".into() }));
}

/// The scripted estimator's frame brightness for each stage (`stage_estimator_scripted.onnx`:
/// mean 0.1 → S1, 0.3 → S2, … 0.9 → S5).
fn looks_like(stage: Stage) -> u8 {
    [26, 77, 128, 178, 230][stage.index()]
}

/// Alice starts a run with `source` over the scripted estimator; returns once it runs.
fn estimating(source: &str) -> Harness {
    let mut h = harness_estimating("stageact_tiny.onnx", Some("stage_estimator_scripted.onnx"));
    h.brightness = looks_like(Stage::S1);
    h.send(ALICE, "alice", json!({"type": "acquire_control"})).unwrap();
    h.send(ALICE, "alice", json!({"type": "start", "stage_source": source})).unwrap();
    h.step_heartbeating(ALICE, "alice", 2);
    assert_eq!(h.run().state, RunState::Running);
    h.events();
    h
}

fn stage_changes(events: &[Event]) -> Vec<(Stage, String, String)> {
    events
        .iter()
        .filter(|e| e.kind == EventKind::StageChange)
        .map(|e| (e.stage.unwrap(), e.source.clone(), e.detail.clone()))
        .collect()
}

#[test]
fn suggest_shows_the_estimate_and_the_operator_accepts_or_overrides() {
    let mut h = estimating("suggest");
    let mut ticks = h.ls.outputs().ticks.subscribe();
    h.brightness = looks_like(Stage::S2);
    h.step_heartbeating(ALICE, "alice", 8);
    let events = h.events();
    let suggestions: Vec<_> = events.iter().filter(|e| e.kind == EventKind::Suggestion).collect();
    assert_eq!(suggestions.len(), 1, "{events:?}");
    assert!(suggestions[0].detail.starts_with("S2 (p 1.00)"), "{}", suggestions[0].detail);
    assert_eq!(h.run().stage, Stage::S1, "a suggestion changes nothing by itself");
    let mut last = None;
    while let Ok(t) = ticks.try_recv() {
        last = Some(t);
    }
    let last = last.unwrap();
    assert_eq!(last.suggestion, Some(Stage::S2));
    assert!(last.estimate.is_some_and(|p| p[1] > 0.99), "{:?}", last.estimate);

    h.send(ALICE, "alice", json!({"type": "accept_suggestion"})).unwrap();
    assert_eq!(h.run().stage, Stage::S2);
    let e = h.send(ALICE, "alice", json!({"type": "accept_suggestion"})).unwrap_err();
    assert!(e.contains("nothing to accept"), "{e}");

    // The estimate says S3; the operator prompts S4 instead: an override, recorded as one.
    h.brightness = looks_like(Stage::S3);
    h.step_heartbeating(ALICE, "alice", 8);
    h.send(ALICE, "alice", json!({"type": "prompt_stage", "stage": "S4"})).unwrap();
    let changes = stage_changes(&h.events());
    assert_eq!(
        changes,
        [
            (Stage::S2, "operator:alice".to_owned(), "accepted".to_owned()),
            (Stage::S4, "operator:alice".to_owned(), "override (suggested S3)".to_owned()),
        ]
    );
    // Viewers may not accept.
    let e = h.send(BOB, "bob", json!({"type": "accept_suggestion"})).unwrap_err();
    assert_eq!(e, "accept_suggestion: alice holds control; send take_control first");
}

#[test]
fn auto_follows_the_estimate_after_its_hold_and_a_prompt_wins() {
    let mut h = estimating("auto");
    h.brightness = looks_like(Stage::S2);
    h.step_heartbeating(ALICE, "alice", 4);
    assert_eq!(h.run().stage, Stage::S1, "4 estimates are not yet the 5 a move forward needs");
    h.step_heartbeating(ALICE, "alice", 1);
    assert_eq!(h.run().stage, Stage::S2);
    // The operator sends it back; the estimate must make its case again from the prompt on.
    h.send(ALICE, "alice", json!({"type": "prompt_stage", "stage": "S1"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 4);
    assert_eq!(h.run().stage, Stage::S1);
    h.step_heartbeating(ALICE, "alice", 1);
    assert_eq!(h.run().stage, Stage::S2);
    // A step back needs 0.9 held 15 estimates.
    h.brightness = looks_like(Stage::S1);
    h.step_heartbeating(ALICE, "alice", 14);
    assert_eq!(h.run().stage, Stage::S2);
    h.step_heartbeating(ALICE, "alice", 1);
    assert_eq!(h.run().stage, Stage::S1);
    let changes = stage_changes(&h.events());
    let sources: Vec<&str> = changes.iter().map(|c| c.1.as_str()).collect();
    assert_eq!(sources, ["estimator", "operator:alice", "estimator", "estimator"]);
    assert!(h.ls.status().control_loop.estimator_ms > 0.0);
}

#[test]
fn suggest_and_auto_are_refused_without_an_estimator() {
    let mut h = harness();
    h.send(ALICE, "alice", json!({"type": "acquire_control"})).unwrap();
    for source in ["suggest", "auto"] {
        let e = h.send(ALICE, "alice", json!({"type": "start", "stage_source": source})).unwrap_err();
        assert_eq!(
            e,
            format!("start: stage_source {source}: this console has no stage estimator (serve --estimator FILE)")
        );
    }
    // An operator run has no suggestion to accept.
    h.send(ALICE, "alice", json!({"type": "start", "stage_source": "operator"})).unwrap();
    h.step_heartbeating(ALICE, "alice", 2);
    let e = h.send(ALICE, "alice", json!({"type": "accept_suggestion"})).unwrap_err();
    assert!(e.contains("only suggest runs have suggestions"), "{e}");
}
