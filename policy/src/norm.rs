//! Normalisation statistics and the exact formulas the runtime applies outside the network.
//!
//! - `mean_std`: `(x − mean)/(std + eps)` in, `y·std + mean` out (ACT with eps 0 and std floored at
//!   export, LeRobot with eps 1e-8 on the way in only).
//! - `min_max`: `2(x − min)/(max − min) − 1` in, `(y + 1)/2·(max − min) + min` out; a zero range is
//!   replaced by eps (LeRobot's rule).
//! - `identity`: unchanged (a raw one-hot stage vector).
//!
//! The formulas mirror `policy/train/stageact/contract.py`, which produced the golden vectors:
//! normalisation is applied outside the network exactly as the training code does (`mean_std` is
//! LeRobot's rule; ACT exports use eps 0 with std already floored, as the trainer here does, the
//! std floored at 0.01). A std + eps of 0, or a zero range with eps 0, is refused at load
//! ([`Norm::from_json`]): it would divide by zero at run time.

use serde::Serialize;

/// One feature's normalisation, validated against its dimension.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum Norm {
    /// Values pass unchanged.
    Identity,
    /// Standardisation by per-dimension mean and std.
    MeanStd {
        /// Per-dimension mean.
        mean: Vec<f32>,
        /// Per-dimension standard deviation.
        std: Vec<f32>,
        /// Added to std when normalising.
        eps: f32,
    },
    /// Per-dimension range mapped to [−1, 1].
    MinMax {
        /// Per-dimension minimum.
        min: Vec<f32>,
        /// Per-dimension maximum.
        max: Vec<f32>,
        /// Replaces a zero range.
        eps: f32,
    },
}

/// Why a norm description was refused: the field and the expected vs found value.
#[derive(Debug, Clone, PartialEq)]
pub struct NormIssue {
    /// Sub-key, e.g. `std` or `mode`.
    pub field: String,
    /// What is required.
    pub expected: String,
    /// What was given.
    pub found: String,
}

impl Norm {
    /// Parses `{"mode": .., "mean": [..], "std": [..], "min": [..], "max": [..], "eps": e}` for a
    /// feature of `dim` values.
    pub fn from_json(value: &serde_json::Value, dim: usize) -> Result<Self, NormIssue> {
        let issue =
            |field: &str, expected: String, found: String| NormIssue { field: field.to_owned(), expected, found };
        let Some(obj) = value.as_object() else {
            return Err(issue("", "a JSON object".into(), short_json(value)));
        };
        let mode = obj.get("mode").and_then(|m| m.as_str()).unwrap_or("");
        let eps = match obj.get("eps") {
            None => 0.0,
            Some(v) => match v.as_f64() {
                Some(e) if e.is_finite() && e >= 0.0 => e as f32,
                _ => return Err(issue("eps", "a finite number ≥ 0".into(), short_json(v))),
            },
        };
        let vector = |field: &str| -> Result<Vec<f32>, NormIssue> {
            let Some(v) = obj.get(field) else {
                return Err(issue(field, format!("a list of {dim} numbers"), "nothing".into()));
            };
            let Some(list) = v.as_array() else {
                return Err(issue(field, format!("a list of {dim} numbers"), short_json(v)));
            };
            if list.len() != dim {
                return Err(issue(field, format!("{dim} values"), format!("{} values", list.len())));
            }
            list.iter()
                .enumerate()
                .map(|(i, x)| match x.as_f64() {
                    Some(f) if f.is_finite() => Ok(f as f32),
                    _ => Err(issue(&format!("{field}[{i}]"), "a finite number".into(), short_json(x))),
                })
                .collect()
        };
        match mode {
            "identity" => Ok(Norm::Identity),
            "mean_std" => {
                let mean = vector("mean")?;
                let std = vector("std")?;
                if let Some(i) = std.iter().position(|s| *s + eps <= 0.0) {
                    return Err(issue(
                        &format!("std[{i}]"),
                        "std + eps > 0 (a constant feature needs a floor or eps at export)".into(),
                        format!("std {} with eps {}", std[i], eps),
                    ));
                }
                Ok(Norm::MeanStd { mean, std, eps })
            }
            "min_max" => {
                let min = vector("min")?;
                let max = vector("max")?;
                for i in 0..dim {
                    let range = max[i] - min[i];
                    if range < 0.0 || (range == 0.0 && eps == 0.0) {
                        return Err(issue(
                            &format!("max[{i}]"),
                            format!("max > min (or eps > 0 for a constant feature), min is {}", min[i]),
                            format!("{} with eps {}", max[i], eps),
                        ));
                    }
                }
                Ok(Norm::MinMax { min, max, eps })
            }
            other => Err(issue("mode", "\"mean_std\", \"min_max\" or \"identity\"".into(), format!("{other:?}"))),
        }
    }

    /// The mode name as written in the contract.
    pub fn mode(&self) -> &'static str {
        match self {
            Norm::Identity => "identity",
            Norm::MeanStd { .. } => "mean_std",
            Norm::MinMax { .. } => "min_max",
        }
    }

    /// Raw to model space: `out[i] = f(x[i])`. Both slices have the feature's dimension.
    pub fn normalize(&self, x: &[f32], out: &mut [f32]) {
        match self {
            Norm::Identity => out.copy_from_slice(x),
            Norm::MeanStd { mean, std, eps } => {
                for (((o, &x), &m), &s) in out.iter_mut().zip(x).zip(mean).zip(std) {
                    *o = (x - m) / (s + eps);
                }
            }
            Norm::MinMax { min, max, eps } => {
                for (((o, &x), &lo), &hi) in out.iter_mut().zip(x).zip(min).zip(max) {
                    *o = 2.0 * (x - lo) / range(lo, hi, *eps) - 1.0;
                }
            }
        }
    }

    /// Model space to raw, in place. `y` has the feature's dimension.
    pub fn denormalize(&self, y: &mut [f32]) {
        match self {
            Norm::Identity => {}
            Norm::MeanStd { mean, std, .. } => {
                for ((y, &m), &s) in y.iter_mut().zip(mean).zip(std) {
                    *y = *y * s + m;
                }
            }
            Norm::MinMax { min, max, eps } => {
                for ((y, &lo), &hi) in y.iter_mut().zip(min).zip(max) {
                    *y = (*y + 1.0) * 0.5 * range(lo, hi, *eps) + lo;
                }
            }
        }
    }

    /// A one-line summary for `model inspect`.
    pub fn summary(&self) -> String {
        fn span(v: &[f32]) -> String {
            let lo = v.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            format!("[{lo:.3} … {hi:.3}]")
        }
        match self {
            Norm::Identity => "identity".to_owned(),
            Norm::MeanStd { mean, std, eps } => {
                format!("mean_std: mean {} std {} eps {eps:e}", span(mean), span(std))
            }
            Norm::MinMax { min, max, eps } => {
                format!("min_max: min {} max {} eps {eps:e}", span(min), span(max))
            }
        }
    }
}

fn range(lo: f32, hi: f32, eps: f32) -> f32 {
    let r = hi - lo;
    if r == 0.0 { eps } else { r }
}

/// A JSON value cut to a readable length for an error message.
pub(crate) fn short_json(v: &serde_json::Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 60 {
        let cut: String = s.chars().take(57).collect();
        format!("{cut}...")
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn mean_std_round_trips_and_uses_eps_only_on_the_way_in() {
        let n = Norm::from_json(&json!({"mode": "mean_std", "mean": [1.0, -2.0], "std": [2.0, 0.5], "eps": 0.5}), 2)
            .unwrap();
        let mut out = [0.0; 2];
        n.normalize(&[3.0, -1.0], &mut out);
        assert_eq!(out, [2.0 / 2.5, 1.0 / 1.0]);
        let mut y = [1.0, 2.0];
        n.denormalize(&mut y);
        assert_eq!(y, [3.0, -1.0]);
    }

    #[test]
    fn min_max_maps_range_to_unit_interval_and_back() {
        let n = Norm::from_json(&json!({"mode": "min_max", "min": [0.0, -1.0], "max": [2.0, 1.0]}), 2).unwrap();
        let mut out = [0.0; 2];
        n.normalize(&[2.0, -1.0], &mut out);
        assert_eq!(out, [1.0, -1.0]);
        let mut y = out;
        n.denormalize(&mut y);
        assert_eq!(y, [2.0, -1.0]);
    }

    #[test]
    fn refusals_name_the_field_and_values() {
        let e = Norm::from_json(&json!({"mode": "mean_std", "mean": [0.0], "std": [0.0, 1.0]}), 2).unwrap_err();
        assert_eq!((e.field.as_str(), e.expected.as_str(), e.found.as_str()), ("mean", "2 values", "1 values"));
        let e = Norm::from_json(&json!({"mode": "mean_std", "mean": [0.0, 0.0], "std": [0.0, 1.0]}), 2).unwrap_err();
        assert_eq!(e.field, "std[0]");
        let e = Norm::from_json(&json!({"mode": "zscore"}), 2).unwrap_err();
        assert_eq!(e.field, "mode");
        assert_eq!(e.found, "\"zscore\"");
        let e = Norm::from_json(&json!({"mode": "min_max", "min": [1.0], "max": [1.0]}), 1).unwrap_err();
        assert_eq!(e.field, "max[0]");
        assert!(Norm::from_json(&json!({"mode": "min_max", "min": [1.0], "max": [1.0], "eps": 1e-8}), 1).is_ok());
    }
}
