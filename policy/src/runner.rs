//! Loading a StageACT ONNX model with tract and running it raw → raw.
//!
//! [`ModelFile::open`] reads the file, its `stageact.*` metadata and sidecar, and checks the
//! contract against the graph's declared inputs and outputs (cheap: no tract optimisation).
//! [`Policy::load`] then fixes every input to its concrete shape, lets tract type and optimise the
//! graph (with the kernel choices of [`crate::tune`] between tract's declutter and codegen),
//! checks the inferred output shape, and builds the plan and its state **once**; every
//! [`Policy::run`] reuses them, as well as the pre-processing and output buffers.
//!
//! Device: the CPU unless [`LoadOptions::device`] asks for a CUDA GPU, with the fallback and its
//! reason in [`Policy::placement`] ([`crate::device`]); the output shape is checked either way.
//!
//! Threads: tract runs single-threaded unless `tract-linalg`'s `multithread-mm` feature is on
//! (this crate turns it on) and the plan gets a multi-threaded executor; [`LoadOptions::threads`]
//! picks the pool size. The policy owns that rayon pool and starts each run on it, with the other
//! workers kept awake for that run, so the thread that calls [`Policy::infer`] waits once per run
//! and no parallel node waits for a sleeping worker.
//!
//! In more words: tract's `multithread-mm` feature is on, and `--threads N` (or
//! [`LoadOptions::threads`]) gives the kernels a rayon pool of N that the policy owns. Each run is
//! started on that pool, and while it runs the other workers stay awake taking its parallel work
//! (as onnxruntime's intra-op pool spins), so no parallel node waits for a sleeping thread; they
//! sleep again between runs. With the workers awake a split is cheap, so the policy lowers tract's
//! (process-wide) threading gate from 64 to 16 kernel tiles. The console's default is 1 thread: on
//! a 2-core machine a second one would take the core the control loop and the simulator use.
//!
//! A non-finite output is an error naming the step and the action. The load-time rewrites that,
//! with the awake pool, make small policy networks faster on x86 (the backbone's convolutions as
//! [`TiledConv`](crate::tiled_conv::TiledConv), a few-input stem as tract's direct convolution;
//! figures in `BENCHMARKS.md`, "Closing the gap") are described in [`crate::tune`].

use std::path::{Path, PathBuf};
use std::sync::Arc;

use tract_onnx::pb;
use tract_onnx::prelude::*;

use crate::contract::{Contract, Props, TensorDecl, fmt_shape};
use crate::device::{Device, Placement};
use crate::error::{PolicyError, Result};
use crate::preprocess::{Frame, ImagePreprocessor};

/// Which sidecar JSON to apply over the ONNX metadata.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum Sidecar {
    /// `<model>.json` next to the model, when it exists.
    #[default]
    Auto,
    /// This file (it must exist).
    Path(PathBuf),
    /// None: the ONNX metadata alone.
    Ignore,
}

/// How to load a model.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Threads for tract's matmul/conv kernels (1 = single-threaded).
    pub threads: usize,
    /// Sidecar selection.
    pub sidecar: Sidecar,
    /// Apply the load-time kernel choices of [`crate::tune`] (on by default; off to A/B them).
    pub rewrites: bool,
    /// Where the graph runs ([`crate::device`]); the CPU unless asked, and the CPU with the reason
    /// in [`Policy::placement`] where a GPU was asked for and none is usable.
    pub device: Device,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { threads: 1, sidecar: Sidecar::Auto, rewrites: true, device: Device::Cpu }
    }
}

/// A model file read and checked against the contract, not yet prepared for running.
#[derive(Debug)]
pub struct ModelFile {
    /// The model path.
    pub path: PathBuf,
    /// The sidecar that was applied, if any.
    pub sidecar: Option<PathBuf>,
    /// The validated contract.
    pub contract: Contract,
    /// The raw `stageact.*` keys after the sidecar.
    pub props: Props,
    /// Graph inputs (initializers excluded), in graph order.
    pub inputs: Vec<TensorDecl>,
    /// Graph outputs.
    pub outputs: Vec<TensorDecl>,
    /// Default-domain opset the file imports.
    pub opset: Option<i64>,
    /// `producer_name producer_version`.
    pub producer: String,
    proto: pb::ModelProto,
}

fn decl(v: &pb::ValueInfoProto) -> TensorDecl {
    let tensor = v.r#type.as_ref().and_then(|t| match &t.value {
        Some(pb::type_proto::Value::TensorType(t)) => Some(t),
        _ => None,
    });
    let elem_type = tensor
        .and_then(|t| pb::tensor_proto::DataType::try_from(t.elem_type).ok())
        .map_or_else(|| "UNDEFINED".to_owned(), |d| d.as_str_name().to_owned());
    let dims = tensor.and_then(|t| t.shape.as_ref()).map(|s| {
        s.dim
            .iter()
            .map(|d| match d.value {
                Some(pb::tensor_shape_proto::dimension::Value::DimValue(n)) if n > 0 => Some(n as usize),
                _ => None,
            })
            .collect()
    });
    TensorDecl { name: v.name.clone(), elem_type, dims }
}

impl ModelFile {
    /// Reads `path`, applies the sidecar, and validates the contract against the declared graph.
    pub fn open(path: &Path, sidecar: &Sidecar) -> Result<ModelFile> {
        let bytes =
            std::fs::read(path).map_err(|source| PolicyError::Io { what: "model", source, path: path.to_owned() })?;
        Self::from_bytes(&bytes, path, sidecar)
    }

    /// Parses model `bytes` (e.g. embedded in a binary); `path` names it in messages and locates
    /// an automatic sidecar.
    pub fn from_bytes(bytes: &[u8], path: &Path, sidecar: &Sidecar) -> Result<ModelFile> {
        let proto = onnx()
            .proto_model_for_read(&mut &bytes[..])
            .map_err(|e| PolicyError::Onnx { message: format!("{e:#}"), path: path.to_owned() })?;
        let Some(graph) = proto.graph.as_ref().filter(|g| !g.node.is_empty() || !g.output.is_empty()) else {
            return Err(PolicyError::Onnx { message: "the file holds no graph".into(), path: path.to_owned() });
        };
        let initializers: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
        let inputs: Vec<TensorDecl> =
            graph.input.iter().filter(|i| !initializers.contains(i.name.as_str())).map(decl).collect();
        let outputs: Vec<TensorDecl> = graph.output.iter().map(decl).collect();

        let mut props = Props::from_onnx(proto.metadata_props.iter().map(|e| (e.key.as_str(), e.value.as_str())));
        let sidecar_path = match sidecar {
            Sidecar::Ignore => None,
            Sidecar::Path(p) => Some(p.clone()),
            Sidecar::Auto => Some(path.with_extension("json")).filter(|p| p.is_file()),
        };
        if let Some(sc) = &sidecar_path {
            let text = std::fs::read_to_string(sc).map_err(|source| PolicyError::Io {
                what: "sidecar",
                source,
                path: sc.clone(),
            })?;
            props.apply_sidecar(&text, sc)?;
        }
        let contract = Contract::from_props(&props, path)?;
        contract.check_graph(&inputs, &outputs, path)?;
        let opset = proto.opset_import.iter().find(|o| o.domain.is_empty() || o.domain == "ai.onnx").map(|o| o.version);
        let producer = format!("{} {}", proto.producer_name, proto.producer_version).trim().to_owned();
        Ok(ModelFile {
            path: path.to_owned(),
            sidecar: sidecar_path,
            contract,
            props,
            inputs,
            outputs,
            opset,
            producer,
            proto,
        })
    }
}

/// The `stage` / `image` / `qpos` slots in graph input order.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Slot {
    Image,
    Qpos,
    Stage,
}

/// One observation, raw: what the robot and the operator provide.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// The head camera frame.
    pub frame: Frame<'a>,
    /// Joint state in the contract's `state_names` order, raw units (rad).
    pub qpos: &'a [f32],
    /// Raw stage vector (`num_stages` values, normally one-hot); ignored by a non-stage model.
    pub stage: &'a [f32],
}

/// The graph's inputs in file order: which observation fills each, and its tensor.
struct Inputs {
    slots: Vec<Slot>,
    tensors: Vec<Arc<Tensor>>,
}

/// A loaded, optimised, runnable policy with its buffers.
pub struct Policy {
    path: PathBuf,
    contract: Contract,
    /// tract's CPU plan state, or tract-cuda's.
    state: Box<dyn State>,
    placement: Placement,
    /// The kernels' pool when `threads` > 1; each run is started on it (see [`Policy::infer`]).
    pool: Option<Arc<rayon::ThreadPool>>,
    slots: Vec<Slot>,
    tensors: Vec<Arc<Tensor>>,
    pre: ImagePreprocessor,
    /// k observations of normalised image / qpos, oldest first (each image is its views in
    /// contract order).
    hist_image: Vec<f32>,
    /// One eye cut out of a binocular frame, for a model with eye views.
    eye: Vec<u8>,
    hist_qpos: Vec<f32>,
    hist_filled: bool,
    stage_norm: Vec<f32>,
    qpos_norm: Vec<f32>,
    chunk: Vec<f32>,
    threads: usize,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy").field("path", &self.path).field("threads", &self.threads).finish_non_exhaustive()
    }
}

impl Policy {
    /// Loads and prepares the model at `path`.
    pub fn load(path: &Path, options: &LoadOptions) -> Result<Policy> {
        Self::from_file(ModelFile::open(path, &options.sidecar)?, options)
    }

    /// Prepares an opened model file for running (`options.sidecar` is not read again).
    pub fn from_file(file: ModelFile, options: &LoadOptions) -> Result<Policy> {
        let threads = options.threads;
        let device = options.device;
        let path = file.path.clone();
        let contract = file.contract.clone();
        let prepare_err = |e: TractError| PolicyError::Prepare { message: format!("{e:#}"), path: path.clone() };
        let mut model = onnx().model_for_proto_model(&file.proto).map_err(prepare_err)?;

        let shapes = contract.input_shapes();
        let mut slots = Vec::new();
        let mut tensors = Vec::new();
        let outlets = model.input_outlets().map_err(prepare_err)?.to_vec();
        for (ix, outlet) in outlets.iter().enumerate() {
            let name = model.node(outlet.node).name.clone();
            let Some((_, shape)) = shapes.iter().find(|(n, _)| *n == name) else {
                return Err(PolicyError::Tensor {
                    direction: "input",
                    tensor: name,
                    expected: "an input named in the contract".into(),
                    found: "an input tract sees but the file does not declare".into(),
                    path,
                });
            };
            model
                .set_input_fact(
                    ix,
                    InferenceFact::dt_shape(f32::datum_type(), shape.iter().copied().collect::<TVec<_>>()),
                )
                .map_err(prepare_err)?;
            slots.push(match name.as_str() {
                "image" => Slot::Image,
                "qpos" => Slot::Qpos,
                _ => Slot::Stage,
            });
            tensors.push(Arc::new(Tensor::zero::<f32>(shape).map_err(prepare_err)?));
        }
        let mut typed = model.into_typed().and_then(TypedModel::into_decluttered).map_err(prepare_err)?;
        let expected = contract.output_shape();
        let found = typed.output_fact(0).map_err(prepare_err)?.shape.as_concrete().map(<[usize]>::to_vec);
        if found.as_deref() != Some(expected.as_slice()) {
            return Err(PolicyError::Tensor {
                direction: "output",
                tensor: "actions".into(),
                expected: format!("f32 {}", fmt_shape(&expected)),
                found: found.map_or_else(
                    || "a shape tract cannot fix".to_owned(),
                    |s| format!("{} (inferred by tract)", fmt_shape(&s)),
                ),
                path,
            });
        }
        let mut fallback = None;
        if device != Device::Cpu {
            match crate::device::prepare_cuda(&typed) {
                Ok(state) => {
                    let placement = Placement { requested: device, runs_on: "cuda", fallback: None };
                    return Ok(Self::with_state(file, Inputs { slots, tensors }, state, None, placement, threads));
                }
                Err(why) => fallback = Some(why),
            }
        }
        if options.rewrites {
            crate::tune::rewrite(&mut typed).map_err(prepare_err)?;
        }
        let typed = typed.into_optimized().map_err(prepare_err)?;
        let pool = crate::tune::kernel_pool(threads).map_err(|e| PolicyError::Prepare {
            message: format!("a {threads}-thread pool: {e}"),
            path: path.clone(),
        })?;
        let executor = pool.clone().map(multithread::Executor::MultiThread);
        let options = RunOptions { executor, ..RunOptions::default() };
        let plan = typed.into_runnable_with_options(&options).map_err(prepare_err)?;
        let state = Box::new(plan.spawn().map_err(prepare_err)?);
        let placement = Placement::cpu(device, fallback);
        Ok(Self::with_state(file, Inputs { slots, tensors }, state, pool, placement, threads))
    }

    /// The policy around a spawned plan state: every buffer a run uses, allocated once.
    fn with_state(
        file: ModelFile,
        inputs: Inputs,
        state: Box<dyn State>,
        pool: Option<Arc<rayon::ThreadPool>>,
        placement: Placement,
        threads: usize,
    ) -> Policy {
        let contract = file.contract;
        let pre = ImagePreprocessor::new(&contract.image);
        let k = contract.history;
        Policy {
            hist_image: vec![0.0; k * contract.image.views.len() * pre.tensor_len()],
            // One eye of the usual 2×640×480 binocular head; a larger one grows it once.
            eye: Vec::with_capacity(if contract.image.views.iter().any(|v| v.is_eye()) { 640 * 480 * 3 } else { 0 }),
            hist_qpos: vec![0.0; k * contract.state_dim],
            hist_filled: false,
            stage_norm: vec![0.0; contract.num_stages],
            qpos_norm: vec![0.0; contract.state_dim],
            chunk: vec![0.0; contract.chunk_size * contract.action_dim],
            pre,
            path: file.path,
            contract,
            state,
            placement,
            pool,
            slots: inputs.slots,
            tensors: inputs.tensors,
            threads,
        }
    }

    /// Where a thread that runs this policy's inferences one after another should live
    /// ([`crate::tune::Home`]: on a worker of its kernel pool, at more than one thread), so that
    /// each [`Self::infer`] starts there rather than handing its run to the pool and waiting.
    /// Inference from any other thread works the same, with two wake-ups more a run.
    pub fn home(&self) -> crate::tune::Home {
        crate::tune::Home::new(self.pool.clone())
    }

    /// Where the graph runs, and why not on the device asked for (see [`crate::device`]).
    pub fn placement(&self) -> &Placement {
        &self.placement
    }

    /// The model's contract.
    pub fn contract(&self) -> &Contract {
        &self.contract
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Kernel threads.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Forgets the observation history (call at episode start; no-op for k = 1).
    pub fn reset(&mut self) {
        self.hist_filled = false;
    }

    /// Pre-processes `obs` into the input tensors (appending it to the history for k > 1).
    pub fn prepare(&mut self, obs: &Observation<'_>) -> Result<()> {
        let c = &self.contract;
        if obs.qpos.len() != c.state_dim {
            return Err(PolicyError::Observation {
                field: "qpos",
                expected: format!("{} values", c.state_dim),
                found: format!("{} values", obs.qpos.len()),
            });
        }
        if let Some(i) = obs.qpos.iter().position(|q| !q.is_finite()) {
            return Err(PolicyError::Observation {
                field: "qpos",
                expected: "finite values".into(),
                found: format!("{} at index {i} (`{}`)", obs.qpos[i], c.state_names.get(i).map_or("?", String::as_str)),
            });
        }
        if c.num_stages > 0 {
            if obs.stage.len() != c.num_stages {
                return Err(PolicyError::Observation {
                    field: "stage",
                    expected: format!("{} values", c.num_stages),
                    found: format!("{} values", obs.stage.len()),
                });
            }
            if let Some(i) = obs.stage.iter().position(|s| !s.is_finite()) {
                return Err(PolicyError::Observation {
                    field: "stage",
                    expected: "finite values".into(),
                    found: format!("{} at index {i}", obs.stage[i]),
                });
            }
            c.norm_stage.normalize(obs.stage, &mut self.stage_norm);
        }
        let k = c.history;
        let view_len = self.pre.tensor_len();
        let img_len = view_len * c.image.views.len();
        let s = c.state_dim;
        // Newest observation goes into the last slot; older ones shift towards the front.
        if self.hist_filled && k > 1 {
            self.hist_image.copy_within(img_len.., 0);
            self.hist_qpos.copy_within(s.., 0);
        }
        let newest = &mut self.hist_image[(k - 1) * img_len..];
        for (view, out) in c.image.views.iter().zip(newest.chunks_exact_mut(view_len)) {
            let frame = crate::preprocess::cut_view(&obs.frame, *view, &mut self.eye)?;
            self.pre.process(&frame, out)?;
        }
        c.norm_qpos.normalize(obs.qpos, &mut self.qpos_norm);
        self.hist_qpos[(k - 1) * s..].copy_from_slice(&self.qpos_norm);
        if !self.hist_filled && k > 1 {
            // The first observation of an episode stands in for the missing history.
            for i in 0..k - 1 {
                self.hist_image.copy_within((k - 1) * img_len.., i * img_len);
                self.hist_qpos.copy_within((k - 1) * s.., i * s);
            }
        }
        self.hist_filled = true;

        for (slot, tensor) in self.slots.iter().zip(self.tensors.iter_mut()) {
            let src: &[f32] = match slot {
                Slot::Image => &self.hist_image,
                Slot::Qpos => &self.hist_qpos,
                Slot::Stage => &self.stage_norm,
            };
            // The state releases its inputs after a run, so the tensor is normally ours again and
            // this writes in place; were it still shared, make_mut would copy it first.
            let t = Arc::make_mut(tensor);
            let mut view = t.try_as_plain_ram_mut().map_err(|e| run_err(&self.path, e))?;
            view.as_slice_mut::<f32>().map_err(|e| run_err(&self.path, e))?.copy_from_slice(src);
        }
        Ok(())
    }

    /// Runs the graph on the prepared inputs and returns the raw (de-normalised) chunk, row-major
    /// `[chunk_size][action_dim]`. A non-finite value is an error that names its position.
    pub fn infer(&mut self) -> Result<&[f32]> {
        let inputs: TVec<TValue> = self.tensors.iter().map(|t| Arc::clone(t).into_tvalue()).collect();
        let state = &mut self.state;
        let outputs =
            crate::tune::run_on(self.pool.as_deref(), || state.run(inputs)).map_err(|e| run_err(&self.path, e))?;
        let Some(out) = outputs.first() else {
            return Err(PolicyError::Run { message: "the graph returned no output".into(), path: self.path.clone() });
        };
        let view = out.try_as_plain_ram().map_err(|e| run_err(&self.path, e))?;
        let values = view.as_slice::<f32>().map_err(|e| run_err(&self.path, e))?;
        if values.len() != self.chunk.len() {
            return Err(PolicyError::Tensor {
                direction: "output",
                tensor: "actions".into(),
                expected: format!("{} values", self.chunk.len()),
                found: format!("{} values", values.len()),
                path: self.path.clone(),
            });
        }
        self.chunk.copy_from_slice(values);
        drop(outputs);
        let a = self.contract.action_dim;
        for (step, row) in self.chunk.chunks_exact_mut(a).enumerate() {
            self.contract.norm_action.denormalize(row);
            if let Some(index) = row.iter().position(|v| !v.is_finite()) {
                return Err(PolicyError::NonFinite {
                    value: row[index],
                    step,
                    index,
                    action: self.contract.action_names.get(index).cloned().unwrap_or_default(),
                    path: self.path.clone(),
                });
            }
        }
        Ok(&self.chunk)
    }

    /// [`prepare`](Self::prepare) then [`infer`](Self::infer).
    pub fn run(&mut self, obs: &Observation<'_>) -> Result<&[f32]> {
        self.prepare(obs)?;
        self.infer()
    }
}

#[allow(clippy::needless_pass_by_value)] // Used as `map_err(|e| run_err(path, e))`.
pub(crate) fn run_err(path: &Path, e: TractError) -> PolicyError {
    PolicyError::Run { message: format!("{e:#}"), path: path.to_owned() }
}
