//! How the loop meets time: the one place where running against the wall clock and running in
//! lockstep differ. The tick never asks which of the two it is in; it asks its [`Pacing`] what to
//! do at the three points where they part, and the driver chose the pacing when it built the loop
//! ([`start`](super::start): real time; [`lockstep`](super::lockstep): lockstep).
//!
//! | | real time | lockstep |
//! | --- | --- | --- |
//! | a tick's record, recorder queue full | dropped and counted: the tick never waits for disk | waits for room: nothing is late on a virtual clock, and a batch run must record every tick |
//! | a run start, end or mark, queue full | kept and retried next tick | waits for room |
//! | camera frames into the recording | the recorder polls the camera itself | handed over by the tick, each new frame once (the recorder has no camera of its own) |
//! | a chunk just asked for | used when it arrives, ticks later (the scheduler aligns it) | waited for and used in the same tick, so an episode is the same on any machine |
//! | a stage estimate just asked for | used when it arrives | waited for and used in the same tick |
//!
//! Time itself comes from the driver too: every tick is given its `now` (the wall clock's instant
//! in real time, the virtual clock's in lockstep), and everything the loop decides on — watchdogs,
//! the robot's observation ages ([`Robot::observe`](crate::bridge::Robot::observe)), the camera's
//! age — is measured against it.

use std::collections::VecDeque;
use std::time::Duration;

use super::estimation::Estimation;
use super::inference::Inference;
use crate::record::recorder::{Record, RecorderTx};

/// How long a lockstep tick waits for its chunk before going on without it.
const LOCKSTEP_INFERENCE_WAIT: Duration = Duration::from_secs(60);

/// Real time or lockstep (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Pacing {
    /// A deadline ticker on the wall clock: nothing the tick does waits.
    RealTime,
    /// Stepped by [`Lockstep`](super::Lockstep) on a virtual clock, as fast as the machine goes.
    Lockstep,
}

impl Pacing {
    /// Hands one tick's record to the recorder.
    pub(super) fn record(self, rec: &RecorderTx, r: Record) {
        match self {
            Pacing::RealTime => rec.send(r),
            Pacing::Lockstep => rec.send_wait(r),
        }
    }

    /// Hands a run start, end or mark to the recorder; in real time one that does not fit is kept
    /// in `pending` (in order, behind any already there) for [`retry`](super::Loop::retry_control).
    pub(super) fn record_control(self, rec: &RecorderTx, r: Record, pending: &mut VecDeque<Record>) {
        match self {
            Pacing::Lockstep => rec.send_wait(r),
            Pacing::RealTime if !pending.is_empty() => pending.push_back(r),
            Pacing::RealTime => {
                if let Some(r) = rec.try_send(r) {
                    pending.push_back(r);
                }
            }
        }
    }

    /// Whether the tick hands each new camera frame to the recorder.
    pub(super) fn records_frames(self) -> bool {
        self == Pacing::Lockstep
    }

    /// Right after a chunk was asked for: whether its result is there to take in this tick
    /// (lockstep waits for it; real time goes on and takes it when it arrives).
    pub(super) fn result_now(self, inference: &Inference) -> bool {
        match self {
            Pacing::RealTime => false,
            Pacing::Lockstep => inference.wait(LOCKSTEP_INFERENCE_WAIT),
        }
    }

    /// The same for a stage estimate just asked for.
    pub(super) fn estimate_now(self, estimation: &Estimation) -> bool {
        match self {
            Pacing::RealTime => false,
            Pacing::Lockstep => estimation.wait(LOCKSTEP_INFERENCE_WAIT),
        }
    }
}
