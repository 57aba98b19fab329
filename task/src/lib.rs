//! `stageact-task`: the door-opening task's vocabulary, shared by the console, the simulator and
//! the tools without either depending on the other — its five stages (StageACT paper, DESIGN §1),
//! by the names models and operators use — and [`follow`], the hysteresis by which an automatic
//! stage source moves from one stage to the next on a stream of estimates.
//!
//! ```
//! use stageact_task::Stage;
//!
//! assert_eq!(Stage::parse("s3"), Some(Stage::S3));
//! assert_eq!(Stage::S3.next(), Some(Stage::S4));
//! assert_eq!(Stage::S4.index(), 3); // the one-hot position a model's stage input uses
//! ```

pub mod follow;

use serde::{Deserialize, Serialize};

/// One stage of the door-opening task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Stage {
    /// Search for the handle (turn until it is in view).
    S1,
    /// Approach the handle with the left arm.
    S2,
    /// Rotate (press) the handle down until the latch releases.
    S3,
    /// Push the door with the right arm while walking through.
    S4,
    /// Stop walking and lower the arms to rest.
    S5,
}

impl Stage {
    /// All stages in order.
    pub const ALL: [Stage; 5] = [Stage::S1, Stage::S2, Stage::S3, Stage::S4, Stage::S5];

    /// `S1` … `S5`.
    pub fn name(self) -> &'static str {
        ["S1", "S2", "S3", "S4", "S5"][self.index()]
    }

    /// 0 … 4 (the one-hot position).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The stage at one-hot position `i`.
    pub fn from_index(i: usize) -> Option<Stage> {
        Stage::ALL.get(i).copied()
    }

    /// Parses `S3`, `s3` or `3`.
    pub fn parse(s: &str) -> Option<Stage> {
        let t = s.trim();
        let digits = t.strip_prefix(['S', 's']).unwrap_or(t);
        digits.parse::<usize>().ok().and_then(|n| n.checked_sub(1)).and_then(Stage::from_index)
    }

    /// What the stage means, for people.
    pub fn description(self) -> &'static str {
        match self {
            Stage::S1 => "search for the handle",
            Stage::S2 => "approach the handle with the left arm",
            Stage::S3 => "press the handle",
            Stage::S4 => "push the door and walk through",
            Stage::S5 => "stop and lower the arms",
        }
    }

    /// The next stage in the canonical sequence.
    pub fn next(self) -> Option<Stage> {
        Stage::from_index(self.index() + 1)
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_parsing() {
        for s in Stage::ALL {
            assert_eq!(Stage::parse(s.name()), Some(s));
            assert_eq!(Stage::from_index(s.index()), Some(s));
        }
        assert_eq!(Stage::parse("s4"), Some(Stage::S4));
        assert_eq!(Stage::parse("2"), Some(Stage::S2));
        assert_eq!(Stage::parse("S0"), None);
        assert_eq!(Stage::parse("S6"), None);
        assert_eq!(Stage::S5.next(), None);
    }
}
