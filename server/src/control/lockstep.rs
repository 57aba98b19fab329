//! The loop driven tick by tick on a virtual clock ([`Lockstep`]), for `stageact eval`, the
//! demonstrations and deterministic tests: the same loop code as the real-time thread.

use super::*;

/// The control loop driven tick by tick on the caller's thread, on a virtual clock: each
/// [`step`](Lockstep::step) is one control period later, and a chunk the scheduler asks for is
/// computed before the tick goes on (so the run does not depend on how fast the machine is).
/// For `stageact eval` and tests; the loop's logic — stage sources, scheduler, safety filter,
/// watchdogs, events — is the same code the real-time thread runs. The driver holds the lease and
/// the heartbeat watchdog is kept satisfied, unless a test plays operators itself
/// ([`message_from`](Lockstep::message_from), [`keep_heartbeat`](Lockstep::keep_heartbeat)).
pub struct Lockstep {
    l: Loop,
    now: Instant,
    period: Duration,
    heartbeat: bool,
}

impl std::fmt::Debug for Lockstep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lockstep").field("tick", &self.l.tick).finish_non_exhaustive()
    }
}

/// The client id lockstep messages come from.
pub const LOCKSTEP_CLIENT: ClientId = u64::MAX;

/// Builds a [`Lockstep`] loop.
pub fn lockstep(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
) -> Result<Lockstep, String> {
    let period = Duration::try_from_secs_f64(1.0 / cfg.hz).map_err(|e| format!("control rate: {e}"))?;
    let (mut l, _tx, outputs) = build(cfg, policy, robot, camera, sim, Pacing::Lockstep)?;
    l.holder = Some((LOCKSTEP_CLIENT, "eval".into()));
    Ok(Lockstep { l, now: outputs.epoch, period, heartbeat: true })
}

/// [`lockstep`] with a demonstrator for runs whose stage source is `expert`.
pub fn lockstep_with_demonstrator(
    cfg: LoopConfig,
    policy: Policy,
    robot: Arc<dyn Robot>,
    camera: Option<Arc<CameraFeed>>,
    sim: Option<BoxedSimHooks>,
    demonstrator: Box<dyn Demonstrator>,
) -> Result<Lockstep, String> {
    let mut l = lockstep(cfg, policy, robot, camera, sim)?;
    l.l.demonstrator = Some(demonstrator);
    Ok(l)
}

impl Lockstep {
    /// Runs the policy drives record the demonstrator's label for each tick as the action (the
    /// policy's action is still what the robot is sent): DAgger data, the expert's correction of
    /// the states the policy itself visits, the demonstrator told the run's stage every tick. For a
    /// loop built by [`lockstep_with_demonstrator`].
    pub fn labelling_policy_runs(mut self) -> Lockstep {
        self.l.label_policy_runs = true;
        self
    }

    /// One control tick, one period after the last.
    pub fn step(&mut self) {
        self.now += self.period;
        if self.heartbeat {
            self.l.heartbeat = self.now;
        }
        self.l.step(self.now, 0.0);
    }

    /// A message from client `client` called `name`, as the server hands it to the loop (the
    /// lease rules apply: [`message`](Lockstep::message) is the driver's own, which holds it).
    pub fn message_from(&mut self, client: ClientId, name: &str, msg: ClientMessage) -> Result<(), String> {
        let now = self.now;
        self.l.message(now, client, name, msg)
    }

    /// Any other input (e.g. a client's disconnection), handled now.
    pub fn input(&mut self, input: Input) {
        let now = self.now;
        self.l.input(now, input);
    }

    /// Whether [`step`](Lockstep::step) keeps the lease's heartbeat fresh (on by default; off, the
    /// holder must send `heartbeat` messages as a real client does).
    pub fn keep_heartbeat(&mut self, on: bool) {
        self.heartbeat = on;
    }

    /// A client message from the driver (which holds the lease).
    pub fn message(&mut self, msg: ClientMessage) -> Result<(), String> {
        let now = self.now;
        self.l.message(now, LOCKSTEP_CLIENT, "eval", msg)
    }

    /// The status now.
    pub fn status(&mut self) -> Status {
        let camera_age = self.l.camera_age(self.now);
        self.l.publish_status(self.now, camera_age);
        status(&self.l.outputs)
    }

    /// The outputs (subscribe to ticks and events before stepping).
    pub fn outputs(&self) -> &Arc<Outputs> {
        &self.l.outputs
    }

    /// Virtual seconds since the loop's epoch.
    pub fn time(&self) -> f64 {
        self.l.t(self.now)
    }

    /// The virtual clock's present, as the instant the loop stamps this tick with (a frame
    /// published for the next tick is received at this time).
    pub fn now(&self) -> Instant {
        self.now
    }
}
