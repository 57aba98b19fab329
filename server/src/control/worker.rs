//! [`Worker`]: a named thread that runs one [`Job`] at a time off the control thread, fed through
//! one-slot mailboxes whose buffers are allocated once. The policy ([`super::inference`]) and the
//! stage estimator ([`super::estimation`]) each run on one.
//!
//! The loop never waits on it in real time: [`Worker::submit`] hands a request over only when the
//! worker is free (the caller fills the request slot in place, nothing is allocated) and
//! [`Worker::poll`] takes the newest finished result, once. Lockstep ([`Worker::wait`]) blocks
//! until the job in progress has published, woken by the worker, not by polling. Dropping the
//! worker stops the thread after the job in progress. A job with a kernel pool (the policy at
//! more than one thread) runs its loop on one of that pool's workers ([`Job::home`]).
//!
//! The locks stay short: with the request slot locked the worker swaps the pending request with a
//! spare of its own (a second request made at start, so nothing is copied or allocated),
//! [`Job::run`] computes on it with no lock held, and [`Job::publish`] copies the result into the
//! outcome slot with that slot locked. After the swap the slot holds the spare's old contents,
//! which the next [`Worker::submit`] overwrites.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use stageact_policy::tune::Home;

use crate::sync::lock;

/// What a [`Worker`] runs, one request at a time.
pub(super) trait Job: Send + 'static {
    /// The request slot's contents: filled in place by [`Worker::submit`] (every field a run
    /// reads, since the slot holds an older request's contents).
    type Request: Clone + Send + 'static;
    /// The outcome slot's contents: read in place by [`Worker::poll`].
    type Outcome: Send + 'static;

    /// Runs the job on `request`, the worker's own copy; no lock is held.
    fn run(&mut self, request: &mut Self::Request);

    /// Copies the result into `outcome` (the outcome slot is locked).
    fn publish(&mut self, outcome: &mut Self::Outcome);

    /// Where the worker's loop runs: on a worker of the job's kernel pool when it has one
    /// (`Policy::home`), so each run starts there instead of being handed to the pool and waited
    /// for; by default on the worker's own thread.
    fn home(&self) -> Home {
        Home::default()
    }
}

struct Shared<Req, Out> {
    /// (pending, the request).
    request: Mutex<(bool, Req)>,
    /// Signalled when a request is pending or the worker should stop.
    ready: Condvar,
    /// (new, the outcome). `busy` is cleared with this lock held, so a waiter that saw `busy`
    /// under it cannot miss `done`.
    outcome: Mutex<(bool, Out)>,
    /// Signalled when a job has published.
    done: Condvar,
    busy: AtomicBool,
    stop: AtomicBool,
}

/// The thread running a [`Job`], and the loop's side of its mailboxes.
pub(super) struct Worker<J: Job> {
    shared: Arc<Shared<J::Request, J::Outcome>>,
    thread: Option<JoinHandle<()>>,
}

impl<J: Job> std::fmt::Debug for Worker<J> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = self.thread.as_ref().and_then(|t| t.thread().name());
        f.debug_struct("Worker").field("thread", &name).field("busy", &self.busy()).finish()
    }
}

impl<J: Job> Worker<J> {
    /// Starts the thread `name` running `job`, with the two slots' initial contents (their
    /// buffers are the ones every later request and outcome is copied through).
    pub(super) fn start(
        name: &str,
        mut job: J,
        request: J::Request,
        outcome: J::Outcome,
    ) -> std::io::Result<Worker<J>> {
        let mut mine = request.clone();
        let shared = Arc::new(Shared {
            request: Mutex::new((false, request)),
            ready: Condvar::new(),
            outcome: Mutex::new((false, outcome)),
            done: Condvar::new(),
            busy: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        });
        let thread = {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new().name(name.into()).spawn(move || {
                // The loop runs on `home` (this thread waits there); the job comes back out so
                // that it is dropped here, outside the pool it may own.
                let home = job.home();
                let _job = home.run(move || {
                    loop {
                        {
                            let mut r = lock(&shared.request);
                            while !r.0 && !shared.stop.load(Ordering::Acquire) {
                                r = shared.ready.wait(r).unwrap_or_else(PoisonError::into_inner);
                            }
                            if shared.stop.load(Ordering::Acquire) {
                                return job;
                            }
                            r.0 = false;
                            std::mem::swap(&mut r.1, &mut mine);
                        }
                        job.run(&mut mine);
                        {
                            let mut slot = lock(&shared.outcome);
                            job.publish(&mut slot.1);
                            slot.0 = true;
                            shared.busy.store(false, Ordering::Release);
                        }
                        shared.done.notify_all();
                    }
                });
            })?
        };
        Ok(Worker { shared, thread: Some(thread) })
    }

    /// Whether a job is in progress.
    pub(super) fn busy(&self) -> bool {
        self.shared.busy.load(Ordering::Acquire)
    }

    /// Hands a request over unless a job is in progress (then false and `fill` is not called):
    /// `fill` writes it into the request slot in place.
    pub(super) fn submit(&self, fill: impl FnOnce(&mut J::Request)) -> bool {
        if self.busy() {
            return false;
        }
        self.shared.busy.store(true, Ordering::Release);
        {
            let mut r = lock(&self.shared.request);
            fill(&mut r.1);
            r.0 = true;
        }
        self.shared.ready.notify_one();
        true
    }

    /// Lockstep: waits (up to `timeout`) until the job in progress has published; false if it has
    /// not by then.
    pub(super) fn wait(&self, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        let mut slot = lock(&self.shared.outcome);
        while self.busy() {
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            slot = self.shared.done.wait_timeout(slot, left).unwrap_or_else(PoisonError::into_inner).0;
        }
        true
    }

    /// The newest published outcome, once: `read` sees it in its slot (locked).
    pub(super) fn poll<R>(&self, read: impl FnOnce(&J::Outcome) -> R) -> Option<R> {
        let mut slot = lock(&self.shared.outcome);
        if !slot.0 {
            return None;
        }
        slot.0 = false;
        Some(read(&slot.1))
    }
}

impl<J: Job> Drop for Worker<J> {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Doubles its input after a pause; counts its runs.
    struct Double {
        output: u32,
        pause: Duration,
    }

    impl Job for Double {
        type Request = u32;
        type Outcome = (u32, u32);
        fn run(&mut self, request: &mut u32) {
            std::thread::sleep(self.pause);
            self.output = *request * 2;
        }
        fn publish(&mut self, outcome: &mut (u32, u32)) {
            *outcome = (outcome.0 + 1, self.output);
        }
    }

    fn worker(pause: Duration) -> Worker<Double> {
        Worker::start("worker-test", Double { output: 0, pause }, 0, (0, 0)).unwrap()
    }

    #[test]
    fn a_busy_worker_refuses_a_second_request_and_each_outcome_is_read_once() {
        let w = worker(Duration::from_millis(50));
        assert!(w.submit(|r| *r = 21));
        assert!(w.busy());
        let mut called = false;
        assert!(!w.submit(|_| called = true), "a second request while busy is refused");
        assert!(!called, "the refused request is not written");
        assert_eq!(w.poll(|o| *o), None, "nothing published yet");
        assert!(w.wait(Duration::from_secs(10)));
        assert!(!w.busy());
        assert_eq!(w.poll(|o| *o), Some((1, 42)));
        assert_eq!(w.poll(|o| *o), None, "an outcome is read once");
    }

    #[test]
    fn wait_gives_up_at_its_timeout_and_drop_stops_the_thread_after_the_job() {
        let w = worker(Duration::from_millis(300));
        assert!(w.submit(|r| *r = 1));
        let started = Instant::now();
        assert!(!w.wait(Duration::from_millis(20)), "the job takes longer than the wait");
        assert!(started.elapsed() < Duration::from_millis(250), "wait returned at its timeout");
        drop(w); // joins after the job in progress
    }

    /// Records the name of the thread each run ran on; lives on a 2-worker kernel pool.
    struct Named {
        home: Home,
        ran_on: String,
    }

    impl Job for Named {
        type Request = u32;
        type Outcome = String;
        fn run(&mut self, _request: &mut u32) {
            self.ran_on = std::thread::current().name().unwrap_or("").to_owned();
        }
        fn publish(&mut self, outcome: &mut String) {
            outcome.clone_from(&self.ran_on);
        }
        fn home(&self) -> Home {
            self.home.clone()
        }
    }

    #[test]
    fn a_job_with_a_kernel_pool_runs_on_one_of_its_workers_and_stops_on_drop() {
        let pool = stageact_policy::tune::kernel_pool(2).unwrap();
        assert!(pool.is_some(), "two threads make a pool");
        let job = Named { home: Home::new(pool), ran_on: String::new() };
        let w = Worker::start("worker-test", job, 0, String::new()).unwrap();
        for i in 0..3 {
            assert!(w.submit(|r| *r = i));
            assert!(w.wait(Duration::from_secs(30)));
            let name = w.poll(String::clone).unwrap();
            assert!(name.starts_with("policy-"), "run {i} ran on {name:?}, not on the pool");
        }
        let started = Instant::now();
        drop(w);
        assert!(started.elapsed() < Duration::from_secs(5), "the worker stopped");
        // Without a pool, the worker's own thread.
        let w = Worker::start("worker-test", Named { home: Home::default(), ran_on: String::new() }, 0, String::new())
            .unwrap();
        assert!(w.submit(|r| *r = 0) && w.wait(Duration::from_secs(30)));
        assert_eq!(w.poll(String::clone).as_deref(), Some("worker-test"));
    }

    #[test]
    fn wait_returns_when_the_job_publishes_not_at_the_timeout() {
        let w = worker(Duration::from_millis(10));
        for i in 0..20 {
            assert!(w.submit(|r| *r = i));
            let started = Instant::now();
            assert!(w.wait(Duration::from_secs(30)));
            assert!(started.elapsed() < Duration::from_secs(5));
            assert_eq!(w.poll(|o| o.1), Some(2 * i));
        }
    }
}
