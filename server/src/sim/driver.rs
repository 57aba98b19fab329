//! Headless episodes through the console's own control loop, in lockstep: what `stageact eval`
//! and `stageact demos` are made of.
//!
//! An [`EpisodeDriver`] owns one simulator, the [`LockstepRobot`] over it, a [`LockstepCamera`]
//! and a [`Lockstep`] control loop (the same stage sources, scheduler, safety filter, watchdogs,
//! events and recorder as `serve`). Each tick it advances physics by one control period, renders
//! the head camera and steps the loop. The camera takes the live path by default: render → JPEG
//! (the simulator peer's encoder and quality) → decode (the console's decoder), so a policy sees
//! the pixels a live run gives it, and a recording holds the JPEG bytes a live run records.
//!
//! Demonstrations replace the policy by an [`ExpertDemonstrator`]: the scripted expert acting on
//! the simulator's privileged state, with optional DART-style perturbations of what is sent
//! (the recorded label stays the expert's own command).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use stageact_policy::{ColorOrder, Policy};
use tokio::sync::broadcast;

use super::camera::HeadCamera;
use super::episode::{DoorMix, GroundTruth};
use super::expert::{Expert, StageHolds};
use super::lockstep::{LockstepHooks, LockstepRobot};
use super::render::{HEIGHT, WIDTH};
use super::{EpisodeParams, Sim};
use crate::bridge::Command;
use crate::camera::{CameraFeed, CameraFrame, CameraLayout, FrameDecoder};
use crate::control::{self, Demonstration, Demonstrator, Lockstep, LoopConfig, RunStatus, Tick};
use crate::protocol::{ClientMessage, Event, EventKind, RunState};
use crate::robot::joints::BODY_JOINTS;
use crate::stage::Stage;
use crate::sync::lock;

/// How lockstep frames reach the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum CameraPath {
    /// Render → JPEG → decode: the pixels of a live run (and the JPEG a recording keeps).
    #[default]
    Jpeg,
    /// The rendered pixels as they are (faster; no JPEG artefacts, nothing to record).
    Raw,
}

/// The head camera in lockstep: renders the simulator's view and hands it over as a live camera
/// would (see [`CameraPath`]).
#[derive(Debug)]
pub struct LockstepCamera {
    camera: HeadCamera,
    decoder: FrameDecoder,
    path: CameraPath,
    frame_id: u64,
}

impl LockstepCamera {
    /// Opens the renderer (on this thread: GL contexts belong to one thread).
    pub fn new(path: CameraPath) -> anyhow::Result<LockstepCamera> {
        let camera = HeadCamera::new().context("opening the renderer for the head camera")?;
        Ok(LockstepCamera { camera, decoder: FrameDecoder::new(CameraLayout::default()), path, frame_id: 0 })
    }

    /// The frame of `sim`'s view now, received at `received`, captured at `capture_unix` (Unix s).
    pub fn frame(&mut self, sim: &Sim, received: Instant, capture_unix: f64) -> anyhow::Result<CameraFrame> {
        self.frame_id += 1;
        let started = Instant::now();
        let (rgb, jpeg, width, height) = match self.path {
            CameraPath::Raw => {
                let rgba = self.camera.render(sim)?;
                let mut rgb = Vec::with_capacity(rgba.len() / 4 * 3);
                for px in rgba.chunks_exact(4) {
                    rgb.extend_from_slice(&px[..3]);
                }
                (rgb, bytes::Bytes::new(), WIDTH as usize, HEIGHT as usize)
            }
            CameraPath::Jpeg => {
                let jpeg = bytes::Bytes::copy_from_slice(self.camera.jpeg(sim, &[])?);
                let mut rgb = Vec::new();
                let d = self.decoder.decode(&jpeg, &mut rgb).map_err(anyhow::Error::msg)?;
                (rgb, jpeg, d.width, d.height)
            }
        };
        Ok(CameraFrame {
            frame_id: self.frame_id,
            capture_time: Some(capture_unix),
            received,
            decode_time: started.elapsed(),
            width,
            height,
            rgb,
            color: ColorOrder::Rgb,
            jpeg,
            source_size: (width, height),
        })
    }
}

/// DART-style perturbations of a demonstration: what is sent is the expert's command plus an
/// offset held for 0.5–1.5 s at a time, so the recording covers recovery from states the expert
/// alone never visits; the label stays the expert's command for the perturbed state. Scaled by
/// `scale` (0 = off): base velocity σ 0.06 m/s, 0.04 m/s, 0.12 rad/s and arm joints σ 0.04 rad
/// at 1. Off while pressing the handle (S3) and at rest (S5), where the expert does not correct.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Perturbation {
    /// The scale (σ multiplier), ≥ 0.
    pub scale: f32,
}

/// How `stageact demos` varies the expert's demonstrations: DART-style noise on what is sent,
/// and stage changes held back ([`StageHolds`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Variation {
    /// Noise on what is sent.
    pub noise: Perturbation,
    /// Stage changes the expert delays.
    pub holds: StageHolds,
}

/// The scripted expert as the loop's [`Demonstrator`].
#[derive(Debug)]
pub struct ExpertDemonstrator {
    sim: Arc<Mutex<Sim>>,
    expert: Expert,
    noise: Perturbation,
    holds: StageHolds,
    rng: Xoshiro256PlusPlus,
    offset_v: [f32; 3],
    offset_q: [f32; BODY_JOINTS],
    hold: u32,
}

impl ExpertDemonstrator {
    /// An expert acting on `sim`.
    pub fn new(sim: Arc<Mutex<Sim>>, variation: Variation) -> ExpertDemonstrator {
        ExpertDemonstrator {
            sim,
            expert: Expert::default(),
            noise: variation.noise,
            holds: variation.holds,
            rng: Xoshiro256PlusPlus::seed_from_u64(0),
            offset_v: [0.0; 3],
            offset_q: [0.0; BODY_JOINTS],
            hold: 0,
        }
    }

    fn normal(&mut self) -> f32 {
        // Box–Muller (rand without rand_distr).
        let u1: f32 = self.rng.random_range(f32::EPSILON..1.0);
        let u2: f32 = self.rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }

    fn perturb(&mut self, stage: Stage, dt: f32, cmd: &mut Command) {
        if self.noise.scale <= 0.0 || matches!(stage, Stage::S3 | Stage::S5) {
            self.hold = 0;
            return;
        }
        if self.hold == 0 {
            let s = self.noise.scale;
            self.offset_v = [0.06 * s * self.normal(), 0.04 * s * self.normal(), 0.12 * s * self.normal()];
            for j in 15..BODY_JOINTS {
                self.offset_q[j] = 0.04 * s * self.normal();
            }
            self.hold = (self.rng.random_range(0.5f32..1.5) / dt).round().max(1.0) as u32;
        }
        self.hold -= 1;
        for (v, o) in cmd.velocity.iter_mut().zip(self.offset_v) {
            *v += o;
        }
        for (q, o) in cmd.body_q.iter_mut().zip(self.offset_q) {
            *q += o;
        }
    }
}

impl Demonstrator for ExpertDemonstrator {
    fn reset(&mut self, seed: u64) {
        self.expert = Expert::holding_stages(self.holds, seed ^ 0x57A6_E000_0000_0001);
        self.rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xDA27_0000_0000_0001);
        self.hold = 0;
    }

    fn act(&mut self, dt: f32) -> Demonstration {
        let p = lock(&self.sim).privileged();
        // The label is the stage whose behaviour produced the command (the expert may move on
        // within `act`; the next tick is then labelled with the new stage).
        let stage = self.expert.stage();
        let label = self.expert.act(&p, dt);
        let mut applied = label;
        self.perturb(stage, dt, &mut applied);
        Demonstration { stage, label, applied }
    }

    fn label(&mut self, stage: Stage, dt: f32) -> Command {
        let p = lock(&self.sim).privileged();
        self.expert.follow(stage);
        self.expert.act(&p, dt)
    }
}

/// A disturbance the driver injects into an episode, to measure recovery.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Injection {
    /// A failed press: 0.25 s into the first S3, with the latch still shut, the base is pulled back
    /// 16 cm (0.4 m/s for 0.4 s, as feet slipping), so the fist comes off the lever and the latch
    /// stays shut. The run must go back to S2 and press again.
    Slip,
}

/// What an end rule sees each tick.
#[derive(Debug)]
pub struct View<'a> {
    /// The simulator's ground truth so far.
    pub truth: &'a GroundTruth,
    /// The oracle's stage now.
    pub oracle: Stage,
    /// The run's stage now.
    pub stage: Stage,
    /// Seconds since the run started (virtual).
    pub elapsed_s: f64,
    /// Seconds the run has been in its current stage.
    pub in_stage_s: f64,
}

/// How the driver ends an episode: a mark for the run (success, failed stage, note).
#[derive(Debug, Clone, PartialEq)]
pub struct Mark {
    /// Success.
    pub success: bool,
    /// The failed stage, if not.
    pub failed_stage: Option<Stage>,
    /// Why (the mark's note).
    pub note: &'static str,
}

/// The usual end rule: success when the ground truth says so, failed at the oracle's stage at
/// the time limit.
pub fn end_on_success(timeout_s: f64) -> impl FnMut(&View<'_>) -> Option<Mark> {
    move |v| {
        if v.truth.success {
            Some(Mark { success: true, failed_stage: None, note: "ground truth" })
        } else if v.elapsed_s >= timeout_s {
            Some(Mark { success: false, failed_stage: Some(v.oracle), note: "time limit" })
        } else {
            None
        }
    }
}

/// One episode as the driver saw it.
#[derive(Debug)]
pub struct Episode {
    /// The episode seed.
    pub seed: u64,
    /// The run at its end.
    pub run: RunStatus,
    /// The ticks while running.
    pub ticks: Vec<Tick>,
    /// The oracle's stage at each of `ticks` (what an estimate is scored against).
    pub oracle: Vec<Stage>,
    /// The run's events.
    pub events: Vec<Event>,
    /// An abort or fault that ended it, in words.
    pub ended_by: Option<String>,
    /// Wall-clock time it took.
    pub wall: Duration,
    /// When the injected disturbance happened, s since the run started.
    pub injected_at: Option<f64>,
}

/// Lockstep episodes through the control loop.
pub struct EpisodeDriver {
    sim: Arc<Mutex<Sim>>,
    robot: Arc<LockstepRobot>,
    feed: Arc<CameraFeed>,
    camera: LockstepCamera,
    lockstep: Lockstep,
    ticks: broadcast::Receiver<Tick>,
    events: broadcast::Receiver<Event>,
    dt: Duration,
    epoch_unix: f64,
    next_seed: u64,
    inject: Option<Injection>,
}

impl std::fmt::Debug for EpisodeDriver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeDriver").field("next_seed", &self.next_seed).finish_non_exhaustive()
    }
}

/// What an [`EpisodeDriver`] is built from.
#[derive(Debug)]
pub struct DriverConfig {
    /// The loop's configuration (rate, safety, scheduler, recorder, first run id).
    pub cfg: LoopConfig,
    /// The doors.
    pub doors: DoorMix,
    /// The first episode's seed; each episode after it takes the next.
    pub first_seed: u64,
    /// How frames reach the policy.
    pub camera: CameraPath,
    /// Drive `expert` runs with the scripted expert, varied so.
    pub expert: Option<Variation>,
    /// Record, in runs the policy drives, the scripted expert's command for each tick's state
    /// (told the run's stage) as the action: DAgger labels (`eval --expert-labels`).
    pub expert_labels: bool,
    /// A disturbance to inject into every episode.
    pub inject: Option<Injection>,
}

impl EpisodeDriver {
    /// Builds the simulator, camera and loop, and runs one tick so the loop has seen the robot
    /// and a frame before the first episode.
    pub fn new(policy: Policy, c: DriverConfig) -> anyhow::Result<EpisodeDriver> {
        let first = EpisodeParams::from_seed(c.first_seed, c.doors.variant(c.first_seed));
        let sim = Arc::new(Mutex::new(Sim::new(first)));
        let robot = Arc::new(LockstepRobot::new(Arc::clone(&sim)));
        let hooks = LockstepHooks::new(Arc::clone(&sim), c.doors, c.first_seed);
        let feed = CameraFeed::local("simulator head camera (lockstep)");
        let camera = LockstepCamera::new(c.camera)?;
        let dt = Duration::try_from_secs_f64(1.0 / c.cfg.hz).context("the model's control rate")?;
        let robot_dyn: Arc<dyn crate::bridge::Robot> = robot.clone();
        let feed_opt = Some(Arc::clone(&feed));
        let hooks = Some(Box::new(hooks) as control::BoxedSimHooks);
        let lockstep = match c.expert {
            Some(variation) => {
                let demo = Box::new(ExpertDemonstrator::new(Arc::clone(&sim), variation));
                control::lockstep_with_demonstrator(c.cfg, policy, robot_dyn, feed_opt, hooks, demo)
            }
            None if c.expert_labels => {
                let labeler = Box::new(ExpertDemonstrator::new(Arc::clone(&sim), Variation::default()));
                control::lockstep_with_demonstrator(c.cfg, policy, robot_dyn, feed_opt, hooks, labeler)
                    .map(Lockstep::labelling_policy_runs)
            }
            None => control::lockstep(c.cfg, policy, robot_dyn, feed_opt, hooks),
        }
        .map_err(anyhow::Error::msg)?;
        let ticks = lockstep.outputs().ticks.subscribe();
        let events = lockstep.outputs().events.subscribe();
        let epoch_unix = lockstep.outputs().epoch_unix;
        let mut d = EpisodeDriver {
            sim,
            robot,
            feed,
            camera,
            lockstep,
            ticks,
            events,
            dt,
            epoch_unix,
            next_seed: c.first_seed,
            inject: c.inject,
        };
        d.publish()?;
        d.lockstep.step();
        Ok(d)
    }

    /// Renders the camera now and publishes the frame (received now on the virtual clock).
    fn publish(&mut self) -> anyhow::Result<()> {
        let now = self.lockstep.now();
        let t = self.lockstep.time();
        let frame = self.camera.frame(&lock(&self.sim), now, self.epoch_unix + t)?;
        self.feed.publish(Arc::new(frame));
        Ok(())
    }

    /// The loop's status now.
    pub fn status(&mut self) -> control::Status {
        self.lockstep.status()
    }

    /// Runs the next episode (the next seed) from `start` until `end` marks it or the run ends
    /// by itself (abort, fault), then releases the arms.
    pub fn episode(
        &mut self,
        start: ClientMessage,
        mut end: impl FnMut(&View<'_>) -> Option<Mark>,
    ) -> anyhow::Result<Episode> {
        let seed = self.next_seed;
        self.next_seed += 1;
        self.publish()?;
        self.lockstep.message(start).map_err(|e| anyhow::anyhow!("episode {seed}: {e}"))?;
        let (mut ticks, mut events, mut oracle) = (Vec::new(), Vec::new(), Vec::new());
        let mut ended_by = None;
        let wall = Instant::now();
        let mut stage_since = (Stage::S1, 0.0);
        let mut injected_at = None;
        loop {
            self.robot.advance(self.dt);
            self.publish()?;
            self.lockstep.step();
            while let Ok(e) = self.events.try_recv() {
                if matches!(e.kind, EventKind::Abort | EventKind::Fault) {
                    ended_by = Some(format!("{:?}: {}", e.kind, e.detail));
                }
                events.push(e);
            }
            while let Ok(t) = self.ticks.try_recv() {
                if t.state == RunState::Running {
                    ticks.push(t);
                    oracle.push(lock(&self.sim).oracle_stage());
                }
            }
            let status = self.lockstep.status();
            let Some(run) = status.run.as_ref() else { anyhow::bail!("episode {seed}: the run vanished") };
            if run.state == RunState::Finished {
                break;
            }
            if run.stage != stage_since.0 {
                stage_since = (run.stage, run.elapsed_s);
            }
            if self.inject == Some(Injection::Slip)
                && injected_at.is_none()
                && run.stage == Stage::S3
                && run.elapsed_s - stage_since.1 >= 0.25
            {
                let mut sim = lock(&self.sim);
                if sim.door().latched {
                    sim.shove([-0.4, 0.0], 0.4);
                    injected_at = Some(run.elapsed_s);
                }
            }
            let mark = {
                let sim = lock(&self.sim);
                end(&View {
                    truth: sim.truth(),
                    oracle: sim.oracle_stage(),
                    stage: run.stage,
                    elapsed_s: run.elapsed_s,
                    in_stage_s: run.elapsed_s - stage_since.1,
                })
            };
            if let Some(m) = mark {
                self.lockstep
                    .message(ClientMessage::MarkOutcome {
                        success: m.success,
                        failed_stage: m.failed_stage,
                        note: m.note.into(),
                    })
                    .map_err(|e| anyhow::anyhow!("episode {seed}: {e}"))?;
            }
        }
        let run = self.lockstep.status().run.context("the run vanished")?;
        // Back to idle for the next episode (a new start resets the simulator).
        let _ = self.lockstep.message(ClientMessage::Release);
        for _ in 0..3 {
            self.robot.advance(self.dt);
            self.lockstep.step();
        }
        while self.events.try_recv().is_ok() {}
        while self.ticks.try_recv().is_ok() {}
        Ok(Episode { seed, run, ticks, oracle, events, ended_by, wall: wall.elapsed(), injected_at })
    }
}
