//! The crate's one error type.
//!
//! Every message names the thing at fault (a metadata key, a tensor, a sidecar field), the
//! expected and the found value, and ends with the model file, so that a researcher who exported
//! a model from PyTorch can fix the exporter from the message alone.

use std::path::PathBuf;

/// Result alias for this crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;

/// Everything that can go wrong loading, validating or running a policy.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The model or sidecar file could not be read.
    #[error("failed to read {what}: {source}; file {path}")]
    Io {
        /// "model" or "sidecar".
        what: &'static str,
        /// The underlying error.
        source: std::io::Error,
        /// The file.
        path: PathBuf,
    },

    /// The file is not a parseable ONNX model.
    #[error("not a valid ONNX model: {message}; file {path}")]
    Onnx {
        /// What the ONNX parser said.
        message: String,
        /// The model file.
        path: PathBuf,
    },

    /// A required `stageact.*` metadata key is absent.
    #[error("metadata key `{key}` is missing{hint}; model {path}")]
    MissingKey {
        /// The key, e.g. `stageact.state_dim`.
        key: String,
        /// Extra advice (empty or starting with ": ").
        hint: String,
        /// The model file.
        path: PathBuf,
    },

    /// A metadata key (from the ONNX file or the sidecar) has a wrong value.
    #[error("metadata key `{key}`{origin}: expected {expected}, found {found}; model {path}")]
    BadKey {
        /// The key, e.g. `stageact.norm.qpos` or `stageact.norm.qpos.std`.
        key: String,
        /// Where the value came from: empty for the ONNX file, " (from sidecar FILE)" otherwise.
        origin: String,
        /// What the contract requires.
        expected: String,
        /// What the model carries.
        found: String,
        /// The model file.
        path: PathBuf,
    },

    /// The sidecar JSON is malformed.
    #[error("sidecar is not a JSON object of `stageact.*` keys: {message}; sidecar {path}")]
    Sidecar {
        /// What is wrong.
        message: String,
        /// The sidecar file.
        path: PathBuf,
    },

    /// A graph input or output disagrees with the contract.
    #[error("{direction} `{tensor}`: expected {expected}, found {found}; model {path}")]
    Tensor {
        /// "input" or "output".
        direction: &'static str,
        /// The tensor name.
        tensor: String,
        /// What the contract requires.
        expected: String,
        /// What the graph declares or tract inferred.
        found: String,
        /// The model file.
        path: PathBuf,
    },

    /// tract could not type, optimise or plan the graph.
    #[error("tract could not prepare the model: {message}; model {path}")]
    Prepare {
        /// tract's error chain.
        message: String,
        /// The model file.
        path: PathBuf,
    },

    /// A raw input handed to the runtime does not fit the contract.
    #[error("observation `{field}`: expected {expected}, found {found}")]
    Observation {
        /// `frame`, `qpos` or `stage` (a stage estimator's: `image`, `state`, `effort`).
        field: &'static str,
        /// What the contract requires.
        expected: String,
        /// What was given.
        found: String,
    },

    /// tract failed while running the graph.
    #[error("inference failed: {message}; model {path}")]
    Run {
        /// tract's error chain.
        message: String,
        /// The model file.
        path: PathBuf,
    },

    /// The model produced NaN or an infinity.
    #[error("output `actions` is not finite: {value} at step {step}, action `{action}` (index {index}); model {path}")]
    NonFinite {
        /// The offending value.
        value: f32,
        /// Chunk step.
        step: usize,
        /// Action index within the step.
        index: usize,
        /// Its name from the contract.
        action: String,
        /// The model file.
        path: PathBuf,
    },

    /// A scheduler setting is out of range.
    #[error("scheduler setting `{setting}`: expected {expected}, found {found}")]
    Scheduler {
        /// The setting.
        setting: &'static str,
        /// Allowed values.
        expected: String,
        /// Given value.
        found: String,
    },
}
