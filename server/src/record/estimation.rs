//! How a stage estimate is scored against the simulator's oracle (issue 19): per tick, whether the
//! estimate's most likely stage is the oracle's (accuracy, per stage, and the confusion matrix);
//! for the estimate followed with hysteresis (the stage an `auto` run follows, a `suggest` run's
//! suggestion), how many ticks after each of the oracle's transitions it got there (the transition
//! delay), and how often an operator would have had to step in: a transition it did not make
//! within [`OVERRIDE_AFTER`] ticks, or a move to a stage the oracle was not in.
//!
//! A run whose stage did not follow the estimate (an oracle run with the estimator beside it) is
//! scored as a `suggest` run would have gone with an operator who watches the oracle: the
//! estimate followed with the same hysteresis, and each transition it has not made within
//! [`OVERRIDE_AFTER`] ticks prompted by the operator (an override, and the follower starts again
//! there). That is the "how often would `suggest` have needed an override" figure, on runs whose
//! stage was right throughout.

use serde::{Deserialize, Serialize};

use crate::stage::Stage;
use crate::stage::follow::{FollowRules, StageFollower};

/// Ticks a followed estimate may lag the oracle before an operator would have overridden it
/// (0.5 s at 30 Hz).
pub const OVERRIDE_AFTER: u64 = 15;

/// One tick as scored: the oracle's stage, the estimate, and the stage the estimate was followed
/// to (if the run's source follows it).
#[derive(Debug, Clone, Copy)]
pub struct ScoredTick {
    /// The oracle's stage.
    pub oracle: Stage,
    /// P(S1) … P(S5), if there was an estimate.
    pub estimate: Option<[f32; 5]>,
    /// The followed stage, if the source follows the estimate.
    pub followed: Option<Stage>,
}

/// One run's (or, added up, many runs') score.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EstimationScore {
    /// Ticks with an estimate.
    pub ticks: u64,
    /// Of them, the estimate's most likely stage was the oracle's.
    pub agree: u64,
    /// `confusion[oracle][estimate]`, S1 first.
    pub confusion: [[u64; 5]; 5],
    /// Ticks with a followed stage, and of them those where it was the oracle's.
    pub followed_ticks: u64,
    /// See `followed_ticks`.
    pub followed_agree: u64,
    /// For each of the oracle's transitions while the estimate was followed: ticks until the
    /// followed stage reached the oracle's new stage, negative when it got there first (by at
    /// most OVERRIDE_AFTER ticks); None: it did not before the oracle moved on or the run ended.
    pub delays: Vec<Option<i64>>,
    /// Moves of the followed stage to a stage the oracle did not reach within OVERRIDE_AFTER
    /// ticks.
    pub wrong_moves: u64,
    /// Ticks whose followed stage was simulated (a suggest run with an operator watching the
    /// oracle, over a run that did not follow the estimate).
    #[serde(default)]
    pub simulated_ticks: u64,
}

fn argmax(p: &[f32; 5]) -> usize {
    let mut best = 0;
    for i in 1..5 {
        if p[i] > p[best] {
            best = i;
        }
    }
    best
}

impl EstimationScore {
    /// Scores one run's ticks, in order.
    pub fn of_run(ticks: &[ScoredTick]) -> EstimationScore {
        let mut s = EstimationScore::default();
        // Without a followed stage of its own, the suggestion an operator would have seen.
        let mut simulated = StageFollower::new(FollowRules::default(), ticks.first().map_or(Stage::S1, |t| t.oracle));
        // The oracle's transition being waited for: (its stage, ticks since).
        let mut waiting: Option<(Stage, u64)> = None;
        // A move of the followed stage ahead of the oracle: (its stage, ticks since). The oracle
        // getting there within OVERRIDE_AFTER ticks makes it an early transition (a negative
        // delay); otherwise it was a wrong move.
        let mut early: Option<(Stage, u64)> = None;
        let mut last_oracle: Option<Stage> = None;
        let mut last_followed: Option<Stage> = None;
        for t in ticks {
            if let Some(p) = &t.estimate {
                let e = argmax(p);
                s.ticks += 1;
                s.agree += u64::from(e == t.oracle.index());
                s.confusion[t.oracle.index()][e] += 1;
            }
            let followed = match (t.followed, &t.estimate) {
                (Some(f), _) => f,
                (None, Some(p)) => {
                    let _ = simulated.update(p);
                    // The operator steps in for a transition the suggestion has not made in time,
                    // and for a wrong suggestion once it is one.
                    let late = waiting.filter(|(target, n)| *n > OVERRIDE_AFTER && simulated.current() != *target);
                    let wrong = early.filter(|(_, age)| *age >= OVERRIDE_AFTER);
                    if let Some((target, _)) = late {
                        simulated.prompt(target);
                    } else if wrong.is_some() {
                        simulated.prompt(t.oracle);
                    }
                    s.simulated_ticks += 1;
                    simulated.current()
                }
                (None, None) => {
                    last_oracle = Some(t.oracle);
                    continue;
                }
            };
            if last_oracle.is_some_and(|o| o != t.oracle) {
                if waiting.take().is_some() {
                    s.delays.push(None);
                }
                match early {
                    Some((x, age)) if x == t.oracle => {
                        s.delays.push(Some(-(age as i64)));
                        early = None;
                    }
                    _ => waiting = Some((t.oracle, 0)),
                }
            }
            if last_followed.is_some_and(|f| f != followed) {
                if early.take().is_some() {
                    s.wrong_moves += 1;
                }
                if followed != t.oracle {
                    early = Some((followed, 0));
                }
            }
            if let Some((target, n)) = waiting {
                if followed == target {
                    s.delays.push(Some(n as i64));
                    waiting = None;
                } else {
                    waiting = Some((target, n + 1));
                }
            }
            if let Some((x, age)) = early {
                if age >= OVERRIDE_AFTER {
                    s.wrong_moves += 1;
                    early = None;
                } else {
                    early = Some((x, age + 1));
                }
            }
            s.followed_ticks += 1;
            s.followed_agree += u64::from(followed == t.oracle);
            last_oracle = Some(t.oracle);
            last_followed = Some(followed);
        }
        if waiting.is_some() {
            s.delays.push(None);
        }
        s.wrong_moves += u64::from(early.is_some());
        s
    }

    /// Adds another score to this one.
    pub fn add(&mut self, o: &EstimationScore) {
        self.ticks += o.ticks;
        self.agree += o.agree;
        for (row, orow) in self.confusion.iter_mut().zip(&o.confusion) {
            for (c, oc) in row.iter_mut().zip(orow) {
                *c += oc;
            }
        }
        self.followed_ticks += o.followed_ticks;
        self.followed_agree += o.followed_agree;
        self.delays.extend_from_slice(&o.delays);
        self.wrong_moves += o.wrong_moves;
        self.simulated_ticks += o.simulated_ticks;
    }

    /// Transitions an operator would have had to make by hand, and wrong moves to undo.
    pub fn overrides_needed(&self) -> u64 {
        self.delays.iter().filter(|d| d.is_none_or(|n| n > OVERRIDE_AFTER as i64)).count() as u64 + self.wrong_moves
    }

    /// The median delay of the transitions that were made, ticks.
    pub fn median_delay(&self) -> Option<i64> {
        let mut d: Vec<i64> = self.delays.iter().flatten().copied().collect();
        d.sort_unstable();
        d.get(d.len() / 2).copied().filter(|_| !d.is_empty())
    }

    /// The summary `stageact eval` reports: accuracy overall and per stage (of the oracle's
    /// ticks in it), the followed stage's agreement, delays, misses and overrides.
    pub fn summary(&self, episodes: usize) -> serde_json::Value {
        let ratio = |a: u64, n: u64| if n > 0 { Some(a as f64 / n as f64) } else { None };
        let per_stage: serde_json::Map<String, serde_json::Value> = Stage::ALL
            .iter()
            .map(|st| {
                let row = &self.confusion[st.index()];
                (st.name().to_owned(), serde_json::json!(ratio(row[st.index()], row.iter().sum())))
            })
            .collect();
        let made = self.delays.iter().flatten().count();
        serde_json::json!({
            "ticks": self.ticks,
            "accuracy": ratio(self.agree, self.ticks),
            "per_stage": per_stage,
            "confusion": self.confusion,
            "followed_agreement": ratio(self.followed_agree, self.followed_ticks),
            "transitions": self.delays.len(),
            "transitions_made": made,
            "median_delay_ticks": self.median_delay(),
            "wrong_moves": self.wrong_moves,
            "overrides_needed": self.overrides_needed(),
            "overrides_per_episode": if episodes > 0 { Some(self.overrides_needed() as f64 / episodes as f64) } else { None },
            "followed": if self.simulated_ticks > 0 { "a simulated suggest run (operator prompts what the suggestion misses)" } else { "the run's stage" },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Stage::*;

    fn tick(oracle: Stage, best: Stage, followed: Option<Stage>) -> ScoredTick {
        let mut p = [0.0; 5];
        p[best.index()] = 1.0;
        ScoredTick { oracle, estimate: Some(p), followed }
    }

    #[test]
    fn accuracy_confusion_and_delays_are_counted_against_the_oracle() {
        // The oracle goes S1 → S2 at tick 2; the estimate sees it at tick 3, the follower at 5.
        let ticks = [
            tick(S1, S1, Some(S1)),
            tick(S1, S1, Some(S1)),
            tick(S2, S1, Some(S1)),
            tick(S2, S2, Some(S1)),
            tick(S2, S2, Some(S1)),
            tick(S2, S2, Some(S2)),
            tick(S2, S2, Some(S2)),
        ];
        let s = EstimationScore::of_run(&ticks);
        assert_eq!((s.ticks, s.agree), (7, 6));
        assert_eq!(s.confusion[S2.index()][S1.index()], 1);
        assert_eq!(s.delays, [Some(3)]);
        assert_eq!((s.followed_ticks, s.followed_agree), (7, 4));
        assert_eq!((s.wrong_moves, s.overrides_needed()), (0, 0));
        assert_eq!(s.median_delay(), Some(3));
    }

    #[test]
    fn a_move_a_few_ticks_ahead_of_the_oracle_is_an_early_transition_not_a_wrong_move() {
        let mut ticks = vec![tick(S1, S1, Some(S1)); 3];
        ticks.extend([tick(S1, S2, Some(S2)); 2]);
        ticks.extend([tick(S2, S2, Some(S2)); 3]);
        let s = EstimationScore::of_run(&ticks);
        assert_eq!(s.delays, [Some(-2)]);
        assert_eq!((s.wrong_moves, s.overrides_needed()), (0, 0));
        // Ahead by more than OVERRIDE_AFTER ticks: a wrong move, and the transition still counts.
        let mut far = vec![tick(S1, S1, Some(S1))];
        far.extend(vec![tick(S1, S2, Some(S2)); OVERRIDE_AFTER as usize + 2]);
        far.push(tick(S2, S2, Some(S2)));
        let f = EstimationScore::of_run(&far);
        assert_eq!((f.wrong_moves, f.delays.clone()), (1, vec![Some(0)]));
        assert_eq!(f.overrides_needed(), 1);
    }

    #[test]
    fn a_missed_transition_and_a_wrong_move_each_need_an_override() {
        // The oracle goes S1 → S4 → S5; the follower never reaches S4 and wanders into S3.
        let mut ticks = vec![tick(S1, S1, Some(S1)); 3];
        ticks.extend([tick(S4, S3, Some(S3)); 4]);
        ticks.extend([tick(S5, S5, Some(S5)); 2]);
        let s = EstimationScore::of_run(&ticks);
        assert_eq!(s.delays, [None, Some(0)]);
        assert_eq!(s.wrong_moves, 1, "S1 → S3 while the oracle was in S4");
        assert_eq!(s.overrides_needed(), 2);
        // A late transition (over OVERRIDE_AFTER ticks) needs one too.
        let mut late = vec![tick(S1, S1, Some(S1))];
        late.extend(vec![tick(S2, S1, Some(S1)); OVERRIDE_AFTER as usize + 1]);
        late.push(tick(S2, S2, Some(S2)));
        let l = EstimationScore::of_run(&late);
        assert_eq!(l.delays, [Some(OVERRIDE_AFTER as i64 + 1)]);
        assert_eq!(l.overrides_needed(), 1);
    }

    #[test]
    fn a_run_that_did_not_follow_the_estimate_is_scored_as_a_suggest_run_would_have_gone() {
        // The oracle goes S1 → S2 at tick 3; the estimate agrees at once: the simulated suggestion
        // follows after the 5 estimates a move forward needs (delay 4), no override.
        let mut ticks = vec![tick(S1, S1, None); 3];
        ticks.extend(vec![tick(S2, S2, None); 8]);
        let s = EstimationScore::of_run(&ticks);
        assert_eq!((s.ticks, s.agree, s.simulated_ticks), (11, 11, 11));
        assert_eq!(s.delays, [Some(4)]);
        assert_eq!(s.overrides_needed(), 0);
        // The estimate never sees S4: the operator prompts it after OVERRIDE_AFTER ticks (one
        // override), and the suggestion is S4 from then on.
        let mut missed = vec![tick(S1, S1, None); 2];
        missed.extend(vec![tick(S4, S1, None); OVERRIDE_AFTER as usize + 3]);
        let m = EstimationScore::of_run(&missed);
        assert_eq!(m.delays, [Some(OVERRIDE_AFTER as i64 + 1)]);
        assert_eq!(m.overrides_needed(), 1);
        assert_eq!(m.followed_agree, 2 + 2, "S1 twice, then S4 from the prompt on");
        // Ticks without an estimate are not scored at all.
        let mut s2 = EstimationScore::of_run(&[ScoredTick { oracle: S2, estimate: None, followed: None }]);
        assert_eq!((s2.ticks, s2.followed_ticks), (0, 0));
        s2.add(&s);
        assert_eq!((s2.ticks, s2.confusion[S2.index()][S2.index()]), (11, 8));
    }
}
