//! The console's log of what happened: every control event — run started and finished, stage
//! change, pause, resume, abort, fault, outcome, lease change, arms released, recording fault —
//! as one log line with its run, tick, stage, source and detail. Its own thread writes them, never
//! the control thread (a log write may block on a full pipe), and it outlives the async runtime:
//! the events of the shutdown path (the run aborted because the console is stopping) are logged
//! too. Faults, aborts and recording faults are `warn`, the rest `info`; events it fell behind on
//! are counted in one `warn` line.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use tokio::sync::broadcast;
use tokio::sync::broadcast::error::TryRecvError;

use crate::protocol::{Event, EventKind};

/// The logging thread; dropping it logs what is still queued, then stops it.
#[derive(Debug)]
pub struct EventLog {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl EventLog {
    /// Starts logging every event from `events` on a thread named `event-log`.
    pub fn start(mut events: broadcast::Receiver<Event>) -> std::io::Result<EventLog> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let thread = std::thread::Builder::new().name("event-log".into()).spawn(move || {
            loop {
                match events.try_recv() {
                    Ok(e) => log_event(&e),
                    Err(TryRecvError::Lagged(n)) => {
                        tracing::warn!(missed = n, "the event log fell behind: {n} events not logged");
                    }
                    Err(TryRecvError::Closed) => return,
                    Err(TryRecvError::Empty) if flag.load(Ordering::Acquire) => return,
                    Err(TryRecvError::Empty) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        })?;
        Ok(EventLog { stop, thread: Some(thread) })
    }
}

impl Drop for EventLog {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One event as one log line.
pub fn log_event(e: &Event) {
    let kind = serde_json::to_value(e.kind).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default();
    let stage = e.stage.map(|s| s.to_string());
    let previous = e.previous.map(|s| s.to_string());
    macro_rules! line {
        ($level:ident) => {
            tracing::$level!(
                event = %kind,
                run = e.run,
                tick = e.tick,
                stage = stage.as_deref(),
                previous = previous.as_deref(),
                source = %e.source,
                "{kind}{}{}",
                e.run.map(|r| format!(" (run {r})")).unwrap_or_default(),
                if e.detail.is_empty() { String::new() } else { format!(": {}", e.detail) },
            )
        };
    }
    match e.kind {
        EventKind::Abort | EventKind::Fault | EventKind::RecordingFault => line!(warn),
        _ => line!(info),
    }
}
