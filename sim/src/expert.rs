//! Privileged helpers: the stage oracle (what a human supervisor would prompt, from the true
//! state) and the scripted expert that performs S1→S5 with privileged state and labels its own
//! stages — the demonstrations the policy trains on.
//!
//! The oracle and the expert share the stage boundaries ([`handle_centred`], [`ready_to_press`],
//! [`S5_X`]): the oracle prompts a stage when the task is where the expert's demonstrations
//! begin that stage (with some slack, since a policy only approximates the expert), so a policy
//! trained on the expert's labels is prompted on the same boundaries it was trained on. A
//! boundary the oracle put elsewhere would deadlock a faithful policy — e.g. "press" only once
//! the fist touches the handle, which a policy imitating the expert's approach (the fist stops
//! above the lever) never does. One boundary is not the expert's: the oracle moves on to S4 once
//! the latch is released, whatever stage it was in — a policy that pressed the lever on its
//! approach has done what S3 asks, and a supervisor watching prompts the push (the expert never
//! presses early, so its demonstrations never show this).
//!
//! The expert also falls back as the oracle does: a push on a door that has latched again (the
//! fist slipped off the handle, or the door swung shut before it was out of the frame) goes back to
//! S2 after [`RELATCHED_FOR`], approaches and presses again. So the demonstrations show the retry
//! that a prompt back to S2 asks a policy for, from where a failed push leaves the robot.
//!
//! With [`StageHolds`] the expert waits, at some of its own stage changes, in the stage it is
//! finishing — as a policy must when the operator has not yet prompted the next stage: looking at
//! the handle without walking up (S1), standing ready above the lever without pressing (S2),
//! holding the lever down without pushing (S3). Demonstrations without holds show a stage's label
//! only where that stage's work is still to do, so a policy can learn to read the next step from
//! the image alone and ignore its stage input; held stages show the same view under two stages
//! with two different actions.

use rapier3d::glamx::Vec3;

use super::kinematics::{self, BasePose};
use super::world::DoorState;
use stageact_robot::Command;
use stageact_robot::joints::{BODY_JOINTS, Side};
use stageact_task::Stage;

/// Half the camera's horizontal field of view used for "the handle is in view", rad.
pub const VIEW_HALF_FOV: f32 = 0.55;

/// S1 ends (the handle found) once its azimuth is within this of the view's centre: the expert's
/// boundary, rad.
pub const CENTRED_AZ: f32 = 0.2;
/// The oracle's slack on [`CENTRED_AZ`].
pub const ORACLE_CENTRED_AZ: f32 = 0.25;
/// S4 ends (through the door: stop and lower the arms) once the base is this far past the wall
/// plane, m.
pub const S5_X: f32 = 0.5;

/// Where the base stands to press the handle with the left fist: the shoulder above-behind the
/// lever tip (world, on the floor).
pub fn stand_point(p: &Privileged) -> Vec3 {
    Vec3::new(p.handle_tip.x - 0.34, p.handle_tip.y - 0.17, 0.0)
}

/// Where the left fist waits before pressing: just above the lever tip (world).
pub fn press_above(p: &Privileged) -> Vec3 {
    p.handle_tip + Vec3::new(-0.02, 0.0, 0.07)
}

/// Whether the handle is within `max_az` of the camera's centre (S1's end).
pub fn handle_centred(p: &Privileged, max_az: f32) -> bool {
    let (az, el, d) = kinematics::view_angles(&p.base, &p.q, p.handle_tip);
    az.abs() < max_az && el.abs() < 0.4 && d < 4.0
}

/// Whether the robot is ready to press (S2's end): standing at [`stand_point`] facing the door,
/// the physical left fist at [`press_above`] (above the lever, not caught under it), each within
/// `slack` times the expert's own tolerance (1: the expert's; the oracle allows 2.5).
pub fn ready_to_press(p: &Privileged, slack: f32) -> bool {
    let to_stand = p.base.inverse_transform(stand_point(p)).truncate().length();
    let fist = p.fists[Side::Left.index()];
    to_stand < 0.04 * slack && (fist - press_above(p)).length() < 0.03 * slack && wrap(p.base.yaw).abs() < 0.05 * slack
}

/// On a latched door the expert holds the handle down (pushing with that fist) until the door is
/// open this far, rad: far enough that the spring does not swing it back into the latch while the
/// right arm comes up to push, even when that takes a policy 0.4 s longer than the expert (with
/// 0.15 rad, 22 of 30 seeds' doors latched again after such a gap; with 0.35, none).
pub const HELD_OPEN: f32 = 0.35;

/// The base's walk while the left fist holds the handle, m/s: a creep until the door is out of the
/// latch's reach, then faster, so holding on to [`HELD_OPEN`] costs about a second.
pub const HOLD_WALK: [f32; 2] = [0.04, 0.12];

/// Holding the handle, the base walks faster once the door is open this far, rad.
pub const HOLD_WALK_FASTER: f32 = 0.15;

/// After letting go, the expert takes the handle again if the door swings back below this, rad.
pub const REGRAB_BELOW: f32 = 0.10;

/// S2: back off when the fist is below the lever this close to the stand point, m (only reached
/// when S2 starts again after a push, at the door).
pub const RETREAT_INSIDE: f32 = 0.25;

/// S4 goes back to S2 once the door has been latched again this long, s.
pub const RELATCHED_FOR: f32 = 1.0;

/// The oracle's slack on the expert's S2 → S3 tolerances.
pub const ORACLE_PRESS_SLACK: f32 = 2.5;

/// What the helpers can see: the true state.
#[derive(Debug, Clone, Copy)]
pub struct Privileged {
    /// Robot base.
    pub base: BasePose,
    /// Body joints.
    pub q: [f32; BODY_JOINTS],
    /// Door, handle and latch.
    pub door: DoorState,
    /// The handle's lever tip (world).
    pub handle_tip: Vec3,
    /// A push point on the door's robot-side face (world).
    pub push_point: Vec3,
    /// The door's outward normal on the robot side (world).
    pub door_normal: Vec3,
    /// Whether the latch exists in this episode.
    pub latch_enabled: bool,
    /// Where the physical fists are (force-limited bodies that lag, or are blocked short of, where
    /// the joints put them), left then right (world).
    pub fists: [Vec3; 2],
}

impl Privileged {
    /// Whether the handle is inside the head camera's view.
    pub fn handle_in_view(&self) -> bool {
        let (az, el, d) = kinematics::view_angles(&self.base, &self.q, self.handle_tip);
        az.abs() < VIEW_HALF_FOV && el.abs() < 0.4 && d < 4.0
    }

    /// Left fist distance to the handle tip.
    pub fn fist_to_handle(&self) -> f32 {
        (kinematics::arm_pose(&self.base, &self.q, Side::Left).fist - self.handle_tip).length()
    }
}

/// The stage a human would give now, with hysteresis through `previous`: the expert's stage
/// boundaries on the true state, with slack (module docs). Moves on when a stage's goal is met
/// early: a latch released during the approach (a fist that pressed the lever before the robot
/// stood at the press point) is the end of pressing, and a supervisor who sees the handle down
/// prompts the push. Falls back when a stage failed: a press whose fist slipped off the lever
/// (latch still shut) goes back to S2, and so does a push against a door that is (again) latched.
pub fn oracle(p: &Privileged, previous: Stage) -> Stage {
    if p.base.x > S5_X {
        return Stage::S5;
    }
    let released = p.door.door_angle > 0.08 || !p.door.latched || !p.latch_enabled;
    if released && (previous >= Stage::S2 || !p.latch_enabled) {
        // Out of sequence on a latch-free door: search, then push.
        if !p.latch_enabled
            && previous == Stage::S1
            && !handle_centred(p, ORACLE_CENTRED_AZ)
            && p.door.door_angle < 0.08
        {
            return Stage::S1;
        }
        return Stage::S4;
    }
    match previous {
        Stage::S1 if !handle_centred(p, ORACLE_CENTRED_AZ) => Stage::S1,
        Stage::S3 if p.fist_to_handle() < 0.12 => Stage::S3,
        Stage::S1 | Stage::S2 if ready_to_press(p, ORACLE_PRESS_SLACK) => Stage::S3,
        _ => Stage::S2,
    }
}

/// Stage changes the expert delays (module docs): at each of its own changes S1 → S2, S1 → S4,
/// S2 → S3 and S3 → S4, with probability `share` it stays in the stage it is finishing for a time
/// drawn uniformly from `seconds`, doing what that stage does at its end, then moves on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageHolds {
    /// The share of stage changes held, 0–1 (0: none).
    pub share: f32,
    /// How long a held stage lasts, s (min, max).
    pub seconds: (f32, f32),
}

/// The scripted expert.
#[derive(Debug, Clone)]
pub struct Expert {
    stage: Stage,
    press_depth: f32,
    settle: f32,
    skip_press: bool,
    /// S4: the right fist has reached the pre-push point in front of the door.
    push_ready: bool,
    /// S4 on a latched door: the handle has been let go (the door was open past [`HELD_OPEN`]);
    /// it is not taken again as the door swings.
    let_go: bool,
    /// S4: how long the door has been latched again, s.
    relatched: f32,
    /// The last IK solution per arm (left, right), if that arm reached last tick.
    last_reach: [Option<[f32; BODY_JOINTS]>; 2],
    /// This tick's solutions (next tick's `last_reach`; an arm not reached drops its own).
    this_reach: [Option<[f32; BODY_JOINTS]>; 2],
    /// Which stage changes it delays, and the state of its draws (splitmix64).
    holds: StageHolds,
    rng: u64,
    /// The stage change being held, seconds still to hold it (`None`: no hold drawn).
    hold: Option<f32>,
}

impl Default for Expert {
    fn default() -> Self {
        Expert {
            stage: Stage::S1,
            press_depth: 0.0,
            settle: 0.0,
            skip_press: false,
            push_ready: false,
            let_go: false,
            relatched: 0.0,
            last_reach: [None, None],
            this_reach: [None, None],
            holds: StageHolds::default(),
            rng: 0,
            hold: None,
        }
    }
}

/// splitmix64's next value, as a uniform draw in [0, 1).
fn uniform(state: &mut u64) -> f32 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 24) as f32
}

fn clamp(v: f32, m: f32) -> f32 {
    v.clamp(-m, m)
}

fn wrap(a: f32) -> f32 {
    (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}

impl Expert {
    /// An expert that goes from S2 straight to S4 without pressing the handle (for tests: on a
    /// latched door it must fail).
    pub fn skipping_the_press() -> Self {
        Expert { skip_press: true, ..Expert::default() }
    }

    /// An expert that delays some of its stage changes ([`StageHolds`]), its draws seeded by
    /// `seed` (the same seed, the same holds).
    pub fn holding_stages(holds: StageHolds, seed: u64) -> Self {
        Expert { holds, rng: seed, ..Expert::default() }
    }

    /// The IK for one arm, solved from the default pose and from last tick's solution; the latter
    /// wins unless it is stuck (over 1 cm worse), so the commanded arm moves continuously with its
    /// target. Solving from the default pose alone jumps between far-apart solutions for nearby
    /// targets (limit to limit), which no policy can learn and no arm should follow; tracking
    /// alone drifts into joint-limit corners it cannot leave.
    fn reach(&mut self, base: &BasePose, q: &mut [f32; BODY_JOINTS], side: Side, target: Vec3, iters: usize) {
        let b = kinematics::arm_base(side);
        let mut fresh = *q;
        let miss_fresh = kinematics::reach(base, &mut fresh, side, target, iters);
        let best = match self.last_reach[side.index()] {
            Some(mut tracked) => {
                let miss_tracked = kinematics::reach(base, &mut tracked, side, target, iters);
                if miss_tracked <= miss_fresh + 0.01 { tracked } else { fresh }
            }
            None => fresh,
        };
        q[b..b + 7].copy_from_slice(&best[b..b + 7]);
        self.this_reach[side.index()] = Some(best);
    }

    /// The stage the expert is in (its own label).
    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// Puts the expert in `stage` as if it had just begun it there (nothing, when it is in it
    /// already): for labelling a run someone else drives (DAgger), whose stage is the oracle's,
    /// not the expert's. Entering S3 starts the press from above the lever; entering S4 starts
    /// the push afresh (the handle held again on a latched door, the right arm not yet up).
    pub fn follow(&mut self, stage: Stage) {
        if stage == self.stage {
            return;
        }
        self.stage = stage;
        self.hold = None;
        match stage {
            Stage::S3 => self.press_depth = 0.07,
            Stage::S4 => {
                self.push_ready = false;
                self.let_go = false;
                self.relatched = 0.0;
                self.settle = 0.0;
            }
            Stage::S5 => self.settle = 0.0,
            Stage::S1 | Stage::S2 => {}
        }
    }

    /// Whether it has finished (S5 and settled).
    pub fn done(&self) -> bool {
        self.stage == Stage::S5 && self.settle > 1.0
    }

    /// The next command, `dt` after the previous one.
    pub fn act(&mut self, p: &Privileged, dt: f32) -> Command {
        self.last_reach = std::mem::take(&mut self.this_reach);
        let before = self.stage;
        let cmd = self.act_now(p, dt);
        if self.stage != before {
            self.stage = self.held_back(before, self.stage, dt);
        }
        cmd
    }

    /// The stage after the expert's own change `from` → `to` this tick: `from` while a hold drawn
    /// for this change lasts (the tick's command is already `from`'s), else `to`. Only the
    /// changes [`StageHolds`] names are held; a change's other effects (the press starting from
    /// above the lever, S4's counters) are the entry's, made again when it goes through.
    fn held_back(&mut self, from: Stage, to: Stage, dt: f32) -> Stage {
        let holdable =
            matches!((from, to), (Stage::S1, Stage::S2 | Stage::S4) | (Stage::S2, Stage::S3) | (Stage::S3, Stage::S4));
        if !holdable || self.holds.share <= 0.0 {
            return to;
        }
        let left = match self.hold {
            Some(left) => left,
            None if uniform(&mut self.rng) < self.holds.share => {
                let (lo, hi) = self.holds.seconds;
                lo + (hi - lo).max(0.0) * uniform(&mut self.rng)
            }
            None => return to,
        };
        if left > 0.0 {
            self.hold = Some(left - dt);
            from
        } else {
            self.hold = None;
            to
        }
    }

    fn act_now(&mut self, p: &Privileged, dt: f32) -> Command {
        let mut q = kinematics::default_pose();
        q[12] = 0.0;
        let mut v = [0.0f32; 3];
        let base = p.base;
        let to_stand = base.inverse_transform(stand_point(p));
        let face_door = clamp(-1.5 * wrap(base.yaw), 0.6);
        match self.stage {
            Stage::S1 => {
                let (az, _, _) = kinematics::view_angles(&base, &p.q, p.handle_tip);
                v[2] = clamp(2.0 * az, 0.6);
                if handle_centred(p, CENTRED_AZ) {
                    self.stage = if p.latch_enabled { Stage::S2 } else { Stage::S4 };
                }
            }
            Stage::S2 => {
                v = [clamp(1.2 * to_stand.x, 0.35), clamp(1.2 * to_stand.y, 0.3), face_door];
                let d = to_stand.truncate().length();
                // The fist comes down onto the lever from above and behind as the base closes in
                // (15 cm back and up from 0.3 m out, none at the stand): rising to it from below,
                // as the rate-limited arm would while the base approaches, catches the fist under
                // the lever. (The press-skipping expert keeps its left arm down: lowering it from
                // above the lever later would sweep the lever down and press it after all.)
                if d < 0.7 && !self.skip_press {
                    let back = 0.5 * d.min(0.3);
                    let above = press_above(p) + Vec3::new(-back, 0.0, back);
                    self.reach(&base, &mut q, Side::Left, above, 40);
                    // Wait for the arm: no closer than 0.35 m while the fist is below the lever. Back
                    // off when well inside that (back in S2 after a push, standing where it pressed):
                    // a fist rising there would catch the lever from below.
                    let fist = p.fists[Side::Left.index()];
                    if d < 0.35 && fist.z < p.handle_tip.z + 0.04 {
                        v[0] = if d < RETREAT_INSIDE { -0.15 } else { v[0].min(0.0) };
                    }
                }
                // Ready once the measured fist is there, not the commanded one: through the
                // console's safety filter (joint steps rate-limited) the arm lags its target, and
                // pressing from where it lags brings the fist under the lever instead of onto it.
                let ready = if self.skip_press {
                    to_stand.truncate().length() < 0.04 && wrap(base.yaw).abs() < 0.05
                } else {
                    ready_to_press(p, 1.0)
                };
                if ready {
                    self.stage = if self.skip_press { Stage::S4 } else { Stage::S3 };
                    self.press_depth = 0.07;
                }
            }
            Stage::S3 => {
                v = [clamp(1.2 * to_stand.x, 0.1), clamp(1.2 * to_stand.y, 0.1), face_door];
                self.press_depth = (self.press_depth - 0.08 * dt).max(-0.06);
                let target = p.handle_tip + Vec3::new(-0.02, 0.0, self.press_depth.max(-0.06));
                self.reach(&base, &mut q, Side::Left, target, 40);
                if !p.door.latched && p.door.handle_angle > 0.0 {
                    self.stage = Stage::S4;
                    self.settle = 0.0;
                }
            }
            Stage::S4 if self.relatched >= RELATCHED_FOR => {
                // The door swung back into the frame and latched again (let go too early, or
                // pushed off its line): press again, the oracle's fall-back. Without it the push
                // goes on against a shut door until the time limit.
                self.stage = Stage::S2;
                self.let_go = false;
                self.push_ready = false;
                self.relatched = 0.0;
                return self.act_now(p, dt);
            }
            Stage::S4 => {
                self.settle += dt;
                // The latch catches for a few ticks while the fist moves from pressing to holding
                // the handle down; only a latch that stays caught is a failed push.
                let relatched = p.latch_enabled && !self.skip_press && p.door.latched;
                self.relatched = if relatched { self.relatched + dt } else { 0.0 };
                // A latched door: keep the handle down and push the door out of the frame with the
                // same fist, standing where it pressed (the right arm cannot reach the door from
                // there, and stepping sideways would pull the fist off the lever). Then let go,
                // and push on with the right arm while walking through.
                // Let go once the door is well open; take the handle again only if the door swings
                // nearly shut before the robot is in the doorway (a band, so the label does not
                // flip between holding and pushing as the door sways).
                if p.door.door_angle >= HELD_OPEN {
                    self.let_go = true;
                } else if p.door.door_angle < REGRAB_BELOW && base.x < -0.2 {
                    self.let_go = false;
                }
                let holding = p.latch_enabled && !self.skip_press && !self.let_go;
                if holding {
                    let target = p.handle_tip + Vec3::new(-0.02, 0.0, -0.06) - p.door_normal * 0.10;
                    self.reach(&base, &mut q, Side::Left, target, 40);
                    let walk = if p.door.door_angle > HOLD_WALK_FASTER { HOLD_WALK[1] } else { HOLD_WALK[0] };
                    v = [walk, 0.0, face_door];
                    return Command { body_q: q, hand_q: [[0.0; 7]; 2], velocity: v };
                }
                // Bring the right fist up in front of the door first, then push: rising straight to
                // the push point would catch the lever from below.
                let pre_push = p.push_point + p.door_normal * 0.12;
                let push = if self.push_ready { p.push_point + p.door_normal * -0.06 } else { pre_push };
                self.reach(&base, &mut q, Side::Right, push, 40);
                let fist = kinematics::arm_pose(&base, &p.q, Side::Right).fist;
                self.push_ready |= (fist - pre_push).length() < 0.04;
                let walk = if p.door.door_angle > 0.12 { 0.3 } else { 0.05 };
                v = [walk, clamp(-base.y, 0.3), face_door];
                if base.x > S5_X {
                    self.stage = Stage::S5;
                    self.settle = 0.0;
                }
            }
            Stage::S5 => {
                self.settle += dt;
            }
        }
        Command { body_q: q, hand_q: [[0.0; 7]; 2], velocity: v }
    }
}
