//! Small synchronisation helpers shared by the bridge, camera, simulator and CLI threads.

use std::sync::{Mutex, MutexGuard, PoisonError};

/// Locks `m`, carrying on if another thread panicked while holding it: every mutex in this crate
/// guards plain data that is copied in and out whole, so a poisoned lock holds nothing half-done.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}
