//! The inference thread: it owns the [`Policy`] and runs one observation at a time, so a model
//! slower than a tick never stalls the control loop. It is a `control::worker::Worker`: the loop
//! copies the joint state and stage into its request slot (the camera frame is an `Arc`, not a
//! copy) and copies the finished chunk out of its outcome slot.

use std::sync::Arc;
use std::time::{Duration, Instant};

use stageact_policy::{Frame, Observation, Policy, PolicyError, Ticket};

use super::worker::{Job, Worker};
use crate::camera::CameraFrame;

#[derive(Debug, Clone)]
struct Request {
    ticket: Option<Ticket>,
    tick: u64,
    frame: Option<Arc<CameraFrame>>,
    qpos: Vec<f32>,
    stage: Vec<f32>,
    reset: bool,
}

/// A finished inference.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The request's ticket.
    pub ticket: Option<Ticket>,
    /// Control tick of the observation.
    pub tick: u64,
    /// The chunk (raw units), `chunk_size × action_dim`; empty on error.
    pub chunk: Vec<f32>,
    /// How long the model took.
    pub elapsed: Duration,
    /// The model's error, and whether it was a non-finite output.
    pub error: Option<(String, bool)>,
}

impl Outcome {
    fn empty(chunk_len: usize) -> Outcome {
        Outcome { ticket: None, tick: 0, chunk: Vec::with_capacity(chunk_len), elapsed: Duration::ZERO, error: None }
    }

    fn copy_from(&mut self, o: &Outcome) {
        self.ticket = o.ticket;
        self.tick = o.tick;
        self.chunk.clear();
        self.chunk.extend_from_slice(&o.chunk);
        self.elapsed = o.elapsed;
        self.error.clone_from(&o.error);
    }
}

/// The policy on the worker thread, and its chunk.
struct Run {
    policy: Policy,
    out: Outcome,
}

impl Job for Run {
    type Request = Request;
    type Outcome = Outcome;

    fn run(&mut self, r: &mut Request) {
        if std::mem::take(&mut r.reset) {
            self.policy.reset();
        }
        let started = Instant::now();
        let out = &mut self.out;
        out.ticket = r.ticket;
        out.tick = r.tick;
        out.chunk.clear();
        out.error = None;
        let frame = r.frame.take();
        let result = match &frame {
            Some(f) => self.policy.run(&Observation {
                frame: Frame::rgb(&f.rgb, f.width, f.height),
                qpos: &r.qpos,
                stage: &r.stage,
            }),
            None => Err(PolicyError::Observation {
                field: "frame",
                expected: "a camera frame".into(),
                found: "none yet".into(),
            }),
        };
        match result {
            Ok(chunk) => out.chunk.extend_from_slice(chunk),
            Err(e) => out.error = Some((e.to_string(), matches!(e, PolicyError::NonFinite { .. }))),
        }
        out.elapsed = started.elapsed();
    }

    fn publish(&mut self, outcome: &mut Outcome) {
        outcome.copy_from(&self.out);
    }

    fn home(&self) -> stageact_policy::tune::Home {
        self.policy.home()
    }
}

/// The running worker. Dropping it stops the thread (after the inference in progress).
#[derive(Debug)]
pub struct Inference {
    worker: Worker<Run>,
    received: Outcome,
}

impl Inference {
    /// Starts the `inference` thread with `policy`.
    pub fn start(policy: Policy) -> std::io::Result<Inference> {
        let c = policy.contract().clone();
        let chunk_len = c.chunk_size * c.action_dim;
        let request = Request {
            ticket: None,
            tick: 0,
            frame: None,
            qpos: vec![0.0; c.state_dim],
            stage: vec![0.0; c.num_stages],
            reset: false,
        };
        let run = Run { policy, out: Outcome::empty(chunk_len) };
        let worker = Worker::start("inference", run, request, Outcome::empty(chunk_len))?;
        Ok(Inference { worker, received: Outcome::empty(chunk_len) })
    }

    /// Whether an inference is in progress.
    pub fn busy(&self) -> bool {
        self.worker.busy()
    }

    /// Starts an inference unless one is in progress (then returns false).
    pub fn submit(
        &self,
        ticket: Option<Ticket>,
        tick: u64,
        frame: &Arc<CameraFrame>,
        qpos: &[f32],
        stage: &[f32],
        reset: bool,
    ) -> bool {
        self.worker.submit(|r| {
            r.ticket = ticket;
            r.tick = tick;
            r.frame = Some(Arc::clone(frame));
            r.qpos.copy_from_slice(qpos);
            r.stage.copy_from_slice(stage);
            r.reset = reset;
        })
    }

    /// Lockstep: waits (up to `timeout`) until the inference in progress has finished.
    pub fn wait(&self, timeout: Duration) -> bool {
        self.worker.wait(timeout)
    }

    /// The newest finished inference, once.
    pub fn poll(&mut self) -> Option<&Outcome> {
        let received = &mut self.received;
        self.worker.poll(|o| received.copy_from(o))?;
        Some(&self.received)
    }
}
