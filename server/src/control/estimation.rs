//! The stage estimator beside the policy (issue 19): its own `estimator` thread, so that it never
//! delays the tick, fed like the inference thread through one-slot mailboxes with buffers
//! allocated once.
//!
//! The estimator reads the arm torques of the last `stageact.history` acting ticks. The loop keeps
//! one torque row per running tick whether or not the thread is free ([`Estimation::push_effort`]:
//! at most `history` rows wait, older ones would have left the window anyway) and hands them over
//! with the next frame and joint state ([`Estimation::submit`]); the thread pushes them into the
//! estimator's history in order and runs it. So the estimate sees the same torque window at any
//! rate it manages to run, every tick on a fast machine, every few ticks on a slow one. A run start
//! forgets the history ([`Estimation::reset`]), as the estimator was trained: until `history` rows
//! have come the first stands for the ticks before it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use stageact_policy::{Frame, StageEstimator};

use super::actions::{fill_positions, joint_refs};
use crate::bridge::Observation;
use crate::camera::CameraFrame;
use crate::robot::joints::JointRef;
use crate::stage::Stage;
use crate::sync::lock;

/// An estimator file, as a loop configuration carries it (the loop loads it at build).
#[derive(Clone)]
pub struct EstimatorFile {
    /// How it is named in errors and the status (a path, or `bundled:…`).
    pub name: String,
    /// The ONNX bytes.
    pub bytes: Arc<[u8]>,
}

impl std::fmt::Debug for EstimatorFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EstimatorFile").field("name", &self.name).field("bytes", &self.bytes.len()).finish()
    }
}

/// One finished estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// The control tick of the observation it was made from.
    pub tick: u64,
    /// P(S1) … P(S5).
    pub probs: [f32; 5],
    /// How long the estimator took.
    pub elapsed: Duration,
}

#[derive(Debug)]
struct Request {
    pending: bool,
    tick: u64,
    frame: Option<Arc<CameraFrame>>,
    state: Vec<f32>,
    /// `rows` torque rows, oldest first.
    effort: Vec<f32>,
    rows: usize,
    reset: bool,
}

#[derive(Debug)]
struct Shared {
    request: Mutex<Request>,
    ready: Condvar,
    /// (new, the estimate or the estimator's error).
    outcome: Mutex<(bool, Result<Estimate, String>)>,
    busy: AtomicBool,
    stop: AtomicBool,
}

/// The running estimator thread and the loop's side of its mailboxes. Dropping it stops the
/// thread (after the estimate in progress).
#[derive(Debug)]
pub struct Estimation {
    shared: Arc<Shared>,
    name: String,
    state_joints: Vec<JointRef>,
    effort_slots: Vec<usize>,
    history: usize,
    /// Rows pushed since the last submit, oldest first (at most `history`).
    effort: Vec<f32>,
    rows: usize,
    reset: bool,
    state: Vec<f32>,
    thread: Option<JoinHandle<()>>,
}

impl Estimation {
    /// Loads `file`, checks that its names are the G1's and its stages S1…S5, and starts the
    /// `estimator` thread.
    pub fn start(file: &EstimatorFile) -> Result<Estimation, String> {
        let path = std::path::Path::new(&file.name);
        let mut estimator = StageEstimator::from_bytes(&file.bytes, path).map_err(|e| e.to_string())?;
        let c = estimator.contract().clone();
        let stages: Vec<&str> = Stage::ALL.iter().map(|s| s.name()).collect();
        if c.stage_names != stages {
            return Err(format!(
                "stage estimator {}: stageact.stage_names: expected {stages:?}, found {:?}",
                file.name, c.stage_names
            ));
        }
        let prefix = |e: String| format!("stage estimator {}: {e}", file.name);
        let state_joints = joint_refs("stageact.state_names", &c.state_names).map_err(prefix)?;
        let effort_slots = joint_refs("stageact.effort_names", &c.effort_names)
            .map_err(prefix)?
            .into_iter()
            .zip(&c.effort_names)
            .map(|(j, n)| match j {
                JointRef::Body(i) => Ok(i),
                JointRef::Hand(..) => Err(format!(
                    "stage estimator {}: stageact.effort_names: {n:?} is a hand joint; expected body joints (the \
                     torques come from rt/lowstate)",
                    file.name
                )),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let (history, e, s) = (c.history, effort_slots.len(), state_joints.len());
        let shared = Arc::new(Shared {
            request: Mutex::new(Request {
                pending: false,
                tick: 0,
                frame: None,
                state: vec![0.0; s],
                effort: vec![0.0; history * e],
                rows: 0,
                reset: false,
            }),
            ready: Condvar::new(),
            outcome: Mutex::new((false, Err(String::new()))),
            busy: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        });
        let thread = {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new()
                .name("estimator".into())
                .spawn(move || {
                    let mut state = vec![0.0; s];
                    let mut effort = vec![0.0; history * e];
                    loop {
                        let (tick, frame, rows, reset) = {
                            let mut r = lock(&shared.request);
                            while !r.pending && !shared.stop.load(Ordering::Acquire) {
                                r = shared.ready.wait(r).unwrap_or_else(std::sync::PoisonError::into_inner);
                            }
                            if shared.stop.load(Ordering::Acquire) {
                                return;
                            }
                            r.pending = false;
                            state.copy_from_slice(&r.state);
                            effort.copy_from_slice(&r.effort);
                            (r.tick, r.frame.take(), r.rows, std::mem::take(&mut r.reset))
                        };
                        if reset {
                            estimator.reset();
                        }
                        let started = Instant::now();
                        let result = run_once(&mut estimator, frame.as_deref(), &state, &effort[..rows * e], e)
                            .map(|probs| Estimate { tick, probs, elapsed: started.elapsed() });
                        drop(frame);
                        {
                            let mut slot = lock(&shared.outcome);
                            *slot = (true, result);
                        }
                        shared.busy.store(false, Ordering::Release);
                    }
                })
                .map_err(|e| format!("starting the estimator thread: {e}"))?
        };
        Ok(Estimation {
            shared,
            name: file.name.clone(),
            state_joints,
            effort_slots,
            history,
            effort: vec![0.0; history * e],
            rows: 0,
            reset: true,
            state: vec![0.0; s],
            thread: Some(thread),
        })
    }

    /// The estimator's name (its file).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A new run: the torque history starts again with its next row.
    pub fn reset(&mut self) {
        self.rows = 0;
        self.reset = true;
    }

    /// This tick's arm torques (call once per acting tick).
    pub fn push_effort(&mut self, obs: &Observation) {
        let e = self.effort_slots.len();
        if self.rows == self.history {
            // The oldest waiting row would leave the estimator's window before it is used.
            self.effort.copy_within(e.., 0);
            self.rows -= 1;
        }
        let at = self.rows * e;
        for (dst, &slot) in self.effort[at..at + e].iter_mut().zip(&self.effort_slots) {
            *dst = obs.body_tau[slot];
        }
        self.rows += 1;
    }

    /// Whether an estimate is in progress.
    pub fn busy(&self) -> bool {
        self.shared.busy.load(Ordering::Acquire)
    }

    /// Starts an estimate of `frame` and the joint state in `obs` with the torques pushed so far,
    /// unless one is in progress or no torque row has come since the run started (then false).
    pub fn submit(&mut self, tick: u64, frame: &Arc<CameraFrame>, obs: &Observation) -> bool {
        if self.busy() || (self.reset && self.rows == 0) {
            return false;
        }
        fill_positions(&self.state_joints, obs, &mut self.state);
        self.shared.busy.store(true, Ordering::Release);
        {
            let mut r = lock(&self.shared.request);
            r.pending = true;
            r.tick = tick;
            r.frame = Some(Arc::clone(frame));
            r.state.copy_from_slice(&self.state);
            let n = self.rows * self.effort_slots.len();
            r.effort[..n].copy_from_slice(&self.effort[..n]);
            r.rows = self.rows;
            r.reset = std::mem::take(&mut self.reset);
        }
        self.rows = 0;
        self.shared.ready.notify_one();
        true
    }

    /// Lockstep: waits (up to `timeout`) until the estimate in progress has finished.
    pub fn wait(&self, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        while self.busy() {
            if Instant::now() > end {
                return false;
            }
            std::thread::sleep(Duration::from_micros(100));
        }
        true
    }

    /// The newest finished estimate (or the estimator's error), once.
    pub fn poll(&self) -> Option<Result<Estimate, String>> {
        let mut slot = lock(&self.shared.outcome);
        if !slot.0 {
            return None;
        }
        slot.0 = false;
        Some(slot.1.clone())
    }
}

fn run_once(
    estimator: &mut StageEstimator,
    frame: Option<&CameraFrame>,
    state: &[f32],
    rows: &[f32],
    e: usize,
) -> Result<[f32; 5], String> {
    let frame = frame.ok_or("no camera frame")?;
    for row in rows.chunks_exact(e) {
        estimator.push_effort(row).map_err(|err| err.to_string())?;
    }
    let probs =
        estimator.estimate(&Frame::rgb(&frame.rgb, frame.width, frame.height), state).map_err(|err| err.to_string())?;
    let mut out = [0.0; 5];
    out.copy_from_slice(probs);
    Ok(out)
}

impl Drop for Estimation {
    fn drop(&mut self) {
        {
            let _r = lock(&self.shared.request);
            self.shared.stop.store(true, Ordering::Release);
        }
        self.shared.ready.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
