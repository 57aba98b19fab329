//! The server's side of the loop: [`start`] puts the loop on its `control` thread, and the
//! [`ControlHandle`] sends it [`Input`]s (bounded, never waiting), aborts from the caller's thread
//! and shuts it down; [`CommandError`] is the command path's one error.

use super::*;

/// One client input for the loop.
#[derive(Debug)]
pub enum Input {
    /// A protocol message.
    Message {
        /// Who sent it.
        client: ClientId,
        /// Their display name.
        name: String,
        /// The message.
        msg: ClientMessage,
        /// Where to say whether it was accepted.
        reply: Option<oneshot::Sender<Result<(), String>>>,
    },
    /// A client went away (its lease, if any, is released).
    Disconnected(ClientId),
    /// `select_model` with the model already loaded (loading takes longer than a tick, so the
    /// server does it first): swapped in if `client` holds the lease and no run is in progress.
    SwapModel {
        /// Who asked.
        client: ClientId,
        /// Their display name.
        name: String,
        /// The model, loaded.
        model: Box<crate::catalog::Loaded>,
        /// Where to say whether it was swapped in.
        reply: Option<oneshot::Sender<Result<(), String>>>,
    },
}

/// Why a client message did not take effect: the one error of the command path, for the
/// WebSocket's `error` replies and REST's status codes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    /// The loop's bounded input queue is full (a burst beyond what the loop drains per tick).
    #[error("the control loop's input queue is full; try again")]
    QueueFull,
    /// The loop has stopped (the console is shutting down).
    #[error("the control loop has stopped")]
    Stopped,
    /// The loop did not answer in time.
    #[error("the control loop did not answer within 1 s")]
    Timeout,
    /// The loop refused the message, with its reason (not the holder, no fresh state, …).
    #[error("{0}")]
    Refused(String),
}

impl CommandError {
    /// The HTTP status a REST caller gets: 503 (queue full, loop stopped: try again later), 504
    /// (no answer in time), 409 (refused, with the reason).
    pub fn http_status(&self) -> u16 {
        match self {
            CommandError::QueueFull | CommandError::Stopped => 503,
            CommandError::Timeout => 504,
            CommandError::Refused(_) => 409,
        }
    }
}

/// The handle the server holds.
pub struct ControlHandle {
    tx: SyncSender<Input>,
    robot: Arc<dyn Robot>,
    outputs: Arc<Outputs>,
    stop: Arc<AtomicBool>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

impl std::fmt::Debug for ControlHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlHandle").finish_non_exhaustive()
    }
}

impl ControlHandle {
    /// Hands an input to the loop without waiting; a full queue refuses it (counted).
    pub fn send(&self, input: Input) -> Result<(), CommandError> {
        match self.tx.try_send(input) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.outputs.inputs_dropped.fetch_add(1, Ordering::Relaxed);
                Err(CommandError::QueueFull)
            }
            Err(TrySendError::Disconnected(_)) => Err(CommandError::Stopped),
        }
    }

    /// Abort from any client: stops the robot at once from this thread (non-blocking: velocity 0 +
    /// StopMove, arms hold their measured position), then lets the loop end the run.
    pub fn abort(&self, client: ClientId, name: &str) -> Result<(), CommandError> {
        self.robot.stop();
        self.send(Input::Message { client, name: name.to_owned(), msg: ClientMessage::Abort, reply: None })
    }

    /// The outputs.
    pub fn outputs(&self) -> &Arc<Outputs> {
        &self.outputs
    }
}

impl ControlHandle {
    /// Stops the loop and waits for it: a run in progress ends as aborted by `shutdown`, its end
    /// handed to the recorder; the robot is stopped. Idempotent; dropping the handle does it too.
    pub fn shutdown(&self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = lock(&self.thread).take() {
            let _ = t.join();
        }
        self.robot.stop();
    }
}

impl Drop for ControlHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Starts the control loop on its `control` thread.
pub fn start(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
) -> Result<ControlHandle, String> {
    let (mut l, tx, outputs) = build(cfg, policy, Arc::clone(&robot), camera, sim, Pacing::RealTime)?;
    let stop = Arc::new(AtomicBool::new(false));
    let thread = {
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("control".into())
            .spawn(move || l.run_realtime(&stop))
            .map_err(|e| format!("starting the control thread: {e}"))?
    };
    Ok(ControlHandle { tx, robot, outputs, stop, thread: Mutex::new(Some(thread)) })
}
