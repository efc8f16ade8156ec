//! ONNX Runtime for the learned priors: finding and loading the shared library once per process,
//! choosing the execution provider, and model sessions shared by every SLAM session of a server.
//!
//! `ort` is built with `load-dynamic`, so nothing is downloaded or linked at build time: the
//! library is opened at run time from `ORT_DYLIB_PATH` or, failing that, from the project's
//! `.venv` (the `onnxruntime` wheel of `requirements-dev.txt`, whose version matches the ONNX
//! Runtime API that `ort` targets).

use std::collections::BTreeMap;
use std::ffi::{CStr, OsStr};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::execution_providers::{
    CPUExecutionProvider, CUDAExecutionProvider, ExecutionProvider as _, ExecutionProviderDispatch,
    TensorRTExecutionProvider,
};
use ort::session::run_options::{OutputSelector, RunOptions};
use ort::session::Session;
use ort::value::{Tensor, ValueType};

use super::PriorError;

/// The environment variable naming the ONNX Runtime shared library to load.
pub const DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// Where inside a project root the `onnxruntime` wheel keeps its library (`*` = any Python 3).
const VENV_CAPI: &str = ".venv/lib/python3*/site-packages/onnxruntime/capi";

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RuntimeError {
    /// Neither `ORT_DYLIB_PATH` nor a project `.venv` gave a library.
    #[error("{}", not_found_message(.env.as_deref(), .searched))]
    LibraryNotFound {
        /// What `ORT_DYLIB_PATH` was set to (it does not exist), if it was set.
        env: Option<PathBuf>,
        /// The `.venv` library folders that were searched (patterns with `python3*`).
        searched: Vec<PathBuf>,
    },
    #[error("cannot load the ONNX Runtime library {}: {reason}", .path.display())]
    LibraryLoad { path: PathBuf, reason: String },
    #[error(
        "execution provider `{provider}` is not available in the ONNX Runtime library {} \
         (it offers: {offered}): {reason}",
        .library.display()
    )]
    ProviderUnavailable {
        provider: ExecutionProvider,
        library: PathBuf,
        offered: String,
        reason: String,
    },
    #[error("ONNX model file {} does not exist", .0.display())]
    ModelNotFound(PathBuf),
    #[error("cannot load the ONNX model {}: {reason}", .path.display())]
    ModelLoad { path: PathBuf, reason: String },
    /// The model loads but its inputs/outputs are not what the caller needs.
    #[error("{} does not have the expected signature: {problem}. It has {signature}; {expected}", .path.display())]
    Contract {
        path: PathBuf,
        problem: String,
        signature: String,
        expected: String,
    },
    #[error("inference with {} failed: {reason}", .path.display())]
    Inference { path: PathBuf, reason: String },
}

impl From<RuntimeError> for PriorError {
    fn from(e: RuntimeError) -> Self {
        PriorError::Model(e.to_string())
    }
}

fn not_found_message(env: Option<&Path>, searched: &[PathBuf]) -> String {
    let venvs = searched
        .iter()
        .map(|p| format!("{}/libonnxruntime.so*", p.display()))
        .collect::<Vec<_>>()
        .join(", ");
    let how = format!(
        "run `make setup` to install the onnxruntime wheel (ONNX Runtime 1.{}) into .venv, or set \
         {DYLIB_ENV} to a libonnxruntime shared library of that version",
        ort::MINOR_VERSION
    );
    match env {
        Some(p) => format!(
            "ONNX Runtime library not found: {DYLIB_ENV}={} does not exist (unset it to use the \
             project's .venv: {venvs}); {how}",
            p.display()
        ),
        None => format!(
            "ONNX Runtime library not found: {DYLIB_ENV} is not set and there is none in the \
             project's .venv ({venvs}); {how}"
        ),
    }
}

/// The project roots whose `.venv` is searched: the current directory, then the crate's own
/// source directory (so `cargo run`/`cargo test` find the venv from anywhere).
pub fn default_roots() -> Vec<PathBuf> {
    let mut roots = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        roots.push(cwd);
    }
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    if !roots.iter().any(|r| same_dir(r, &manifest)) {
        roots.push(manifest);
    }
    roots
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// The library to load: `ORT_DYLIB_PATH` if set, else the first project root's `.venv` wheel.
pub fn find_library() -> Result<PathBuf, RuntimeError> {
    find_library_in(std::env::var_os(DYLIB_ENV).as_deref(), &default_roots())
}

/// [`find_library`] with the environment value and the roots given, for testing. A set but
/// missing `env` is an error rather than a fallback to the venv: the user asked for that file.
pub fn find_library_in(env: Option<&OsStr>, roots: &[PathBuf]) -> Result<PathBuf, RuntimeError> {
    let searched: Vec<PathBuf> = roots.iter().map(|r| r.join(VENV_CAPI)).collect();
    if let Some(env) = env.filter(|e| !e.is_empty()) {
        let p = PathBuf::from(env);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(RuntimeError::LibraryNotFound {
                env: Some(p),
                searched,
            })
        };
    }
    roots
        .iter()
        .find_map(|r| venv_library(r))
        .ok_or(RuntimeError::LibraryNotFound {
            env: None,
            searched,
        })
}

/// `libonnxruntime.so[.X.Y.Z]` (or `.dylib`) in `root/.venv/lib/python3*/…/onnxruntime/capi`,
/// newest Python first; the `libonnxruntime_providers_*` plug-ins beside it are not the runtime.
fn venv_library(root: &Path) -> Option<PathBuf> {
    let lib = root.join(".venv/lib");
    let mut pythons: Vec<PathBuf> = std::fs::read_dir(&lib)
        .ok()?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("python3"))
        .map(|e| e.path())
        .collect();
    pythons.sort();
    pythons.reverse();
    pythons.into_iter().find_map(|py| {
        let capi = py.join("site-packages/onnxruntime/capi");
        let mut libs: Vec<PathBuf> = std::fs::read_dir(capi)
            .ok()?
            .flatten()
            .filter(|e| {
                let n = e.file_name().to_string_lossy().into_owned();
                n == "libonnxruntime.so"
                    || n.starts_with("libonnxruntime.so.")
                    || (n.starts_with("libonnxruntime.") && n.ends_with(".dylib"))
            })
            .map(|e| e.path())
            .filter(|p| p.is_file())
            .collect();
        libs.sort();
        libs.pop()
    })
}

/// Finds and loads ONNX Runtime, once per process; later calls return the first outcome.
/// Every `ort` use must come after this (`OnnxModel::load` calls it).
pub fn init() -> Result<&'static Path, RuntimeError> {
    static RUNTIME: OnceLock<Result<PathBuf, RuntimeError>> = OnceLock::new();
    RUNTIME
        .get_or_init(|| {
            let path = find_library()?;
            load(&path)?;
            Ok(path)
        })
        .as_ref()
        .map(PathBuf::as_path)
        .map_err(Clone::clone)
}

fn load(path: &Path) -> Result<(), RuntimeError> {
    let fail = |reason: String| RuntimeError::LibraryLoad {
        path: path.to_owned(),
        reason,
    };
    let version = library_version(path).map_err(fail)?;
    let minor = version
        .split('.')
        .nth(1)
        .and_then(|m| m.parse::<u32>().ok());
    if minor.is_none_or(|m| m < ort::MINOR_VERSION) {
        return Err(fail(format!(
            "it is ONNX Runtime {version}, older than the 1.{} this build needs",
            ort::MINOR_VERSION
        )));
    }
    // `ort` panics where it cannot load the library; the checks above make that unlikely, and
    // this turns what is left into an error instead of taking the server down.
    let committed = std::panic::catch_unwind(|| {
        ort::init_from(path.display().to_string())
            .with_name("geogs")
            .commit()
    });
    match committed {
        Ok(Ok(_)) => Ok(()),
        Ok(Err(e)) => Err(fail(e.to_string())),
        Err(panic) => Err(fail(panic_text(panic.as_ref()))),
    }
}

fn panic_text(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "ONNX Runtime initialisation panicked".into())
}

/// Opens the library on its own and asks its version, so that a wrong file or an old runtime
/// is reported as an error (`ort` itself would panic).
fn library_version(path: &Path) -> Result<String, String> {
    // SAFETY: loading a shared library runs its initialisers; the file is the ONNX Runtime the
    // user (or the venv) designated, which `ort` loads the same way right after.
    let lib = unsafe { libloading::Library::new(path) }.map_err(|e| e.to_string())?;
    // SAFETY: `OrtGetApiBase` is ONNX Runtime's stable C entry point with this signature; the
    // returned table is static, and `GetVersionString` returns a static NUL-terminated string.
    unsafe {
        let get_base: libloading::Symbol<unsafe extern "C" fn() -> *const ort::sys::OrtApiBase> =
            lib.get(b"OrtGetApiBase")
                .map_err(|e| format!("not an ONNX Runtime library ({e})"))?;
        let base = get_base();
        if base.is_null() {
            return Err("OrtGetApiBase returned null".into());
        }
        let version = ((*base).GetVersionString)();
        if version.is_null() {
            return Err("GetVersionString returned null".into());
        }
        Ok(CStr::from_ptr(version).to_string_lossy().into_owned())
    }
}

/// Where inference runs. A provider the loaded library lacks is an error, never a silent
/// fallback to the CPU: a VGGT pass that takes seconds on a GPU takes minutes on a CPU.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    Hash,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProvider {
    #[default]
    Cpu,
    /// Needs a GPU build of ONNX Runtime (`onnxruntime-gpu`) and the CUDA/cuDNN libraries.
    Cuda,
    /// TensorRT for the nodes it supports, CUDA for the rest (as ONNX Runtime partitions).
    Tensorrt,
}

impl ExecutionProvider {
    pub const ALL: [ExecutionProvider; 3] = [Self::Cpu, Self::Cuda, Self::Tensorrt];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
            Self::Tensorrt => "tensorrt",
        }
    }

    /// Whether the loaded ONNX Runtime library was built with this provider.
    pub fn is_available(self) -> Result<bool, RuntimeError> {
        let library = init()?;
        let res = match self {
            Self::Cpu => CPUExecutionProvider::default().is_available(),
            Self::Cuda => CUDAExecutionProvider::default().is_available(),
            Self::Tensorrt => TensorRTExecutionProvider::default().is_available(),
        };
        res.map_err(|e| RuntimeError::LibraryLoad {
            path: library.to_owned(),
            reason: e.to_string(),
        })
    }

    fn dispatch(self) -> Vec<ExecutionProviderDispatch> {
        match self {
            Self::Cpu => vec![CPUExecutionProvider::default().build().error_on_failure()],
            Self::Cuda => vec![CUDAExecutionProvider::default().build().error_on_failure()],
            Self::Tensorrt => vec![
                TensorRTExecutionProvider::default()
                    .build()
                    .error_on_failure(),
                CUDAExecutionProvider::default().build().error_on_failure(),
            ],
        }
    }

    /// An error unless the loaded library offers this provider (and, for TensorRT, CUDA).
    fn require(self) -> Result<(), RuntimeError> {
        let needed: &[ExecutionProvider] = match self {
            Self::Cpu => &[Self::Cpu],
            Self::Cuda => &[Self::Cuda],
            Self::Tensorrt => &[Self::Tensorrt, Self::Cuda],
        };
        for p in needed {
            if !p.is_available()? {
                return Err(self.unavailable(format!(
                    "this library was built without it; for GPUs install onnxruntime-gpu 1.{} \
                     and point {DYLIB_ENV} at its libonnxruntime.so, or use --ort-provider cpu",
                    ort::MINOR_VERSION
                )));
            }
        }
        Ok(())
    }

    fn unavailable(self, reason: String) -> RuntimeError {
        let offered = Self::ALL
            .into_iter()
            .filter(|p| p.is_available().unwrap_or(false))
            .map(Self::as_str)
            .collect::<Vec<_>>()
            .join(", ");
        RuntimeError::ProviderUnavailable {
            provider: self,
            library: init().map(Path::to_owned).unwrap_or_default(),
            offered,
            reason,
        }
    }
}

impl fmt::Display for ExecutionProvider {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for ExecutionProvider {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|p| p.as_str().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| format!("unknown ONNX Runtime provider `{s}` (cpu, cuda or tensorrt)"))
    }
}

/// One dimension of a model input or output as the model declares it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Dim {
    Fixed(i64),
    /// Dynamic, with the export's symbol (may be empty).
    Dynamic(String),
}

impl Dim {
    /// The size if fixed.
    pub fn fixed(&self) -> Option<i64> {
        match self {
            Dim::Fixed(n) => Some(*n),
            Dim::Dynamic(_) => None,
        }
    }

    /// Fixed to `n` or dynamic (so it may be `n`).
    pub fn admits(&self, n: i64) -> bool {
        self.fixed().is_none_or(|d| d == n)
    }
}

/// A model input or output: name, element type (`f32`, …; `sequence`/`map` for non-tensors)
/// and declared dimensions.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    pub name: String,
    pub element: String,
    pub dims: Vec<Dim>,
}

impl TensorInfo {
    fn from_ort(name: &str, ty: &ValueType) -> Self {
        match ty {
            ValueType::Tensor {
                ty,
                shape,
                dimension_symbols,
            } => TensorInfo {
                name: name.to_owned(),
                element: ty.to_string(),
                dims: shape
                    .iter()
                    .enumerate()
                    .map(|(i, &d)| {
                        if d >= 0 {
                            Dim::Fixed(d)
                        } else {
                            Dim::Dynamic(dimension_symbols.get(i).cloned().unwrap_or_default())
                        }
                    })
                    .collect(),
            },
            ValueType::Sequence(_) => Self::non_tensor(name, "sequence"),
            ValueType::Map { .. } => Self::non_tensor(name, "map"),
            ValueType::Optional(_) => Self::non_tensor(name, "optional"),
        }
    }

    fn non_tensor(name: &str, kind: &str) -> Self {
        TensorInfo {
            name: name.to_owned(),
            element: kind.to_owned(),
            dims: Vec::new(),
        }
    }
}

impl fmt::Display for TensorInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let dims = self
            .dims
            .iter()
            .map(|d| match d {
                Dim::Fixed(n) => n.to_string(),
                Dim::Dynamic(s) if s.is_empty() => "?".into(),
                Dim::Dynamic(s) => s.clone(),
            })
            .collect::<Vec<_>>()
            .join(", ");
        write!(f, "{}: {}[{dims}]", self.name, self.element)
    }
}

/// The metadata key under which `clients/export_*_onnx.py` record the export size, "WxH".
pub const INPUT_SIZE_KEY: &str = "geogs_input_size";

fn read_metadata(session: &Session) -> ort::Result<BTreeMap<String, String>> {
    let meta = session.metadata()?;
    let mut out = BTreeMap::new();
    for key in meta.custom_keys()? {
        if let Some(value) = meta.custom(&key)? {
            out.insert(key, value);
        }
    }
    Ok(out)
}

/// A dense f32 tensor in row-major order.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorF32 {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// An ONNX model loaded into one ONNX Runtime session.
///
/// A server loads each model once and shares it between its SLAM sessions (`Arc<…>`); the
/// session sits behind a `Mutex`, so inference is serialised. That is deliberate: there is one
/// GPU, a single VGGT pass already saturates it, and a pool of sessions would multiply the
/// model's multi-GB weights and activations in GPU memory without finishing any sooner.
pub struct OnnxModel {
    path: PathBuf,
    provider: ExecutionProvider,
    inputs: Vec<TensorInfo>,
    outputs: Vec<TensorInfo>,
    /// The model's custom metadata (`metadata_props`), e.g. the `geogs_input_size` the export
    /// scripts write.
    metadata: BTreeMap<String, String>,
    session: Mutex<Session>,
}

impl fmt::Debug for OnnxModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OnnxModel")
            .field("path", &self.path)
            .field("provider", &self.provider)
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .field("metadata", &self.metadata)
            .finish_non_exhaustive()
    }
}

impl OnnxModel {
    /// Loads `path` (external-data files beside it are found by ONNX Runtime) on `provider`.
    pub fn load(path: &Path, provider: ExecutionProvider) -> Result<Self, RuntimeError> {
        if !path.is_file() {
            return Err(RuntimeError::ModelNotFound(path.to_owned()));
        }
        init()?;
        provider.require()?;
        let fail = |e: ort::Error| RuntimeError::ModelLoad {
            path: path.to_owned(),
            reason: e.to_string(),
        };
        let builder = Session::builder().map_err(fail)?;
        let builder = builder
            .with_execution_providers(provider.dispatch())
            .map_err(|e| provider.unavailable(e.to_string()))?;
        let session = builder.commit_from_file(path).map_err(fail)?;
        let inputs = session
            .inputs
            .iter()
            .map(|i| TensorInfo::from_ort(&i.name, &i.input_type))
            .collect();
        let outputs = session
            .outputs
            .iter()
            .map(|o| TensorInfo::from_ort(&o.name, &o.output_type))
            .collect();
        let metadata = read_metadata(&session).map_err(fail)?;
        Ok(Self {
            path: path.to_owned(),
            provider,
            inputs,
            outputs,
            metadata,
            session: Mutex::new(session),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn provider(&self) -> ExecutionProvider {
        self.provider
    }

    pub fn inputs(&self) -> &[TensorInfo] {
        &self.inputs
    }

    pub fn outputs(&self) -> &[TensorInfo] {
        &self.outputs
    }

    /// A custom metadata entry of the model, if it has one.
    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    pub fn input(&self, name: &str) -> Option<&TensorInfo> {
        self.inputs.iter().find(|t| t.name == name)
    }

    pub fn output(&self, name: &str) -> Option<&TensorInfo> {
        self.outputs.iter().find(|t| t.name == name)
    }

    /// Checks the model's inputs and outputs with `check` (which says what is wrong); a
    /// failure names the model, its signature and `expected`.
    pub fn check_contract<T>(
        &self,
        check: impl FnOnce(&[TensorInfo], &[TensorInfo]) -> Result<T, String>,
        expected: &str,
    ) -> Result<T, RuntimeError> {
        check(&self.inputs, &self.outputs).map_err(|problem| RuntimeError::Contract {
            path: self.path.clone(),
            problem,
            signature: self.signature(),
            expected: expected.into(),
        })
    }

    /// The image size (width, height) the model was exported for: its input's fixed H and W
    /// axes and the [`INPUT_SIZE_KEY`] metadata the export scripts write ("WxH"), which must
    /// agree; the metadata alone also covers an export that declares H and W dynamic though
    /// tracing froze them. `None` when neither says: any size is taken.
    pub fn export_size(
        &self,
        input: &str,
        h_axis: usize,
        w_axis: usize,
    ) -> Result<Option<(u32, u32)>, RuntimeError> {
        let contract = |problem: String| RuntimeError::Contract {
            path: self.path.clone(),
            problem,
            signature: self.signature(),
            expected: format!("its input's H and W to agree with its `{INPUT_SIZE_KEY}` metadata"),
        };
        let fixed = |axis: usize| {
            self.input(input)
                .and_then(|t| t.dims.get(axis))
                .and_then(Dim::fixed)
                .and_then(|n| u32::try_from(n).ok())
        };
        let (h, w) = (fixed(h_axis), fixed(w_axis));
        let Some(text) = self.metadata(INPUT_SIZE_KEY) else {
            return Ok(w.zip(h));
        };
        let parsed = text
            .split_once('x')
            .and_then(|(a, b)| Some((a.trim().parse::<u32>().ok()?, b.trim().parse::<u32>().ok()?)))
            .filter(|&(a, b)| a > 0 && b > 0);
        let Some((mw, mh)) = parsed else {
            return Err(contract(format!(
                "its metadata `{INPUT_SIZE_KEY}` is {text:?}, not WIDTHxHEIGHT"
            )));
        };
        if w.is_some_and(|w| w != mw) || h.is_some_and(|h| h != mh) {
            return Err(contract(format!(
                "its metadata says it was exported for {mw}x{mh} but `{input}` is fixed to {}x{}",
                w.map_or("W".into(), |v| v.to_string()),
                h.map_or("H".into(), |v| v.to_string())
            )));
        }
        Ok(Some((mw, mh)))
    }

    /// "inputs [a: f32[…]], outputs [b: f32[…], …]", for error messages.
    pub fn signature(&self) -> String {
        let list = |v: &[TensorInfo]| {
            v.iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "inputs [{}], outputs [{}]",
            list(&self.inputs),
            list(&self.outputs)
        )
    }

    /// Runs the model on one f32 input and returns the named f32 outputs in that order (only
    /// those are computed and copied out). Waits for any inference already running.
    pub fn run_f32(
        &self,
        input: &str,
        tensor: TensorF32,
        outputs: &[&str],
    ) -> Result<Vec<TensorF32>, RuntimeError> {
        self.run_f32_inputs(vec![(input, tensor)], outputs)
    }

    /// [`OnnxModel::run_f32`] with several named inputs.
    pub fn run_f32_inputs(
        &self,
        inputs: Vec<(&str, TensorF32)>,
        outputs: &[&str],
    ) -> Result<Vec<TensorF32>, RuntimeError> {
        let fail = |reason: String| RuntimeError::Inference {
            path: self.path.clone(),
            reason,
        };
        let mut values = Vec::with_capacity(inputs.len());
        for (input, tensor) in inputs {
            let expected: usize = tensor.shape.iter().product();
            if expected != tensor.data.len() {
                return Err(fail(format!(
                    "input {input} has shape {:?} but {} values",
                    tensor.shape,
                    tensor.data.len()
                )));
            }
            let value =
                Tensor::from_array((tensor.shape, tensor.data)).map_err(|e| fail(e.to_string()))?;
            values.push((
                input.to_owned(),
                ort::session::SessionInputValue::from(value),
            ));
        }
        let selector = outputs
            .iter()
            .fold(OutputSelector::no_default(), |s, o| s.with(*o));
        let options = RunOptions::new()
            .map_err(|e| fail(e.to_string()))?
            .with_outputs(selector);
        // A panic elsewhere while holding the lock leaves the session itself intact.
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let results = session
            .run_with_options(values, &options)
            .map_err(|e| fail(e.to_string()))?;
        outputs
            .iter()
            .map(|name| {
                let v = results
                    .get(name)
                    .ok_or_else(|| fail(format!("the model gave no output {name}")))?;
                let (shape, data) = v
                    .try_extract_tensor::<f32>()
                    .map_err(|e| fail(format!("output {name}: {e}")))?;
                Ok(TensorF32 {
                    shape: shape.iter().map(|&d| d.max(0) as usize).collect(),
                    data: data.to_vec(),
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_library_names_the_env_var_and_the_venv() {
        let root = tempfile::tempdir().unwrap();
        let roots = vec![root.path().to_owned()];
        let err = find_library_in(Some(OsStr::new("/nonexistent/libonnxruntime.so")), &roots)
            .unwrap_err();
        let msg = err.to_string();
        assert!(matches!(
            err,
            RuntimeError::LibraryNotFound { env: Some(_), .. }
        ));
        assert!(
            msg.contains("ORT_DYLIB_PATH=/nonexistent/libonnxruntime.so"),
            "{msg}"
        );
        let venv = root.path().join(VENV_CAPI);
        assert!(msg.contains(&venv.display().to_string()), "{msg}");

        let msg = find_library_in(None, &roots).unwrap_err().to_string();
        assert!(msg.contains("ORT_DYLIB_PATH is not set"), "{msg}");
        assert!(msg.contains(&venv.display().to_string()), "{msg}");
    }

    #[test]
    fn finds_the_wheel_library_and_not_its_plugins() {
        let root = tempfile::tempdir().unwrap();
        let capi = root
            .path()
            .join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).unwrap();
        for f in [
            "libonnxruntime_providers_shared.so",
            "libonnxruntime.so.1.22.0",
            "onnxruntime_pybind11_state.so",
        ] {
            std::fs::write(capi.join(f), b"").unwrap();
        }
        let roots = vec![PathBuf::from("/nonexistent-root"), root.path().to_owned()];
        assert_eq!(
            find_library_in(None, &roots).unwrap(),
            capi.join("libonnxruntime.so.1.22.0")
        );
        // An explicit path wins over the venv; an empty one counts as unset.
        let explicit = capi.join("libonnxruntime_providers_shared.so");
        assert_eq!(
            find_library_in(Some(explicit.as_os_str()), &roots).unwrap(),
            explicit
        );
        assert_eq!(
            find_library_in(Some(OsStr::new("")), &roots).unwrap(),
            capi.join("libonnxruntime.so.1.22.0")
        );
    }

    #[test]
    fn a_file_that_is_not_onnx_runtime_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let junk = dir.path().join("libonnxruntime.so");
        std::fs::write(&junk, b"not a shared library").unwrap();
        assert!(library_version(&junk).is_err());
        let err = load(&junk).unwrap_err();
        assert!(matches!(err, RuntimeError::LibraryLoad { .. }), "{err:?}");
        assert!(err.to_string().contains("libonnxruntime.so"), "{err}");
        // The venv's wheel, where there is one, reports the version `ort` targets.
        if let Some(lib) = venv_library(Path::new(env!("CARGO_MANIFEST_DIR"))) {
            let v = library_version(&lib).unwrap();
            assert!(v.starts_with(&format!("1.{}.", ort::MINOR_VERSION)), "{v}");
        }
    }

    #[test]
    fn providers_parse_and_print() {
        for p in ExecutionProvider::ALL {
            assert_eq!(p.as_str().parse::<ExecutionProvider>().unwrap(), p);
            assert_eq!(
                serde_json::to_string(&p).unwrap(),
                format!("\"{}\"", p.as_str())
            );
            let v = <ExecutionProvider as clap::ValueEnum>::to_possible_value(&p).unwrap();
            assert_eq!(v.get_name(), p.as_str());
        }
        assert_eq!(
            "CUDA".parse::<ExecutionProvider>(),
            Ok(ExecutionProvider::Cuda)
        );
        assert!("rocm"
            .parse::<ExecutionProvider>()
            .unwrap_err()
            .contains("cpu, cuda or tensorrt"));
    }

    #[test]
    fn missing_model_file_is_a_clear_error() {
        let err = OnnxModel::load(Path::new("/nonexistent/model.onnx"), ExecutionProvider::Cpu)
            .unwrap_err();
        assert_eq!(
            err,
            RuntimeError::ModelNotFound("/nonexistent/model.onnx".into())
        );
        assert!(err
            .to_string()
            .contains("/nonexistent/model.onnx does not exist"));
    }
}
