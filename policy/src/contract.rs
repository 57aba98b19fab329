//! The StageACT ONNX contract: what a model file must declare, read and validated.
//!
//! A model carries its contract as ONNX `metadata_props` with `stageact.`-prefixed keys (string
//! values, JSON where structured). An optional sidecar `<model>.json` — a JSON object with the
//! same keys — overrides them key by key, so that stats or names can be fixed without
//! re-exporting. [`Contract::from_props`] parses and cross-checks the keys;
//! [`Contract::check_graph`] then checks them against the graph's declared inputs and outputs.
//! The keys are listed below (and in `DESIGN.md` §4).
//!
//! # Tensors
//!
//! One ONNX file per model, f32, batch 1, static shapes, opset ≥ 17:
//!
//! | tensor | shape | meaning |
//! | --- | --- | --- |
//! | input `image` | `[1, 3, H, W]` | RGB (or BGR if the contract says so), NCHW, `(u8·scale − mean)/std` per channel |
//! | input `qpos` | `[1, 29]` | joint state in model space |
//! | input `stage` | `[1, S]` | stage vector in model space; **absent** in a non-stage baseline (`num_stages` 0) |
//! | output `actions` | `[1, chunk, 32]` | action chunk in model space; the runtime de-normalises |
//!
//! With `stageact.history` = k > 1, `image` is `[1, k, 3, H, W]` and `qpos` `[1, k, 29]`, oldest
//! first (the paper's "ACT with history" baseline); the runtime keeps the last k observations and
//! repeats the first one of an episode to fill the history.
//!
//! # Metadata keys
//!
//! The contract lives in ONNX `metadata_props` (string values, JSON where structured). An optional
//! sidecar `<model>.json` next to the model — an object with the same keys, values as strings or
//! plain JSON — overrides them key by key (`--sidecar FILE` picks another, `--no-sidecar` ignores
//! it; [`Sidecar`](crate::Sidecar) in the API):
//!
//! | key | value |
//! | --- | --- |
//! | `stageact.contract_version` | `"1"` (required) |
//! | `stageact.chunk_size`, `stageact.state_dim`, `stageact.action_dim`, `stageact.num_stages` | integers (required; `num_stages` 0 for a baseline) |
//! | `stageact.state_names`, `stageact.action_names` | JSON lists in tensor order (required) |
//! | `stageact.stage_names` | JSON list (required when `num_stages` > 0) |
//! | `stageact.image` | `{"height", "width", "color": "RGB"\|"BGR", "layout": "NCHW", "scale", "mean": [3], "std": [3], "resize": "pil_bilinear"\|"cv_linear"\|"nearest", "camera", "views"}` (required; defaults: RGB, NCHW, 1/255, mean 0, std 1, `pil_bilinear`, views `["head"]`) |
//! | `stageact.norm.qpos`, `stageact.norm.action` | `{"mode": "mean_std"\|"min_max"\|"identity", "mean", "std", "min", "max", "eps"}` (required) |
//! | `stageact.norm.stage` | the same (default `identity`: a raw one-hot) |
//! | `stageact.control_hz` | training control rate (default 30) |
//! | `stageact.source`, `stageact.scheduler`, `stageact.history` | provenance text; suggested scheduler JSON; k (default 1) |
//!
//! Trained models also carry `stageact.training` (the data, steps, batch, seed, training time,
//! samples/s and the git commit of the code that trained them; `stageact model inspect` prints it).
//!
//! **State layout** (names are the contract, this is the default order): left arm 7 (G1 joints
//! 15–21), right arm 7 (22–28), left Dex-3 7, right Dex-3 7, waist yaw (12). Actions: the same 29
//! targets, then `base_vx`, `base_vy`, `base_yaw_rate`.
//!
//! **Normalisation** is applied outside the network exactly as the training code does; the
//! formulas, and which statistics are refused at load, are in [`crate::norm`].
//!
//! # Two head cameras
//!
//! `"views": ["head_left", "head_right"]` ([`View`]) asks for both eyes of the G1's binocular head
//! camera, as Unitree's ACT deployment (unitree_IL_lerobot) feeds them: the `image` input is then
//! `[1, 2, 3, H, W]` (`[1, k, 2, 3, H, W]` with history), the eyes in the listed order, each cut
//! from the head image (left half, right half) and resized to H×W on its own. `serve` then keeps
//! the whole head image (`--eye` left out; `--eye left` or `right` is refused, since the model
//! would get one eye twice over or not at all), and `start` is refused while the camera's head
//! image is not wider than 2:1 — a monocular camera, or a missing `--head-columns` — naming the
//! frame's size. The simulator renders one monocular head camera, so `serve` on the simulator and
//! `eval` refuse such a model. `policy/models/fixtures/stageact_stereo.onnx` (random weights) is
//! checked against PyTorch on whole 320×120 binocular frames and served both eyes of Unitree's
//! 2560×480 composite (head + wrists) by `server/tests/faults.rs`. The live page's details list
//! the head image the policy gets and the frame it came from ("1280×480 of 2560×480"). The trainer
//! makes one-view models only: the simulator has no second eye to record.
//!
//! # Refusals
//!
//! The runtime refuses a model whose metadata and graph disagree, naming the key or tensor, the
//! expected and the found value, and the file ([`crate::PolicyError`]), e.g.
//!
//! ```text
//! error: input `qpos`: expected f32 [1, 29], found [1, 28]; model policy/models/broken_qpos28.onnx
//! error: metadata key `stageact.norm.qpos.mean` (from sidecar m.json): expected 29 values, found 1 values; model m.onnx
//! error: metadata key `stageact.contract_version` is missing: the file carries no `stageact.*` metadata (…); model plain.onnx
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::{PolicyError, Result};
use crate::norm::{Norm, short_json};

/// The contract version this runtime implements.
pub const CONTRACT_VERSION: &str = "1";
/// Prefix of every contract key.
pub const KEY_PREFIX: &str = "stageact.";

/// Channel order of a frame in memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum ColorOrder {
    /// Red, green, blue (what the model contract uses).
    Rgb,
    /// Blue, green, red (what OpenCV decodes to).
    Bgr,
}

/// How a frame of another size is brought to the model's input size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizeFilter {
    /// Bilinear convolution with an antialiasing support that widens when shrinking: PIL's
    /// `Image.resize(.., BILINEAR)` and torchvision's `Resize(antialias=True)`. The default.
    PilBilinear,
    /// Fixed 2×2 bilinear interpolation: OpenCV's `cv2.resize(.., INTER_LINEAR)`.
    CvLinear,
    /// Nearest neighbour.
    Nearest,
}

/// One camera view the model takes, cut from the head image the console receives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum View {
    /// The head image as delivered (a monocular head, or the eye `--eye` keeps).
    Head,
    /// The left half of a binocular head image (the left eye).
    HeadLeft,
    /// The right half of a binocular head image (the right eye).
    HeadRight,
}

impl View {
    /// The name in `stageact.image.views`.
    pub fn name(self) -> &'static str {
        match self {
            View::Head => "head",
            View::HeadLeft => "head_left",
            View::HeadRight => "head_right",
        }
    }

    /// Whether this view is one eye of a binocular head image (so the whole image is needed).
    pub fn is_eye(self) -> bool {
        self != View::Head
    }
}

/// The `stageact.image` description of the `image` input.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImageSpec {
    /// Camera the model was trained on (informational).
    pub camera: Option<String>,
    /// The views the `image` input stacks, in tensor order (`stageact.image.views`; default
    /// `["head"]`). Two or more make the input `[1, V, 3, H, W]` (`[1, k, V, 3, H, W]` with
    /// history): Unitree's ACT deployment feeds the two eyes of the binocular head camera as two
    /// cameras, `["head_left", "head_right"]`. Each view is resized to `height`×`width` on its own.
    pub views: Vec<View>,
    /// Input height in pixels.
    pub height: usize,
    /// Input width in pixels.
    pub width: usize,
    /// Channel order the network expects.
    pub color: ColorOrder,
    /// Multiplier from u8 to [0, 1] (normally 1/255).
    pub scale: f32,
    /// Per-channel mean, subtracted after scaling.
    pub mean: [f32; 3],
    /// Per-channel std, divided after subtracting the mean.
    pub std: [f32; 3],
    /// Filter used when a frame's size differs from `height`×`width`.
    pub resize: ResizeFilter,
}

/// A validated model contract.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Contract {
    /// Actions per chunk.
    pub chunk_size: usize,
    /// Joint state dimension (`qpos`).
    pub state_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Number of stages; 0 for a non-stage baseline (no `stage` input).
    pub num_stages: usize,
    /// Observations the model sees at once (1, or k > 1 for a history model).
    pub history: usize,
    /// Names of the `qpos` entries, in tensor order.
    pub state_names: Vec<String>,
    /// Names of the action entries, in tensor order.
    pub action_names: Vec<String>,
    /// Names of the stages, in one-hot order.
    pub stage_names: Vec<String>,
    /// The image input.
    pub image: ImageSpec,
    /// `qpos` normalisation.
    pub norm_qpos: Norm,
    /// Stage vector normalisation.
    pub norm_stage: Norm,
    /// Action de-normalisation.
    pub norm_action: Norm,
    /// Control rate the model was trained at.
    pub control_hz: f64,
    /// Free-text provenance.
    pub source: Option<String>,
    /// Suggested scheduler settings, as given.
    pub scheduler: Option<serde_json::Value>,
}

/// Where a metadata value came from.
#[derive(Clone, Debug, PartialEq)]
pub enum Origin {
    /// The ONNX file's `metadata_props`.
    Onnx,
    /// A sidecar JSON file.
    Sidecar(PathBuf),
}

/// The raw `stageact.*` key/value pairs with their origins.
#[derive(Clone, Debug, Default)]
pub struct Props {
    values: BTreeMap<String, (String, Origin)>,
}

impl Props {
    /// Keeps the `stageact.*` entries of an ONNX `metadata_props` list.
    pub fn from_onnx<'a>(entries: impl IntoIterator<Item = (&'a str, &'a str)>) -> Self {
        let values = entries
            .into_iter()
            .filter(|(k, _)| k.starts_with(KEY_PREFIX))
            .map(|(k, v)| (k.to_owned(), (v.to_owned(), Origin::Onnx)))
            .collect();
        Props { values }
    }

    /// Overrides keys from a sidecar JSON object. Values may be strings (as in ONNX) or any JSON
    /// value, which is then used as its JSON text. Keys without the `stageact.` prefix are refused
    /// so that a typo does not silently leave the ONNX value in force.
    pub fn apply_sidecar(&mut self, text: &str, sidecar: &Path) -> Result<()> {
        let err = |message: String| PolicyError::Sidecar { message, path: sidecar.to_owned() };
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| err(format!("invalid JSON: {e}")))?;
        let Some(obj) = value.as_object() else {
            return Err(err(format!("expected a JSON object, found {}", short_json(&value))));
        };
        for (key, v) in obj {
            if !key.starts_with(KEY_PREFIX) {
                return Err(err(format!("key `{key}` does not start with `{KEY_PREFIX}`")));
            }
            let text = match v {
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            self.values.insert(key.clone(), (text, Origin::Sidecar(sidecar.to_owned())));
        }
        Ok(())
    }

    /// True when no `stageact.*` key is present.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// The raw value of a key.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.values.get(key).map(|(v, _)| v.as_str())
    }

    /// All keys with their values, sorted.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &str)> {
        self.values.iter().map(|(k, (v, _))| (k.as_str(), v.as_str()))
    }
}

/// A graph input or output as the ONNX file declares it.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorDecl {
    /// Tensor name.
    pub name: String,
    /// ONNX element type name, e.g. `FLOAT`.
    pub elem_type: String,
    /// Dimensions: `Some(n)` for a fixed size, `None` for a symbolic or unknown one.
    pub dims: Option<Vec<Option<usize>>>,
}

/// Reads and cross-checks the contract keys.
struct Reader<'a> {
    props: &'a Props,
    path: &'a Path,
}

impl Reader<'_> {
    fn origin(&self, key: &str) -> String {
        match self.props.values.get(key) {
            Some((_, Origin::Sidecar(p))) => format!(" (from sidecar {})", p.display()),
            _ => String::new(),
        }
    }

    fn bad(&self, key: &str, expected: impl Into<String>, found: impl Into<String>) -> PolicyError {
        PolicyError::BadKey {
            key: key.to_owned(),
            origin: self.origin(key),
            expected: expected.into(),
            found: found.into(),
            path: self.path.to_owned(),
        }
    }

    fn required(&self, key: &str) -> Result<&str> {
        self.props.get(key).ok_or_else(|| self.missing(key))
    }

    fn missing(&self, key: &str) -> PolicyError {
        PolicyError::MissingKey {
            key: key.to_owned(),
            hint: if self.props.is_empty() {
                ": the file carries no `stageact.*` metadata (export it with policy/train, or put the keys in a sidecar <model>.json)".to_owned()
            } else {
                String::new()
            },
            path: self.path.to_owned(),
        }
    }

    fn int(&self, key: &str, min: usize) -> Result<usize> {
        let raw = self.required(key)?;
        match raw.trim().parse::<usize>() {
            Ok(n) if n >= min => Ok(n),
            _ => Err(self.bad(key, format!("an integer ≥ {min}"), format!("{raw:?}"))),
        }
    }

    fn json(&self, key: &str) -> Result<Option<serde_json::Value>> {
        let Some(raw) = self.props.get(key) else { return Ok(None) };
        serde_json::from_str(raw).map(Some).map_err(|e| self.bad(key, "JSON", format!("{} ({e})", cut(raw))))
    }

    fn required_json(&self, key: &str) -> Result<serde_json::Value> {
        match self.json(key)? {
            Some(v) => Ok(v),
            None => Err(self.missing(key)),
        }
    }

    fn names(&self, key: &str, len: usize, required: bool) -> Result<Vec<String>> {
        let value = match self.json(key)? {
            Some(v) => v,
            None if required => return Err(self.missing(key)),
            None => return Ok(Vec::new()),
        };
        let Some(list) = value.as_array() else {
            return Err(self.bad(key, "a JSON list of names", short_json(&value)));
        };
        let names: Option<Vec<String>> = list.iter().map(|v| v.as_str().map(str::to_owned)).collect();
        let Some(names) = names else {
            return Err(self.bad(key, "a JSON list of strings", short_json(&value)));
        };
        if names.len() != len {
            return Err(self.bad(key, format!("{len} names"), format!("{} names", names.len())));
        }
        if let Some(dup) = names.iter().enumerate().find_map(|(i, n)| names[..i].contains(n).then_some(n)) {
            return Err(self.bad(key, "distinct names", format!("`{dup}` twice")));
        }
        Ok(names)
    }

    fn norm(&self, key: &str, dim: usize, default: Option<Norm>) -> Result<Norm> {
        let value = match (self.json(key)?, default) {
            (Some(v), _) => v,
            (None, Some(n)) => return Ok(n),
            (None, None) => return Err(self.missing(key)),
        };
        let base = key;
        Norm::from_json(&value, dim).map_err(|issue| {
            let key = if issue.field.is_empty() { key.to_owned() } else { format!("{key}.{}", issue.field) };
            PolicyError::BadKey {
                origin: self.origin(base),
                key,
                expected: issue.expected,
                found: issue.found,
                path: self.path.to_owned(),
            }
        })
    }

    fn image(&self) -> Result<ImageSpec> {
        const KEY: &str = "stageact.image";
        let value = self.required_json(KEY)?;
        let Some(obj) = value.as_object() else {
            return Err(self.bad(KEY, "a JSON object", short_json(&value)));
        };
        let field_err = |field: &str, expected: &str, found: Option<&serde_json::Value>| {
            self.bad(&format!("{KEY}.{field}"), expected, found.map_or_else(|| "nothing".to_owned(), short_json))
        };
        let dim = |field: &str| -> Result<usize> {
            let v = obj.get(field);
            match v.and_then(serde_json::Value::as_u64) {
                Some(n) if (1..=8192).contains(&n) => Ok(n as usize),
                _ => Err(field_err(field, "an integer in 1..=8192", v)),
            }
        };
        let height = dim("height")?;
        let width = dim("width")?;
        let color = match obj.get("color").and_then(|c| c.as_str()) {
            Some("RGB") | None => ColorOrder::Rgb,
            Some("BGR") => ColorOrder::Bgr,
            Some(_) => return Err(field_err("color", "\"RGB\" or \"BGR\"", obj.get("color"))),
        };
        match obj.get("layout").and_then(|c| c.as_str()) {
            Some("NCHW") | None => {}
            Some(_) => return Err(field_err("layout", "\"NCHW\"", obj.get("layout"))),
        }
        let scale = match obj.get("scale") {
            None => 1.0 / 255.0,
            Some(v) => match v.as_f64() {
                Some(s) if s.is_finite() && s > 0.0 => s as f32,
                _ => return Err(field_err("scale", "a number > 0", Some(v))),
            },
        };
        let triple = |field: &str, default: [f32; 3], positive: bool| -> Result<[f32; 3]> {
            let Some(v) = obj.get(field) else { return Ok(default) };
            let list = v.as_array().filter(|l| l.len() == 3);
            let parsed: Option<Vec<f32>> = list.and_then(|l| {
                l.iter()
                    .map(|x| x.as_f64().filter(|f| f.is_finite() && (!positive || *f > 0.0)).map(|f| f as f32))
                    .collect()
            });
            match parsed {
                Some(p) => Ok([p[0], p[1], p[2]]),
                None => Err(field_err(field, if positive { "3 numbers > 0" } else { "3 numbers" }, Some(v))),
            }
        };
        let mean = triple("mean", [0.0; 3], false)?;
        let std = triple("std", [1.0; 3], true)?;
        let resize = match obj.get("resize").and_then(|c| c.as_str()) {
            None | Some("pil_bilinear") => ResizeFilter::PilBilinear,
            Some("cv_linear") => ResizeFilter::CvLinear,
            Some("nearest") => ResizeFilter::Nearest,
            Some(_) => {
                return Err(field_err("resize", "\"pil_bilinear\", \"cv_linear\" or \"nearest\"", obj.get("resize")));
            }
        };
        let camera = obj.get("camera").and_then(|c| c.as_str()).map(str::to_owned);
        let views = match obj.get("views") {
            None => vec![View::Head],
            Some(v) => {
                let expected = "a non-empty list of distinct views: [\"head\"], or one or both of \"head_left\" and \"head_right\"";
                let names =
                    v.as_array().filter(|l| !l.is_empty()).ok_or_else(|| field_err("views", expected, Some(v)))?;
                let mut views = Vec::with_capacity(names.len());
                for n in names {
                    let view = match n.as_str() {
                        Some("head") => View::Head,
                        Some("head_left") => View::HeadLeft,
                        Some("head_right") => View::HeadRight,
                        _ => return Err(field_err("views", expected, Some(v))),
                    };
                    if views.contains(&view) || (views.iter().any(|w: &View| w.is_eye() != view.is_eye())) {
                        return Err(field_err("views", expected, Some(v)));
                    }
                    views.push(view);
                }
                views
            }
        };
        Ok(ImageSpec { camera, views, height, width, color, scale, mean, std, resize })
    }
}

fn cut(s: &str) -> String {
    if s.chars().count() > 60 { format!("{}...", s.chars().take(57).collect::<String>()) } else { s.to_owned() }
}

impl Contract {
    /// Parses and cross-checks the contract keys of the model at `path` (used in messages).
    pub fn from_props(props: &Props, path: &Path) -> Result<Contract> {
        let r = Reader { props, path };
        let version = r.required("stageact.contract_version")?;
        if version.trim() != CONTRACT_VERSION {
            return Err(r.bad("stageact.contract_version", format!("\"{CONTRACT_VERSION}\""), format!("{version:?}")));
        }
        let chunk_size = r.int("stageact.chunk_size", 1)?;
        let state_dim = r.int("stageact.state_dim", 1)?;
        let action_dim = r.int("stageact.action_dim", 1)?;
        let num_stages = r.int("stageact.num_stages", 0)?;
        let history = if props.get("stageact.history").is_some() { r.int("stageact.history", 1)? } else { 1 };
        let state_names = r.names("stageact.state_names", state_dim, true)?;
        let action_names = r.names("stageact.action_names", action_dim, true)?;
        let stage_names = r.names("stageact.stage_names", num_stages, num_stages > 0)?;
        let image = r.image()?;
        let norm_qpos = r.norm("stageact.norm.qpos", state_dim, None)?;
        let norm_stage = r.norm("stageact.norm.stage", num_stages, Some(Norm::Identity))?;
        let norm_action = r.norm("stageact.norm.action", action_dim, None)?;
        let control_hz = match props.get("stageact.control_hz") {
            None => 30.0,
            Some(raw) => match raw.trim().parse::<f64>() {
                Ok(hz) if hz.is_finite() && hz > 0.0 && hz <= 1000.0 => hz,
                _ => return Err(r.bad("stageact.control_hz", "a rate in (0, 1000] Hz", format!("{raw:?}"))),
            },
        };
        let scheduler = r.json("stageact.scheduler")?;
        Ok(Contract {
            chunk_size,
            state_dim,
            action_dim,
            num_stages,
            history,
            state_names,
            action_names,
            stage_names,
            image,
            norm_qpos,
            norm_stage,
            norm_action,
            control_hz,
            source: props.get("stageact.source").map(str::to_owned),
            scheduler,
        })
    }

    /// The input tensor shapes this contract requires, by name, in the order image, qpos, stage.
    pub fn input_shapes(&self) -> Vec<(&'static str, Vec<usize>)> {
        let (h, w) = (self.image.height, self.image.width);
        let mut image = vec![1];
        if self.history > 1 {
            image.push(self.history);
        }
        if self.image.views.len() > 1 {
            image.push(self.image.views.len());
        }
        image.extend([3, h, w]);
        let mut out = if self.history > 1 {
            vec![("image", image), ("qpos", vec![1, self.history, self.state_dim])]
        } else {
            vec![("image", image), ("qpos", vec![1, self.state_dim])]
        };
        if self.num_stages > 0 {
            out.push(("stage", vec![1, self.num_stages]));
        }
        out
    }

    /// The output shape this contract requires.
    pub fn output_shape(&self) -> Vec<usize> {
        vec![1, self.chunk_size, self.action_dim]
    }

    /// Checks the graph's declared inputs and outputs against the contract. Symbolic or unknown
    /// dimensions are accepted (the runtime fixes them to the contract's values); fixed ones must
    /// match. Every input must be one of the contract's, and every contract input present.
    pub fn check_graph(&self, inputs: &[TensorDecl], outputs: &[TensorDecl], path: &Path) -> Result<()> {
        let tensor_err = |direction, tensor: &str, expected: String, found: String| PolicyError::Tensor {
            direction,
            tensor: tensor.to_owned(),
            expected,
            found,
            path: path.to_owned(),
        };
        let wanted = self.input_shapes();
        for decl in inputs {
            if !wanted.iter().any(|(n, _)| *n == decl.name) {
                let expected = if decl.name == "stage" && self.num_stages == 0 {
                    "no `stage` input, since stageact.num_stages is 0".to_owned()
                } else {
                    format!("one of {}", wanted.iter().map(|(n, _)| format!("`{n}`")).collect::<Vec<_>>().join(", "))
                };
                return Err(tensor_err("input", &decl.name, expected, "an input of that name".into()));
            }
        }
        for (name, shape) in &wanted {
            let Some(decl) = inputs.iter().find(|d| d.name == *name) else {
                let found = format!(
                    "no such input (the graph has {})",
                    inputs.iter().map(|d| format!("`{}`", d.name)).collect::<Vec<_>>().join(", ")
                );
                return Err(tensor_err("input", name, format!("f32 {}", fmt_shape(shape)), found));
            };
            check_decl(decl, shape).map_err(|(e, f)| tensor_err("input", name, e, f))?;
        }
        let out_shape = self.output_shape();
        let Some(actions) = outputs.iter().find(|d| d.name == "actions") else {
            let names: Vec<_> = outputs.iter().map(|d| format!("`{}`", d.name)).collect();
            return Err(tensor_err(
                "output",
                "actions",
                format!("f32 {}", fmt_shape(&out_shape)),
                format!("no such output (the graph has {})", names.join(", ")),
            ));
        };
        check_decl(actions, &out_shape).map_err(|(e, f)| tensor_err("output", "actions", e, f))
    }

    /// Writes the one-hot vector of stage `index` into `out` (length `num_stages`).
    pub fn one_hot(&self, index: usize, out: &mut [f32]) {
        for (i, o) in out.iter_mut().enumerate() {
            *o = if i == index { 1.0 } else { 0.0 };
        }
    }

    /// The index of a stage by name.
    pub fn stage_index(&self, name: &str) -> Option<usize> {
        self.stage_names.iter().position(|n| n == name)
    }
}

fn check_decl(decl: &TensorDecl, shape: &[usize]) -> std::result::Result<(), (String, String)> {
    let expected = format!("f32 {}", fmt_shape(shape));
    if decl.elem_type != "FLOAT" {
        return Err((expected, format!("element type {}", decl.elem_type)));
    }
    let Some(dims) = &decl.dims else { return Ok(()) };
    let found = format!(
        "[{}]",
        dims.iter().map(|d| d.map_or_else(|| "?".to_owned(), |n| n.to_string())).collect::<Vec<_>>().join(", ")
    );
    if dims.len() != shape.len() {
        return Err((expected, format!("{found} (rank {})", dims.len())));
    }
    if dims.iter().zip(shape).any(|(d, s)| d.is_some_and(|d| d != *s)) {
        return Err((expected, found));
    }
    Ok(())
}

/// `[1, 3, 120, 160]`.
pub fn fmt_shape(shape: &[usize]) -> String {
    format!("[{}]", shape.iter().map(usize::to_string).collect::<Vec<_>>().join(", "))
}
