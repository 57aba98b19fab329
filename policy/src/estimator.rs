//! The stage estimator (issue 19): a second, small ONNX model beside the policy that gives the
//! probability of each stage from the head camera, the joint state and a short history of the arm
//! joints' torques. Its contract is its own (`policy/train/stageact/estimate.py` writes it):
//!
//! | key | value |
//! | --- | --- |
//! | `stageact.role` | `stage_estimator` (a policy file is refused with that said) |
//! | `stageact.contract_version` | `1` |
//! | `stageact.stage_names` | JSON list, the output's order (`["S1", …, "S5"]`) |
//! | `stageact.state_names` | JSON list, the `state` input's order (the policy's 29) |
//! | `stageact.effort_names` | JSON list, the torque joints of the `effort` input (14 arm joints) |
//! | `stageact.history` | ticks of torque the `effort` input holds, oldest first |
//! | `stageact.image_size` | JSON `[height, width]` of the `image` input |
//!
//! Inputs are raw — `image` `[1, 3, H, W]` RGB in 0–1 (the frame resized with PIL's bilinear
//! filter, as the policy's image is), `state` `[1, S]`, `effort` `[1, k, E]` — and the output
//! `stage_probs` `[1, N]` is a probability vector (normalisation and softmax are in the graph).
//! [`StageEstimator::push_effort`] keeps the torque history (one row a tick; until `k` rows have
//! come, the first is repeated, as in training), [`StageEstimator::estimate`] runs it. Like the
//! policy it is loaded and planned once and reuses its buffers.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use tract_onnx::prelude::*;

use crate::contract::{ColorOrder, ImageSpec, ResizeFilter, View};
use crate::error::{PolicyError, Result};
use crate::preprocess::{Frame, ImagePreprocessor};
use crate::runner::run_err;

/// The `stageact.role` value of an estimator.
pub const ROLE: &str = "stage_estimator";

/// What an estimator file declares.
#[derive(Clone, Debug, PartialEq)]
pub struct EstimatorContract {
    /// The output's stages, in order.
    pub stage_names: Vec<String>,
    /// The `state` input's names.
    pub state_names: Vec<String>,
    /// The torque joints of the `effort` input.
    pub effort_names: Vec<String>,
    /// Ticks of torque in the `effort` input.
    pub history: usize,
    /// `image` input height.
    pub height: usize,
    /// `image` input width.
    pub width: usize,
}

/// A loaded, planned stage estimator.
pub struct StageEstimator {
    contract: EstimatorContract,
    path: PathBuf,
    state: TypedSimpleState,
    pre: ImagePreprocessor,
    /// image, state, effort.
    tensors: [Arc<Tensor>; 3],
    image: Vec<f32>,
    /// The last `history` torque rows, oldest first (the `effort` tensor's order).
    effort: Vec<f32>,
    /// Whether a row has been pushed since the start or the last reset.
    effort_started: bool,
    probs: Vec<f32>,
}

impl std::fmt::Debug for StageEstimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StageEstimator").field("path", &self.path).field("contract", &self.contract).finish()
    }
}

/// A raw input of `found` values where the contract names `names`.
fn check_len(field: &'static str, names: &[String], found: usize) -> Result<()> {
    if found == names.len() {
        return Ok(());
    }
    Err(PolicyError::Observation {
        field,
        expected: format!("{} values ({} …)", names.len(), names[0]),
        found: format!("{found} values"),
    })
}

fn prepare_err(path: &Path) -> impl Fn(TractError) -> PolicyError + '_ {
    move |e| PolicyError::Prepare { message: format!("{e:#}"), path: path.to_owned() }
}

impl EstimatorContract {
    /// Reads and checks the `stageact.*` keys of an estimator file.
    pub fn from_props(props: &[(String, String)], path: &Path) -> Result<EstimatorContract> {
        let get = |key: &str| props.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str());
        let missing = |key: &str, hint: &str| PolicyError::MissingKey {
            key: key.into(),
            hint: hint.into(),
            path: path.to_owned(),
        };
        let bad = |key: &str, expected: &str, found: &str| PolicyError::BadKey {
            key: key.into(),
            origin: String::new(),
            expected: expected.into(),
            found: found.into(),
            path: path.to_owned(),
        };
        match get("stageact.role") {
            Some(ROLE) => {}
            Some(other) => return Err(bad("stageact.role", "\"stage_estimator\"", &format!("{other:?}"))),
            None if get("stageact.chunk_size").is_some() => {
                return Err(missing(
                    "stageact.role",
                    ": this is a policy (it has stageact.chunk_size), not a stage estimator; give it as the model",
                ));
            }
            None => {
                return Err(missing("stageact.role", ": export the estimator with python -m stageact.estimate export"));
            }
        }
        match get("stageact.contract_version") {
            Some("1") => {}
            Some(v) => return Err(bad("stageact.contract_version", "\"1\"", &format!("{v:?}"))),
            None => return Err(missing("stageact.contract_version", "")),
        }
        let names = |key: &str| -> Result<Vec<String>> {
            let text = get(key).ok_or_else(|| missing(key, ""))?;
            let v: Vec<String> = serde_json::from_str(text).map_err(|_| bad(key, "a JSON list of names", text))?;
            if v.is_empty() {
                return Err(bad(key, "at least one name", "[]"));
            }
            Ok(v)
        };
        let history_text = get("stageact.history").ok_or_else(|| missing("stageact.history", ""))?;
        let history = history_text
            .parse::<usize>()
            .ok()
            .filter(|k| *k >= 1)
            .ok_or_else(|| bad("stageact.history", "an integer ≥ 1", history_text))?;
        let size_text = get("stageact.image_size").ok_or_else(|| missing("stageact.image_size", ""))?;
        let [height, width]: [usize; 2] = serde_json::from_str(size_text)
            .ok()
            .filter(|[h, w]: &[usize; 2]| *h > 0 && *w > 0)
            .ok_or_else(|| bad("stageact.image_size", "[height, width], both > 0", size_text))?;
        Ok(EstimatorContract {
            stage_names: names("stageact.stage_names")?,
            state_names: names("stageact.state_names")?,
            effort_names: names("stageact.effort_names")?,
            history,
            height,
            width,
        })
    }

    fn shapes(&self) -> [(&'static str, Vec<usize>); 3] {
        [
            ("image", vec![1, 3, self.height, self.width]),
            ("state", vec![1, self.state_names.len()]),
            ("effort", vec![1, self.history, self.effort_names.len()]),
        ]
    }
}

impl StageEstimator {
    /// Loads, checks and plans an estimator (single-threaded: it is small, and the policy has the
    /// inference threads).
    pub fn load(path: &Path) -> Result<StageEstimator> {
        let bytes =
            std::fs::read(path).map_err(|source| PolicyError::Io { what: "model", source, path: path.to_owned() })?;
        StageEstimator::from_bytes(&bytes, path)
    }

    /// [`load`](Self::load) from the file's bytes (e.g. compiled into the binary); `path` names it
    /// in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<StageEstimator> {
        let proto = onnx()
            .proto_model_for_read(&mut &bytes[..])
            .map_err(|e| PolicyError::Onnx { message: format!("{e:#}"), path: path.to_owned() })?;
        let props: Vec<(String, String)> =
            proto.metadata_props.iter().map(|e| (e.key.clone(), e.value.clone())).collect();
        let contract = EstimatorContract::from_props(&props, path)?;
        let mut model = onnx().model_for_proto_model(&proto).map_err(prepare_err(path))?;
        let shapes = contract.shapes();
        let outlets = model.input_outlets().map_err(prepare_err(path))?.to_vec();
        let names: Vec<String> = outlets.iter().map(|o| model.node(o.node).name.clone()).collect();
        if names != ["image", "state", "effort"] {
            return Err(PolicyError::Tensor {
                direction: "input",
                tensor: names.join(", "),
                expected: "inputs image, state, effort in that order".into(),
                found: format!("{names:?}"),
                path: path.to_owned(),
            });
        }
        for (ix, (_, shape)) in shapes.iter().enumerate() {
            model
                .set_input_fact(
                    ix,
                    InferenceFact::dt_shape(f32::datum_type(), shape.iter().copied().collect::<TVec<_>>()),
                )
                .map_err(prepare_err(path))?;
        }
        let typed = model.into_optimized().map_err(prepare_err(path))?;
        let n = contract.stage_names.len();
        let found = typed.output_fact(0).map_err(prepare_err(path))?.shape.as_concrete().map(<[usize]>::to_vec);
        if found.as_deref() != Some(&[1, n][..]) {
            return Err(PolicyError::Tensor {
                direction: "output",
                tensor: "stage_probs".into(),
                expected: format!("f32 [1, {n}] (one per stage name)"),
                found: found.map_or_else(|| "a shape tract cannot fix".into(), |s| format!("{s:?}")),
                path: path.to_owned(),
            });
        }
        let plan = typed.into_runnable().map_err(prepare_err(path))?;
        let state = plan.spawn().map_err(prepare_err(path))?;
        let zero = |shape: &[usize]| Tensor::zero::<f32>(shape).map(Arc::new).map_err(prepare_err(path));
        let tensors = [zero(&shapes[0].1)?, zero(&shapes[1].1)?, zero(&shapes[2].1)?];
        let spec = ImageSpec {
            camera: None,
            views: vec![View::Head],
            height: contract.height,
            width: contract.width,
            color: ColorOrder::Rgb,
            scale: 1.0 / 255.0,
            mean: [0.0; 3],
            std: [1.0; 3],
            resize: ResizeFilter::PilBilinear,
        };
        let pre = ImagePreprocessor::new(&spec);
        let e = contract.effort_names.len();
        Ok(StageEstimator {
            image: vec![0.0; pre.tensor_len()],
            effort: vec![0.0; contract.history * e],
            effort_started: false,
            probs: vec![0.0; n],
            pre,
            tensors,
            state,
            path: path.to_owned(),
            contract,
        })
    }

    /// What the file declares.
    pub fn contract(&self) -> &EstimatorContract {
        &self.contract
    }

    /// The file it was loaded from (as given).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Forgets the torque history (a new run).
    pub fn reset(&mut self) {
        self.effort_started = false;
    }

    /// One tick's torques, in `effort_names` order.
    pub fn push_effort(&mut self, row: &[f32]) -> Result<()> {
        let e = self.contract.effort_names.len();
        check_len("effort", &self.contract.effort_names, row.len())?;
        if self.effort_started {
            // Oldest first: drop the oldest row, the new one goes last (k × 14 floats).
            self.effort.copy_within(e.., 0);
            let last = self.effort.len() - e;
            self.effort[last..].copy_from_slice(row);
        } else {
            // Until k rows have come, the first stands for the ticks before it (as in training).
            for slot in self.effort.chunks_exact_mut(e) {
                slot.copy_from_slice(row);
            }
            self.effort_started = true;
        }
        Ok(())
    }

    /// The stage probabilities for this frame and state with the torque history pushed so far.
    pub fn estimate(&mut self, frame: &Frame<'_>, state: &[f32]) -> Result<&[f32]> {
        if !self.effort_started {
            return Err(PolicyError::Observation {
                field: "effort",
                expected: "at least one torque row pushed before the first estimate".into(),
                found: "none".into(),
            });
        }
        let mut image = std::mem::take(&mut self.image);
        let effort = std::mem::take(&mut self.effort);
        let loaded = self.pre.process(frame, &mut image).and_then(|()| self.load_inputs(&image, state, &effort));
        self.image = image;
        self.effort = effort;
        loaded?;
        self.infer()
    }

    /// Runs the graph on inputs already in tensor form: `image` CHW RGB 0–1 at model size, `state`,
    /// `effort` `[history][effort]` oldest first.
    pub fn run(&mut self, image: &[f32], state: &[f32], effort: &[f32]) -> Result<&[f32]> {
        self.load_inputs(image, state, effort)?;
        self.infer()
    }

    fn load_inputs(&mut self, image: &[f32], state: &[f32], effort: &[f32]) -> Result<()> {
        check_len("state", &self.contract.state_names, state.len())?;
        for (field, t, src) in [("image", 0, image), ("state", 1, state), ("effort", 2, effort)] {
            let tensor = Arc::make_mut(&mut self.tensors[t]);
            let mut view = tensor.try_as_plain_ram_mut().map_err(|e| run_err(&self.path, e))?;
            let dst = view.as_slice_mut::<f32>().map_err(|e| run_err(&self.path, e))?;
            if dst.len() != src.len() {
                return Err(PolicyError::Observation {
                    field,
                    expected: format!("{} values", dst.len()),
                    found: format!("{} values", src.len()),
                });
            }
            dst.copy_from_slice(src);
        }
        Ok(())
    }

    fn infer(&mut self) -> Result<&[f32]> {
        let inputs: TVec<TValue> = self.tensors.iter().map(|t| Arc::clone(t).into_tvalue()).collect();
        let outputs = self.state.run(inputs).map_err(|e| run_err(&self.path, e))?;
        let view = outputs[0].try_as_plain_ram().map_err(|e| run_err(&self.path, e))?;
        let values = view.as_slice::<f32>().map_err(|e| run_err(&self.path, e))?;
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::Run {
                message: format!("output stage_probs is not finite: {} at {index}", values[index]),
                path: self.path.clone(),
            });
        }
        self.probs.copy_from_slice(values);
        Ok(&self.probs)
    }
}
