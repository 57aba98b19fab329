//! The run's life outside the tick's main line: the stream watchdogs and their reasons, the state
//! machine's timed steps (arming → running, finished → releasing → idle), stage changes, and how a
//! run ends (finish, abort, fault); control records retried when the recorder's queue is full.

use super::*;

impl Loop {
    /// Why the robot state or the camera is too old to act on, if one is: what the watchdogs
    /// fault a run for and what `start` refuses for.
    pub(super) fn stale_stream(&self, camera_age: Option<Duration>) -> Option<String> {
        let s = self.cfg.safety;
        match self.obs.lowstate_age {
            None => return Some("no robot state".into()),
            Some(a) if a > s.state_timeout => {
                return Some(format!("robot state is {:.0} ms old (limit {:.0} ms)", ms(a), ms(s.state_timeout)));
            }
            _ => {}
        }
        if let Some(why) = crate::bridge::locomotion_refusal(&self.obs, LOCOMOTION_STATE_TIMEOUT) {
            return Some(why);
        }
        let camera = self.camera.as_ref()?;
        match camera_age {
            None => Some(format!("no camera frame ({})", camera.name())),
            Some(a) if a > s.camera_timeout => Some(format!(
                "camera frame is {:.0} ms old (limit {:.0} ms, {})",
                ms(a),
                ms(s.camera_timeout),
                camera.name()
            )),
            _ => None,
        }
    }

    /// Why the camera's frames cannot feed this model, if they cannot: a model that takes the
    /// eyes of a binocular head (`stageact.image.views`) needs frames wider than 2:1.
    pub(super) fn camera_mismatch(&self) -> Option<String> {
        let views = &self.contract.image.views;
        if !views.iter().any(|v| v.is_eye()) {
            return None;
        }
        let frame = self.camera.as_ref()?.latest()?;
        (frame.width <= 2 * frame.height).then(|| {
            format!(
                "the model takes the eyes of a binocular head camera (stageact.image.views {:?}), but the camera's head \
                 image is {}x{} (of a {}x{} frame), not wider than 2:1: check --camera and --head-columns",
                views.iter().map(|v| v.name()).collect::<Vec<_>>(),
                frame.width,
                frame.height,
                frame.source_size.0,
                frame.source_size.1
            )
        })
    }

    pub(super) fn watchdogs(&mut self, now: Instant, camera_age: Option<Duration>) {
        let remote_stop = self.obs.remote_stops != self.remote_stops_seen;
        self.remote_stops_seen = self.obs.remote_stops;
        let velocity_refused = self.obs.velocity_refusals != self.velocity_refusals_seen;
        self.velocity_refusals_seen = self.obs.velocity_refusals;
        let Some(state) = self.run.as_ref().map(|r| r.state) else { return };
        if !state.in_progress() {
            return;
        }
        if remote_stop {
            // The bridge has already stopped the robot from its state callback.
            return self.abort(now, "remote", "L2+B pressed on the Unitree remote".into());
        }
        if velocity_refused {
            let code = self.obs.velocity_refused.map_or("?".to_owned(), |c| c.to_string());
            return self.fault(
                now,
                format!("the robot refused a SetVelocity (status {code}): the locomotion controller is not following"),
            );
        }
        if let Some(reason) = self.stale_stream(camera_age) {
            return self.fault(now, reason);
        }
        let s = self.cfg.safety;
        if state == RunState::Running && now.saturating_duration_since(self.heartbeat) > s.heartbeat_timeout {
            let who = self.holder.as_ref().map_or("nobody holds control".to_owned(), |h| format!("{} ({})", h.1, h.0));
            if let Some(r) = self.run.as_mut() {
                r.state = RunState::Paused;
            }
            self.event(now, EventKind::Pause, None, "watchdog", format!("operator heartbeat lost: {who}"));
        }
    }

    pub(super) fn advance_state(&mut self, now: Instant) {
        let oracle = self.sim.as_ref().and_then(|o| o.oracle());
        let Some(run) = self.run.as_mut() else { return };
        match run.state {
            RunState::Arming
                if run.engage_pending && now.saturating_duration_since(run.arming_since) >= RESET_SETTLE =>
            {
                run.engage_pending = false;
                match self.robot.engage() {
                    Ok(()) => {
                        let hold = hold_measured(&self.obs);
                        self.safety.reset(hold);
                    }
                    Err(e) => self.fault(now, format!("engaging after the episode reset: {e}")),
                }
            }
            // Still waiting for the new episode's state.
            RunState::Arming if run.engage_pending => {}
            RunState::Arming => {
                if self.obs.arm_phase == ArmPhase::Engaged {
                    run.state = RunState::Running;
                    let stage = run.stage;
                    self.scheduler.reset();
                    self.set_stage_vec(stage);
                } else if now.saturating_duration_since(run.arming_since) > self.cfg.safety.arming_timeout {
                    self.fault(now, format!("arming: weight not at 1 after {:?}", self.cfg.safety.arming_timeout));
                }
            }
            RunState::Running => {
                let current = run.stage;
                if let Some((stage, source)) = run.source.on_tick(self.tick, current, oracle) {
                    self.change_stage(now, stage, source);
                }
            }
            RunState::Releasing if self.obs.arm_phase == ArmPhase::Released => {
                run.state = RunState::Idle;
                self.event(now, EventKind::Released, None, "bridge", "arms back with Unitree's controller".into());
            }
            _ => {}
        }
    }

    /// Hands a run start, end or mark to the recorder; kept and retried if its queue is full.
    pub(super) fn send_control(&mut self, r: Record) {
        let Some(rec) = &self.cfg.recorder else { return };
        self.pacing.record_control(rec, r, &mut self.pending);
    }

    pub(super) fn retry_control(&mut self) {
        let Some(rec) = &self.cfg.recorder else { return };
        while let Some(r) = self.pending.pop_front() {
            if let Some(r) = rec.try_send(r) {
                self.pending.push_front(r);
                break;
            }
        }
    }

    pub(super) fn set_stage_vec(&mut self, stage: Stage) {
        let i = self.contract.stage_names.iter().position(|n| n == stage.name()).unwrap_or(stage.index());
        if self.contract.num_stages > 0 {
            self.contract.one_hot(i.min(self.contract.num_stages - 1), &mut self.stage_vec);
        }
    }

    pub(super) fn change_stage(&mut self, now: Instant, stage: Stage, source: &str) {
        self.change_stage_with(now, stage, source, String::new());
    }

    /// [`change_stage`](Self::change_stage) with the event's detail (a `suggest` run's
    /// `accepted` or `override`).
    pub(super) fn change_stage_with(&mut self, now: Instant, stage: Stage, source: &str, detail: String) {
        let Some(run) = self.run.as_mut() else { return };
        let previous = run.stage;
        if previous == stage {
            return;
        }
        run.stage = stage;
        // A model without a stage input predicts the same under any stage: its predictions stay
        // (a prompt relabels the run and changes nothing the baseline does).
        if self.contract.num_stages > 0 {
            self.scheduler.stage_changed();
        }
        self.set_stage_vec(stage);
        self.event(now, EventKind::StageChange, Some(previous), source, detail);
    }

    pub(super) fn finish(&mut self, now: Instant, end: RunEnd, kind: EventKind, source: &str, detail: String) {
        let Some(run) = self.run.as_mut() else { return };
        if !run.state.in_progress() {
            return;
        }
        self.robot.stop();
        run.state = RunState::Finished;
        run.ended = Some(now);
        run.end = Some(end);
        run.truth = self.sim.as_ref().and_then(|o| o.truth());
        let record = self.cfg.recorder.as_ref().map(|_| Record::Finish {
            end: run.end.clone().unwrap_or(RunEnd::Aborted { reason: String::new() }),
            outcome: run.outcome.clone(),
            truth: run.truth.clone(),
        });
        self.event(now, kind, None, source, detail.clone());
        self.event(now, EventKind::RunFinished, None, source, detail);
        if let Some(r) = record {
            self.send_control(r);
        }
    }

    pub(super) fn abort(&mut self, now: Instant, source: &str, reason: String) {
        self.finish(now, RunEnd::Aborted { reason: reason.clone() }, EventKind::Abort, source, reason);
    }

    pub(super) fn fault(&mut self, now: Instant, reason: String) {
        self.finish(now, RunEnd::Faulted { reason: reason.clone() }, EventKind::Fault, "watchdog", reason);
    }
}
