//! Stage sources: where a run's stage comes from — the operator's prompts, a sequence program
//! advanced by "next" or by the simulator oracle, the oracle itself, a constant stage, or random
//! stages (ablations). The operator can prompt any stage whatever the source.
//!
//! - `operator`: prompts only.
//! - `sequence`: a list, default S1…S5; advanced by `next_stage`, or by the oracle with
//!   `"advance": "oracle"`.
//! - `oracle`: the simulator's; edge-triggered, so an operator's prompt stands until the oracle
//!   sees a new transition.
//! - `constant`, and `random` (seeded, 1–5 s per stage).
//! - `suggest` and `auto`: the stage estimator's estimates followed with hysteresis
//!   ([`stageact_task::follow`]); `suggest` only shows where that says the run is (the operator
//!   accepts or prompts), `auto` moves the stage there. A prompt resets the follower to the
//!   prompted stage, so the estimate has to make its case again. Given a `sequence` (the stage
//!   program of the door the operator knows is there: S1…S5 for a latched door, S1 S4 S5 for a
//!   latch-free one), the estimate decides only *when*: it is renormalised over the program's
//!   stages up to the next one, so it can move one step along the program (or back), never skip
//!   to a stage the program does not reach yet — the latch a camera cannot see is the operator's
//!   knowledge, as in the paper's behaviour guidance.

use crate::protocol::{Advance, StageSourceKind};
use crate::stage::Stage;
use crate::stage::follow::{FollowRules, StageFollower};

/// What an estimate did to a run's stage source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimateMove {
    /// `auto`: the stage moves here.
    Stage(Stage),
    /// `suggest`: the suggestion is now this stage.
    Suggestion(Stage),
}

/// A run's stage source.
#[derive(Debug, Clone, PartialEq)]
pub struct StageSource {
    kind: StageSourceKind,
    sequence: Vec<Stage>,
    index: usize,
    advance: Advance,
    rng: u64,
    next_random_tick: u64,
    /// The oracle's last opinion: it acts on changes, so an operator's prompt stands until the
    /// oracle sees a new transition.
    last_oracle: Option<Stage>,
    /// `suggest` and `auto`: the estimate followed with hysteresis.
    follower: Option<StageFollower>,
}

/// The canonical program.
pub const CANONICAL: [Stage; 5] = Stage::ALL;

/// Ticks a random stage lasts: 1–5 s at 30 Hz.
const RANDOM_DWELL: (u64, u64) = (30, 150);

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl StageSource {
    /// Builds a source; `oracle_available` says whether the robot is the simulator.
    pub fn new(
        kind: StageSourceKind,
        sequence: Option<Vec<Stage>>,
        stage: Option<Stage>,
        advance: Advance,
        seed: Option<u64>,
        oracle_available: bool,
    ) -> Result<StageSource, String> {
        let needs_oracle =
            kind == StageSourceKind::Oracle || (kind == StageSourceKind::Sequence && advance == Advance::Oracle);
        if needs_oracle && !oracle_available {
            return Err("stage_source oracle: expected the simulator (a real robot has no oracle)".into());
        }
        if kind == StageSourceKind::Expert && !oracle_available {
            return Err("stage_source expert: expected the simulator (the scripted expert drives it)".into());
        }
        let sequence = match (kind, sequence) {
            (StageSourceKind::Sequence | StageSourceKind::Suggest | StageSourceKind::Auto, Some(s)) if s.is_empty() => {
                return Err("sequence: expected at least one stage, found an empty list".into());
            }
            (StageSourceKind::Sequence | StageSourceKind::Suggest | StageSourceKind::Auto, Some(s)) => s,
            (StageSourceKind::Sequence, None) => CANONICAL.to_vec(),
            (_, Some(_)) => {
                return Err(format!("sequence: only used with stage_source sequence, suggest or auto, not {kind:?}"));
            }
            (_, None) => Vec::new(),
        };
        let mut rng = seed.unwrap_or(0x5EED);
        let next_random_tick = RANDOM_DWELL.0 + splitmix(&mut rng) % (RANDOM_DWELL.1 - RANDOM_DWELL.0);
        let mut s =
            StageSource { kind, sequence, index: 0, advance, rng, next_random_tick, last_oracle: None, follower: None };
        if let (StageSourceKind::Sequence | StageSourceKind::Suggest | StageSourceKind::Auto, Some(first)) =
            (kind, stage.filter(|_| !s.sequence.is_empty()))
        {
            s.index = s.sequence.iter().position(|x| *x == first).ok_or_else(|| {
                format!(
                    "stage {first}: expected one of the sequence {:?}",
                    s.sequence.iter().map(|x| x.name()).collect::<Vec<_>>()
                )
            })?;
        }
        let start = s.initial(stage, None);
        s.follower = kind.needs_estimator().then(|| StageFollower::new(FollowRules::default(), start));
        Ok(s)
    }

    /// The kind.
    pub fn kind(&self) -> StageSourceKind {
        self.kind
    }

    /// The stage a run starts in.
    pub fn initial(&self, stage: Option<Stage>, oracle: Option<Stage>) -> Stage {
        match self.kind {
            StageSourceKind::Sequence => self.sequence[self.index],
            StageSourceKind::Suggest | StageSourceKind::Auto if !self.sequence.is_empty() => self.sequence[self.index],
            StageSourceKind::Oracle => oracle.or(stage).unwrap_or(Stage::S1),
            _ => stage.unwrap_or(Stage::S1),
        }
    }

    /// `next_stage`: the next stage of the sequence (or S(n+1)); `None` at the end.
    pub fn next(&mut self, current: Stage) -> Option<Stage> {
        match self.kind {
            StageSourceKind::Sequence => {
                // After a prompt outside the list, continue after the first list entry past `current`.
                let pos = self.sequence.iter().position(|s| *s == current);
                let next = match pos {
                    Some(i) if i >= self.index => i + 1,
                    Some(_) | None => self.sequence.iter().position(|s| *s > current).unwrap_or(self.sequence.len()),
                };
                let stage = *self.sequence.get(next)?;
                self.index = next;
                Some(stage)
            }
            _ => current.next(),
        }
    }

    /// Keeps the sequence position (and the estimate's follower) in step with an operator prompt.
    pub fn prompted(&mut self, stage: Stage) {
        if let Some(i) = self.sequence.iter().position(|s| *s == stage) {
            self.index = i;
        }
        if let Some(f) = self.follower.as_mut() {
            f.prompt(stage);
        }
    }

    /// `suggest` and `auto`: where the estimate, followed with hysteresis, says the run is.
    pub fn suggestion(&self) -> Option<Stage> {
        self.follower.as_ref().map(StageFollower::current)
    }

    /// Estimates the follower refused as not a probability vector.
    pub fn rejected_estimates(&self) -> u64 {
        self.follower.as_ref().map_or(0, StageFollower::rejected)
    }

    /// One stage estimate (P(S1) … P(S5)): what it changes, if anything.
    pub fn on_estimate(&mut self, probs: &[f32; 5]) -> Option<EstimateMove> {
        let follower = self.follower.as_mut()?;
        let moved = if self.sequence.is_empty() {
            follower.update(probs)?
        } else {
            // The program's stages up to the next one. A stage the program skips counts for the
            // first of them after it: on a latch-free door (S1 S4 S5) an estimate of "approach
            // the handle" or "press" (S2, S3) says the search is over, and the door's program
            // says that means the push. A later stage of the program is no evidence yet.
            let reach = &self.sequence[..(self.index + 2).min(self.sequence.len())];
            let mut masked = [0.0f32; 5];
            for s in Stage::ALL {
                let counts_for = if reach.contains(&s) {
                    Some(s)
                } else if self.sequence.contains(&s) {
                    None
                } else {
                    reach.iter().copied().filter(|r| *r > s).min()
                };
                if let Some(r) = counts_for {
                    masked[r.index()] += probs[s.index()];
                }
            }
            let sum: f32 = masked.iter().sum();
            if sum.is_finite() && sum > 0.0 {
                for p in &mut masked {
                    *p /= sum;
                }
            } else {
                // No weight on any stage it may go to: refused like any non-probability.
                masked = [f32::NAN; 5];
            }
            let moved = follower.update(&masked)?;
            if let Some(i) = self.sequence.iter().position(|s| *s == moved) {
                self.index = i;
            }
            moved
        };
        Some(if self.kind == StageSourceKind::Auto {
            EstimateMove::Stage(moved)
        } else {
            EstimateMove::Suggestion(moved)
        })
    }

    /// Per tick: a stage change this source makes by itself, with its source name. The oracle
    /// is edge-triggered: it changes the stage when its own opinion changes (or at the first tick),
    /// so an operator's prompt is not undone on the next tick.
    pub fn on_tick(&mut self, tick: u64, current: Stage, oracle: Option<Stage>) -> Option<(Stage, &'static str)> {
        let oracle_changed = oracle.is_some() && oracle != std::mem::replace(&mut self.last_oracle, oracle);
        match self.kind {
            StageSourceKind::Oracle => oracle.filter(|o| oracle_changed && *o != current).map(|o| (o, "oracle")),
            StageSourceKind::Sequence if self.advance == Advance::Oracle => {
                let next = *self.sequence.get(self.index + 1)?;
                (oracle == Some(next)).then(|| {
                    self.index += 1;
                    (next, "sequence")
                })
            }
            StageSourceKind::Random if tick >= self.next_random_tick => {
                self.next_random_tick =
                    tick + RANDOM_DWELL.0 + splitmix(&mut self.rng) % (RANDOM_DWELL.1 - RANDOM_DWELL.0);
                let s = Stage::ALL[(splitmix(&mut self.rng) % 5) as usize];
                (s != current).then_some((s, "random"))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SURE_S2: [f32; 5] = [0.05, 0.9, 0.05, 0.0, 0.0];

    #[test]
    fn auto_moves_the_stage_and_suggest_only_suggests_after_the_hold() {
        for (kind, moved) in [
            (StageSourceKind::Auto, EstimateMove::Stage(Stage::S2)),
            (StageSourceKind::Suggest, EstimateMove::Suggestion(Stage::S2)),
        ] {
            let mut s = StageSource::new(kind, None, None, Advance::Operator, None, false).unwrap();
            assert_eq!(s.suggestion(), Some(Stage::S1));
            let moves: Vec<_> = (0..5).map(|_| s.on_estimate(&SURE_S2)).collect();
            assert_eq!(moves, [None, None, None, None, Some(moved)], "{kind:?}");
            assert_eq!(s.suggestion(), Some(Stage::S2));
            // A prompt puts the follower where the operator says; the estimate starts over.
            s.prompted(Stage::S4);
            assert_eq!(s.suggestion(), Some(Stage::S4));
            assert_eq!(s.on_estimate(&SURE_S2), None);
            // Not a probability vector: refused and counted.
            assert_eq!(s.on_estimate(&[f32::NAN, 1.0, 0.0, 0.0, 0.0]), None);
            assert_eq!(s.rejected_estimates(), 1);
        }
        // The other sources take no notice of estimates.
        let mut s = StageSource::new(StageSourceKind::Operator, None, None, Advance::Operator, None, false).unwrap();
        assert!((0..20).all(|_| s.on_estimate(&SURE_S2).is_none()));
        assert_eq!(s.suggestion(), None);
    }

    /// An `auto` source along `program`.
    fn auto_along(program: &[Stage]) -> StageSource {
        StageSource::new(StageSourceKind::Auto, Some(program.to_vec()), None, Advance::Operator, None, false).unwrap()
    }

    #[test]
    fn with_a_program_the_estimate_moves_one_step_along_it_and_never_skips_ahead() {
        // The estimate says "push" from the start (a latched door looks like a latch-free one):
        // following the latched program S1…S5, that is evidence for S2 at most.
        let push = [0.05, 0.2, 0.0, 0.75, 0.0];
        let mut s = auto_along(&CANONICAL);
        let moves: Vec<_> = (0..5).map(|_| s.on_estimate(&push)).collect();
        assert_eq!(moves[4], Some(EstimateMove::Stage(Stage::S2)), "{moves:?}");
        // From S2, S4 is still two steps away: the renormalised estimate holds S2 (0.2 of 0.25).
        assert!((0..20).all(|_| s.on_estimate(&push).is_none()));
        assert_eq!(s.suggestion(), Some(Stage::S2));
        // The latch-free program goes S1 → S4 on the same estimate.
        let mut free = auto_along(&[Stage::S1, Stage::S4, Stage::S5]);
        let moves: Vec<_> = (0..5).map(|_| free.on_estimate(&push)).collect();
        assert_eq!(moves[4], Some(EstimateMove::Stage(Stage::S4)), "{moves:?}");
        // At the door, an estimate split between "approach the handle" and "push" (the doors
        // look alike): along the latch-free program the skipped S2 and S3 count for S4, so it
        // moves on; along the latched one it is S2's turn.
        let at_the_door = [0.15, 0.5, 0.05, 0.3, 0.0];
        let mut free = auto_along(&[Stage::S1, Stage::S4, Stage::S5]);
        let moves: Vec<_> = (0..5).map(|_| free.on_estimate(&at_the_door)).collect();
        assert_eq!(moves, [None, None, None, None, Some(EstimateMove::Stage(Stage::S4))]);
        // … and holds S4 on it (S2 and S3 are S4's there), never back to S1.
        assert!((0..40).all(|_| free.on_estimate(&at_the_door).is_none()));
        let mut latched = auto_along(&CANONICAL);
        let moves: Vec<_> = (0..5).map(|_| latched.on_estimate(&at_the_door)).collect();
        assert_eq!(moves[4], Some(EstimateMove::Stage(Stage::S2)), "{moves:?}");
        // Nothing on a stage it may reach: refused as no evidence.
        let mut none = auto_along(&[Stage::S1, Stage::S2]);
        assert_eq!(none.on_estimate(&[0.0, 0.0, 0.0, 1.0, 0.0]), None);
        assert_eq!(none.rejected_estimates(), 1);
        // A program must not be empty, and a first stage must be in it.
        assert!(StageSource::new(StageSourceKind::Auto, Some(vec![]), None, Advance::Operator, None, false).is_err());
        let e = StageSource::new(
            StageSourceKind::Suggest,
            Some(vec![Stage::S1, Stage::S4]),
            Some(Stage::S2),
            Advance::Operator,
            None,
            false,
        )
        .unwrap_err();
        assert!(e.contains("expected one of the sequence"), "{e}");
    }

    #[test]
    fn skip_latch_sequence_advances_on_next() {
        let mut s = StageSource::new(
            StageSourceKind::Sequence,
            Some(vec![Stage::S1, Stage::S4, Stage::S5]),
            None,
            Advance::Operator,
            None,
            false,
        )
        .unwrap();
        let first = s.initial(None, None);
        assert_eq!(first, Stage::S1);
        assert_eq!(s.next(first), Some(Stage::S4));
        assert_eq!(s.next(Stage::S4), Some(Stage::S5));
        assert_eq!(s.next(Stage::S5), None);
    }

    #[test]
    fn a_prompt_back_to_s1_restarts_the_sequence_from_there() {
        let mut s = StageSource::new(StageSourceKind::Sequence, None, None, Advance::Operator, None, false).unwrap();
        assert_eq!(s.next(Stage::S1), Some(Stage::S2));
        assert_eq!(s.next(Stage::S2), Some(Stage::S3));
        s.prompted(Stage::S1);
        assert_eq!(s.next(Stage::S1), Some(Stage::S2));
    }

    #[test]
    fn the_oracle_needs_the_simulator() {
        let e = StageSource::new(StageSourceKind::Oracle, None, None, Advance::Operator, None, false).unwrap_err();
        assert!(e.contains("oracle"), "{e}");
        let mut s = StageSource::new(StageSourceKind::Oracle, None, None, Advance::Operator, None, true).unwrap();
        assert_eq!(s.on_tick(5, Stage::S1, Some(Stage::S2)), Some((Stage::S2, "oracle")));
        assert_eq!(s.on_tick(6, Stage::S2, Some(Stage::S2)), None);
        // The operator prompts S4; the oracle still says S2: the prompt stands until the oracle
        // sees a transition of its own.
        assert_eq!(s.on_tick(7, Stage::S4, Some(Stage::S2)), None);
        assert_eq!(s.on_tick(8, Stage::S4, Some(Stage::S3)), Some((Stage::S3, "oracle")));
    }

    #[test]
    fn oracle_advanced_sequences_only_take_the_next_listed_stage() {
        let mut s = StageSource::new(
            StageSourceKind::Sequence,
            Some(vec![Stage::S1, Stage::S4, Stage::S5]),
            None,
            Advance::Oracle,
            None,
            true,
        )
        .unwrap();
        assert_eq!(s.on_tick(1, Stage::S1, Some(Stage::S2)), None, "S2 is not in the list");
        assert_eq!(s.on_tick(2, Stage::S1, Some(Stage::S4)), Some((Stage::S4, "sequence")));
    }

    #[test]
    fn random_changes_are_seeded_and_dwell() {
        let run = |seed| {
            let mut s =
                StageSource::new(StageSourceKind::Random, None, None, Advance::Operator, Some(seed), false).unwrap();
            let mut stage = Stage::S1;
            let mut changes = vec![];
            for t in 0..3000 {
                if let Some((n, _)) = s.on_tick(t, stage, None) {
                    changes.push((t, n));
                    stage = n;
                }
            }
            changes
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
        let c = run(1);
        assert!(c.len() > 10);
        assert!(c.windows(2).all(|w| w[1].0 - w[0].0 >= 30), "at least 1 s per stage");
    }
}
