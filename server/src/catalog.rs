//! The models a console offers an operator: the shipped policies (compiled into the binary), the
//! `--model` file and every `*.onnx` file in `--model-dir`. Each is read and its contract checked
//! once at start-up, so the page can show what it would switch to (stages, chunk, image, source)
//! and a broken file is listed with its error instead of stopping the console; loading one for a
//! switch (`select_model`) builds its [`Policy`] again from the same bytes.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use serde::Serialize;
use stageact_policy::{Contract, Device, LoadOptions, ModelFile, Policy, Sidecar};

use crate::record::store::ModelInfo;

/// The shipped StageACT (`policy/models/stageact_door.onnx`), trained on the simulator's expert:
/// the simulator's default. A real robot gets its own `--model` (this one has only seen the
/// simulator's door).
pub const STAGEACT_DOOR: &[u8] = include_bytes!("../../policy/models/stageact_door.onnx");
/// The shipped ACT baseline (`policy/models/act_door.onnx`): the same network and data, no stage
/// input.
pub const ACT_DOOR: &[u8] = include_bytes!("../../policy/models/act_door.onnx");

/// The shipped stage estimator (`policy/models/estimator/stage_estimator.onnx`), trained on the
/// same demonstrations: what `suggest` and `auto` runs follow in the simulator. A real robot gets
/// its own `--estimator` (this one has only seen the simulator's door).
pub const STAGE_ESTIMATOR: &[u8] = include_bytes!("../../policy/models/estimator/stage_estimator.onnx");

/// The shipped models, in the order they are listed: (name, bytes).
pub const SHIPPED: [(&str, &[u8]); 2] = [("stageact_door", STAGEACT_DOOR), ("act_door", ACT_DOOR)];

/// Where a model's bytes come from.
#[derive(Debug, Clone)]
enum Source {
    /// Compiled into the binary.
    Shipped(&'static [u8]),
    /// A file, read again when the model is loaded.
    File(PathBuf),
}

/// What the page shows about a model before switching to it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// Stages the model takes (0: a baseline without a stage input).
    pub num_stages: usize,
    /// Their names.
    pub stage_names: Vec<String>,
    /// Actions per chunk.
    pub chunk_size: usize,
    /// Observations seen at once.
    pub history: usize,
    /// Image input, `HxW`.
    pub image: String,
    /// The camera views it stacks.
    pub views: Vec<&'static str>,
    /// Control rate it was trained at.
    pub control_hz: f64,
    /// Provenance text from its metadata.
    pub source: Option<String>,
}

impl Summary {
    fn of(c: &Contract) -> Summary {
        Summary {
            num_stages: c.num_stages,
            stage_names: c.stage_names.clone(),
            chunk_size: c.chunk_size,
            history: c.history,
            image: format!("{}x{}", c.image.height, c.image.width),
            views: c.image.views.iter().map(|v| v.name()).collect(),
            control_hz: c.control_hz,
            source: c.source.clone(),
        }
    }
}

/// One model on offer.
#[derive(Debug, Clone)]
pub struct Entry {
    /// The name the page and `select_model` use (the file stem; unique in the catalogue).
    pub name: String,
    /// Where it is: `bundled:NAME.onnx` or the file's path.
    pub path: String,
    /// Its contract, or why it cannot be used.
    pub contract: Result<Summary, String>,
    source: Source,
}

impl Entry {
    /// As `hello.models` lists it: name, path, the contract's summary fields or `error`.
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = match &self.contract {
            Ok(summary) => serde_json::to_value(summary).unwrap_or_default(),
            Err(why) => serde_json::json!({ "error": why }),
        };
        if let Some(o) = v.as_object_mut() {
            o.insert("name".into(), self.name.clone().into());
            o.insert("path".into(), self.path.clone().into());
        }
        v
    }
}

/// A model ready to run: the policy, where it came from and what a recording says about it.
#[derive(Debug)]
pub struct Loaded {
    /// The catalogue name.
    pub name: String,
    /// The policy.
    pub policy: Policy,
    /// For the run summaries.
    pub info: ModelInfo,
}

/// The models on offer.
#[derive(Debug, Clone, Default)]
pub struct Catalog {
    entries: Vec<Entry>,
    /// How every model it loads is loaded: where it runs (`--device`) and on how many threads
    /// (`--threads`).
    options: LoadOptions,
}

impl Catalog {
    /// The shipped models, then `model` (if given), then `model_dir`'s `*.onnx` files by name. A
    /// file that cannot be read or whose contract is refused is listed with the reason; an
    /// unreadable `model_dir` is an error.
    /// Every model it loads is asked to run on the CPU ([`Catalog::on`] to ask for another device).
    pub fn new(model: Option<&Path>, model_dir: Option<&Path>) -> anyhow::Result<Catalog> {
        let mut c = Catalog::default();
        for (name, bytes) in SHIPPED {
            c.push(name.to_owned(), Source::Shipped(bytes));
        }
        if let Some(m) = model {
            c.push(stem(m), Source::File(m.to_owned()));
        }
        if let Some(dir) = model_dir {
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .with_context(|| format!("--model-dir {}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "onnx") && p.is_file())
                .collect();
            files.sort();
            for f in files {
                if model.is_some_and(|m| same_file(m, &f)) {
                    continue;
                }
                c.push(stem(&f), Source::File(f));
            }
        }
        Ok(c)
    }

    fn push(&mut self, name: String, source: Source) {
        let path = match &source {
            Source::Shipped(_) => format!("bundled:{name}.onnx"),
            Source::File(p) => p.display().to_string(),
        };
        // Names are unique: a later file with a taken name goes by its path.
        let name = if self.entries.iter().any(|e| e.name == name) { path.clone() } else { name };
        let contract = read(&source, &path).map(|(file, _)| Summary::of(&file.contract)).map_err(|e| format!("{e:#}"));
        self.entries.push(Entry { name, path, contract, source });
    }

    /// Everything on offer, in order.
    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    /// The entry called `name`, or an error that lists the names there are.
    pub fn entry(&self, name: &str) -> Result<&Entry, String> {
        self.entries.iter().find(|e| e.name == name).ok_or_else(|| {
            format!(
                "no model named {name:?} (there are: {})",
                self.entries.iter().map(|e| e.name.as_str()).collect::<Vec<_>>().join(", ")
            )
        })
    }

    /// The same catalog, loading every model on `device` (`--device cpu|cuda|auto`; a GPU that is
    /// asked for and not usable falls back to the CPU, logged with the reason).
    pub fn on(mut self, device: Device) -> Catalog {
        self.options.device = device;
        self
    }

    /// The same catalog, each model it loads inferring on `threads` threads (`--threads`).
    pub fn with_threads(mut self, threads: usize) -> Catalog {
        self.options.threads = threads;
        self
    }

    /// Loads the model called `name` (reading its file again) into a runnable policy.
    pub fn load(&self, name: &str) -> anyhow::Result<Loaded> {
        let entry = self.entry(name).map_err(anyhow::Error::msg)?;
        if let Err(e) = &entry.contract {
            anyhow::bail!("model {name}: {e}");
        }
        let (file, sha256) = read(&entry.source, &entry.path)?;
        let policy = Policy::from_file(file, &self.options)?;
        say_placement(&entry.name, &policy);
        let info = model_info(policy.contract(), &entry.path, sha256);
        Ok(Loaded { name: entry.name.clone(), policy, info })
    }
}

/// Logs where a loaded policy runs: at info on the device asked for, as a warning with the reason
/// where `--device cuda|auto` fell back to the CPU (the run goes on there).
pub fn say_placement(model: &str, policy: &Policy) {
    let p = policy.placement();
    match &p.fallback {
        None if p.requested == Device::Cpu => {}
        None => tracing::info!(model, device = p.runs_on, "policy runs on the GPU"),
        Some(why) => tracing::warn!(model, requested = %p.requested, "policy runs on the CPU: {why}"),
    }
}

/// What a run summary records about a model at `path` with these bytes' SHA-256.
pub fn model_info(contract: &Contract, path: &str, sha256: String) -> ModelInfo {
    ModelInfo {
        name: Path::new(path)
            .file_stem()
            .map_or_else(|| path.to_owned(), |s| s.to_string_lossy().trim_start_matches("bundled:").to_owned()),
        path: path.to_owned(),
        sha256,
        control_hz: contract.control_hz,
        chunk_size: contract.chunk_size,
        stage_names: contract.stage_names.clone(),
        state_names: contract.state_names.clone(),
        action_names: contract.action_names.clone(),
    }
}

/// Reads and checks a model's bytes (a file's sidecar applies as for `--model`).
fn read(source: &Source, path: &str) -> anyhow::Result<(ModelFile, String)> {
    match source {
        Source::Shipped(bytes) => {
            Ok((ModelFile::from_bytes(bytes, Path::new(path), &Sidecar::Ignore)?, sha256_hex(bytes)))
        }
        Source::File(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading model {}", p.display()))?;
            Ok((ModelFile::from_bytes(&bytes, p, &Sidecar::Auto)?, sha256_hex(&bytes)))
        }
    }
}

/// SHA-256 of `bytes`, lowercase hex (what a run summary identifies its model by).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn stem(p: &Path) -> String {
    p.file_stem().map_or_else(|| p.display().to_string(), |s| s.to_string_lossy().into_owned())
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_the_shipped_models_and_a_directory_s_files_with_their_errors() {
        let dir = std::env::temp_dir().join(format!("stageact-catalog-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let fixtures = stageact_policy::fixtures_dir();
        std::fs::copy(fixtures.join("act_tiny.onnx"), dir.join("act_tiny.onnx")).unwrap();
        std::fs::copy(fixtures.join("broken_qpos28.onnx"), dir.join("broken.onnx")).unwrap();
        // A file named like a shipped model goes by its path.
        std::fs::copy(fixtures.join("stageact_tiny.onnx"), dir.join("act_door.onnx")).unwrap();
        std::fs::write(dir.join("notes.txt"), "not a model").unwrap();
        let c = Catalog::new(None, Some(&dir)).unwrap();
        let names: Vec<&str> = c.entries().iter().map(|e| e.name.as_str()).collect();
        let taken = dir.join("act_door.onnx").display().to_string();
        assert_eq!(names, ["stageact_door", "act_door", taken.as_str(), "act_tiny", "broken"]);
        assert_eq!(c.entry("stageact_door").unwrap().contract.as_ref().unwrap().num_stages, 5);
        assert_eq!(c.entry("act_door").unwrap().contract.as_ref().unwrap().num_stages, 0);
        let broken = c.entry("broken").unwrap().contract.as_ref().unwrap_err();
        assert!(broken.contains("input `qpos`"), "{broken}");
        assert!(c.load("broken").unwrap_err().to_string().contains("input `qpos`"));
        let missing = c.entry("nope").unwrap_err();
        assert!(missing.contains("\"nope\"") && missing.contains("stageact_door, act_door"), "{missing}");
        let loaded = c.load("act_tiny").unwrap();
        assert_eq!((loaded.info.name.as_str(), loaded.policy.contract().num_stages), ("act_tiny", 0));
        assert!(Catalog::new(None, Some(&dir.join("absent"))).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
