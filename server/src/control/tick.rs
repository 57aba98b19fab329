//! One control tick ([`Loop::step`] — observe, watchdogs, run state, inference hand-off, scheduler,
//! safety filter, command, telemetry), the real-time loop that calls it every period, and the
//! status refresh.

use super::*;

impl Loop {
    pub(super) fn run_realtime(&mut self, stop: &AtomicBool) {
        // `start` checked 0 < hz ≤ 1000.
        let period = Duration::try_from_secs_f64(1.0 / self.cfg.hz).unwrap_or(Duration::from_millis(33));
        let mut next = Instant::now();
        while !stop.load(Ordering::Acquire) {
            let now = Instant::now();
            if now < next {
                std::thread::sleep(next - now);
            }
            let woke = Instant::now();
            let lateness = woke.saturating_duration_since(next);
            if lateness > period {
                // Too late for this slot: skip to the next one instead of bursting.
                let missed = (lateness.as_secs_f64() / period.as_secs_f64()) as u64;
                self.health.overruns += missed;
                next += period * missed as u32;
            }
            self.health.max_lateness_ms = self.health.max_lateness_ms.max(ms(lateness));
            let cpu = cpu_time::ThreadTime::try_now().ok();
            self.step(woke, ms(lateness.min(period)));
            let work = woke.elapsed();
            if let Some(cpu) = cpu.and_then(|c| c.try_elapsed().ok()) {
                self.work_cpu[(self.tick as usize) % WORK_WINDOW] = ms(cpu);
            }
            self.health.tick_ms = ms(work);
            self.health.max_tick_ms = self.health.max_tick_ms.max(ms(work));
            self.work[(self.tick as usize) % WORK_WINDOW] = ms(work);
            next += period;
        }
        // The console is shutting down (a signal, or the handle dropped): a run in progress ends
        // as aborted by `shutdown` — the robot stopped, its end recorded — so that its recording
        // is finished as complete rather than left for crash recovery.
        if self.run.as_ref().is_some_and(|r| r.state.in_progress()) {
            self.abort(Instant::now(), "shutdown", "the console is shutting down".into());
            let until = Instant::now() + Duration::from_millis(500);
            while !self.pending.is_empty() && Instant::now() < until {
                self.retry_control();
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }

    /// The camera frame's age at `now`, the tick's time: the wall clock in real time; in lockstep
    /// the virtual clock, against which lockstep frames are stamped (the wall clock says nothing
    /// there: a slow machine would fault every episode).
    pub(super) fn camera_age(&self, now: Instant) -> Option<Duration> {
        self.camera.as_ref()?.age_at(now)
    }

    /// The last inference's duration in ticks (at least 1): how far ahead to ask for a chunk.
    pub(super) fn latency_ticks(&self) -> usize {
        (self.health.inference_ms * self.cfg.hz / 1000.0).ceil().max(1.0) as usize
    }

    pub(super) fn t(&self, now: Instant) -> f64 {
        now.saturating_duration_since(self.outputs.epoch).as_secs_f64()
    }

    pub(super) fn event(&self, now: Instant, kind: EventKind, previous: Option<Stage>, source: &str, detail: String) {
        let e = Event {
            kind,
            t: self.t(now),
            tick: self.tick,
            run: self.run.as_ref().map(|r| r.id),
            stage: self.run.as_ref().map(|r| r.stage),
            previous,
            source: source.to_owned(),
            detail,
        };
        if e.run.is_some() {
            self.record(Record::Event(e.clone()));
        }
        let _ = self.outputs.events.send(e);
    }

    /// Hands a record to the recorder: without waiting in real time (a full queue drops it,
    /// counted), waiting for room in lockstep.
    pub(super) fn record(&self, r: Record) {
        if let Some(rec) = &self.cfg.recorder {
            self.pacing.record(rec, r);
        }
    }

    /// One control tick at `now`.
    pub(super) fn step(&mut self, now: Instant, lateness_ms: f64) {
        self.tick += 1;
        self.health.ticks += 1;
        for _ in 0..64 {
            match self.rx.try_recv() {
                Ok(input) => self.input(now, input),
                Err(_) => break,
            }
        }
        self.robot.observe(now, &mut self.obs);
        let frame = self.camera.as_ref().and_then(|c| c.latest());
        let camera_age = self.camera_age(now);
        self.watchdogs(now, camera_age);
        self.advance_state(now);

        // In lockstep the recorder has no camera of its own: every new frame goes through its
        // queue, so a run's recording holds each frame a tick saw.
        if self.pacing.records_frames()
            && let Some(f) = &frame
            && self.run.as_ref().is_some_and(|r| r.state.in_progress())
            && self.recorded_frame != Some(f.frame_id)
        {
            self.recorded_frame = Some(f.frame_id);
            self.record(Record::Frame(Arc::clone(f)));
        }

        let mut action_len = 0;
        let mut action = [0.0f32; MAX_ACTION];
        let demonstrating = self.demonstrator.is_some()
            && self
                .run
                .as_ref()
                .is_some_and(|r| r.state == RunState::Running && r.source.kind() == StageSourceKind::Expert);
        if demonstrating && let Some(d) = self.demonstrator.as_mut() {
            let demo = d.act((1.0 / self.cfg.hz) as f32);
            if self.run.as_ref().is_some_and(|r| r.stage != demo.stage) {
                self.change_stage(now, demo.stage, "expert");
            }
            action_len = self.contract.action_dim;
            self.map.fill_action(&demo.label, &mut action[..action_len]);
            let mut cmd = demo.applied;
            match self.safety.apply(&mut cmd) {
                Ok(_) => {
                    self.robot.command(&cmd);
                    self.last_velocity = cmd.velocity;
                }
                Err(e) => self.abort(now, "safety", format!("the demonstrator's action: {e}")),
            }
        } else if let Some(run) = &self.run
            && run.state == RunState::Running
        {
            // The estimate first: a stage it moves an `auto` run to is this tick's policy input.
            self.run_estimator(now, frame.as_ref());
            self.take_inference(now);
            // (Not after the result just taken ended the run: its request would be the next
            // run's first result.)
            if let Some(f) = &frame
                && self.run.as_ref().is_some_and(|r| r.state == RunState::Running)
                && !self.inference.busy()
                && self.scheduler.wants_chunk(self.tick, self.latency_ticks())
            {
                self.map.fill_state(&self.obs, &mut self.qpos);
                let reset = self.run.as_mut().is_some_and(|r| std::mem::take(&mut r.needs_reset));
                let ticket = self.scheduler.ticket(self.tick);
                self.inference.submit(Some(ticket), self.tick, f, &self.qpos, &self.stage_vec, reset);
                if self.pacing.result_now(&self.inference) {
                    self.take_inference(now);
                }
            }
            let label = match (&mut self.demonstrator, &self.run) {
                (Some(d), Some(run)) if self.label_policy_runs => Some(d.label(run.stage, (1.0 / self.cfg.hz) as f32)),
                _ => None,
            };
            match self.scheduler.next(self.tick) {
                Some(a) => {
                    action_len = a.len();
                    match &label {
                        Some(l) => self.map.fill_action(l, &mut action[..action_len]),
                        None => action[..action_len].copy_from_slice(a),
                    }
                    let mut cmd = self.safety.hold();
                    self.map.apply(a, &mut cmd);
                    match self.safety.apply(&mut cmd) {
                        Ok(_) => {
                            self.robot.command(&cmd);
                            self.last_velocity = cmd.velocity;
                        }
                        Err(e) => self.abort(now, "safety", format!("the policy's action: {e}")),
                    }
                }
                None => {
                    self.health.starved += 1;
                    let hold = self.safety.hold();
                    self.robot.command(&hold);
                    self.last_velocity = hold.velocity;
                }
            }
        } else if let Some(run) = &self.run
            && matches!(run.state, RunState::Paused | RunState::Arming)
        {
            let hold = self.safety.hold();
            self.robot.command(&hold);
            self.last_velocity = [0.0; 3];
            // Results arriving while paused are stale by resume; drain them.
            let _ = self.inference.poll();
        } else {
            self.last_velocity = [0.0; 3];
        }

        self.retry_control();
        let active = self.run.as_ref().filter(|r| r.state != RunState::Idle);
        let tick = Tick {
            tick: self.tick,
            t: self.t(now),
            run: active.map(|r| r.id),
            state: active.map_or(RunState::Idle, |r| r.state),
            stage: active.map(|r| r.stage),
            q: self.obs.body_q,
            action,
            action_len,
            frame: frame.as_ref().map(|f| f.frame_id),
            velocity: self.last_velocity,
            inference_ms: self.health.inference_ms,
            lateness_ms,
            estimate: active.and(self.estimate),
            suggestion: active.and_then(|r| r.source.suggestion()),
        };
        if self.cfg.recorder.is_some() {
            if active.is_some_and(|r| r.state.in_progress()) {
                self.map.fill_state(&self.obs, &mut self.qpos);
                let mut state = [0.0f32; MAX_ACTION];
                let n = self.qpos.len().min(MAX_ACTION);
                state[..n].copy_from_slice(&self.qpos[..n]);
                self.record(Record::Tick(TickRecord {
                    tick,
                    state,
                    state_len: n,
                    dq: self.obs.body_dq,
                    tau: self.obs.body_tau,
                    hand_q: self.obs.hand_q,
                    oracle: self.sim.as_ref().and_then(|s| s.oracle()),
                }));
            }
            if let Some(fault) = self.cfg.recorder.as_ref().and_then(RecorderTx::take_fault) {
                self.event(now, EventKind::RecordingFault, None, "recorder", fault);
            }
        }
        let _ = self.outputs.ticks.send(tick);
        if self.tick.is_multiple_of((self.cfg.hz / 5.0).round().max(1.0) as u64) {
            self.publish_status(now, camera_age);
        }
    }

    pub(super) fn publish_status(&mut self, now: Instant, camera_age: Option<Duration>) {
        let n = (self.tick as usize).min(WORK_WINDOW);
        if n > 0 {
            (self.health.tick_p50_ms, self.health.tick_p99_ms) = p50_p99(&self.work[..n], &mut self.work_sorted[..n]);
            (self.health.tick_cpu_p50_ms, self.health.tick_cpu_p99_ms) =
                p50_p99(&self.work_cpu[..n], &mut self.work_sorted[..n]);
        }
        let stats = self.scheduler.stats();
        self.health.chunks_refused = stats.chunks_stale + stats.chunks_other_stage;
        self.health.inputs_dropped = self.outputs.inputs_dropped.load(Ordering::Relaxed);
        let run = self.run.as_ref().map(|r| RunStatus {
            id: r.id,
            state: r.state,
            stage: r.stage,
            elapsed_s: r.ended.unwrap_or(now).saturating_duration_since(r.started).as_secs_f64(),
            stage_source: r.source.kind(),
            end: r.end.clone(),
            outcome: r.outcome.clone(),
            episode_seed: r.episode_seed,
            truth: r.truth.clone().or_else(|| r.state.in_progress().then(|| self.sim.as_ref()?.truth()).flatten()),
        });
        let frame = self.camera.as_ref().and_then(|c| c.latest());
        let streams = StreamHealth {
            lowstate_age_ms: self.obs.lowstate_age.map(ms),
            camera_age_ms: camera_age.map(ms),
            camera_size: frame.as_ref().map(|f| [f.width, f.height]),
            camera_source_size: frame.as_ref().map(|f| [f.source_size.0, f.source_size.1]),
            arm_phase: self.obs.arm_phase,
            arm_weight: self.obs.arm_weight,
            fsm_id: self.obs.fsm.map(|f| f.0),
            fsm_mode: self.obs.fsm.map(|f| f.1),
            sport_state_age_ms: self.obs.sport_state_age.map(ms),
            locomotion_refusal: crate::bridge::locomotion_refusal(&self.obs, LOCOMOTION_STATE_TIMEOUT),
        };
        // Never wait for a reader: skip this refresh if the snapshot is being copied.
        if let Ok(mut s) = self.outputs.status.try_lock() {
            s.run = run;
            s.holder.clone_from(&self.holder);
            s.control_loop = self.health;
            s.streams = streams;
            s.bridge = self.robot.stats();
            if let Some(r) = self.cfg.recorder.as_ref().and_then(RecorderTx::status) {
                s.recorder = Some(r);
            }
        }
    }

    /// One running tick's torques to the estimator, a new estimate asked for when it is free (in
    /// lockstep waited for), and the newest finished one taken.
    pub(super) fn run_estimator(&mut self, now: Instant, frame: Option<&Arc<crate::camera::CameraFrame>>) {
        let Some(est) = self.estimation.as_mut() else { return };
        est.push_effort(&self.obs);
        if let Some(f) = frame
            && est.submit(self.tick, f, &self.obs)
        {
            let _ = self.pacing.estimate_now(est);
        }
        let Some(result) = est.poll() else { return };
        let Some(run) = self.run.as_mut() else { return };
        match result {
            // An estimate of an earlier run's observation says nothing about this one.
            Ok(e) if e.tick < run.first_tick => {}
            Ok(e) => {
                self.health.estimator_ms = ms(e.elapsed);
                self.estimate = Some(e.probs);
                let rejected = run.source.rejected_estimates();
                let moved = run.source.on_estimate(&e.probs);
                self.health.estimator_errors += run.source.rejected_estimates() - rejected;
                match moved {
                    Some(EstimateMove::Stage(s)) => self.change_stage(now, s, "estimator"),
                    Some(EstimateMove::Suggestion(s)) => {
                        let detail = format!("{s} (p {:.2})", e.probs[s.index()]);
                        self.event(now, EventKind::Suggestion, None, "estimator", detail);
                    }
                    None => {}
                }
            }
            Err(msg) if run.source.kind().needs_estimator() => {
                self.fault(now, format!("the stage estimator failed: {msg}"));
            }
            Err(_) => self.health.estimator_errors += 1,
        }
    }

    pub(super) fn take_inference(&mut self, now: Instant) {
        let Some(o) = self.inference.poll() else { return };
        self.health.inference_ms = ms(o.elapsed);
        // A result of an earlier run's observation (in flight when it ended) says nothing about
        // this one: neither its chunk nor its error is this run's.
        if self.run.as_ref().is_some_and(|r| o.tick < r.first_tick) {
            self.health.stale_results_dropped += 1;
            return;
        }
        match &o.error {
            Some((msg, true)) => {
                let msg = msg.clone();
                self.abort(now, "safety", format!("the model's output: {msg}"));
            }
            Some((msg, false)) => {
                let msg = msg.clone();
                self.fault(now, format!("inference failed: {msg}"));
            }
            None => {
                // Refused chunks are counted by the scheduler (`chunks_refused` in the status).
                if let Some(ticket) = o.ticket {
                    let result = match self.scheduler.insert(&o.chunk, ticket, self.tick) {
                        stageact_policy::Inserted::Accepted { .. } => "used",
                        stageact_policy::Inserted::Stale => "stale",
                        stageact_policy::Inserted::OtherStage => "other_stage",
                    };
                    if self.cfg.recorder.is_some() {
                        let inference_ms = ms(o.elapsed);
                        let t = self.t(now);
                        self.record(Record::Chunk {
                            tick: self.tick,
                            t,
                            obs_tick: ticket.obs_tick,
                            inference_ms,
                            result,
                        });
                    }
                }
            }
        }
    }
}
