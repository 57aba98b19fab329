//! Shared harness for the end-to-end tests in `tests/e2e/`.

use std::path::PathBuf;

/// A fresh, empty scratch directory for one test, unique per process.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stageact-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("create {}: {e}", dir.display()));
    dir
}

/// A deterministic textured RGB frame of `h`×`w`.
pub fn textured_frame(h: usize, w: usize, seed: usize) -> Vec<u8> {
    (0..h * w * 3).map(|i| (((i + seed * 7919) * 2_654_435_761usize) >> 13) as u8).collect()
}
