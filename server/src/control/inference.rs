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

#[cfg(test)]
mod tests {
    use super::*;
    use stageact_policy::LoadOptions;

    fn frame(w: usize, h: usize) -> Arc<CameraFrame> {
        Arc::new(CameraFrame {
            frame_id: 1,
            capture_time: None,
            received: Instant::now(),
            decode_time: Duration::ZERO,
            width: w,
            height: h,
            rgb: (0..w * h * 3).map(|i| ((i * 2_654_435_761usize) >> 13) as u8).collect(),
            color: stageact_policy::ColorOrder::Rgb,
            jpeg: bytes::Bytes::new(),
            source_size: (w, h),
        })
    }

    /// At two threads the worker's loop lives on the policy's kernel pool (`Job::home`): its
    /// chunks are the one-thread worker's, run after run (nothing deadlocks between the loop on
    /// the pool and the runs splitting over it), and dropping it stops the thread.
    #[test]
    fn two_threads_on_the_pool_give_the_one_thread_chunks() {
        let path = stageact_policy::fixtures_dir().join("stageact_tiny.onnx");
        let chunks = |threads: usize| {
            let policy = Policy::load(&path, &LoadOptions { threads, ..LoadOptions::default() }).unwrap();
            let c = policy.contract().clone();
            let mut inference = Inference::start(policy).unwrap();
            let frame = frame(160, 120);
            let mut out = Vec::new();
            for tick in 0..4u64 {
                let qpos: Vec<f32> = (0..c.state_dim).map(|i| (i as f32 + tick as f32).sin() * 0.3).collect();
                let mut stage = vec![0.0; c.num_stages];
                stage[tick as usize % c.num_stages] = 1.0;
                assert!(inference.submit(None, tick, &frame, &qpos, &stage, false));
                assert!(inference.wait(Duration::from_secs(60)), "{threads} threads: run {tick} finished");
                let o = inference.poll().expect("an outcome");
                assert_eq!((o.tick, &o.error), (tick, &None));
                out.push(o.chunk.clone());
            }
            let started = Instant::now();
            drop(inference);
            assert!(started.elapsed() < Duration::from_secs(5), "{threads} threads: the worker stopped");
            out
        };
        let (one, two) = (chunks(1), chunks(2));
        for (tick, (a, b)) in one.iter().zip(&two).enumerate() {
            assert_eq!(a.len(), b.len());
            let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(worst <= 1e-4, "run {tick}: two threads differ from one by {worst}");
        }
    }
}
