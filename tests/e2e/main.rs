//! End-to-end tests across crates, built as one test binary (ripgrep's layout): each module is a
//! concern, `stageact_tests` (in `src/`) is the shared harness.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

mod console;
mod recording;
