//! The inference thread: it owns the [`Policy`] and runs one observation at a time, so a model
//! slower than a tick never stalls the control loop. Hand-offs are one-slot mailboxes with
//! buffers allocated once: the loop copies the joint state and stage in (the camera frame is an
//! `Arc`, not a copy) and copies the finished chunk out.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use stageact_policy::{Frame, Observation, Policy, PolicyError, Ticket};

use crate::camera::CameraFrame;
use crate::sync::lock;

#[derive(Debug)]
struct Request {
    pending: bool,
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

#[derive(Debug)]
struct Shared {
    request: Mutex<Request>,
    ready: Condvar,
    outcome: Mutex<(bool, Outcome)>,
    busy: AtomicBool,
    stop: AtomicBool,
}

/// The running worker. Dropping it stops the thread (after the inference in progress).
#[derive(Debug)]
pub struct Inference {
    shared: Arc<Shared>,
    received: Outcome,
    thread: Option<JoinHandle<()>>,
}

impl Inference {
    /// Starts the `inference` thread with `policy`.
    pub fn start(mut policy: Policy) -> std::io::Result<Inference> {
        let c = policy.contract().clone();
        let chunk_len = c.chunk_size * c.action_dim;
        let shared = Arc::new(Shared {
            request: Mutex::new(Request {
                pending: false,
                ticket: None,
                tick: 0,
                frame: None,
                qpos: vec![0.0; c.state_dim],
                stage: vec![0.0; c.num_stages],
                reset: false,
            }),
            ready: Condvar::new(),
            outcome: Mutex::new((false, Outcome::empty(chunk_len))),
            busy: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        });
        let thread = {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new().name("inference".into()).spawn(move || {
                let mut qpos = vec![0.0; c.state_dim];
                let mut stage = vec![0.0; c.num_stages];
                let mut out = Outcome::empty(chunk_len);
                loop {
                    let (frame, reset) = {
                        let mut r = lock(&shared.request);
                        while !r.pending && !shared.stop.load(Ordering::Acquire) {
                            r = shared.ready.wait(r).unwrap_or_else(std::sync::PoisonError::into_inner);
                        }
                        if shared.stop.load(Ordering::Acquire) {
                            return;
                        }
                        r.pending = false;
                        qpos.copy_from_slice(&r.qpos);
                        stage.copy_from_slice(&r.stage);
                        out.ticket = r.ticket;
                        out.tick = r.tick;
                        (r.frame.take(), std::mem::take(&mut r.reset))
                    };
                    if reset {
                        policy.reset();
                    }
                    let started = Instant::now();
                    out.chunk.clear();
                    out.error = None;
                    let result = match &frame {
                        Some(f) => policy.run(&Observation {
                            frame: Frame::rgb(&f.rgb, f.width, f.height),
                            qpos: &qpos,
                            stage: &stage,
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
                    drop(frame);
                    {
                        let mut slot = lock(&shared.outcome);
                        slot.1.copy_from(&out);
                        slot.0 = true;
                    }
                    shared.busy.store(false, Ordering::Release);
                }
            })?
        };
        Ok(Inference { shared, received: Outcome::empty(chunk_len), thread: Some(thread) })
    }

    /// Whether an inference is in progress.
    pub fn busy(&self) -> bool {
        self.shared.busy.load(Ordering::Acquire)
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
        if self.busy() {
            return false;
        }
        self.shared.busy.store(true, Ordering::Release);
        {
            let mut r = lock(&self.shared.request);
            r.pending = true;
            r.ticket = ticket;
            r.tick = tick;
            r.frame = Some(Arc::clone(frame));
            r.qpos.copy_from_slice(qpos);
            r.stage.copy_from_slice(stage);
            r.reset = reset;
        }
        self.shared.ready.notify_one();
        true
    }

    /// Lockstep: waits (up to `timeout`) until the inference in progress has finished.
    pub fn wait(&self, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        while self.busy() {
            if Instant::now() > end {
                return false;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        true
    }

    /// The newest finished inference, once.
    pub fn poll(&mut self) -> Option<&Outcome> {
        let mut slot = lock(&self.shared.outcome);
        if !slot.0 {
            return None;
        }
        slot.0 = false;
        self.received.copy_from(&slot.1);
        drop(slot);
        Some(&self.received)
    }
}

impl Drop for Inference {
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
