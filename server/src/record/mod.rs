//! Recording and review: every run to `runs/<id>/run.mcap` plus `summary.json`, the paper's
//! metrics, and reading runs back for the review API and the CLI.
//!
//! | module | owns |
//! | --- | --- |
//! | [`recorder`] | the `recorder` thread: the loop's bounded queue in, one MCAP + summary per run out, flushes, write faults |
//! | [`schema`] | the recording's topics and schemas (Foxglove `CompressedImage` in protobuf, JSON Schema for the rest) |
//! | [`store`] | the run directory: summaries (atomic), listing and filters, ids, edits, crash recovery at start |
//! | [`annotation`] | an operator's stage segmentation of a recorded run, kept beside it in `stages.json` (the MCAP untouched) |
//! | [`read`] | reading a recording back: through its index, or in recovery mode when it has no footer |
//! | [`estimation`] | a stage estimate scored against the simulator's oracle: accuracy, confusion, transition delay, overrides needed |
//! | [`metrics`] | per-run metrics (outcome, time, per-stage results, E_upper/E_root, timing percentiles) and the paper's Tables I/II |
//!
//! # The run store
//!
//! Every run is recorded. `serve` writes to `--data-dir DIR` (default `$STAGEACT_DATA_DIR`, else
//! `./stageact-data`; or `data_dir` in the config's `[recording]` table):
//!
//! ```text
//! DIR/runs/<id>/run.mcap        the recording (opens in Foxglove; Rerun reads the camera too)
//! DIR/runs/<id>/summary.json    model file + SHA-256, contract, robot, seed, start/end, outcome,
//!                               simulator truth, events, metrics, tags, notes (written atomically)
//! DIR/runs/<id>/stages.json     the operator's stage annotation, if any ([`annotation`])
//! ```
//!
//! Run ids continue after the runs already on disk; they are digits only, so no request can name a
//! path. One server per data directory: a second would take the first one's live run for a crashed
//! one. The summary's `truth.variant` says which door a simulator run had; its `robot` line says
//! what the robot was (for demonstrations, the door mix and the perturbation).
//!
//! # The recorder
//!
//! The recorder has its own `recorder` thread; the control loop only `try_send`s a fixed-size
//! record per tick into its bounded queue (a full queue drops the record and counts it in
//! `summary.json` and `/metrics`), and the recorder polls the camera feed itself, so every frame is
//! written as received. (In lockstep, as `stageact demos` records, the queue waits for room instead
//! of dropping.)
//!
//! # Topics
//!
//! | topic | encoding | what |
//! | --- | --- | --- |
//! | `/camera/head` | protobuf `foxglove.CompressedImage` | the original JPEG bytes, capture time, sequence = frame id |
//! | `/robot/joint_state` | JSON | body q/dq/τ with joint names, Dex-3 positions with names |
//! | `/policy/action` | JSON | the model state the policy saw and this tick's action, with names, the stage, and in the simulator its oracle's stage (`oracle`, a label for training a stage estimator) |
//! | `/policy/chunk` | JSON | each chunk's observation tick, inference time and fate (`used`, `stale`, `other_stage`) |
//! | `/command/velocity` | JSON | vx, vy, yaw rate as sent (after the safety filter) |
//! | `/run/stage` | JSON | the stage at the start and on every change, with its source |
//! | `/run/events` | JSON | every run event (stage changes, prompts, pause/resume, abort, faults, outcome) |
//! | `/loop/timing` | JSON | run state, tick lateness and inference latency per tick |
//! | `/stage/estimate` | JSON | the stage estimator's P(S1) … P(S5) and the suggestion, on every tick with an estimate (a console with an estimator) |
//!
//! JSON channels carry a JSON Schema (Foxglove's plot panel reads e.g.
//! `/robot/joint_state.position[15]`); the camera is protobuf so the bytes stay JPEG (no base64)
//! and both Foxglove and Rerun decode it ([`schema`]). `tests/e2e/recording.rs` checks these nine
//! topics, spelt out, against both our reader and the Python `mcap` package.
//!
//! # Durability
//!
//! Chunks are lz4, at most 256 KiB, and are **closed and synced to disk at least every second**,
//! so a crash loses at most the last second. The writer is finished explicitly at the end of the
//! run and its errors are reported. **On start** the server looks for runs whose summary still
//! says `recording` (the process died mid-run): it reads the MCAP in recovery mode (up to the last
//! complete chunk), rewrites it into a finished, indexed `run.mcap` (the cut-off original is kept
//! as `run.truncated.mcap`), recomputes the metrics and marks the run `interrupted`; `serve`
//! prints one line per recovered run. **A write error** (disk full, I/O error) stops that run's
//! recording — the file keeps what was flushed, readable in recovery mode — shows in the status
//! (`recorder.error`) and as a `recording_fault` event, and the run goes on: the robot side never
//! waits on the disk. The readers cap records at 256 MiB ([`read::RECORD_LIMIT`]) and refuse a
//! chunk index that points past the file, so a damaged file gives an error, not an allocation of
//! exabytes.
//!
//! # Metrics and tables
//!
//! Computed when a run closes and kept in the summary ([`metrics`] has the exact definitions):
//! success (the operator's mark, else the simulator's truth), completion time of successful runs,
//! per-stage entered/succeeded (a stage succeeded when a later stage followed it, or when the run
//! succeeded and ended in it — so each stage's attempts are the previous stage's successes in a
//! canonical run), E_upper = mean over running ticks of ‖q_t − q*_t‖₂ over the model's 29 state dimensions
//! and E_root = mean of ‖V_t − V*_t‖₂ over (vx, vy, yaw rate) as sent, against a **reference
//! trajectory** (the mean of demonstrations, each time-normalised to \[0, 1\], compared at the
//! same normalised time of the trial) when one is configured, inference latency and tick lateness
//! p50/p99/max, camera frames and gaps. Make a reference from demonstration runs with `stageact
//! runs reference --runs 3,4,7 --out ref.json` and give it to `serve --reference ref.json`
//! (checked against the model's state names). **Tables**: Table I (runs, SR, mean time of
//! successes, E_upper, E_root) and Table II (per stage n/m) over any selection, one row per model
//! (or per stage source).
//!
//! # Reading runs back
//!
//! Over HTTP: the review API (the `http::runs` module, above this one). From the command line
//! (`stageact runs`, the `cli::runs` module):
//!
//! ```sh
//! stageact runs list [--model M --outcome O --since D --until D --tag T] [--json]
//! stageact runs show ID
//! stageact runs table [--runs 1,2] [--group model|stage_source|all]   # Markdown, paste-ready
//! stageact runs reference --runs … --out FILE
//! ```
//!
//! All take `--data-dir`.

pub mod annotation;
pub mod estimation;
pub mod metrics;
pub mod read;
pub mod recorder;
pub mod schema;
pub mod store;
