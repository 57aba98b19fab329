//! Where a policy's graph runs: the CPU (tract's own kernels and this crate's rewrites) or a CUDA
//! GPU through tract's CUDA runtime (`tract-cuda`, behind this crate's `cuda` feature).
//!
//! [`Device::Cpu`] is the default and the only device the console's tests and tick budgets are
//! measured on. [`Device::Cuda`] asks for the GPU and [`Device::Auto`] takes it where one is usable;
//! both fall back to the CPU when it is not — a build without the `cuda` feature, no CUDA driver or
//! libraries (`tract-cuda` loads libcuda, cudart, nvrtc, cuBLAS and cuDNN at run time, so a build
//! with the feature still runs on a machine without them), or a graph tract's CUDA runtime cannot
//! prepare (its error names the op) — and say why in [`Placement::fallback`], which the commands
//! print and the console logs. A policy never fails to load because the GPU is missing.
//!
//! The GPU plan is tract's: the graph decluttered as on the CPU, then `tract-cuda`'s transform and
//! optimisation; this crate's CPU rewrites ([`crate::tune`]) are not applied there. Outputs come
//! back to host memory before post-processing, which is the CPU's either way.

use std::fmt;
use std::str::FromStr;

use tract_onnx::prelude::*;

/// The device a policy is asked to run on (`--device cpu|cuda|auto`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Device {
    /// tract's CPU kernels (the default).
    #[default]
    Cpu,
    /// A CUDA GPU through tract's CUDA runtime; the CPU, with the reason, where there is none.
    Cuda,
    /// The CUDA GPU where one is usable, else the CPU.
    Auto,
}

impl Device {
    /// The flag's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Device::Cpu => "cpu",
            Device::Cuda => "cuda",
            Device::Auto => "auto",
        }
    }
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Device {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Device::Cpu),
            "cuda" | "gpu" => Ok(Device::Cuda),
            "auto" => Ok(Device::Auto),
            other => Err(format!("device {other:?}: expected cpu, cuda or auto")),
        }
    }
}

/// Where a loaded policy runs, and why it is not where it was asked to be.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Placement {
    /// What was asked for.
    pub requested: Device,
    /// `"cpu"` or `"cuda"`.
    pub runs_on: &'static str,
    /// Set when `requested` was `cuda` or `auto` and the policy runs on the CPU: the reason.
    pub fallback: Option<String>,
}

impl Placement {
    pub(crate) fn cpu(requested: Device, fallback: Option<String>) -> Placement {
        Placement { requested, runs_on: "cpu", fallback }
    }
}

impl fmt::Display for Placement {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.fallback {
            None => f.write_str(self.runs_on),
            Some(why) => write!(f, "cpu (--device {} fell back: {why})", self.requested),
        }
    }
}

/// Whether this build has tract's CUDA runtime (the `cuda` feature).
pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

/// Prepares `model` (decluttered, concrete input shapes) on the CUDA GPU and spawns its state, or
/// says why it cannot.
pub(crate) fn prepare_cuda(model: &TypedModel) -> Result<Box<dyn State>, String> {
    cuda::prepare(model)
}

#[cfg(feature = "cuda")]
mod cuda {
    use tract_onnx::prelude::*;

    pub fn prepare(model: &TypedModel) -> Result<Box<dyn State>, String> {
        // Naming the crate's transform keeps tract-cuda linked, so its runtime is registered.
        std::hint::black_box(&tract_cuda::CudaTransform);
        let runtime = match runtime_for_name("cuda") {
            Ok(Some(rt)) => rt,
            Ok(None) => return Err("tract's CUDA runtime is not registered in this build".into()),
            Err(e) => return Err(format!("no usable CUDA GPU: {e:#}")),
        };
        let runnable = runtime
            .prepare(model.clone())
            .map_err(|e| format!("tract's CUDA runtime cannot prepare this graph: {e:#}"))?;
        runnable.spawn().map_err(|e| format!("tract's CUDA runtime cannot start this graph: {e:#}"))
    }
}

#[cfg(not(feature = "cuda"))]
mod cuda {
    use tract_onnx::prelude::*;

    pub fn prepare(_: &TypedModel) -> Result<Box<dyn State>, String> {
        Err("this build has no CUDA runtime (build with `--features cuda`: \
             cargo build --release --features stageact-policy/cuda)"
            .into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flag_parses_and_prints_each_device() {
        for d in [Device::Cpu, Device::Cuda, Device::Auto] {
            assert_eq!(d.as_str().parse::<Device>().unwrap(), d);
        }
        assert_eq!("gpu".parse::<Device>().unwrap(), Device::Cuda);
        let e = "tpu".parse::<Device>().unwrap_err();
        assert!(e.contains("\"tpu\"") && e.contains("cpu, cuda or auto"), "{e}");
    }

    #[test]
    fn a_fallback_says_what_was_asked_and_why() {
        let p = Placement::cpu(Device::Cuda, Some("no usable CUDA GPU: libcuda.so".into()));
        assert_eq!(p.to_string(), "cpu (--device cuda fell back: no usable CUDA GPU: libcuda.so)");
        assert_eq!(Placement::cpu(Device::Cpu, None).to_string(), "cpu");
    }
}
