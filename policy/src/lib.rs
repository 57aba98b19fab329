//! `stageact-policy`: run a StageACT (stage-conditioned ACT) ONNX policy, raw inputs to raw
//! actions, with tract.
//!
//! The crate owns the model side of the console and nothing else (no async runtime, no network,
//! no GPU unless asked for: the optional `cuda` feature):
//!
//! - [`contract`]: the `stageact.*` metadata an export carries (dims, names, image and
//!   normalisation stats), read from ONNX `metadata_props` or a sidecar `<model>.json`, and
//!   validated against the graph;
//! - [`norm`]: the normalisation formulas, exactly as the PyTorch side applies them;
//! - [`preprocess`]: camera frame (u8 RGB/BGR, any size) → normalised NCHW tensor;
//! - [`runner`]: loading with tract (concrete shapes, optimised, planned once, state reused) and
//!   [`Policy::run`];
//! - [`device`]: `--device cpu|cuda|auto`, tract's CUDA runtime behind the `cuda` feature and the
//!   fallback to the CPU with its reason;
//! - [`tune`]: load-time kernel choices where tract's cost model is slow for small policy nets;
//! - [`tiled_conv`]: the direct AVX-512 convolution op `tune` puts in place of tract's im2col for
//!   the backbone convolutions past the stem;
//! - [`scheduler`]: [`ActionScheduler`], temporal ensembling or chunked execution with latency
//!   alignment and stage-change flushes;
//! - [`estimator`]: [`StageEstimator`], the stage estimator's own contract and runner (a second
//!   small model: frame, state and arm torques to stage probabilities).
//!
//! Each module's docs are the reference for its part: the ONNX contract an export must satisfy
//! (tensors, `stageact.*` keys, sidecar, two head cameras, refusals) is in [`contract`], the
//! formulas in [`norm`], the resize and the tables in [`preprocess`], loading and threads in
//! [`runner`], the convolution rewrites in [`tune`], chunk execution in [`scheduler`].
//!
//! ```no_run
//! use stageact_policy::{Frame, LoadOptions, Observation, Policy};
//! # fn main() -> Result<(), stageact_policy::PolicyError> {
//! let mut policy = Policy::load("policy/models/fixtures/stageact_tiny.onnx".as_ref(), &LoadOptions::default())?;
//! let frame = vec![0u8; 480 * 640 * 3];
//! let qpos = vec![0.0f32; policy.contract().state_dim];
//! let mut stage = vec![0.0f32; policy.contract().num_stages];
//! policy.contract().one_hot(0, &mut stage);
//! let chunk = policy.run(&Observation { frame: Frame::rgb(&frame, 640, 480), qpos: &qpos, stage: &stage })?;
//! assert_eq!(chunk.len(), 100 * 32);
//! # Ok(()) }
//! ```
//!
//! # Measuring
//!
//! `cargo bench -p stageact-policy` (criterion). `policy/examples/profile_plan.rs` times every node
//! of tract's plan; `ab_runtime.rs` and `ab_models.rs` interleave load/run variants or model files.
//! The `stageact model inspect | run | bench` commands and the comparison with onnxruntime
//! (`policy/train/bench_onnxruntime.py`) are in the server crate's `cli::model` docs. tract runs
//! the 120×160 reference network (`fixtures/stageact_tiny.onnx`) in 1.2–1.3× onnxruntime's time at
//! one thread and 1.44–1.47× at two (medians of interleaved rounds, back to back and paced at
//! 30 Hz), inside the ≤ 1.5× target but close to it at two threads, measured on x86 with AVX-512
//! (`BENCHMARKS.md`, "Closing the gap").

#![warn(missing_docs)]

pub mod contract;
pub mod device;
pub mod error;
pub mod estimator;
pub mod norm;
pub mod plane_downsample;
pub mod plane_max_pool;
pub mod preprocess;
pub mod row_layer_norm;
pub mod row_softmax;
pub mod runner;
pub mod scheduler;
#[cfg(test)]
mod test_values;
pub mod tiled_conv;
pub mod tune;

pub use contract::{ColorOrder, Contract, ImageSpec, ResizeFilter, View};
pub use device::{Device, Placement};
pub use error::{PolicyError, Result};
pub use estimator::{EstimatorContract, StageEstimator};
pub use norm::Norm;
pub use preprocess::{Frame, ImagePreprocessor};
pub use runner::{LoadOptions, ModelFile, Observation, Policy, Sidecar};
pub use scheduler::{ActionScheduler, Inserted, Mode, SchedulerConfig, SchedulerStats, StageChange, Ticket};

/// The bundled default model, relative to the repository root.
pub const BUNDLED_MODEL: &str = "policy/models/stageact_door.onnx";

/// Absolute path of the bundled models directory in this source tree.
pub fn models_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models")
}

/// The runtime's test fixtures: models with random weights (and golden vectors) that exercise the
/// contract, the runner and the fault paths; they are not policies.
pub fn fixtures_dir() -> std::path::PathBuf {
    models_dir().join("fixtures")
}
