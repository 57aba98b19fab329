//! Following a stage estimate with hysteresis: the rules by which an automatic stage source moves
//! the stage a run is in, from a stream of per-stage probabilities (one per estimate), so that a
//! wavering estimate does not flip the policy's stage input back and forth.
//!
//! A move forward needs the estimate's most likely stage to hold at or above a confidence threshold
//! for `hold` estimates in a row; a step back needs stronger evidence for longer (a wrong step back
//! throws away progress — a push prompted back to the approach). An operator's prompt always wins
//! and starts the count again. An estimate that is not a probability vector (NaN, negative, not
//! summing to about 1) is no evidence: it is counted and breaks the streak.
//!
//! ```
//! use stageact_task::Stage;
//! use stageact_task::follow::{FollowRules, StageFollower};
//!
//! let mut f = StageFollower::new(FollowRules::default(), Stage::S1);
//! let s2 = [0.1, 0.85, 0.05, 0.0, 0.0];
//! let moves: Vec<_> = (0..5).map(|_| f.update(&s2)).collect();
//! assert_eq!(moves, [None, None, None, None, Some(Stage::S2)]); // held for 5 estimates
//! ```

use crate::Stage;

/// When a [`StageFollower`] moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FollowRules {
    /// Forward: the most likely stage's probability must be at least this.
    pub forward_confidence: f32,
    /// Forward: for this many estimates in a row.
    pub forward_hold: u32,
    /// Back: the most likely (earlier) stage's probability must be at least this.
    pub back_confidence: f32,
    /// Back: for this many estimates in a row.
    pub back_hold: u32,
}

impl Default for FollowRules {
    /// 0.7 held 5 estimates forward (1/6 s at 30 Hz), 0.9 held 15 back (0.5 s).
    fn default() -> Self {
        FollowRules { forward_confidence: 0.7, forward_hold: 5, back_confidence: 0.9, back_hold: 15 }
    }
}

/// Why a rule set is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RulesError {
    /// A confidence outside (0, 1].
    #[error("{field} must be in (0, 1], found {found}")]
    Confidence {
        /// Which one.
        field: &'static str,
        /// The value given.
        found: f32,
    },
    /// A hold of zero estimates.
    #[error("{field} must be at least 1 estimate, found 0")]
    Hold {
        /// Which one.
        field: &'static str,
    },
    /// Stepping back on weaker evidence than moving forward.
    #[error(
        "back_confidence ({back}) must be at least forward_confidence ({forward}): a step back needs the stronger evidence"
    )]
    WeakerBack {
        /// `back_confidence`.
        back: f32,
        /// `forward_confidence`.
        forward: f32,
    },
}

impl FollowRules {
    /// Checks the rules: confidences in (0, 1], holds of at least one estimate, and a step back
    /// never easier than a step forward.
    pub fn validate(&self) -> Result<(), RulesError> {
        for (field, found) in
            [("forward_confidence", self.forward_confidence), ("back_confidence", self.back_confidence)]
        {
            if !(found > 0.0 && found <= 1.0) {
                return Err(RulesError::Confidence { field, found });
            }
        }
        for (field, hold) in [("forward_hold", self.forward_hold), ("back_hold", self.back_hold)] {
            if hold == 0 {
                return Err(RulesError::Hold { field });
            }
        }
        if self.back_confidence < self.forward_confidence {
            return Err(RulesError::WeakerBack { back: self.back_confidence, forward: self.forward_confidence });
        }
        Ok(())
    }
}

/// The stage an automatic source gives, from a stream of estimates (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct StageFollower {
    rules: FollowRules,
    current: Stage,
    /// The stage the current streak is for, and its length.
    streak: Option<(Stage, u32)>,
    /// Estimates that were not probability vectors.
    rejected: u64,
}

impl StageFollower {
    /// Starts in `start` (unchecked rules: see [`FollowRules::validate`]).
    pub fn new(rules: FollowRules, start: Stage) -> StageFollower {
        StageFollower { rules, current: start, streak: None, rejected: 0 }
    }

    /// The stage it gives now.
    pub fn current(&self) -> Stage {
        self.current
    }

    /// Estimates refused as not probability vectors so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// An operator's prompt: the stage is `stage` now, and any streak starts again.
    pub fn prompt(&mut self, stage: Stage) {
        self.current = stage;
        self.streak = None;
    }

    /// One estimate (a probability per stage, S1 first). Returns the new stage when it moves.
    pub fn update(&mut self, probs: &[f32; 5]) -> Option<Stage> {
        let sum: f32 = probs.iter().sum();
        if probs.iter().any(|p| !p.is_finite() || *p < 0.0) || (sum - 1.0).abs() > 0.01 {
            self.rejected += 1;
            self.streak = None;
            return None;
        }
        let (best, p) =
            probs.iter().enumerate().fold((0, f32::MIN), |(bi, bp), (i, &p)| if p > bp { (i, p) } else { (bi, bp) });
        let best = Stage::ALL[best];
        let (confidence, hold) = match best.cmp(&self.current) {
            std::cmp::Ordering::Equal => {
                self.streak = None;
                return None;
            }
            std::cmp::Ordering::Greater => (self.rules.forward_confidence, self.rules.forward_hold),
            std::cmp::Ordering::Less => (self.rules.back_confidence, self.rules.back_hold),
        };
        if p < confidence {
            self.streak = None;
            return None;
        }
        let held = match self.streak {
            Some((s, n)) if s == best => n + 1,
            _ => 1,
        };
        if held >= hold {
            self.current = best;
            self.streak = None;
            Some(best)
        } else {
            self.streak = Some((best, held));
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_hot(stage: Stage, p: f32) -> [f32; 5] {
        let rest = (1.0 - p) / 4.0;
        let mut v = [rest; 5];
        v[stage.index()] = p;
        v
    }

    /// Feeds a scripted stream, returns the stage after each estimate.
    fn follow(f: &mut StageFollower, stream: &[(Stage, f32, usize)]) -> Vec<Stage> {
        let mut out = vec![];
        for &(stage, p, n) in stream {
            for _ in 0..n {
                f.update(&one_hot(stage, p));
                out.push(f.current());
            }
        }
        out
    }

    #[test]
    fn forward_after_exactly_the_hold_and_a_broken_streak_starts_again() {
        let mut f = StageFollower::new(FollowRules::default(), Stage::S1);
        // Four confident S2 estimates, one wavering one, then five: moves on the fifth of those.
        let got = follow(&mut f, &[(Stage::S2, 0.8, 4), (Stage::S2, 0.5, 1), (Stage::S2, 0.8, 5)]);
        assert!(got[..9].iter().all(|&s| s == Stage::S1), "{got:?}");
        assert_eq!(got[9], Stage::S2);
        // A streak for another stage does not count towards this one.
        let mut f = StageFollower::new(FollowRules::default(), Stage::S2);
        let got = follow(&mut f, &[(Stage::S3, 0.8, 4), (Stage::S4, 0.8, 4)]);
        assert!(got.iter().all(|&s| s == Stage::S2), "{got:?}");
    }

    #[test]
    fn a_stage_may_be_skipped_forward_as_on_a_latch_free_door() {
        let mut f = StageFollower::new(FollowRules::default(), Stage::S1);
        let got = follow(&mut f, &[(Stage::S4, 0.9, 5)]);
        assert_eq!(got.last(), Some(&Stage::S4));
    }

    #[test]
    fn a_step_back_needs_stronger_evidence_for_longer() {
        let mut f = StageFollower::new(FollowRules::default(), Stage::S4);
        // Confident enough to move forward, not back; then strong but too short; then enough.
        let got = follow(&mut f, &[(Stage::S2, 0.85, 30), (Stage::S2, 0.95, 14), (Stage::S3, 0.95, 1)]);
        assert!(got.iter().all(|&s| s == Stage::S4), "{got:?}");
        let got = follow(&mut f, &[(Stage::S2, 0.95, 15)]);
        assert_eq!(got[13], Stage::S4);
        assert_eq!(got[14], Stage::S2);
    }

    #[test]
    fn an_operator_prompt_wins_and_restarts_the_count() {
        let mut f = StageFollower::new(FollowRules::default(), Stage::S1);
        follow(&mut f, &[(Stage::S2, 0.9, 4)]);
        f.prompt(Stage::S3);
        assert_eq!(f.current(), Stage::S3);
        // The estimate still says S2: going back there takes the full back hold from now.
        let got = follow(&mut f, &[(Stage::S2, 0.95, 14)]);
        assert!(got.iter().all(|&s| s == Stage::S3), "{got:?}");
        assert_eq!(f.update(&one_hot(Stage::S2, 0.95)), Some(Stage::S2));
    }

    #[test]
    fn estimates_that_are_not_probabilities_are_no_evidence() {
        let mut f = StageFollower::new(FollowRules::default(), Stage::S1);
        follow(&mut f, &[(Stage::S2, 0.9, 4)]);
        for bad in [[f32::NAN, 1.0, 0.0, 0.0, 0.0], [-0.5, 1.5, 0.0, 0.0, 0.0], [0.0, 0.9, 0.0, 0.0, 0.0]] {
            assert_eq!(f.update(&bad), None, "{bad:?}");
        }
        assert_eq!(f.rejected(), 3);
        // The streak was broken: four more are not enough, the fifth is.
        let got = follow(&mut f, &[(Stage::S2, 0.9, 5)]);
        assert_eq!(&got[3..], [Stage::S1, Stage::S2]);
    }

    #[test]
    fn rules_are_checked_and_the_problem_named() {
        assert_eq!(FollowRules::default().validate(), Ok(()));
        let bad = FollowRules { forward_confidence: 1.5, ..FollowRules::default() };
        assert_eq!(bad.validate().unwrap_err().to_string(), "forward_confidence must be in (0, 1], found 1.5");
        let bad = FollowRules { back_hold: 0, ..FollowRules::default() };
        assert!(bad.validate().unwrap_err().to_string().starts_with("back_hold must be at least 1"));
        let bad = FollowRules { back_confidence: 0.6, ..FollowRules::default() };
        assert!(matches!(bad.validate(), Err(RulesError::WeakerBack { .. })));
    }
}
