//! The stage estimator beside the policy (issue 19): its own `estimator` thread (a
//! `control::worker::Worker`, as the policy's), so that it never delays the tick.
//!
//! The estimator reads the arm torques of the last `stageact.history` acting ticks. The loop keeps
//! one torque row per running tick whether or not the thread is free ([`Estimation::push_effort`]:
//! at most `history` rows wait, older ones would have left the window anyway) and hands them over
//! with the next frame and joint state ([`Estimation::submit`]); the thread pushes them into the
//! estimator's history in order and runs it. So the estimate sees the same torque window at any
//! rate it manages to run, every tick on a fast machine, every few ticks on a slow one. A run start
//! forgets the history ([`Estimation::reset`]), as the estimator was trained: until `history` rows
//! have come the first stands for the ticks before it.

use std::sync::Arc;
use std::time::{Duration, Instant};

use stageact_policy::{Frame, StageEstimator};

use super::actions::{fill_positions, joint_refs};
use super::worker::{Job, Worker};
use crate::bridge::Observation;
use crate::camera::CameraFrame;
use crate::robot::joints::JointRef;
use crate::stage::Stage;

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

#[derive(Debug, Clone)]
struct Request {
    tick: u64,
    frame: Option<Arc<CameraFrame>>,
    state: Vec<f32>,
    /// `rows` torque rows, oldest first.
    effort: Vec<f32>,
    rows: usize,
    reset: bool,
}

/// The estimator on the worker thread, and its latest result.
struct Run {
    estimator: StageEstimator,
    /// Torques per row.
    e: usize,
    result: Result<Estimate, String>,
}

impl Job for Run {
    type Request = Request;
    /// The estimate or the estimator's error.
    type Outcome = Result<Estimate, String>;

    fn run(&mut self, r: &mut Request) {
        if std::mem::take(&mut r.reset) {
            self.estimator.reset();
        }
        let started = Instant::now();
        let frame = r.frame.take();
        let rows = &r.effort[..r.rows * self.e];
        self.result = run_once(&mut self.estimator, frame.as_deref(), &r.state, rows, self.e).map(|probs| Estimate {
            tick: r.tick,
            probs,
            elapsed: started.elapsed(),
        });
    }

    fn publish(&mut self, outcome: &mut Self::Outcome) {
        outcome.clone_from(&self.result);
    }
}

/// The running estimator thread and the loop's side of its mailboxes. Dropping it stops the
/// thread (after the estimate in progress).
#[derive(Debug)]
pub struct Estimation {
    worker: Worker<Run>,
    name: String,
    state_joints: Vec<JointRef>,
    effort_slots: Vec<usize>,
    history: usize,
    /// Rows pushed since the last submit, oldest first (at most `history`).
    effort: Vec<f32>,
    rows: usize,
    reset: bool,
    state: Vec<f32>,
}

impl Estimation {
    /// Loads `file`, checks that its names are the G1's and its stages S1…S5, and starts the
    /// `estimator` thread.
    pub fn start(file: &EstimatorFile) -> Result<Estimation, String> {
        let path = std::path::Path::new(&file.name);
        let estimator = StageEstimator::from_bytes(&file.bytes, path).map_err(|e| e.to_string())?;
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
        let request = Request {
            tick: 0,
            frame: None,
            state: vec![0.0; s],
            effort: vec![0.0; history * e],
            rows: 0,
            reset: false,
        };
        let run = Run { estimator, e, result: Err(String::new()) };
        let worker = Worker::start("estimator", run, request, Err(String::new()))
            .map_err(|e| format!("starting the estimator thread: {e}"))?;
        Ok(Estimation {
            worker,
            name: file.name.clone(),
            state_joints,
            effort_slots,
            history,
            effort: vec![0.0; history * e],
            rows: 0,
            reset: true,
            state: vec![0.0; s],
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
        self.worker.busy()
    }

    /// Starts an estimate of `frame` and the joint state in `obs` with the torques pushed so far,
    /// unless one is in progress or no torque row has come since the run started (then false).
    pub fn submit(&mut self, tick: u64, frame: &Arc<CameraFrame>, obs: &Observation) -> bool {
        if self.busy() || (self.reset && self.rows == 0) {
            return false;
        }
        fill_positions(&self.state_joints, obs, &mut self.state);
        let n = self.rows * self.effort_slots.len();
        let (state, effort, rows, reset) = (&self.state, &self.effort[..n], self.rows, self.reset);
        let submitted = self.worker.submit(|r| {
            r.tick = tick;
            r.frame = Some(Arc::clone(frame));
            r.state.copy_from_slice(state);
            r.effort[..n].copy_from_slice(effort);
            r.rows = rows;
            r.reset = reset;
        });
        if submitted {
            self.rows = 0;
            self.reset = false;
        }
        submitted
    }

    /// Lockstep: waits (up to `timeout`) until the estimate in progress has finished.
    pub fn wait(&self, timeout: Duration) -> bool {
        self.worker.wait(timeout)
    }

    /// The newest finished estimate (or the estimator's error), once.
    pub fn poll(&self) -> Option<Result<Estimate, String>> {
        self.worker.poll(Clone::clone)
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
