//! Client inputs: lease rules and every v1 command (start, prompt, pause/resume, abort, mark,
//! release, select_model), each answered with `Ok` or the reason it was refused.

use super::*;

impl Loop {
    pub(super) fn input(&mut self, now: Instant, input: Input) {
        match input {
            Input::Disconnected(client) => {
                if self.holder.as_ref().is_some_and(|h| h.0 == client) {
                    let name = self.holder.take().map(|h| h.1).unwrap_or_default();
                    self.event(
                        now,
                        EventKind::Control,
                        None,
                        "server",
                        format!("{name} disconnected; control released"),
                    );
                }
            }
            Input::Message { client, name, msg, reply } => {
                let result = self.message(now, client, &name, msg);
                if let Some(reply) = reply {
                    let _ = reply.send(result);
                }
            }
            Input::SwapModel { client, name, model, reply } => {
                let result = self.swap_model(now, client, &name, *model);
                if let Some(reply) = reply {
                    let _ = reply.send(result);
                }
            }
        }
    }

    /// Switches to `model` (already loaded) if `client` holds the lease, no run is in progress and
    /// the model fits this loop (its rate, its action layout, the simulator's camera). The old
    /// inference thread is stopped and a new one started; the buffers sized by the contract are
    /// made again (once, here, never in a tick).
    pub(super) fn swap_model(
        &mut self,
        now: Instant,
        client: ClientId,
        who: &str,
        model: crate::catalog::Loaded,
    ) -> Result<(), String> {
        let holds = self.holder.as_ref().is_some_and(|h| h.0 == client);
        if !holds {
            return Err(match &self.holder {
                Some((_, h)) => format!("select_model: {h} holds control; send take_control first"),
                None => "select_model: acquire control first (acquire_control)".into(),
            });
        }
        if let Some(r) = self.run.as_ref().filter(|r| r.state.in_progress()) {
            return Err(format!("select_model: run {} is {:?}; switch models when it has finished", r.id, r.state));
        }
        let crate::catalog::Loaded { name, policy, info } = model;
        let contract = policy.contract().clone();
        if (contract.control_hz - self.cfg.hz).abs() > 1e-6 {
            return Err(format!(
                "select_model {name}: trained at {} Hz, and this loop runs at {} Hz",
                contract.control_hz, self.cfg.hz
            ));
        }
        if contract.action_dim > MAX_ACTION {
            return Err(format!(
                "select_model {name}: action_dim {}: at most {MAX_ACTION} supported",
                contract.action_dim
            ));
        }
        if self.sim.is_some()
            && let Some(why) = crate::camera::simulator_refusal(&contract.image.views)
        {
            return Err(format!("select_model {name}: {why}"));
        }
        let map = ActionMap::new(&contract).map_err(|e| format!("select_model {name}: {e}"))?;
        let scheduler = ActionScheduler::new(
            LoopConfig::for_contract(&contract).scheduler,
            contract.chunk_size,
            contract.action_dim,
        )
        .map_err(|e| format!("select_model {name}: {e}"))?;
        let path = policy.path().display().to_string();
        let inference = Inference::start(policy).map_err(|e| format!("select_model {name}: {e}"))?;
        // The old thread finishes what it is computing (if anything) and stops.
        self.inference = inference;
        self.map = map;
        self.scheduler = scheduler;
        self.qpos = vec![0.0; contract.state_dim];
        self.stage_vec = vec![0.0; contract.num_stages];
        let version = self.outputs.model().version + 1;
        *lock(&self.outputs.model) =
            Arc::new(CurrentModel { name: name.clone(), path, contract: contract.clone(), version });
        self.contract = contract;
        self.model_info = Some(info);
        let stages = if self.contract.num_stages > 0 {
            format!("takes the stage ({} stages)", self.contract.num_stages)
        } else {
            "a baseline without a stage input".to_owned()
        };
        self.event(now, EventKind::ModelChanged, None, &format!("operator:{who}"), format!("model {name}: {stages}"));
        Ok(())
    }

    pub(super) fn message(
        &mut self,
        now: Instant,
        client: ClientId,
        name: &str,
        msg: ClientMessage,
    ) -> Result<(), String> {
        let holds = self.holder.as_ref().is_some_and(|h| h.0 == client);
        if msg.needs_lease() && !holds {
            return Err(match &self.holder {
                Some((_, who)) => format!("{}: {who} holds control; send take_control first", msg.kind()),
                None => format!("{}: acquire control first (acquire_control)", msg.kind()),
            });
        }
        let by = format!("operator:{name}");
        match msg {
            ClientMessage::AcquireControl => match &self.holder {
                Some((id, _)) if *id == client => Ok(()),
                Some((_, who)) => Err(format!("acquire_control: {who} holds control; take_control takes it")),
                None => {
                    self.holder = Some((client, name.to_owned()));
                    self.heartbeat = now;
                    self.event(now, EventKind::Control, None, &by, format!("{name} acquired control"));
                    Ok(())
                }
            },
            ClientMessage::TakeControl => {
                let from = self.holder.replace((client, name.to_owned())).map(|h| h.1);
                self.heartbeat = now;
                let detail = match from {
                    Some(f) if f != name => format!("{name} took control from {f}"),
                    _ => format!("{name} took control"),
                };
                self.event(now, EventKind::Control, None, &by, detail);
                Ok(())
            }
            ClientMessage::ReleaseControl => {
                if holds {
                    self.holder = None;
                    self.event(now, EventKind::Control, None, &by, format!("{name} released control"));
                }
                Ok(())
            }
            ClientMessage::Heartbeat => {
                if holds {
                    self.heartbeat = now;
                }
                Ok(())
            }
            ClientMessage::Abort => {
                self.robot.stop();
                match &self.run {
                    Some(r) if r.state.in_progress() => {
                        self.abort(now, &by, format!("aborted by {name}"));
                    }
                    _ => {}
                }
                Ok(())
            }
            ClientMessage::Start { stage_source, sequence, stage, advance, seed, episode_seed, door } => {
                let recorded_sequence = sequence.clone();
                if let Some(r) = &self.run
                    && !matches!(r.state, RunState::Idle | RunState::Finished)
                {
                    return Err(format!("start: a run is {:?}; abort or finish it first", r.state));
                }
                let source = StageSource::new(stage_source, sequence, stage, advance, seed, self.sim.is_some())
                    .map_err(|e| format!("start: {e}"))?;
                if self.sim.is_none() && (episode_seed.is_some() || door.is_some()) {
                    return Err("start: episode_seed and door choose a simulated episode; this console drives a \
                                robot, whose door is the one in front of it"
                        .into());
                }
                if stage_source.needs_estimator() && self.estimation.is_none() {
                    return Err(format!(
                        "start: stage_source {}: this console has no stage estimator (serve --estimator FILE)",
                        format!("{stage_source:?}").to_lowercase()
                    ));
                }
                if stage_source == StageSourceKind::Expert && self.demonstrator.is_none() {
                    return Err(
                        "start: stage_source expert: this console has no demonstrator (stageact demos has)".into()
                    );
                }
                // Refuse rather than start and fault at once.
                if let Some(reason) = self.stale_stream(self.camera_age(now)) {
                    return Err(format!("start: {reason}; is the robot connected?"));
                }
                if let Some(reason) = self.camera_mismatch() {
                    return Err(format!("start: {reason}"));
                }
                let id = self.next_run_id;
                // In the simulator every run is a fresh episode (the k-th run of this loop gets seed
                // base + k − 1); it engages once the new state is in.
                let episode_seed = self
                    .sim
                    .as_ref()
                    .map(|o| episode_seed.unwrap_or_else(|| o.base_seed() + (id - self.cfg.first_run_id.max(1))));
                if let (Some(sim), Some(seed)) = (&self.sim, episode_seed) {
                    // The new episode puts the robot back at its start: arms still held at the
                    // last run's pose would be pulled back there (engage then starts afresh).
                    self.robot.release_now();
                    sim.reset(seed, door);
                    if let Some(d) = self.demonstrator.as_mut() {
                        d.reset(seed);
                    }
                }
                // The new episode's oracle is not known yet: an oracle run starts in `stage` (S1).
                let first = source.initial(stage, None);
                if episode_seed.is_none() {
                    self.robot.engage().map_err(|e| format!("start: {e}"))?;
                    let hold = hold_measured(&self.obs);
                    self.safety.reset(hold);
                }
                self.scheduler.reset();
                if let Some(e) = self.estimation.as_mut() {
                    e.reset();
                }
                self.estimate = None;
                self.heartbeat = now;
                self.next_run_id += 1;
                self.run = Some(ActiveRun {
                    id,
                    state: RunState::Arming,
                    stage: first,
                    source,
                    started: now,
                    first_tick: self.tick,
                    ended: None,
                    end: None,
                    outcome: None,
                    arming_since: now,
                    needs_reset: true,
                    engage_pending: episode_seed.is_some(),
                    episode_seed,
                    truth: None,
                });
                self.set_stage_vec(first);
                let detail = match episode_seed {
                    Some(seed) if door.is_some() => {
                        format!("stage source {stage_source:?}, simulator episode seed {seed}, door {door:?}")
                    }
                    Some(seed) => format!("stage source {stage_source:?}, simulator episode seed {seed}"),
                    None => format!("stage source {stage_source:?}"),
                };
                if self.cfg.recorder.is_some() {
                    let t = self.t(now);
                    self.send_control(Record::Start(Box::new(RunStart {
                        id,
                        stage_source,
                        sequence: recorded_sequence,
                        episode_seed,
                        epoch: self.outputs.epoch,
                        epoch_unix: self.outputs.epoch_unix,
                        t,
                        model: self.model_info.clone(),
                    })));
                }
                self.event(now, EventKind::RunStarted, None, &by, detail);
                Ok(())
            }
            ClientMessage::PromptStage { stage } => {
                let run = self.active("prompt_stage")?;
                // A `suggest` run: the prompt answers a pending suggestion (the same stage) or
                // overrides it.
                let detail = match run.source.suggestion() {
                    Some(s) if run.source.kind() == StageSourceKind::Suggest && s != run.stage => {
                        if s == stage {
                            "accepted".to_owned()
                        } else {
                            format!("override (suggested {s})")
                        }
                    }
                    _ => String::new(),
                };
                run.source.prompted(stage);
                self.change_stage_with(now, stage, &by, detail);
                Ok(())
            }
            ClientMessage::AcceptSuggestion => {
                let run = self.active("accept_suggestion")?;
                if run.source.kind() != StageSourceKind::Suggest {
                    return Err(format!(
                        "accept_suggestion: the run's stage source is {:?}; only suggest runs have suggestions",
                        run.source.kind()
                    ));
                }
                let current = run.stage;
                let Some(s) = run.source.suggestion().filter(|s| *s != current) else {
                    return Err(format!("accept_suggestion: nothing to accept (the estimate agrees with {current})"));
                };
                run.source.prompted(s);
                self.change_stage_with(now, s, &by, "accepted".into());
                Ok(())
            }
            ClientMessage::NextStage => {
                let run = self.active("next_stage")?;
                let current = run.stage;
                let next =
                    run.source.next(current).ok_or_else(|| format!("next_stage: {current} is the last stage"))?;
                self.change_stage(now, next, &by);
                Ok(())
            }
            ClientMessage::Pause => {
                let run = self.active("pause")?;
                if run.state == RunState::Running {
                    run.state = RunState::Paused;
                    self.event(now, EventKind::Pause, None, &by, String::new());
                }
                Ok(())
            }
            ClientMessage::Resume => {
                let run = self.active("resume")?;
                if run.state == RunState::Paused {
                    run.state = RunState::Running;
                    self.heartbeat = now;
                    // Predictions made before the pause are for ticks that have passed.
                    self.scheduler.reset();
                    self.event(now, EventKind::Resume, None, &by, String::new());
                }
                Ok(())
            }
            ClientMessage::MarkOutcome { success, failed_stage, note } => {
                let Some(run) = self.run.as_mut() else { return Err("mark_outcome: no run to mark".into()) };
                if run.state == RunState::Idle {
                    return Err("mark_outcome: no run to mark".into());
                }
                let outcome = Outcome { success, failed_stage, note, by: name.to_owned() };
                let detail = outcome.detail();
                run.outcome = Some(outcome);
                if run.state.in_progress() {
                    self.finish(now, RunEnd::Marked { success, failed_stage }, EventKind::Outcome, &by, detail);
                } else {
                    run.truth = self.sim.as_ref().and_then(|o| o.truth()).or(run.truth.take());
                    let mark = run.outcome.clone().map(|outcome| Record::Outcome {
                        id: run.id,
                        outcome,
                        truth: run.truth.clone(),
                    });
                    if let Some(r) = mark.filter(|_| self.cfg.recorder.is_some()) {
                        self.send_control(r);
                    }
                    self.event(now, EventKind::Outcome, None, &by, detail);
                }
                Ok(())
            }
            // The server asks first whether a switch is allowed now (the lease was checked
            // above), then loads the model and hands it over as `Input::SwapModel`.
            ClientMessage::SelectModel { .. } => match self.run.as_ref().filter(|r| r.state.in_progress()) {
                Some(r) => {
                    Err(format!("select_model: run {} is {:?}; switch models when it has finished", r.id, r.state))
                }
                None => Ok(()),
            },
            ClientMessage::Release => {
                let Some(run) = self.run.as_mut() else { return Err("release: no run".into()) };
                if run.state != RunState::Finished {
                    return Err(format!("release: the run is {:?}; it must be finished", run.state));
                }
                run.state = RunState::Releasing;
                self.robot.release();
                Ok(())
            }
        }
    }

    pub(super) fn active(&mut self, what: &str) -> Result<&mut ActiveRun, String> {
        match self.run.as_mut() {
            Some(r) if r.state.in_progress() => Ok(r),
            Some(r) => Err(format!("{what}: the run is {:?}", r.state)),
            None => Err(format!("{what}: no run; start one first")),
        }
    }
}
