//! Framework-free checkpoints: one folder per model holding `model.safetensors` + `config.json` (DESIGN §5).
//!
//! # Layout
//!
//! ```text
//! RUN/vla/
//!   config.json        {"kind": "vla", "format_version": 1, "config": { … the model's serde config … }}
//!   model.safetensors  named f32 tensors, row-major, with shapes (the burn module's parameter paths)
//!   *.json             optional extra files written with the checkpoint (e.g. tokenizer.json)
//! ```
//!
//! Nothing here depends on burn's record formats, so a Python tool (or a later SmolVLA port) reads the weights with
//! any safetensors reader. Tensor names are the burn module paths joined with `.` (`blocks.0.attn.query.weight`),
//! which is what the derive macro reports through [`ModuleVisitor::enter_module`].
//!
//! # Writing is atomic
//!
//! [`save`] writes every file into a fresh sibling temp directory, syncs them, then renames the folder into place
//! (moving a previous checkpoint aside first and deleting it afterwards). A crash mid-save leaves either the old
//! checkpoint or the new one, never a folder with a config from one run and weights from another.
//!
//! # Loading validates
//!
//! [`load`] checks the envelope (`kind`, `format_version`) and parses the config; the caller rebuilds the model
//! from the config and calls [`load_module`], which requires that every parameter of the module is present with
//! exactly its shape and that the file holds no tensor the module lacks. Every error names the file and, where it
//! concerns one, the tensor.
//!
//! # How every model checkpoints the same way
//!
//! ```ignore
//! let tensors = checkpoint::module_to_tensors(&model);          // burn Module → NamedTensors
//! checkpoint::save(dir, "vla", &config, &tensors, &[])?;        // atomic folder write
//! let ckpt = checkpoint::load::<VlaConfig>(dir, "vla")?;        // envelope + config
//! let model = VlaModel::new(&ckpt.config, &device);             // fresh parameters of the right shapes
//! let model = checkpoint::load_module(model, &ckpt.tensors, &ckpt.weights_path)?; // names + shapes checked
//! ```

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use routerlt_data::{AtomicDir, Existing};
use serde::{Deserialize, Serialize, de::DeserializeOwned};
use std::collections::BTreeMap;
use std::fmt;
use std::fs;
use std::path::{Path, PathBuf};

/// File name of the weights inside a checkpoint folder.
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// File name of the configuration inside a checkpoint folder.
pub const CONFIG_FILE: &str = "config.json";
/// Version of the `config.json` envelope this crate writes and accepts.
pub const FORMAT_VERSION: u32 = 1;

/// Why a checkpoint could not be written or read. Every variant names the file (and the tensor, where one is
/// concerned).
#[derive(Debug)]
pub enum CheckpointError {
    /// An I/O operation on `path` failed.
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// `config.json` is not valid JSON of the expected shape.
    Config {
        /// The config file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// The safetensors file could not be parsed or written.
    Format {
        /// The weights file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// A tensor the model needs is absent.
    MissingTensor {
        /// The weights file.
        path: PathBuf,
        /// Tensor name.
        tensor: String,
    },
    /// A tensor is present but not of the shape the model (built from the config) expects.
    ShapeMismatch {
        /// The weights file.
        path: PathBuf,
        /// Tensor name.
        tensor: String,
        /// Shape the model expects.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// The file holds a tensor the model has no parameter for (a config/weights mismatch).
    UnexpectedTensor {
        /// The weights file.
        path: PathBuf,
        /// Tensor name.
        tensor: String,
    },
    /// A tensor is not f32 or holds non-finite values.
    BadTensor {
        /// The weights file.
        path: PathBuf,
        /// Tensor name.
        tensor: String,
        /// What was wrong.
        message: String,
    },
}

impl fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Self::Config { path, message } => write!(f, "{}: {message}", path.display()),
            Self::Format { path, message } => write!(f, "{}: {message}", path.display()),
            Self::MissingTensor { path, tensor } => {
                write!(f, "{}: tensor `{tensor}` is missing", path.display())
            }
            Self::ShapeMismatch { path, tensor, expected, found } => write!(
                f,
                "{}: tensor `{tensor}` has shape {found:?}, the model built from config.json expects {expected:?}",
                path.display()
            ),
            Self::UnexpectedTensor { path, tensor } => write!(
                f,
                "{}: tensor `{tensor}` is not a parameter of the model built from config.json",
                path.display()
            ),
            Self::BadTensor { path, tensor, message } => {
                write!(f, "{}: tensor `{tensor}`: {message}", path.display())
            }
        }
    }
}

impl std::error::Error for CheckpointError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

/// One named f32 tensor: shape + row-major values.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedTensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values, row-major.
    pub data: Vec<f32>,
}

/// Named f32 tensors, ordered by name (the safetensors file is therefore byte-identical for identical weights).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NamedTensors {
    map: BTreeMap<String, NamedTensor>,
}

impl NamedTensors {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Insert (or replace) a tensor. Returns `None` (and inserts nothing) when `data.len()` does not match the
    /// shape.
    pub fn insert(&mut self, name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) -> Option<()> {
        (shape.iter().product::<usize>() == data.len()).then(|| {
            self.map.insert(name.into(), NamedTensor { shape, data });
        })
    }

    /// Look a tensor up by name.
    pub fn get(&self, name: &str) -> Option<&NamedTensor> {
        self.map.get(name)
    }

    /// Remove a tensor by name.
    pub fn remove(&mut self, name: &str) -> Option<NamedTensor> {
        self.map.remove(name)
    }

    /// Names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.map.keys().map(String::as_str)
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    /// Whether there is no tensor.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// Total number of scalar values.
    pub fn num_values(&self) -> usize {
        self.map.values().map(|t| t.data.len()).sum()
    }

    /// Move every tensor of `other` in under `prefix.` (so several modules share one file).
    pub fn extend_prefixed(&mut self, prefix: &str, other: NamedTensors) {
        for (k, v) in other.map {
            self.map.insert(format!("{prefix}.{k}"), v);
        }
    }

    /// Take the tensors whose name starts with `prefix.`, with the prefix stripped.
    pub fn split_prefixed(&mut self, prefix: &str) -> NamedTensors {
        let p = format!("{prefix}.");
        let keys: Vec<String> = self.map.keys().filter(|k| k.starts_with(&p)).cloned().collect();
        let mut out = NamedTensors::new();
        for k in keys {
            if let Some(v) = self.map.remove(&k) {
                out.map.insert(k[p.len()..].to_string(), v);
            }
        }
        out
    }

    /// Serialize to safetensors bytes (`path` only names the file in errors).
    pub fn to_safetensors(&self, path: &Path) -> Result<Vec<u8>, CheckpointError> {
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = self
            .map
            .iter()
            .map(|(k, t)| (k.clone(), t.data.iter().flat_map(|v| v.to_le_bytes()).collect(), t.shape.clone()))
            .collect();
        let mut views = Vec::with_capacity(bytes.len());
        for (name, data, shape) in &bytes {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data).map_err(
                |e| CheckpointError::Format { path: path.to_path_buf(), message: format!("`{name}`: {e}") },
            )?;
            views.push((name.as_str(), view));
        }
        safetensors::serialize(views, None)
            .map_err(|e| CheckpointError::Format { path: path.to_path_buf(), message: e.to_string() })
    }

    /// Parse safetensors bytes (`path` only names the file in errors). Only f32 tensors are accepted.
    pub fn from_safetensors(bytes: &[u8], path: &Path) -> Result<Self, CheckpointError> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| CheckpointError::Format { path: path.to_path_buf(), message: e.to_string() })?;
        let mut out = NamedTensors::new();
        for (name, view) in st.iter() {
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(CheckpointError::BadTensor {
                    path: path.to_path_buf(),
                    tensor: name.to_string(),
                    message: format!("dtype {:?}, expected F32", view.dtype()),
                });
            }
            let data: Vec<f32> =
                view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            out.map.insert(name.to_string(), NamedTensor { shape: view.shape().to_vec(), data });
        }
        Ok(out)
    }
}

#[derive(Serialize)]
struct EnvelopeOut<'a, C> {
    kind: &'a str,
    format_version: u32,
    config: &'a C,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EnvelopeIn {
    kind: String,
    format_version: u32,
    config: serde_json::Value,
}

/// A loaded checkpoint folder.
#[derive(Clone, Debug)]
pub struct Checkpoint<C> {
    /// The model's configuration from `config.json`.
    pub config: C,
    /// The weights from `model.safetensors`.
    pub tensors: NamedTensors,
    /// The checkpoint folder.
    pub dir: PathBuf,
    /// `dir/model.safetensors` (for error messages of [`load_module`]).
    pub weights_path: PathBuf,
}

impl<C> Checkpoint<C> {
    /// Read an extra file written with the checkpoint (e.g. `tokenizer.json`).
    pub fn read_extra(&self, name: &str) -> Result<Vec<u8>, CheckpointError> {
        let p = self.dir.join(name);
        fs::read(&p).map_err(io_err(&p))
    }
}

/// Write a checkpoint folder atomically: `config.json` (`{"kind", "format_version", "config"}`),
/// `model.safetensors` and the `extra` files (name, bytes). An existing folder at `dir` is replaced.
pub fn save<C: Serialize>(
    dir: &Path,
    kind: &str,
    config: &C,
    tensors: &NamedTensors,
    extra: &[(&str, Vec<u8>)],
) -> Result<(), CheckpointError> {
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    for (name, _) in extra {
        if name.contains(['/', '\\']) || *name == CONFIG_FILE || *name == WEIGHTS_FILE || name.starts_with('.') {
            return Err(CheckpointError::Config {
                path: dir.join(name),
                message: "extra checkpoint files must be plain names other than config.json/model.safetensors"
                    .into(),
            });
        }
    }
    // One atomic directory commit for every artifact (data's `AtomicDir`): written under a temporary name,
    // fsynced, renamed over `dir` (an old folder is moved aside first and removed after); on error nothing changes.
    let out = AtomicDir::begin(dir).map_err(io_err(dir))?;
    let tmp = out.path();
    let cfg_path = dir.join(CONFIG_FILE);
    let json = serde_json::to_vec_pretty(&EnvelopeOut { kind, format_version: FORMAT_VERSION, config })
        .map_err(|e| CheckpointError::Config { path: cfg_path.clone(), message: e.to_string() })?;
    let put = |name: &str, bytes: &[u8]| {
        fs::write(tmp.join(name), bytes).map_err(|source| CheckpointError::Io { path: dir.join(name), source })
    };
    put(CONFIG_FILE, &json)?;
    put(WEIGHTS_FILE, &tensors.to_safetensors(&dir.join(WEIGHTS_FILE))?)?;
    for (name, bytes) in extra {
        put(name, bytes)?;
    }
    out.commit(Existing::Replace).map_err(io_err(dir))?;
    Ok(())
}

/// Read a checkpoint folder: the envelope must say `kind` and [`FORMAT_VERSION`], the config must parse as `C`
/// (unknown or missing fields are errors naming `config.json`), and the weights must be a valid f32 safetensors
/// file. Shapes are validated by [`load_module`] against the model built from the config.
pub fn load<C: DeserializeOwned>(dir: &Path, kind: &str) -> Result<Checkpoint<C>, CheckpointError> {
    let cfg_path = dir.join(CONFIG_FILE);
    let bytes = fs::read(&cfg_path).map_err(io_err(&cfg_path))?;
    let env: EnvelopeIn = serde_json::from_slice(&bytes)
        .map_err(|e| CheckpointError::Config { path: cfg_path.clone(), message: e.to_string() })?;
    if env.kind != kind {
        return Err(CheckpointError::Config {
            path: cfg_path,
            message: format!("checkpoint kind is `{}`, expected `{kind}`", env.kind),
        });
    }
    if env.format_version != FORMAT_VERSION {
        return Err(CheckpointError::Config {
            path: cfg_path,
            message: format!("format_version {} is not supported (expected {FORMAT_VERSION})", env.format_version),
        });
    }
    let config: C = serde_json::from_value(env.config)
        .map_err(|e| CheckpointError::Config { path: cfg_path.clone(), message: format!("config: {e}") })?;
    let weights_path = dir.join(WEIGHTS_FILE);
    let wbytes = fs::read(&weights_path).map_err(io_err(&weights_path))?;
    let tensors = NamedTensors::from_safetensors(&wbytes, &weights_path)?;
    Ok(Checkpoint { config, tensors, dir: dir.to_path_buf(), weights_path })
}

struct Collect {
    path: Vec<String>,
    out: NamedTensors,
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let data = t.into_data().convert::<f32>();
        // A module parameter's data is always readable as f32 after `convert`; fall back to zeros only to keep the
        // visitor infallible — the shape check on load would then still catch a truncated tensor.
        let values = data.try_into_vec::<f32>().unwrap_or_else(|_| vec![0.0; shape.iter().product()]);
        self.out.map.insert(self.path.join("."), NamedTensor { shape, data: values });
    }
}

/// Every float parameter of a burn module as named tensors (names = module paths joined by `.`).
pub fn module_to_tensors<M: Module>(module: &M) -> NamedTensors {
    let mut v = Collect { path: Vec::new(), out: NamedTensors::new() };
    module.visit(&mut v);
    v.out
}

struct Assign<'a> {
    path: Vec<String>,
    tensors: &'a NamedTensors,
    file: &'a Path,
    used: Vec<String>,
    error: Option<CheckpointError>,
}

impl ModuleMapper for Assign<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if self.error.is_some() {
            return param;
        }
        let name = self.path.join(".");
        let expected = param.lazy_shape().to_vec();
        let Some(t) = self.tensors.get(&name) else {
            self.error = Some(CheckpointError::MissingTensor { path: self.file.to_path_buf(), tensor: name });
            return param;
        };
        if t.shape != expected {
            self.error = Some(CheckpointError::ShapeMismatch {
                path: self.file.to_path_buf(),
                tensor: name,
                expected,
                found: t.shape.clone(),
            });
            return param;
        }
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            self.error = Some(CheckpointError::BadTensor {
                path: self.file.to_path_buf(),
                tensor: name,
                message: format!("value {i} is not finite"),
            });
            return param;
        }
        self.used.push(name);
        let device = param.lazy_device();
        let id = param.id;
        let value = Tensor::<D>::from_data(TensorData::new(t.data.clone(), t.shape.clone()), &device);
        param.transform_for_load(value, id)
    }
}

/// Load named tensors into a module built from the checkpoint's config. Every parameter must be present with its
/// exact shape, and every tensor in `tensors` must be used; `file` names the weights file in errors.
pub fn load_module<M: Module>(module: M, tensors: &NamedTensors, file: &Path) -> Result<M, CheckpointError> {
    let mut m = Assign { path: Vec::new(), tensors, file, used: Vec::new(), error: None };
    let module = module.map(&mut m);
    if let Some(e) = m.error {
        return Err(e);
    }
    let used: std::collections::BTreeSet<&str> = m.used.iter().map(String::as_str).collect();
    if let Some(extra) = tensors.names().find(|n| !used.contains(n)) {
        return Err(CheckpointError::UnexpectedTensor { path: file.to_path_buf(), tensor: extra.to_string() });
    }
    Ok(module)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    #[derive(Module, Debug)]
    struct Tiny {
        a: Linear,
        b: Vec<Linear>,
    }

    fn tiny(device: &Device, width: usize) -> Tiny {
        Tiny {
            a: LinearConfig::new(3, width).init(device),
            b: vec![
                LinearConfig::new(width, 2).init(device),
                LinearConfig::new(2, 2).with_bias(false).init(device),
            ],
        }
    }

    #[derive(Serialize, Deserialize, Debug, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Cfg {
        width: usize,
    }

    #[test]
    fn module_round_trip_is_exact() {
        let device = crate::default_device();
        let m = tiny(&device, 4);
        let t = module_to_tensors(&m);
        let names: Vec<&str> = t.names().collect();
        assert_eq!(names, ["a.bias", "a.weight", "b.0.bias", "b.0.weight", "b.1.weight"]);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ck");
        save(&p, "tiny", &Cfg { width: 4 }, &t, &[("extra.json", b"{}".to_vec())]).unwrap();
        let ck = load::<Cfg>(&p, "tiny").unwrap();
        assert_eq!(ck.config, Cfg { width: 4 });
        assert_eq!(ck.read_extra("extra.json").unwrap(), b"{}");
        let fresh = tiny(&device, ck.config.width);
        assert_ne!(module_to_tensors(&fresh), t);
        let loaded = load_module(fresh, &ck.tensors, &ck.weights_path).unwrap();
        assert_eq!(module_to_tensors(&loaded), t);
    }

    #[test]
    fn saving_twice_replaces_and_leaves_no_temp_dirs() {
        let device = crate::default_device();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ck");
        save(&p, "tiny", &Cfg { width: 4 }, &module_to_tensors(&tiny(&device, 4)), &[]).unwrap();
        save(&p, "tiny", &Cfg { width: 5 }, &module_to_tensors(&tiny(&device, 5)), &[]).unwrap();
        assert_eq!(load::<Cfg>(&p, "tiny").unwrap().config.width, 5);
        let entries: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(entries, ["ck"]);
    }

    #[test]
    fn shape_mismatch_names_file_and_tensor() {
        let device = crate::default_device();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ck");
        save(&p, "tiny", &Cfg { width: 4 }, &module_to_tensors(&tiny(&device, 4)), &[]).unwrap();
        let ck = load::<Cfg>(&p, "tiny").unwrap();
        let err = load_module(tiny(&device, 6), &ck.tensors, &ck.weights_path).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("model.safetensors") && msg.contains("`a.weight`") && msg.contains("[3, 6]"), "{msg}");
        assert!(matches!(err, CheckpointError::ShapeMismatch { .. }));
    }

    #[test]
    fn missing_and_unexpected_tensors_are_errors() {
        let device = crate::default_device();
        let mut t = module_to_tensors(&tiny(&device, 4));
        t.remove("b.1.weight");
        let err = load_module(tiny(&device, 4), &t, Path::new("x/model.safetensors")).unwrap_err();
        assert!(err.to_string().contains("`b.1.weight` is missing"), "{err}");
        let mut t = module_to_tensors(&tiny(&device, 4));
        t.insert("c.weight", vec![1], vec![0.0]).unwrap();
        let err = load_module(tiny(&device, 4), &t, Path::new("x/model.safetensors")).unwrap_err();
        assert!(matches!(err, CheckpointError::UnexpectedTensor { ref tensor, .. } if tensor == "c.weight"));
    }

    #[test]
    fn config_mismatch_names_config_file() {
        let device = crate::default_device();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ck");
        save(&p, "tiny", &Cfg { width: 4 }, &module_to_tensors(&tiny(&device, 4)), &[]).unwrap();
        let err = load::<Cfg>(&p, "vla").unwrap_err().to_string();
        assert!(err.contains("config.json") && err.contains("`tiny`"), "{err}");
        #[derive(Deserialize, Debug)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct Other {
            depth: usize,
        }
        let err = load::<Other>(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("config.json"), "{err}");
        fs::write(p.join(CONFIG_FILE), b"{not json").unwrap();
        assert!(load::<Cfg>(&p, "tiny").unwrap_err().to_string().contains("config.json"));
    }

    #[test]
    fn corrupt_weights_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ck");
        save(&p, "tiny", &Cfg { width: 4 }, &NamedTensors::new(), &[]).unwrap();
        fs::write(p.join(WEIGHTS_FILE), b"garbage").unwrap();
        let err = load::<Cfg>(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("model.safetensors"), "{err}");
    }

    #[test]
    fn non_finite_weights_are_rejected() {
        let device = crate::default_device();
        let mut t = module_to_tensors(&tiny(&device, 4));
        let mut w = t.get("a.bias").unwrap().clone();
        w.data[1] = f32::NAN;
        t.insert("a.bias", w.shape, w.data).unwrap();
        let err = load_module(tiny(&device, 4), &t, Path::new("m.safetensors")).unwrap_err();
        assert!(err.to_string().contains("`a.bias`"), "{err}");
    }

    #[test]
    fn prefixes_split_back() {
        let device = crate::default_device();
        let t = module_to_tensors(&tiny(&device, 4));
        let mut all = NamedTensors::new();
        all.extend_prefixed("m", t.clone());
        all.insert("other", vec![2], vec![1.0, 2.0]).unwrap();
        assert_eq!(all.split_prefixed("m"), t);
        assert_eq!(all.len(), 1);
        assert!(all.insert("bad", vec![3], vec![1.0]).is_none());
    }
}
