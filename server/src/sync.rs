//! Small synchronisation helpers shared by the bridge, camera, simulator and CLI threads.

use std::sync::{Mutex, MutexGuard, PoisonError};
use std::thread::ScopedJoinHandle;

/// Locks `m`, carrying on if another thread panicked while holding it: every mutex in this crate
/// guards plain data that is copied in and out whole, so a poisoned lock holds nothing half-done.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Joins scoped threads the whole way: waits until each OS thread has exited, its thread-local
/// destructors included, and passes a thread's panic on. `std::thread::scope`'s own join does
/// not: it returns once the closures have returned and detaches the threads, which may still be
/// running their thread-local destructors. A thread that rendered through EGL (every simulator
/// camera) tears its EGL thread state down there; one still doing so while the process exits
/// races the graphics libraries' own teardown at exit — seen as glibc's "corrupted size vs.
/// prev_size in fastbins" abort after an `eval` or `demos` had printed its results (a core dump
/// showed a job thread in `__libc_thread_freeres` beside the main thread in `_dl_fini`).
pub fn join_all<T>(handles: Vec<ScopedJoinHandle<'_, T>>) -> Vec<T> {
    handles.into_iter().map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn join_all_waits_for_each_thread_to_exit_after_its_thread_locals_are_dropped() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static DROPPED: AtomicUsize = AtomicUsize::new(0);
        struct Slow;
        impl Drop for Slow {
            fn drop(&mut self) {
                // Longer than a scope takes to return once the closures are done.
                std::thread::sleep(std::time::Duration::from_millis(50));
                DROPPED.fetch_add(1, Ordering::SeqCst);
            }
        }
        thread_local!(static STATE: std::cell::RefCell<Option<Slow>> = const { std::cell::RefCell::new(None) });
        let out = std::thread::scope(|scope| {
            let handles = (0..2)
                .map(|i| {
                    scope.spawn(move || {
                        STATE.with(|s| *s.borrow_mut() = Some(Slow));
                        i * 10
                    })
                })
                .collect();
            join_all(handles)
        });
        assert_eq!(out, [0, 10]);
        assert_eq!(
            DROPPED.load(Ordering::SeqCst),
            2,
            "both threads' thread-locals were dropped before join_all returned"
        );
    }
}
