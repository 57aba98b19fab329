//! Per-run metrics and the paper's Tables I and II: the definitions live here, the recorder feeds
//! a run's running ticks in and stores the [`RunMetrics`], the review API and the CLI aggregate
//! them with [`table_one`] and [`table_two`]. The mean expert trajectory the tracking errors compare
//! against is a [`Reference`] (a JSON file the operator configures, built with [`Reference::mean_of`]).
//!
//! Definitions, for one run:
//!
//! - **Success**: the operator's mark; `None` while unmarked. Unmarked runs count in a table's run
//!   total, not in its success rate.
//! - **Completion time**: running start to end in seconds, for successful runs only.
//! - **Per-stage result**: stage *k* is *entered* when it appears among the run's stage entries; it
//!   *succeeded* when it was entered and a stage with a larger index was entered after its first
//!   entry, or when the run succeeded and this is the stage it ended in (S5 in a run the operator
//!   took to rest; S4 in an evaluation episode, which ends when the ground truth has the door open
//!   and the robot through, before the oracle prompts S5). A stage's attempts are the runs that
//!   entered it, so on canonical S1→…→S5 runs they are the previous stage's successes; a
//!   skip-latch run (S1→S4→S5) enters neither S2 nor S3 and counts in neither.
//! - **E_upper** = (1/T) Σ_t ‖q_t − q*_t‖₂ over the run's T running samples, with q_t the model state
//!   (29 values on the G1, reference order) and q*_t the reference state.
//! - **E_root** = (1/T) Σ_t ‖V_t − V*_t‖₂, with V_t = (vx, vy, yaw_rate) the velocity command.
//!
//!   The reference is the mean expert trajectory over normalised time u ∈ [0, 1]; a run's sample at
//!   time t is compared with the reference at u = (t − t_first) / (t_last − t_first), linearly
//!   interpolated, where t_first and t_last are the run's first and last sample times. Both errors
//!   are `None` without a reference, when a sample's state dimension differs from the reference's,
//!   when the run has under two samples or zero duration, or when the result is not finite.
//! - **Timing**: nearest-rank p50, p99 and max of inference time and tick lateness in ms over the
//!   running ticks; NaNs are ignored, all zeros when there are none.
//!
//! Over a set of runs (one table row):
//!
//! - **Table I**: SR = successes / marked runs; Time = mean completion time over successful runs;
//!   E_upper, E_root = means over the runs that have them.
//! - **Table II**: per stage, n/m = runs that succeeded in it / runs that entered it.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::stage::Stage;

/// One control tick of a run while it was running (paused/arming ticks are not passed in).
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Seconds since the run started.
    pub t: f64,
    /// The stage the tick ran in.
    pub stage: Stage,
    /// The model state, in reference (`state_names`) order.
    pub state: Vec<f32>,
    /// The velocity command (vx, vy, yaw_rate).
    pub velocity: [f32; 3],
    /// Policy inference time.
    pub inference_ms: f64,
    /// How late the tick started against its schedule.
    pub lateness_ms: f64,
}

/// What the metrics need from a run.
#[derive(Debug, Clone, Copy)]
pub struct RunInput<'a> {
    /// The running ticks, in time order.
    pub samples: &'a [Sample],
    /// Every stage entry `(t, stage)` in time order; the first is the initial stage.
    pub stages_entered: &'a [(f64, Stage)],
    /// The operator's mark; `None` = unmarked.
    pub success: Option<bool>,
    /// Running start to end, in seconds.
    pub duration_s: Option<f64>,
    /// Camera frames received.
    pub frames: u64,
    /// Camera frames dropped.
    pub frames_dropped: u64,
    /// The mean expert trajectory for E_upper/E_root.
    pub reference: Option<&'a Reference>,
}

/// One run's metrics (stored in the run's summary).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunMetrics {
    /// The operator's mark; `None` = unmarked.
    pub success: Option<bool>,
    /// Running start to end in seconds, only for successful runs.
    pub completion_s: Option<f64>,
    /// Per-stage results, indexed by [`Stage::index`].
    pub stages: [StageResult; 5],
    /// Mean L2 state tracking error against the reference.
    pub e_upper: Option<f64>,
    /// Mean L2 velocity-command tracking error against the reference.
    pub e_root: Option<f64>,
    /// Inference time percentiles.
    pub inference_ms: Percentiles,
    /// Tick lateness percentiles.
    pub lateness_ms: Percentiles,
    /// Running ticks.
    pub ticks: u64,
    /// Camera frames received.
    pub frames: u64,
    /// Camera frames dropped.
    pub frames_dropped: u64,
}

/// One stage's result in one run.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageResult {
    /// The run entered the stage.
    pub entered: bool,
    /// The run entered a later stage after first entering this one, or succeeded and ended in it.
    pub succeeded: bool,
}

/// Nearest-rank percentiles; all zeros when there are no values.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

impl Percentiles {
    /// The nearest-rank p50/p99/max of `values`, ignoring NaNs.
    pub fn of(values: impl IntoIterator<Item = f64>) -> Percentiles {
        let mut v: Vec<f64> = values.into_iter().filter(|x| !x.is_nan()).collect();
        v.sort_by(f64::total_cmp);
        let rank = |p: f64| {
            // Nearest rank: the smallest value with at least p % of the values at or below it.
            let r = (p / 100.0 * v.len() as f64).ceil() as usize;
            v[r.clamp(1, v.len()) - 1]
        };
        match v.last() {
            None => Percentiles::default(),
            Some(&max) => Percentiles { p50: rank(50.0), p99: rank(99.0), max },
        }
    }
}

/// Computes one run's metrics (definitions in the module docs).
pub fn run_metrics(input: &RunInput<'_>) -> RunMetrics {
    let (e_upper, e_root) = input.reference.and_then(|r| tracking_errors(input.samples, r)).unzip();
    RunMetrics {
        success: input.success,
        completion_s: if input.success == Some(true) { input.duration_s } else { None },
        stages: stage_results(input.stages_entered, input.success),
        e_upper,
        e_root,
        inference_ms: Percentiles::of(input.samples.iter().map(|s| s.inference_ms)),
        lateness_ms: Percentiles::of(input.samples.iter().map(|s| s.lateness_ms)),
        ticks: input.samples.len() as u64,
        frames: input.frames,
        frames_dropped: input.frames_dropped,
    }
}

/// The per-stage rule: entered = appears; succeeded = entered and a larger stage follows its first
/// entry, or the stage a successful run ended in.
pub fn stage_results(entries: &[(f64, Stage)], success: Option<bool>) -> [StageResult; 5] {
    let mut out = [StageResult::default(); 5];
    let ended_in = entries.last().map(|&(_, s)| s.index()).filter(|_| success == Some(true));
    for (k, r) in out.iter_mut().enumerate() {
        let Some(first) = entries.iter().position(|&(_, s)| s.index() == k) else { continue };
        r.entered = true;
        r.succeeded = entries[first + 1..].iter().any(|&(_, s)| s.index() > k) || ended_in == Some(k);
    }
    out
}

/// `(E_upper, E_root)`, or `None` where the module docs say so.
fn tracking_errors(samples: &[Sample], reference: &Reference) -> Option<(f64, f64)> {
    let dim = reference.state_dim();
    let (first, last) = (samples.first()?, samples.last()?);
    let duration = last.t - first.t;
    if samples.len() < 2 || !(duration > 0.0 && duration.is_finite()) || samples.iter().any(|s| s.state.len() != dim) {
        return None;
    }
    let (mut q_ref, mut v_ref) = (vec![0.0_f32; dim], [0.0_f32; 3]);
    let (mut upper, mut root) = (0.0_f64, 0.0_f64);
    for s in samples {
        reference.at((s.t - first.t) / duration, &mut q_ref, &mut v_ref);
        upper += l2(&s.state, &q_ref);
        root += l2(&s.velocity, &v_ref);
    }
    let n = samples.len() as f64;
    let (upper, root) = (upper / n, root / n);
    (upper.is_finite() && root.is_finite()).then_some((upper, root))
}

/// ‖a − b‖₂ in f64.
fn l2(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2)).sum::<f64>().sqrt()
}

/// The mean expert trajectory over normalised time, as stored in the operator's reference file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    /// The state's names, in model order; their count is the state dimension.
    pub state_names: Vec<String>,
    /// Number of points, evenly spaced over u ∈ [0, 1] (point i at u = i / (samples − 1)).
    pub samples: usize,
    /// `samples` rows of `state_names.len()` values.
    pub state: Vec<Vec<f32>>,
    /// `samples` velocity commands (vx, vy, yaw_rate).
    pub velocity: Vec<[f32; 3]>,
    /// How many demonstrations were averaged.
    pub demonstrations: usize,
}

impl Reference {
    /// The state dimension (`state_names.len()`).
    pub fn state_dim(&self) -> usize {
        self.state_names.len()
    }

    /// Reads and validates a reference file.
    pub fn load(path: &Path) -> Result<Reference, MetricsError> {
        let text = std::fs::read_to_string(path).map_err(|source| MetricsError::Io {
            action: "read",
            path: path.to_owned(),
            source,
        })?;
        let reference: Reference =
            serde_json::from_str(&text).map_err(|source| MetricsError::Json { path: path.to_owned(), source })?;
        reference.validate(path)?;
        Ok(reference)
    }

    /// Validates and writes the reference atomically: a temporary file in the same directory, then
    /// a rename over `path`.
    pub fn save(&self, path: &Path) -> Result<(), MetricsError> {
        self.validate(path)?;
        let json =
            serde_json::to_vec_pretty(self).map_err(|source| MetricsError::Json { path: path.to_owned(), source })?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let name = path.file_name().map_or_else(|| "reference".into(), |n| n.to_string_lossy().into_owned());
        let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
        let io = |action: &'static str, p: &Path| {
            let p = p.to_owned();
            move |source| MetricsError::Io { action, path: p, source }
        };
        let written = std::fs::File::create(&tmp)
            .and_then(|mut f| {
                f.write_all(&json)?;
                f.write_all(b"\n")?;
                f.sync_all()
            })
            .map_err(io("write", &tmp))
            .and_then(|()| std::fs::rename(&tmp, path).map_err(io("rename into place", path)));
        if written.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        written
    }

    /// The mean of `demos` (each in time order): every demo is time-normalised to u ∈ [0, 1] by its
    /// own first..last sample time, resampled by linear interpolation at `samples` evenly spaced
    /// points, and the resampled demos are averaged.
    pub fn mean_of(demos: &[&[Sample]], state_names: Vec<String>, samples: usize) -> Result<Reference, MetricsError> {
        let bad = |field: String, expected: String, found: String| MetricsError::Demos { field, expected, found };
        if demos.is_empty() {
            return Err(bad("demonstrations".into(), "at least 1".into(), "0".into()));
        }
        if samples < 2 {
            return Err(bad("samples".into(), "at least 2".into(), samples.to_string()));
        }
        let dim = state_names.len();
        for (d, demo) in demos.iter().enumerate() {
            check_demo(d, demo, dim)?;
        }
        let mut state = vec![vec![0.0_f64; dim]; samples];
        let mut velocity = vec![[0.0_f64; 3]; samples];
        for demo in demos {
            let (t0, t1) = (demo[0].t, demo[demo.len() - 1].t);
            let mut j = 0;
            for (i, (q, v)) in state.iter_mut().zip(&mut velocity).enumerate() {
                let tau = if i + 1 == samples { t1 } else { t0 + (t1 - t0) * i as f64 / (samples - 1) as f64 };
                while j + 2 < demo.len() && demo[j + 1].t <= tau {
                    j += 1;
                }
                let (a, b) = (&demo[j], &demo[j + 1]);
                let f = if b.t > a.t { ((tau - a.t) / (b.t - a.t)).clamp(0.0, 1.0) } else { 1.0 };
                let lerp = |x: f32, y: f32| f64::from(x) + (f64::from(y) - f64::from(x)) * f;
                for (k, acc) in q.iter_mut().enumerate() {
                    *acc += lerp(a.state[k], b.state[k]);
                }
                for (k, acc) in v.iter_mut().enumerate() {
                    *acc += lerp(a.velocity[k], b.velocity[k]);
                }
            }
        }
        let n = demos.len() as f64;
        Ok(Reference {
            state_names,
            samples,
            state: state.into_iter().map(|row| row.into_iter().map(|x| (x / n) as f32).collect()).collect(),
            velocity: velocity.into_iter().map(|v| v.map(|x| (x / n) as f32)).collect(),
            demonstrations: demos.len(),
        })
    }

    /// Writes the reference at normalised time `u` (clamped to [0, 1]; NaN reads as 0) into `state`
    /// and `velocity`, linearly interpolated between the neighbouring points. Writes
    /// `min(state.len(), state_dim)` state values; leaves everything untouched when there are no points.
    pub fn at(&self, u: f64, state: &mut [f32], velocity: &mut [f32; 3]) {
        let n = self.state.len().min(self.velocity.len());
        if n == 0 {
            return;
        }
        let u = if u.is_nan() { 0.0 } else { u.clamp(0.0, 1.0) };
        let x = u * (n - 1) as f64;
        let i = (x.floor() as usize).min(n.saturating_sub(2));
        let j = (i + 1).min(n - 1);
        let f = x - i as f64;
        let lerp = |a: f32, b: f32| (f64::from(a) + (f64::from(b) - f64::from(a)) * f) as f32;
        for ((out, &a), &b) in state.iter_mut().zip(&self.state[i]).zip(&self.state[j]) {
            *out = lerp(a, b);
        }
        for ((out, &a), &b) in velocity.iter_mut().zip(&self.velocity[i]).zip(&self.velocity[j]) {
            *out = lerp(a, b);
        }
    }

    /// Checks the shape and finiteness rules [`Reference::load`] documents; `path` names the file.
    fn validate(&self, path: &Path) -> Result<(), MetricsError> {
        let bad = |field: String, expected: String, found: String| MetricsError::Invalid {
            path: path.to_owned(),
            field,
            expected,
            found,
        };
        if self.samples < 2 {
            return Err(bad("samples".into(), "at least 2".into(), self.samples.to_string()));
        }
        if self.state.len() != self.samples {
            return Err(bad(
                "state".into(),
                format!("{} rows (`samples`)", self.samples),
                self.state.len().to_string(),
            ));
        }
        if self.velocity.len() != self.samples {
            let found = self.velocity.len().to_string();
            return Err(bad("velocity".into(), format!("{} rows (`samples`)", self.samples), found));
        }
        let dim = self.state_dim();
        for (i, row) in self.state.iter().enumerate() {
            if row.len() != dim {
                return Err(bad(format!("state[{i}]"), format!("{dim} values (`state_names`)"), row.len().to_string()));
            }
            if let Some(k) = row.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("state[{i}][{k}]"), "a finite number".into(), row[k].to_string()));
            }
        }
        for (i, v) in self.velocity.iter().enumerate() {
            if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("velocity[{i}][{k}]"), "a finite number".into(), v[k].to_string()));
            }
        }
        Ok(())
    }
}

/// Checks one demonstration for [`Reference::mean_of`].
fn check_demo(d: usize, demo: &[Sample], dim: usize) -> Result<(), MetricsError> {
    let bad = |field: String, expected: &str, found: String| MetricsError::Demos {
        field: format!("demo {d} {field}"),
        expected: expected.to_owned(),
        found,
    };
    if demo.len() < 2 {
        return Err(bad("samples".into(), "at least 2", demo.len().to_string()));
    }
    for (i, s) in demo.iter().enumerate() {
        if !s.t.is_finite() || (i > 0 && s.t < demo[i - 1].t) {
            return Err(bad(format!("sample {i} t"), "finite and not before the previous sample", s.t.to_string()));
        }
        if s.state.len() != dim {
            return Err(bad(
                format!("sample {i} state"),
                &format!("{dim} values (`state_names`)"),
                s.state.len().to_string(),
            ));
        }
        if s.state.iter().chain(&s.velocity).any(|x| !x.is_finite()) {
            return Err(bad(format!("sample {i} state/velocity"), "finite numbers", "a non-finite value".into()));
        }
    }
    let duration = demo[demo.len() - 1].t - demo[0].t;
    if duration <= 0.0 {
        return Err(bad("duration".into(), "more than 0 s", format!("{duration} s")));
    }
    Ok(())
}

/// Why a reference could not be read, written or built.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// Reading, writing or renaming a file failed.
    #[error("reference {path}: cannot {action}: {source}", path = path.display())]
    Io {
        /// `read`, `write` or `rename into place`.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not reference JSON.
    #[error("reference {path}: not a reference JSON file: {source}", path = path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        source: serde_json::Error,
    },
    /// A field of a reference file breaks a rule.
    #[error("reference {path}: field `{field}`: expected {expected}, found {found}", path = path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The field, e.g. `state[3]`.
        field: String,
        /// What the rule requires.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// The demonstrations cannot be averaged.
    #[error("mean reference: {field}: expected {expected}, found {found}")]
    Demos {
        /// What is wrong, e.g. `demo 1 sample 4 state`.
        field: String,
        /// What is required.
        expected: String,
        /// What was given.
        found: String,
    },
}

/// One table row's input: a label and its runs' metrics.
#[derive(Debug, Clone, Copy)]
pub struct TableRow<'a> {
    /// The row's label, e.g. the model name.
    pub label: &'a str,
    /// The row's runs.
    pub metrics: &'a [&'a RunMetrics],
}

/// The paper's Table I: success rate, completion time and tracking errors per policy.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableOne {
    /// One row per policy.
    pub rows: Vec<TableOneRow>,
}

/// One Table I row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableOneRow {
    /// The policy.
    pub label: String,
    /// All runs, marked or not.
    pub runs: usize,
    /// Runs without a success mark.
    pub unmarked: usize,
    /// Runs marked successful.
    pub successes: usize,
    /// `successes` / marked runs, in [0, 1]; `None` without marked runs.
    pub success_rate: Option<f64>,
    /// Mean completion time over successful runs, in seconds.
    pub completion_s: Option<f64>,
    /// Mean E_upper over the runs that have it.
    pub e_upper: Option<f64>,
    /// Mean E_root over the runs that have it.
    pub e_root: Option<f64>,
}

/// The paper's Table II: per-stage successes over attempts per policy.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableTwo {
    /// One row per policy.
    pub rows: Vec<TableTwoRow>,
}

/// One Table II row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableTwoRow {
    /// The policy.
    pub label: String,
    /// Per stage, indexed by [`Stage::index`].
    pub stages: [StageCount; 5],
}

/// One Table II cell, `n/m`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct StageCount {
    /// n: runs that succeeded in the stage.
    pub succeeded: usize,
    /// m: runs that entered the stage.
    pub attempts: usize,
}

/// Aggregates Table I.
pub fn table_one(rows: &[TableRow<'_>]) -> TableOne {
    let rows = rows
        .iter()
        .map(|row| {
            let m = row.metrics;
            let unmarked = m.iter().filter(|r| r.success.is_none()).count();
            let successes = m.iter().filter(|r| r.success == Some(true)).count();
            let marked = m.len() - unmarked;
            TableOneRow {
                label: row.label.to_owned(),
                runs: m.len(),
                unmarked,
                successes,
                success_rate: (marked > 0).then(|| successes as f64 / marked as f64),
                completion_s: mean(m.iter().filter(|r| r.success == Some(true)).filter_map(|r| r.completion_s)),
                e_upper: mean(m.iter().filter_map(|r| r.e_upper)),
                e_root: mean(m.iter().filter_map(|r| r.e_root)),
            }
        })
        .collect();
    TableOne { rows }
}

/// Aggregates Table II.
pub fn table_two(rows: &[TableRow<'_>]) -> TableTwo {
    let rows = rows
        .iter()
        .map(|row| {
            let mut stages = [StageCount::default(); 5];
            for r in row.metrics {
                for (count, s) in stages.iter_mut().zip(&r.stages) {
                    count.attempts += usize::from(s.entered);
                    count.succeeded += usize::from(s.entered && s.succeeded);
                }
            }
            TableTwoRow { label: row.label.to_owned(), stages }
        })
        .collect();
    TableTwo { rows }
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0_usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// A Markdown cell: `|` escaped, newlines as spaces.
fn cell(s: &str) -> String {
    s.replace('|', "\\|").replace(['\r', '\n'], " ")
}

fn or_dash(v: Option<f64>, decimals: usize) -> String {
    v.map_or_else(|| "—".to_owned(), |x| format!("{x:.decimals$}"))
}

impl TableOne {
    /// A GitHub Markdown table `| Policy | Runs | SR | Time (s) | E_upper | E_root |`: SR as
    /// `55.0 % (11/20)` over marked runs, Runs with `(n unmarked)` when there are any, time to 0.1 s,
    /// errors to 3 decimals, `—` where there is no value.
    pub fn markdown(&self) -> String {
        let mut out = String::from("| Policy | Runs | SR | Time (s) | E_upper | E_root |\n");
        out.push_str("| --- | ---: | ---: | ---: | ---: | ---: |\n");
        for r in &self.rows {
            let runs = match r.unmarked {
                0 => r.runs.to_string(),
                u => format!("{} ({u} unmarked)", r.runs),
            };
            let sr = r.success_rate.map_or_else(
                || "—".to_owned(),
                |sr| format!("{:.1} % ({}/{})", sr * 100.0, r.successes, r.runs - r.unmarked),
            );
            let _ = writeln!(
                out,
                "| {} | {runs} | {sr} | {} | {} | {} |",
                cell(&r.label),
                or_dash(r.completion_s, 1),
                or_dash(r.e_upper, 3),
                or_dash(r.e_root, 3),
            );
        }
        out
    }
}

impl TableTwo {
    /// A GitHub Markdown table `| Policy | S1 | S2 | S3 | S4 | S5 |` with cells `n/m`.
    pub fn markdown(&self) -> String {
        let mut out = String::from("| Policy |");
        for s in Stage::ALL {
            let _ = write!(out, " {} |", s.name());
        }
        out.push_str("\n| --- |");
        out.push_str(&" ---: |".repeat(Stage::ALL.len()));
        out.push('\n');
        for r in &self.rows {
            let _ = write!(out, "| {} |", cell(&r.label));
            for c in &r.stages {
                let _ = write!(out, " {}/{} |", c.succeeded, c.attempts);
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const EPS: f64 = 1e-5;

    fn names(dim: usize) -> Vec<String> {
        (0..dim).map(|i| format!("q{i}")).collect()
    }

    fn sample(t: f64, state: Vec<f32>, velocity: [f32; 3]) -> Sample {
        Sample { t, stage: Stage::S1, state, velocity, inference_ms: 0.0, lateness_ms: 0.0 }
    }

    /// A reference with `n` points, state row i = `f(u_i)` per dim, velocity = `vel(u_i)`.
    fn reference(n: usize, dim: usize, f: impl Fn(f64) -> f32, vel: impl Fn(f64) -> [f32; 3]) -> Reference {
        let u = |i: usize| i as f64 / (n - 1) as f64;
        Reference {
            state_names: names(dim),
            samples: n,
            state: (0..n).map(|i| vec![f(u(i)); dim]).collect(),
            velocity: (0..n).map(|i| vel(u(i))).collect(),
            demonstrations: 1,
        }
    }

    fn input<'a>(samples: &'a [Sample], entries: &'a [(f64, Stage)], success: Option<bool>) -> RunInput<'a> {
        RunInput {
            samples,
            stages_entered: entries,
            success,
            duration_s: Some(12.5),
            frames: 100,
            frames_dropped: 2,
            reference: None,
        }
    }

    fn entries(stages: &[Stage]) -> Vec<(f64, Stage)> {
        stages.iter().enumerate().map(|(i, &s)| (i as f64, s)).collect()
    }

    fn stages_of(stages: &[Stage], success: Option<bool>) -> [(bool, bool); 5] {
        let e = entries(stages);
        run_metrics(&input(&[], &e, success)).stages.map(|r| (r.entered, r.succeeded))
    }

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("stageact-metrics-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn tracking_errors_with_constant_offsets() {
        let dim = 29;
        let r = reference(11, dim, |u| (u * 2.0) as f32, |u| [u as f32, 0.5, -(u as f32)]);
        let samples: Vec<Sample> = (0..=20)
            .map(|i| {
                let u = i as f64 / 20.0;
                let mut q = vec![(u * 2.0) as f32; dim];
                q[7] += 0.3;
                sample(u * 10.0, q, [u as f32 + 0.3, 0.5 + 0.4, -(u as f32)])
            })
            .collect();
        let mut inp = input(&samples, &[], Some(true));
        inp.reference = Some(&r);
        let m = run_metrics(&inp);
        assert!((m.e_upper.unwrap() - 0.3).abs() < EPS, "{:?}", m.e_upper);
        assert!((m.e_root.unwrap() - 0.5).abs() < EPS, "{:?}", m.e_root);
    }

    #[test]
    fn tracking_errors_compare_at_normalised_time() {
        // The reference ramps 0 → 1 over u; the run ramps the same way over 20 s, twice the
        // reference demos' length, starting at t = 3 s.
        let r = reference(5, 2, |u| u as f32, |u| [u as f32, 0.0, 0.0]);
        let samples: Vec<Sample> = (0..=40)
            .map(|i| {
                let u = i as f64 / 40.0;
                sample(3.0 + 20.0 * u, vec![u as f32; 2], [u as f32, 0.0, 0.0])
            })
            .collect();
        let mut inp = input(&samples, &[], None);
        inp.reference = Some(&r);
        let m = run_metrics(&inp);
        assert!(m.e_upper.unwrap() < EPS, "{:?}", m.e_upper);
        assert!(m.e_root.unwrap() < EPS, "{:?}", m.e_root);

        // A run that stops halfway along the ramp is stretched over the whole reference: at its
        // sample u the state is u/2 against u, so E = mean |u/2| · √2 for the state, mean u/2 for vx.
        let half: Vec<Sample> = (0..=40)
            .map(|i| {
                let u = i as f64 / 40.0;
                sample(10.0 * u, vec![(u / 2.0) as f32; 2], [(u / 2.0) as f32, 0.0, 0.0])
            })
            .collect();
        let mut inp = input(&half, &[], None);
        inp.reference = Some(&r);
        let m = run_metrics(&inp);
        assert!((m.e_upper.unwrap() - 0.25 * 2f64.sqrt()).abs() < EPS, "{:?}", m.e_upper);
        assert!((m.e_root.unwrap() - 0.25).abs() < EPS, "{:?}", m.e_root);
    }

    #[test]
    fn tracking_errors_need_a_matching_reference() {
        let r = reference(3, 4, |_| 0.0, |_| [0.0; 3]);
        let samples = vec![sample(0.0, vec![0.0; 3], [0.0; 3]), sample(1.0, vec![0.0; 3], [0.0; 3])];
        let mut inp = input(&samples, &[], None);
        assert_eq!((run_metrics(&inp).e_upper, run_metrics(&inp).e_root), (None, None));
        inp.reference = Some(&r);
        assert_eq!((run_metrics(&inp).e_upper, run_metrics(&inp).e_root), (None, None), "dim 3 vs 4");
        let one = vec![sample(0.0, vec![0.0; 4], [0.0; 3])];
        inp.samples = &one;
        assert_eq!(run_metrics(&inp).e_upper, None, "one sample has no duration");
    }

    #[test]
    fn reference_at_interpolates_and_clamps() {
        let r = reference(3, 1, |u| (u * 4.0) as f32, |u| [0.0, (u * 2.0) as f32, 1.0]);
        let (mut q, mut v) = ([0.0_f32; 1], [0.0_f32; 3]);
        r.at(0.25, &mut q, &mut v);
        assert_eq!((q, v), ([1.0], [0.0, 0.5, 1.0]));
        r.at(0.75, &mut q, &mut v);
        assert_eq!((q, v), ([3.0], [0.0, 1.5, 1.0]));
        r.at(1.0, &mut q, &mut v);
        assert_eq!(q, [4.0]);
        r.at(7.0, &mut q, &mut v);
        assert_eq!(q, [4.0]);
        r.at(-1.0, &mut q, &mut v);
        assert_eq!(q, [0.0]);
    }

    #[test]
    fn mean_of_two_demos_of_different_lengths() {
        // Demo A: 0 → 1 over 2 s (3 samples); demo B: 2 → 4 over 8 s (5 samples), starting at 1 s.
        // Both linear, so the mean at u is ((u) + (2 + 2u)) / 2 = 1 + 1.5u.
        let a: Vec<Sample> = (0..3).map(|i| sample(f64::from(i), vec![i as f32 / 2.0], [1.0, 0.0, 0.0])).collect();
        let b: Vec<Sample> =
            (0..5).map(|i| sample(1.0 + 2.0 * f64::from(i), vec![2.0 + i as f32 / 2.0], [0.0, 2.0, 0.0])).collect();
        let r = Reference::mean_of(&[&a, &b], names(1), 5).unwrap();
        assert_eq!((r.samples, r.demonstrations, r.state.len(), r.velocity.len()), (5, 2, 5, 5));
        for (i, row) in r.state.iter().enumerate() {
            let u = i as f32 / 4.0;
            assert!((row[0] - (1.0 + 1.5 * u)).abs() < 1e-6, "point {i}: {row:?}");
        }
        assert!(r.velocity.iter().all(|v| *v == [0.5, 1.0, 0.0]));
    }

    #[test]
    fn mean_of_rejects_bad_demos() {
        let ok: Vec<Sample> = (0..3).map(|i| sample(f64::from(i), vec![0.0; 2], [0.0; 3])).collect();
        let short = vec![sample(0.0, vec![0.0; 2], [0.0; 3])];
        let wide: Vec<Sample> = (0..3).map(|i| sample(f64::from(i), vec![0.0; 3], [0.0; 3])).collect();
        let flat: Vec<Sample> = (0..3).map(|_| sample(1.0, vec![0.0; 2], [0.0; 3])).collect();
        assert!(Reference::mean_of(&[], names(2), 10).is_err());
        assert!(Reference::mean_of(&[&ok], names(2), 1).is_err());
        assert_eq!(
            Reference::mean_of(&[&ok, &short], names(2), 10).unwrap_err().to_string(),
            "mean reference: demo 1 samples: expected at least 2, found 1"
        );
        assert_eq!(
            Reference::mean_of(&[&ok, &wide], names(2), 10).unwrap_err().to_string(),
            "mean reference: demo 1 sample 0 state: expected 2 values (`state_names`), found 3"
        );
        assert!(Reference::mean_of(&[&flat], names(2), 10).unwrap_err().to_string().contains("duration"));
    }

    #[test]
    fn stages_canonical_run_failing_at_s3() {
        use Stage::*;
        let s = stages_of(&[S1, S2, S3], Some(false));
        assert_eq!(s, [(true, true), (true, true), (true, false), (false, false), (false, false)]);
    }

    /// An evaluation episode ends when the ground truth has the door open, in S4 before the
    /// oracle's S5: its push succeeded, and S5 was never attempted. A failed or unmarked run that
    /// ended in S4 did not succeed in it; a success that went back from S4 to S2 and ended there
    /// succeeded in S2, not in S4 (only a smaller stage followed S4).
    #[test]
    fn a_successful_run_succeeded_in_the_stage_it_ended_in() {
        use Stage::*;
        let s = stages_of(&[S1, S2, S3, S4], Some(true));
        assert_eq!(s, [(true, true), (true, true), (true, true), (true, true), (false, false)]);
        assert_eq!(stages_of(&[S1, S2, S3, S4], Some(false))[3], (true, false));
        assert_eq!(stages_of(&[S1, S2, S3, S4], None)[3], (true, false));
        let back = stages_of(&[S1, S2, S3, S4, S2], Some(true));
        assert_eq!(back[1], (true, true), "S2: a later stage followed, and the run ended in it");
        assert_eq!(back[3], (true, false), "S4 was followed by S2 only, and the run did not end in it");
    }

    #[test]
    fn stages_canonical_success() {
        use Stage::*;
        let e = entries(&[S1, S2, S3, S4, S5]);
        let m = run_metrics(&input(&[], &e, Some(true)));
        assert!(m.stages.iter().all(|r| r.entered && r.succeeded));
        assert_eq!(m.completion_s, Some(12.5));
        let unmarked = run_metrics(&input(&[], &e, None));
        assert_eq!(unmarked.stages[4], StageResult { entered: true, succeeded: false });
        assert_eq!(unmarked.completion_s, None);
        assert_eq!(run_metrics(&input(&[], &e, Some(false))).completion_s, None);
    }

    #[test]
    fn stages_skip_latch() {
        use Stage::*;
        let s = stages_of(&[S1, S4, S5], Some(true));
        assert_eq!(s, [(true, true), (false, false), (false, false), (true, true), (true, true)]);
    }

    #[test]
    fn stages_retry() {
        use Stage::*;
        let s = stages_of(&[S1, S2, S1, S2, S3, S4], Some(false));
        assert_eq!(s, [(true, true), (true, true), (true, true), (true, false), (false, false)]);
        // Falling back from S3 to S2 and ending there: S3 never led to a later stage.
        let s = stages_of(&[S1, S2, S3, S2], Some(false));
        assert_eq!(s, [(true, true), (true, true), (true, false), (false, false), (false, false)]);
    }

    #[test]
    fn percentiles_nearest_rank() {
        let p = Percentiles::of((1..=100).rev().map(f64::from));
        assert_eq!(p, Percentiles { p50: 50.0, p99: 99.0, max: 100.0 });
        let p = Percentiles::of([3.0, 1.0, f64::NAN, 2.0, 10.0]);
        assert_eq!(p, Percentiles { p50: 2.0, p99: 10.0, max: 10.0 });
        assert_eq!(Percentiles::of([7.0]), Percentiles { p50: 7.0, p99: 7.0, max: 7.0 });
        assert_eq!(Percentiles::of([]), Percentiles::default());

        let samples: Vec<Sample> = (1..=10)
            .map(|i| Sample {
                inference_ms: f64::from(i),
                lateness_ms: f64::from(i) / 10.0,
                ..sample(0.0, vec![], [0.0; 3])
            })
            .collect();
        let m = run_metrics(&input(&samples, &[], None));
        assert_eq!(m.inference_ms, Percentiles { p50: 5.0, p99: 10.0, max: 10.0 });
        assert_eq!(m.lateness_ms.p50, 0.5);
        assert_eq!((m.ticks, m.frames, m.frames_dropped), (10, 100, 2));
    }

    fn run(stages: &[Stage], success: Option<bool>, completion: f64, e: Option<f64>) -> RunMetrics {
        let e_list = entries(stages);
        let mut inp = input(&[], &e_list, success);
        inp.duration_s = Some(completion);
        RunMetrics { e_upper: e, e_root: e.map(|x| x / 10.0), ..run_metrics(&inp) }
    }

    #[test]
    fn table_two_counts_attempts_and_successes() {
        use Stage::*;
        let runs = [
            run(&[S1, S2, S3, S4, S5], Some(true), 10.0, None),
            run(&[S1, S2, S3, S4], Some(false), 10.0, None),
            run(&[S1, S2, S3], Some(false), 10.0, None),
            run(&[S1, S2], Some(false), 10.0, None),
        ];
        let refs: Vec<&RunMetrics> = runs.iter().collect();
        let t = table_two(&[TableRow { label: "act|v2", metrics: &refs }]);
        let cells: Vec<(usize, usize)> = t.rows[0].stages.iter().map(|c| (c.succeeded, c.attempts)).collect();
        assert_eq!(cells, [(4, 4), (3, 4), (2, 3), (1, 2), (1, 1)]);
        assert_eq!(
            t.markdown(),
            "| Policy | S1 | S2 | S3 | S4 | S5 |\n\
             | --- | ---: | ---: | ---: | ---: | ---: |\n\
             | act\\|v2 | 4/4 | 3/4 | 2/3 | 1/2 | 1/1 |\n"
        );
    }

    #[test]
    fn table_one_with_unmarked_runs() {
        use Stage::*;
        let all = [S1, S2, S3, S4, S5];
        let a = [
            run(&all, Some(true), 10.0, Some(0.2)),
            run(&all, Some(true), 20.0, None),
            run(&all, Some(false), 99.0, Some(0.4)),
            run(&all, None, 50.0, None),
        ];
        let b = [run(&all, None, 5.0, None)];
        let (a, b): (Vec<&RunMetrics>, Vec<&RunMetrics>) = (a.iter().collect(), b.iter().collect());
        let t = table_one(&[TableRow { label: "stageact", metrics: &a }, TableRow { label: "act", metrics: &b }]);
        let r = &t.rows[0];
        assert_eq!((r.runs, r.unmarked, r.successes), (4, 1, 2));
        assert!((r.success_rate.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.completion_s, Some(15.0));
        assert!((r.e_upper.unwrap() - 0.3).abs() < 1e-12);
        assert!((r.e_root.unwrap() - 0.03).abs() < 1e-12);
        let r = &t.rows[1];
        assert_eq!((r.runs, r.unmarked, r.successes, r.success_rate, r.completion_s), (1, 1, 0, None, None));
        assert_eq!(
            t.markdown(),
            "| Policy | Runs | SR | Time (s) | E_upper | E_root |\n\
             | --- | ---: | ---: | ---: | ---: | ---: |\n\
             | stageact | 4 (1 unmarked) | 66.7 % (2/3) | 15.0 | 0.300 | 0.030 |\n\
             | act | 1 (1 unmarked) | — | — | — | — |\n"
        );
    }

    #[test]
    fn run_metrics_json_round_trip() {
        let e = entries(&[Stage::S1, Stage::S2]);
        let m = RunMetrics { e_upper: Some(0.25), ..run_metrics(&input(&[], &e, Some(false))) };
        let json = serde_json::to_string(&m).unwrap();
        assert_eq!(serde_json::from_str::<RunMetrics>(&json).unwrap(), m);
    }

    #[test]
    fn reference_load_errors_name_the_field() {
        let dir = temp("load");
        let path = dir.join("ref.json");
        let write = |v: serde_json::Value| std::fs::write(&path, v.to_string()).unwrap();
        let base = serde_json::json!({
            "state_names": ["a", "b", "c"],
            "samples": 2,
            "state": [[0, 0, 0], [1, 1, 1]],
            "velocity": [[0, 0, 0], [1, 0, 0]],
            "demonstrations": 2,
        });
        write(base.clone());
        assert_eq!(Reference::load(&path).unwrap().state[1], [1.0; 3]);

        let case = |field: &str, value: serde_json::Value| {
            let mut v = base.clone();
            v[field] = value;
            write(v);
            Reference::load(&path).unwrap_err().to_string()
        };
        let p = path.display();
        assert_eq!(
            case("state", serde_json::json!([[0, 0, 0], [1, 1]])),
            format!("reference {p}: field `state[1]`: expected 3 values (`state_names`), found 2")
        );
        assert_eq!(
            case("samples", serde_json::json!(1)),
            format!("reference {p}: field `samples`: expected at least 2, found 1")
        );
        assert_eq!(
            case("velocity", serde_json::json!([[0, 0, 0]])),
            format!("reference {p}: field `velocity`: expected 2 rows (`samples`), found 1")
        );
        assert_eq!(
            case("state", serde_json::json!([[0, 0, 0]])),
            format!("reference {p}: field `state`: expected 2 rows (`samples`), found 1")
        );
        assert_eq!(
            case("velocity", serde_json::json!([[0, 0, 0], [0, 1e39, 0]])),
            format!("reference {p}: field `velocity[1][1]`: expected a finite number, found inf")
        );
        assert!(
            case("velocity", serde_json::json!([[0, 0], [0, 0]]))
                .starts_with(&format!("reference {p}: not a reference JSON file:"))
        );
        let missing = Reference::load(&dir.join("absent.json")).unwrap_err().to_string();
        assert!(missing.starts_with(&format!("reference {}: cannot read:", dir.join("absent.json").display())));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reference_save_load_round_trip() {
        let dir = temp("save");
        let path = dir.join("reference.json");
        let r = reference(4, 29, |u| (u * 0.7) as f32 - 0.1, |u| [0.1, u as f32, -0.25]);
        r.save(&path).unwrap();
        assert_eq!(Reference::load(&path).unwrap(), r);
        let mut r2 = r.clone();
        r2.demonstrations = 7;
        r2.save(&path).unwrap();
        assert_eq!(Reference::load(&path).unwrap(), r2);
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, ["reference.json"], "no temporary file left behind");

        let mut bad = r;
        bad.state[2].pop();
        assert!(bad.save(&dir.join("bad.json")).unwrap_err().to_string().contains("`state[2]`"));
        assert!(!dir.join("bad.json").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
