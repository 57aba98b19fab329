//! Recording and review: every run to `runs/<id>/run.mcap` plus `summary.json`, the paper's
//! metrics, and reading runs back for the review API and the CLI.
//!
//! | module | owns |
//! | --- | --- |
//! | [`recorder`] | the `recorder` thread: the loop's bounded queue in, one MCAP + summary per run out, flushes, write faults |
//! | [`schema`] | the recording's topics and schemas (Foxglove `CompressedImage` in protobuf, JSON Schema for the rest) |
//! | [`store`] | the run directory: summaries (atomic), listing and filters, ids, edits, crash recovery at start |
//! | [`read`] | reading a recording back: through its index, or in recovery mode when it has no footer |
//! | [`metrics`] | per-run metrics (outcome, time, per-stage results, E_upper/E_root, timing percentiles) and the paper's Tables I/II |

pub mod metrics;
pub mod read;
pub mod recorder;
pub mod schema;
pub mod store;
