//! Turning action chunks into one action per control tick.
//!
//! The scheduler owns the execution of chunks; nothing else in the console blends or queues
//! actions. Ticks are absolute control-tick numbers. A chunk is inserted with the tick of the
//! **observation** it was computed from; if inference took `d` ticks, the chunk's first `d`
//! actions are already in the past and are dropped, and the rest line up with the ticks they were
//! predicted for. So inference may run on another thread at any speed while the loop keeps
//! commanding at its rate — neither ACT's nor LeRobot's code models that latency.
//!
//! Modes:
//! - [`Mode::Ensemble`]: ACT's temporal ensembling. At tick t, every prediction made for t by
//!   earlier chunks is averaged with weights `exp(−k·i)`, `i = 0` for the **oldest** (k = 0.01 in
//!   ACT). Kept as a running weighted sum per future tick in a ring of `chunk_size` slots: O(dims)
//!   per inserted action and per tick, fixed memory, instead of ACT's O(T²) buffer.
//! - [`Mode::Chunk`]: LeRobot's `n_action_steps`: execute `n` actions of each chunk (starting at
//!   its aligned head), then the next (fresher) chunk replaces what is left.
//!   [`ActionScheduler::wants_chunk`]`(now, latency)` asks for the next chunk early enough that the
//!   queue never runs dry.
//!
//! As configuration ([`SchedulerConfig`], serde): `{"mode": "ensemble", "k": 0.01}` or
//! `{"mode": "chunk", "n_action_steps": n}`, with `"on_stage_change"`: `"flush"` (default) or
//! `"keep"`.
//!
//! A stage change ([`ActionScheduler::stage_changed`]) flushes every prediction made under the
//! previous stage and refuses chunks still in flight for it ([`StageChange::Flush`], the default),
//! or keeps them ([`StageChange::Keep`]). Without the flush, the ensemble would keep blending the
//! old stage's actions for up to `chunk_size` ticks. The console calls it only for a model that
//! takes the stage: a baseline's predictions do not depend on it, so they are kept.
//!
//! The scheduler never allocates after [`ActionScheduler::new`].

use serde::Serialize;

use crate::error::{PolicyError, Result};

/// How chunks become per-tick actions.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum Mode {
    /// ACT temporal ensembling with coefficient `k` (weights `exp(−k·i)`, oldest first).
    Ensemble {
        /// ACT uses 0.01 (at 50 Hz); 0 gives a plain mean; negative favours newer predictions.
        k: f32,
    },
    /// Execute `n_action_steps` actions of each chunk.
    Chunk {
        /// Actions executed per chunk, 1..=chunk_size.
        n_action_steps: usize,
    },
}

impl Default for Mode {
    fn default() -> Self {
        Mode::Ensemble { k: 0.01 }
    }
}

/// What a stage change does to predictions made under the previous stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageChange {
    /// Drop them, and refuse chunks in flight for the old stage (default).
    #[default]
    Flush,
    /// Keep blending them.
    Keep,
}

/// Scheduler settings.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct SchedulerConfig {
    /// The execution mode.
    #[serde(flatten)]
    pub mode: Mode,
    /// Stage-change policy.
    #[serde(default)]
    pub on_stage_change: StageChange,
}

/// Identifies what a chunk was computed from; take it with [`ActionScheduler::ticket`] when the
/// observation is captured and hand it back with the chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ticket {
    /// Control tick of the observation.
    pub obs_tick: u64,
    /// Stage epoch at that time.
    epoch: u64,
}

/// What [`ActionScheduler::insert`] did with a chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Inserted {
    /// Accepted; its first `dropped` actions were stale.
    Accepted {
        /// Actions dropped from the head (= ticks of latency).
        dropped: usize,
    },
    /// Every action was already in the past.
    Stale,
    /// Computed under a stage that has since been flushed (or before a reset).
    OtherStage,
}

/// Counters, for telemetry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct SchedulerStats {
    /// Chunks accepted.
    pub chunks_accepted: u64,
    /// Chunks refused because all their actions were in the past.
    pub chunks_stale: u64,
    /// Chunks refused because the stage changed while they were computed.
    pub chunks_other_stage: u64,
    /// Stale head actions dropped from accepted chunks.
    pub actions_dropped: u64,
    /// Ticks at which no action was available.
    pub ticks_starved: u64,
    /// Stage flushes.
    pub flushes: u64,
}

/// Per-tick action scheduling over a fixed ring of `chunk_size` future ticks.
#[derive(Debug)]
pub struct ActionScheduler {
    config: SchedulerConfig,
    chunk_size: usize,
    dims: usize,
    /// Per slot: weighted sum of predictions (`dims` values each).
    sum: Vec<f32>,
    /// Per slot: sum of weights.
    weight: Vec<f32>,
    /// Per slot: predictions added so far.
    count: Vec<u32>,
    /// Per slot: the absolute tick it holds, or `EMPTY`.
    slot_tick: Vec<u64>,
    /// `exp(−k·i)` for i in 0..chunk_size (ensemble mode).
    weights: Vec<f32>,
    out: Vec<f32>,
    epoch: u64,
    stats: SchedulerStats,
}

const EMPTY: u64 = u64::MAX;

impl ActionScheduler {
    /// A scheduler for chunks of `chunk_size` actions of `dims` values.
    pub fn new(config: SchedulerConfig, chunk_size: usize, dims: usize) -> Result<Self> {
        if chunk_size == 0 || dims == 0 {
            return Err(PolicyError::Scheduler {
                setting: "chunk_size/dims",
                expected: "both ≥ 1".into(),
                found: format!("{chunk_size}/{dims}"),
            });
        }
        let weights = match config.mode {
            Mode::Ensemble { k } => {
                if !k.is_finite() || k.abs() > 10.0 {
                    return Err(PolicyError::Scheduler {
                        setting: "ensemble.k",
                        expected: "a finite number in [-10, 10]".into(),
                        found: k.to_string(),
                    });
                }
                (0..chunk_size).map(|i| (-k * i as f32).exp()).collect()
            }
            Mode::Chunk { n_action_steps } => {
                if n_action_steps == 0 || n_action_steps > chunk_size {
                    return Err(PolicyError::Scheduler {
                        setting: "chunk.n_action_steps",
                        expected: format!("1..={chunk_size}"),
                        found: n_action_steps.to_string(),
                    });
                }
                vec![1.0; chunk_size]
            }
        };
        Ok(ActionScheduler {
            config,
            chunk_size,
            dims,
            sum: vec![0.0; chunk_size * dims],
            weight: vec![0.0; chunk_size],
            count: vec![0; chunk_size],
            slot_tick: vec![EMPTY; chunk_size],
            weights,
            out: vec![0.0; dims],
            epoch: 0,
            stats: SchedulerStats::default(),
        })
    }

    /// The settings.
    pub fn config(&self) -> &SchedulerConfig {
        &self.config
    }

    /// Counters so far.
    pub fn stats(&self) -> &SchedulerStats {
        &self.stats
    }

    /// Bytes held by the scheduler's buffers (fixed at construction).
    pub fn buffer_bytes(&self) -> usize {
        self.sum.capacity() * 4
            + self.weight.capacity() * 4
            + self.count.capacity() * 4
            + self.slot_tick.capacity() * 8
            + self.weights.capacity() * 4
            + self.out.capacity() * 4
    }

    /// The ticket for a chunk about to be computed from the observation of tick `obs_tick`.
    pub fn ticket(&self, obs_tick: u64) -> Ticket {
        Ticket { obs_tick, epoch: self.epoch }
    }

    fn clear(&mut self) {
        self.slot_tick.fill(EMPTY);
        self.count.fill(0);
        self.weight.fill(0.0);
    }

    /// Forgets everything (episode start); chunks in flight are refused when they arrive.
    pub fn reset(&mut self) {
        self.clear();
        self.epoch += 1;
    }

    /// The stage input changed. With [`StageChange::Flush`], drops every prediction and refuses
    /// chunks computed under the previous stage.
    pub fn stage_changed(&mut self) {
        if self.config.on_stage_change == StageChange::Flush {
            self.clear();
            self.epoch += 1;
            self.stats.flushes += 1;
        }
    }

    /// Adds a chunk (row-major `[chunk_size][dims]`) computed for `ticket`, at tick `now`.
    ///
    /// # Panics
    /// If `chunk` does not hold `chunk_size·dims` values (a programming error: the policy's
    /// contract fixes both).
    pub fn insert(&mut self, chunk: &[f32], ticket: Ticket, now: u64) -> Inserted {
        assert_eq!(chunk.len(), self.chunk_size * self.dims, "chunk length");
        if ticket.epoch != self.epoch {
            self.stats.chunks_other_stage += 1;
            return Inserted::OtherStage;
        }
        let start = ticket.obs_tick;
        let dropped = now.saturating_sub(start) as usize;
        if dropped >= self.chunk_size {
            self.stats.chunks_stale += 1;
            return Inserted::Stale;
        }
        let end = match self.config.mode {
            Mode::Ensemble { .. } => self.chunk_size,
            Mode::Chunk { n_action_steps } => {
                // The new chunk replaces whatever is left of the previous one.
                self.clear();
                (dropped + n_action_steps).min(self.chunk_size)
            }
        };
        let d = self.dims;
        for i in dropped..end {
            let tick = start + i as u64;
            let slot = (tick % self.chunk_size as u64) as usize;
            if self.slot_tick[slot] != tick {
                self.slot_tick[slot] = tick;
                self.count[slot] = 0;
                self.weight[slot] = 0.0;
                self.sum[slot * d..(slot + 1) * d].fill(0.0);
            }
            let n = self.count[slot] as usize;
            let w = self.weights[n.min(self.chunk_size - 1)];
            let acc = &mut self.sum[slot * d..(slot + 1) * d];
            for (a, &p) in acc.iter_mut().zip(&chunk[i * d..(i + 1) * d]) {
                *a += w * p;
            }
            self.weight[slot] += w;
            self.count[slot] += 1;
        }
        self.stats.chunks_accepted += 1;
        self.stats.actions_dropped += dropped as u64;
        Inserted::Accepted { dropped }
    }

    /// The action for tick `now`, consuming it; `None` if no prediction covers `now` (counted as
    /// a starved tick: the caller holds).
    pub fn next(&mut self, now: u64) -> Option<&[f32]> {
        let slot = (now % self.chunk_size as u64) as usize;
        if self.slot_tick[slot] != now || self.count[slot] == 0 {
            self.stats.ticks_starved += 1;
            return None;
        }
        let d = self.dims;
        let inv = 1.0 / self.weight[slot];
        for (o, &s) in self.out.iter_mut().zip(&self.sum[slot * d..(slot + 1) * d]) {
            *o = s * inv;
        }
        self.slot_tick[slot] = EMPTY;
        self.count[slot] = 0;
        self.weight[slot] = 0.0;
        Some(&self.out)
    }

    /// Consecutive ticks from `now` that already have an action.
    pub fn queued(&self, now: u64) -> usize {
        (0..self.chunk_size as u64)
            .take_while(|i| {
                let tick = now + i;
                let slot = (tick % self.chunk_size as u64) as usize;
                self.slot_tick[slot] == tick && self.count[slot] > 0
            })
            .count()
    }

    /// Whether a new chunk should be requested at `now`, given the expected inference latency in
    /// ticks. Ensembling wants one as often as inference can deliver; chunk mode when the queue
    /// would run dry before a chunk requested now arrives.
    pub fn wants_chunk(&self, now: u64, latency_ticks: usize) -> bool {
        match self.config.mode {
            Mode::Ensemble { .. } => true,
            Mode::Chunk { .. } => self.queued(now) <= latency_ticks,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const C: usize = 10;
    const D: usize = 3;

    fn chunk_of(mut f: impl FnMut(usize, usize) -> f32) -> Vec<f32> {
        (0..C * D).map(|j| f(j / D, j % D)).collect()
    }

    fn sched(mode: Mode, on_stage_change: StageChange) -> ActionScheduler {
        ActionScheduler::new(SchedulerConfig { mode, on_stage_change }, C, D).unwrap()
    }

    /// ACT's rule, written out directly: all chunks kept, predictions for t collected oldest first.
    fn act_reference(chunks: &[(u64, Vec<f32>)], t: u64, k: f32) -> Option<Vec<f32>> {
        let preds: Vec<&[f32]> = chunks
            .iter()
            .filter(|(start, _)| *start <= t && t < start + C as u64)
            .map(|(start, c)| &c[(t - start) as usize * D..(t - start + 1) as usize * D])
            .collect();
        if preds.is_empty() {
            return None;
        }
        let w: Vec<f64> = (0..preds.len()).map(|i| (-(k as f64) * i as f64).exp()).collect();
        let total: f64 = w.iter().sum();
        Some((0..D).map(|j| (preds.iter().zip(&w).map(|(p, w)| p[j] as f64 * w).sum::<f64>() / total) as f32).collect())
    }

    #[test]
    fn ensembling_matches_act_rule_over_a_long_sequence() {
        for k in [0.01f32, 0.5, 0.0, -0.1] {
            let mut s = sched(Mode::Ensemble { k }, StageChange::Flush);
            let mut all = Vec::new();
            let mut seed = 7u64;
            let mut rand = move || {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((seed >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
            };
            for t in 0..2000u64 {
                // A chunk every tick, as ACT queries the policy at every step.
                let c = chunk_of(|_, _| rand());
                assert_eq!(s.insert(&c, s.ticket(t), t), Inserted::Accepted { dropped: 0 });
                all.push((t, c));
                let got = s.next(t).unwrap().to_vec();
                let want = act_reference(&all, t, k).unwrap();
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() < 1e-5, "k {k} tick {t}: {got:?} vs {want:?}");
                }
            }
            assert_eq!(s.stats().ticks_starved, 0);
        }
    }

    #[test]
    fn the_oldest_prediction_weighs_most() {
        let mut s = sched(Mode::Ensemble { k: 1.0 }, StageChange::Flush);
        s.insert(&chunk_of(|_, _| 0.0), s.ticket(0), 0);
        s.next(0);
        s.insert(&chunk_of(|_, _| 1.0), s.ticket(1), 1);
        // Tick 1 has the old 0.0 (weight 1) and the new 1.0 (weight e^-1).
        let a = s.next(1).unwrap()[0];
        let e = (-1.0f32).exp();
        assert!((a - e / (1.0 + e)).abs() < 1e-6);
    }

    #[test]
    fn latency_alignment_drops_exactly_d_actions() {
        for mode in [Mode::Ensemble { k: 0.01 }, Mode::Chunk { n_action_steps: 5 }] {
            for d in 0..C as u64 {
                let mut s = sched(mode, StageChange::Flush);
                let ticket = s.ticket(100);
                let c = chunk_of(|step, j| (step * 10 + j) as f32);
                assert_eq!(s.insert(&c, ticket, 100 + d), Inserted::Accepted { dropped: d as usize });
                assert_eq!(s.stats().actions_dropped, d);
                // The action for tick 100+d is the chunk's entry d.
                assert_eq!(s.next(100 + d).unwrap(), &[d as f32 * 10.0, d as f32 * 10.0 + 1.0, d as f32 * 10.0 + 2.0]);
            }
            let mut s = sched(mode, StageChange::Flush);
            let ticket = s.ticket(0);
            assert_eq!(s.insert(&chunk_of(|_, _| 1.0), ticket, C as u64), Inserted::Stale);
        }
    }

    #[test]
    fn chunk_mode_executes_n_steps_then_starves_and_asks_in_time() {
        let mut s = sched(Mode::Chunk { n_action_steps: 4 }, StageChange::Flush);
        assert!(s.wants_chunk(0, 2));
        s.insert(&chunk_of(|step, _| step as f32), s.ticket(0), 1);
        assert_eq!(s.queued(1), 4);
        assert!(!s.wants_chunk(1, 2));
        for t in 1..5 {
            assert_eq!(s.next(t).unwrap()[0], t as f32);
        }
        assert!(s.next(5).is_none());
        assert_eq!(s.stats().ticks_starved, 1);
        // A newer chunk replaces the rest of the old one.
        let mut s = sched(Mode::Chunk { n_action_steps: 8 }, StageChange::Flush);
        s.insert(&chunk_of(|_, _| 1.0), s.ticket(0), 0);
        s.next(0);
        s.insert(&chunk_of(|_, _| 2.0), s.ticket(1), 2);
        assert_eq!(s.next(2).unwrap()[0], 2.0);
    }

    #[test]
    fn a_stage_change_flushes_and_refuses_chunks_in_flight() {
        let mut s = sched(Mode::Ensemble { k: 0.01 }, StageChange::Flush);
        s.insert(&chunk_of(|_, _| 1.0), s.ticket(0), 0);
        let in_flight = s.ticket(1);
        s.stage_changed();
        assert!(s.next(1).is_none(), "old-stage predictions are gone");
        assert_eq!(s.insert(&chunk_of(|_, _| 1.0), in_flight, 2), Inserted::OtherStage);
        s.insert(&chunk_of(|_, _| 5.0), s.ticket(2), 2);
        assert_eq!(s.next(2).unwrap(), &[5.0; 3], "only the new stage is blended");

        let mut keep = sched(Mode::Ensemble { k: 0.0 }, StageChange::Keep);
        keep.insert(&chunk_of(|_, _| 1.0), keep.ticket(0), 0);
        let in_flight = keep.ticket(1);
        keep.stage_changed();
        assert_eq!(keep.insert(&chunk_of(|_, _| 3.0), in_flight, 1), Inserted::Accepted { dropped: 0 });
        assert_eq!(keep.next(1).unwrap(), &[2.0; 3]);
    }

    #[test]
    fn memory_does_not_grow_with_episode_length() {
        let mut s = sched(Mode::Ensemble { k: 0.01 }, StageChange::Flush);
        let before = s.buffer_bytes();
        let c = chunk_of(|i, j| (i + j) as f32);
        for t in 0..200_000u64 {
            if t % 3 == 0 {
                let ticket = s.ticket(t.saturating_sub(2));
                s.insert(&c, ticket, t);
            }
            if t % 997 == 0 {
                s.stage_changed();
            }
            let _ = s.next(t);
        }
        assert_eq!(s.buffer_bytes(), before);
        assert_eq!(before, (C * D + C + C + 2 * C + C + D) * 4);
    }

    #[test]
    fn skipped_ticks_leave_no_stale_actions_behind() {
        let mut s = sched(Mode::Ensemble { k: 0.0 }, StageChange::Flush);
        s.insert(&chunk_of(|step, _| step as f32), s.ticket(0), 0);
        // The loop overran and skipped ticks 0..15: the slots those ticks used are reused safely.
        assert!(s.next(15).is_none());
        s.insert(&chunk_of(|_, _| 9.0), s.ticket(15), 15);
        assert_eq!(s.next(15).unwrap(), &[9.0; 3]);
    }

    #[test]
    fn bad_settings_are_refused_with_the_setting_named() {
        let e = ActionScheduler::new(
            SchedulerConfig { mode: Mode::Chunk { n_action_steps: 11 }, on_stage_change: StageChange::Flush },
            C,
            D,
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "scheduler setting `chunk.n_action_steps`: expected 1..=10, found 11");
        assert!(
            ActionScheduler::new(SchedulerConfig { mode: Mode::Ensemble { k: f32::NAN }, ..Default::default() }, C, D)
                .is_err()
        );
    }
}
