//! Checkpoints: named tensors in one safetensors file, described by the safetensors header's
//! `__metadata__` map (strings only, as safetensors requires).
//!
//! The module knows nothing of the model: it saves and loads any list of named tensors or a
//! [`VarMap`]. The metadata keys, format version 1:
//!
//! | key              | value                                                               |
//! |------------------|---------------------------------------------------------------------|
//! | `format`         | `"xnavdp-checkpoint"`                                               |
//! | `format_version` | `"1"`                                                               |
//! | `model_config`   | the caller's model configuration as JSON, kept opaque here          |
//! | `parts`          | JSON list of the distinct name prefixes (before the first `.`), sorted |
//! | `content_hash`   | 32 lowercase hex digits, see below                                  |
//! | anything else    | the caller's extra entries (step counters, …)                       |
//!
//! **Content hash** (version 1): FNV-1a 128 (offset basis
//! `0x6c62272e07bb014262b821756295c58d`, prime `2^88 + 2^8 + 0x3b`) over, in this order: the
//! number of tensors as a u64; then for every tensor in ascending byte order of its name: the
//! name, the dtype as spelled in the safetensors header (`"F32"`, `"BF16"`, …), the rank as a
//! u64, each dimension as a u64, and the data bytes exactly as stored in the file (little
//! endian, row major). Every string and byte run is preceded by its length as a u64; every u64
//! is little endian. It detects corruption, it is not a cryptographic signature.
//!
//! Writes are atomic: the file is written to `PATH.tmp` beside `PATH`, synced, and renamed over
//! `PATH`, so a reader sees either the old file or the complete new one. Two processes saving
//! to the same path at once would share the `.tmp` file: give each writer its own path.
//!
//! Nothing here panics on a file's contents: truncated, foreign or corrupted files are
//! [`CheckpointError`]s that name the file and say what is wrong.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::PoisonError;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use safetensors::tensor::{Metadata, TensorView};
use safetensors::{Dtype, SafeTensorError, SafeTensors};

/// The value of the `format` metadata entry.
pub const FORMAT: &str = "xnavdp-checkpoint";
/// The format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Metadata keys owned by this module; callers' extra entries may not use them.
pub const RESERVED_KEYS: [&str; 5] = [
    "format",
    "format_version",
    "model_config",
    "parts",
    "content_hash",
];

/// How many names each section of a [`CheckpointError::Mismatch`] report lists.
const REPORT_LIMIT: usize = 10;
/// The largest header safetensors accepts (its own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;
/// The header length prefix: a little-endian u64.
const LEN_PREFIX: u64 = 8;

/// What a checkpoint says about itself (its `__metadata__`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckpointMeta {
    /// The format version of the file (always [`FORMAT_VERSION`] once read successfully).
    pub format_version: u32,
    /// The caller's model configuration, JSON, opaque here.
    pub model_config: String,
    /// The distinct name prefixes (before the first `.`) of the tensors present, sorted.
    pub parts: Vec<String>,
    /// The content hash, 32 lowercase hex digits (see the module documentation).
    pub content_hash: String,
    /// The caller's extra entries.
    pub extra: BTreeMap<String, String>,
    /// Every tensor's shape, by name (read from the header: nothing is loaded).
    pub shapes: BTreeMap<String, Vec<usize>>,
}

/// Why saving or loading a checkpoint failed.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Reading or writing the file failed.
    #[error("checkpoint {}: {source}", .path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file: truncated, or not safetensors at all.
    #[error(
        "{} is not a valid safetensors file (truncated or not a checkpoint): {source}",
        .path.display()
    )]
    NotSafetensors {
        path: PathBuf,
        source: SafeTensorError,
    },
    /// A valid safetensors file whose metadata does not say `format = "xnavdp-checkpoint"`.
    #[error(
        "{} is a safetensors file but not an xnavdp checkpoint ({})",
        .path.display(),
        describe_format(.found)
    )]
    NotACheckpoint {
        path: PathBuf,
        /// The `format` entry found, if any.
        found: Option<String>,
    },
    /// A checkpoint of a format version this build does not read.
    #[error(
        "checkpoint {} has format version {found:?}; this build reads version {expected}",
        .path.display()
    )]
    Version {
        path: PathBuf,
        found: String,
        expected: u32,
    },
    /// A checkpoint whose metadata is incomplete or inconsistent with its tensors.
    #[error("checkpoint {} is malformed: {reason}", .path.display())]
    Malformed { path: PathBuf, reason: String },
    /// The tensors do not hash to the `content_hash` the header records: the file is corrupt.
    #[error(
        "checkpoint {} is corrupt: its header records content hash {expected} but its tensors \
         hash to {found}",
        .path.display()
    )]
    HashMismatch {
        path: PathBuf,
        expected: String,
        found: String,
    },
    /// The checkpoint's tensors do not fit the model's variables; nothing was changed.
    #[error("checkpoint {} does not fit the model (nothing was loaded):\n{details}", .path.display())]
    Mismatch { path: PathBuf, details: String },
    /// The tensors or metadata handed to a save cannot be written as a checkpoint.
    #[error("cannot save checkpoint: {0}")]
    InvalidInput(String),
    /// A tensor operation failed (device transfer, dtype conversion).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

fn describe_format(found: &Option<String>) -> String {
    match found {
        None => "its metadata has no `format` entry".to_string(),
        Some(format) => format!("its format is {format:?}, expected {FORMAT:?}"),
    }
}

/// The part a tensor belongs to: its name before the first `.` (the whole name if none).
pub fn part_of(name: &str) -> &str {
    name.split_once('.').map_or(name, |(part, _)| part)
}

/// Saves named tensors as a checkpoint at `path`, atomically, and returns the metadata written.
///
/// `model_config` is stored verbatim; `extra` entries are stored beside it and may not use a
/// key in [`RESERVED_KEYS`]. Names must be distinct and non-empty. Supported dtypes: u8, u32,
/// i16, i32, i64, bf16, f16, f32, f64, f8e4m3. Tensors on any device are copied to the CPU.
pub fn save(
    path: &Path,
    tensors: &[(String, Tensor)],
    model_config: &str,
    extra: &BTreeMap<String, String>,
) -> Result<CheckpointMeta, CheckpointError> {
    if let Some(key) = extra
        .keys()
        .find(|key| RESERVED_KEYS.contains(&key.as_str()))
    {
        return Err(CheckpointError::InvalidInput(format!(
            "the extra metadata key {key:?} is reserved for the checkpoint's own description"
        )));
    }
    let mut sorted: Vec<&(String, Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    if let Some(pair) = sorted.windows(2).find(|pair| pair[0].0 == pair[1].0) {
        return Err(CheckpointError::InvalidInput(format!(
            "the tensor name {:?} appears twice",
            pair[0].0
        )));
    }
    let mut stored = Vec::with_capacity(sorted.len());
    for (name, tensor) in sorted {
        if name.is_empty() || name == "__metadata__" {
            return Err(CheckpointError::InvalidInput(format!(
                "{name:?} cannot name a tensor"
            )));
        }
        if !is_supported(tensor.dtype()) {
            return Err(CheckpointError::InvalidInput(format!(
                "tensor {name:?} has dtype {:?}, which checkpoints do not store",
                tensor.dtype()
            )));
        }
        stored.push(StoredTensor {
            name: name.as_str(),
            dtype: tensor.dtype().into(),
            shape: tensor.dims().to_vec(),
            data: tensor_bytes(tensor)?,
        });
    }

    let parts: BTreeSet<&str> = stored.iter().map(|t| part_of(t.name)).collect();
    let meta = CheckpointMeta {
        format_version: FORMAT_VERSION,
        model_config: model_config.to_string(),
        parts: parts.into_iter().map(str::to_string).collect(),
        content_hash: content_hash(&stored),
        extra: extra.clone(),
        shapes: stored
            .iter()
            .map(|t| (t.name.to_string(), t.shape.clone()))
            .collect(),
    };
    let mut header: HashMap<String, String> = meta.extra.clone().into_iter().collect();
    header.insert("format".into(), FORMAT.into());
    header.insert("format_version".into(), FORMAT_VERSION.to_string());
    header.insert("model_config".into(), meta.model_config.clone());
    header.insert("parts".into(), json_string_list(&meta.parts));
    header.insert("content_hash".into(), meta.content_hash.clone());

    let views = stored
        .iter()
        .map(|t| Ok((t.name, TensorView::new(t.dtype, t.shape.clone(), &t.data)?)))
        .collect::<Result<Vec<_>, SafeTensorError>>()
        .and_then(|views| safetensors::serialize(views, Some(header)));
    let bytes = views.map_err(|e| CheckpointError::InvalidInput(e.to_string()))?;
    write_atomic(path, &bytes)?;
    Ok(meta)
}

/// Saves every variable of `varmap` (see [`save`]). Do not update the variables while saving.
pub fn save_varmap(
    path: &Path,
    varmap: &VarMap,
    model_config: &str,
    extra: &BTreeMap<String, String>,
) -> Result<CheckpointMeta, CheckpointError> {
    let tensors: Vec<(String, Tensor)> = {
        let vars = varmap.data().lock().unwrap_or_else(PoisonError::into_inner);
        vars.iter()
            .map(|(name, var)| (name.clone(), var.as_tensor().clone()))
            .collect()
    };
    save(path, &tensors, model_config, extra)
}

/// Reads a checkpoint's metadata from its header alone, without reading the tensors (so
/// without verifying the content hash; [`load`] does). The file's length is checked against
/// the header, so a truncated file is still an error here.
pub fn read_meta(path: &Path) -> Result<CheckpointMeta, CheckpointError> {
    let io = |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    };
    let not_safetensors = |source| CheckpointError::NotSafetensors {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(io)?;
    let file_len = file.metadata().map_err(io)?.len();
    if file_len < LEN_PREFIX {
        return Err(not_safetensors(SafeTensorError::HeaderTooSmall));
    }
    let mut prefix = [0u8; LEN_PREFIX as usize];
    file.read_exact(&mut prefix).map_err(io)?;
    let header_len = u64::from_le_bytes(prefix);
    if header_len > MAX_HEADER_BYTES {
        return Err(not_safetensors(SafeTensorError::HeaderTooLarge));
    }
    if LEN_PREFIX + header_len > file_len {
        return Err(not_safetensors(SafeTensorError::InvalidHeaderLength));
    }
    // Bounded by MAX_HEADER_BYTES above, so this fits a usize.
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header).map_err(io)?;
    let header = std::str::from_utf8(&header)
        .map_err(|e| not_safetensors(SafeTensorError::InvalidHeader(e)))?;
    let metadata: Metadata = serde_json::from_str(header)
        .map_err(|e| not_safetensors(SafeTensorError::InvalidHeaderDeserialization(e)))?;
    if LEN_PREFIX + header_len + metadata.data_len() as u64 != file_len {
        return Err(not_safetensors(SafeTensorError::MetadataIncompleteBuffer));
    }
    describe(path, &metadata)
}

/// Loads a checkpoint's tensors onto `device`, sorted by name, after verifying the content
/// hash.
pub fn load(
    path: &Path,
    device: &Device,
) -> Result<(CheckpointMeta, Vec<(String, Tensor)>), CheckpointError> {
    let bytes = fs::read(path).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let not_safetensors = |source| CheckpointError::NotSafetensors {
        path: path.to_path_buf(),
        source,
    };
    let (_, metadata) = SafeTensors::read_metadata(&bytes).map_err(not_safetensors)?;
    let meta = describe(path, &metadata)?;
    let file = SafeTensors::deserialize(&bytes).map_err(not_safetensors)?;
    let mut views = file.tensors();
    views.sort_by(|a, b| a.0.cmp(&b.0));
    let stored: Vec<StoredTensor<'_, &[u8]>> = views
        .iter()
        .map(|(name, view)| StoredTensor {
            name: name.as_str(),
            dtype: view.dtype(),
            shape: view.shape().to_vec(),
            data: view.data(),
        })
        .collect();
    let found = content_hash(&stored);
    if found != meta.content_hash {
        return Err(CheckpointError::HashMismatch {
            path: path.to_path_buf(),
            expected: meta.content_hash,
            found,
        });
    }
    let mut tensors = Vec::with_capacity(stored.len());
    for t in &stored {
        let dtype = DType::try_from(t.dtype)
            .ok()
            .filter(|dtype| is_supported(*dtype))
            .ok_or_else(|| CheckpointError::Malformed {
                path: path.to_path_buf(),
                reason: format!(
                    "tensor {:?} has dtype {}, which this build cannot load",
                    t.name, t.dtype
                ),
            })?;
        let tensor = Tensor::from_raw_buffer(t.data, dtype, &t.shape, device)?;
        tensors.push((t.name.to_string(), tensor));
    }
    Ok((meta, tensors))
}

/// Loads a checkpoint into `varmap`, which must match it exactly: every variable has a tensor
/// of the same shape and dtype in the file and every tensor in the file has a variable, and
/// every part in `required_parts` is present. Everything is checked first; on any problem the
/// variables are left untouched and a [`CheckpointError::Mismatch`] lists each problem.
pub fn load_into(
    path: &Path,
    varmap: &VarMap,
    required_parts: &[&str],
) -> Result<CheckpointMeta, CheckpointError> {
    load_selected(path, varmap, None, required_parts)
}

/// Like [`load_into`], restricted to the tensors and variables of the listed `parts`, each of
/// which must be present in the file: within them the match must be exact; variables and
/// tensors of other parts are left alone (e.g. load a pretrained "base" and "encoder" into a
/// model that also has "ft" and "critic").
pub fn load_parts_into(
    path: &Path,
    varmap: &VarMap,
    parts: &[&str],
) -> Result<CheckpointMeta, CheckpointError> {
    load_selected(path, varmap, Some(parts), parts)
}

fn load_selected(
    path: &Path,
    varmap: &VarMap,
    only: Option<&[&str]>,
    required_parts: &[&str],
) -> Result<CheckpointMeta, CheckpointError> {
    let (meta, tensors) = load(path, &Device::Cpu)?;
    let selected = |name: &str| only.is_none_or(|parts| parts.contains(&part_of(name)));
    let file: BTreeMap<&str, &Tensor> = tensors
        .iter()
        .filter(|(name, _)| selected(name))
        .map(|(name, tensor)| (name.as_str(), tensor))
        .collect();

    let vars = varmap.data().lock().unwrap_or_else(PoisonError::into_inner);
    let model: BTreeMap<&str, &Var> = vars
        .iter()
        .filter(|(name, _)| selected(name))
        .map(|(name, var)| (name.as_str(), var))
        .collect();

    let mut report = MismatchReport::default();
    for part in required_parts {
        if !meta.parts.iter().any(|present| present == part) {
            report.missing_parts.push(part.to_string());
        }
    }
    for (name, var) in &model {
        match file.get(name) {
            None => report.missing.push(format!("{name} {:?}", var.dims())),
            Some(tensor) => {
                if tensor.dims() != var.dims() {
                    report.shapes.push(format!(
                        "{name}: checkpoint {:?}, model {:?}",
                        tensor.dims(),
                        var.dims()
                    ));
                }
                if tensor.dtype() != var.dtype() {
                    report.dtypes.push(format!(
                        "{name}: checkpoint {:?}, model {:?}",
                        tensor.dtype(),
                        var.dtype()
                    ));
                }
            }
        }
    }
    for (name, tensor) in &file {
        if !model.contains_key(name) {
            report
                .unexpected
                .push(format!("{name} {:?}", tensor.dims()));
        }
    }
    if !report.is_empty() {
        return Err(CheckpointError::Mismatch {
            path: path.to_path_buf(),
            details: report.render(&meta.parts),
        });
    }

    // Stage every copy before setting any variable, so a failed device transfer changes
    // nothing either.
    let mut staged = Vec::with_capacity(model.len());
    for (name, var) in &model {
        if let Some(tensor) = file.get(name) {
            staged.push((*var, tensor.to_device(var.device())?));
        }
    }
    for (var, tensor) in staged {
        var.set(&tensor)?;
    }
    Ok(meta)
}

/// The problems found when fitting a checkpoint to a model, each already formatted.
#[derive(Default)]
struct MismatchReport {
    missing: Vec<String>,
    unexpected: Vec<String>,
    shapes: Vec<String>,
    dtypes: Vec<String>,
    missing_parts: Vec<String>,
}

impl MismatchReport {
    fn is_empty(&self) -> bool {
        self.missing.is_empty()
            && self.unexpected.is_empty()
            && self.shapes.is_empty()
            && self.dtypes.is_empty()
            && self.missing_parts.is_empty()
    }

    fn render(&self, parts_present: &[String]) -> String {
        let mut out = String::new();
        let mut section = |title: &str, items: &[String]| {
            if items.is_empty() {
                return;
            }
            out.push_str(&format!("  {} {title}:\n", items.len()));
            for item in items.iter().take(REPORT_LIMIT) {
                out.push_str(&format!("    {item}\n"));
            }
            if items.len() > REPORT_LIMIT {
                out.push_str(&format!("    … and {} more\n", items.len() - REPORT_LIMIT));
            }
        };
        section(
            "required part(s) missing from the checkpoint",
            &self.missing_parts,
        );
        section("model tensor(s) missing from the checkpoint", &self.missing);
        section(
            "checkpoint tensor(s) the model does not have",
            &self.unexpected,
        );
        section("shape mismatch(es)", &self.shapes);
        section("dtype mismatch(es)", &self.dtypes);
        out.push_str(&format!(
            "  the checkpoint has the parts {}",
            json_string_list(parts_present)
        ));
        out
    }
}

/// Turns a checkpoint's safetensors metadata into a [`CheckpointMeta`], checking the format,
/// the version and that `parts` agrees with the tensor names.
fn describe(path: &Path, metadata: &Metadata) -> Result<CheckpointMeta, CheckpointError> {
    let malformed = |reason: String| CheckpointError::Malformed {
        path: path.to_path_buf(),
        reason,
    };
    let entries = metadata.metadata().as_ref();
    let format = entries.and_then(|entries| entries.get("format"));
    let Some(entries) = entries.filter(|_| format.is_some_and(|f| f == FORMAT)) else {
        return Err(CheckpointError::NotACheckpoint {
            path: path.to_path_buf(),
            found: format.cloned(),
        });
    };
    let field = |key: &str| {
        entries
            .get(key)
            .ok_or_else(|| malformed(format!("its metadata has no `{key}` entry")))
    };
    let version = field("format_version")?;
    if version.trim().parse::<u32>().ok() != Some(FORMAT_VERSION) {
        return Err(CheckpointError::Version {
            path: path.to_path_buf(),
            found: version.clone(),
            expected: FORMAT_VERSION,
        });
    }
    let model_config = field("model_config")?.clone();
    let content_hash = field("content_hash")?.clone();
    let parts_json = field("parts")?;
    let parts: Vec<String> = serde_json::from_str(parts_json).map_err(|e| {
        malformed(format!(
            "its `parts` entry is not a JSON list of strings: {e}"
        ))
    })?;
    let names = metadata.offset_keys();
    let present: BTreeSet<&str> = names.iter().map(|name| part_of(name)).collect();
    let present: Vec<String> = present.into_iter().map(str::to_string).collect();
    if parts != present {
        return Err(malformed(format!(
            "its `parts` entry says {} but its tensors belong to {}",
            json_string_list(&parts),
            json_string_list(&present)
        )));
    }
    let extra = entries
        .iter()
        .filter(|(key, _)| !RESERVED_KEYS.contains(&key.as_str()))
        .map(|(key, value)| (key.clone(), value.clone()))
        .collect();
    let shapes = metadata
        .tensors()
        .into_iter()
        .map(|(name, info)| (name, info.shape.clone()))
        .collect();
    Ok(CheckpointMeta {
        format_version: FORMAT_VERSION,
        model_config,
        parts,
        content_hash,
        extra,
        shapes,
    })
}

/// One tensor as stored: the safetensors dtype and the raw little-endian bytes.
struct StoredTensor<'a, D = Vec<u8>> {
    name: &'a str,
    dtype: Dtype,
    shape: Vec<usize>,
    data: D,
}

/// The dtypes checkpoints store: every candle dtype with a byte-exact safetensors form
/// (not the sub-byte and scale-only dummy types).
fn is_supported(dtype: DType) -> bool {
    matches!(
        dtype,
        DType::U8
            | DType::U32
            | DType::I16
            | DType::I32
            | DType::I64
            | DType::BF16
            | DType::F16
            | DType::F32
            | DType::F64
            | DType::F8E4M3
    )
}

/// A tensor's elements as little-endian bytes in row-major order, as safetensors stores them.
fn tensor_bytes(tensor: &Tensor) -> Result<Vec<u8>, CheckpointError> {
    // On the CPU and contiguous, candle's own conversion (`View::data`) cannot fail for the
    // supported dtypes checked by the caller.
    let tensor = tensor
        .to_device(&Device::Cpu)?
        .flatten_all()?
        .contiguous()?;
    Ok(safetensors::View::data(&tensor).into_owned())
}

/// The content hash of tensors sorted by name (see the module documentation).
fn content_hash<D: AsRef<[u8]>>(tensors: &[StoredTensor<'_, D>]) -> String {
    let mut hash = Fnv1a128::new();
    hash.write_u64(tensors.len() as u64);
    for t in tensors {
        hash.write_bytes(t.name.as_bytes());
        hash.write_bytes(t.dtype.to_string().as_bytes());
        hash.write_u64(t.shape.len() as u64);
        for &dim in &t.shape {
            hash.write_u64(dim as u64);
        }
        hash.write_bytes(t.data.as_ref());
    }
    format!("{:032x}", hash.0)
}

/// FNV-1a with a 128-bit state (<http://www.isthe.com/chongo/tech/comp/fnv/>).
struct Fnv1a128(u128);

impl Fnv1a128 {
    const OFFSET_BASIS: u128 = 0x6c62272e07bb014262b821756295c58d;
    const PRIME: u128 = (1 << 88) + (1 << 8) + 0x3b;

    fn new() -> Self {
        Self(Self::OFFSET_BASIS)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &byte in bytes {
            self.0 ^= u128::from(byte);
            self.0 = self.0.wrapping_mul(Self::PRIME);
        }
    }

    fn write_u64(&mut self, value: u64) {
        self.write(&value.to_le_bytes());
    }

    /// A length-prefixed byte run, so that consecutive runs cannot be confused.
    fn write_bytes(&mut self, bytes: &[u8]) {
        self.write_u64(bytes.len() as u64);
        self.write(bytes);
    }
}

fn json_string_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| format!("{items:?}"))
}

/// `PATH.tmp`, beside `PATH`.
fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".tmp");
    PathBuf::from(name)
}

/// Writes `bytes` to `PATH.tmp`, syncs it, and renames it over `path`.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = tmp_path(path);
    let written = File::create(&tmp).and_then(|mut file| {
        file.write_all(bytes)?;
        file.sync_all()
    });
    if let Err(source) = written {
        // Only ever a file we created; a directory in the way is left alone.
        let _ = fs::remove_file(&tmp);
        return Err(CheckpointError::Io { path: tmp, source });
    }
    if let Err(source) = fs::rename(&tmp, path) {
        let _ = fs::remove_file(&tmp);
        return Err(CheckpointError::Io {
            path: path.to_path_buf(),
            source,
        });
    }
    sync_parent_dir(path);
    Ok(())
}

/// Makes the rename durable. Best effort: the new file is complete and in place either way.
fn sync_parent_dir(path: &Path) {
    #[cfg(unix)]
    {
        let dir = match path.parent() {
            Some(dir) if !dir.as_os_str().is_empty() => dir,
            _ => Path::new("."),
        };
        if let Ok(dir) = File::open(dir) {
            let _ = dir.sync_all();
        }
    }
    #[cfg(not(unix))]
    let _ = path;
}

#[cfg(test)]
mod tests {
    use super::*;

    const CONFIG: &str = r#"{"d_model":32,"layers":2}"#;

    fn tensor(values: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_slice(values, shape, &Device::Cpu).unwrap()
    }

    fn ramp(shape: &[usize], offset: f32) -> Tensor {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|i| offset + i as f32 * 0.37 - 1.5).collect();
        tensor(&values, shape)
    }

    fn bytes(tensor: &Tensor) -> Vec<u8> {
        tensor_bytes(tensor).unwrap()
    }

    fn varmap(tensors: &[(String, Tensor)]) -> VarMap {
        let varmap = VarMap::new();
        {
            let mut vars = varmap.data().lock().unwrap();
            for (name, tensor) in tensors {
                vars.insert(name.clone(), Var::from_tensor(tensor).unwrap());
            }
        }
        varmap
    }

    fn varmap_bytes(varmap: &VarMap) -> BTreeMap<String, Vec<u8>> {
        let vars = varmap.data().lock().unwrap();
        vars.iter()
            .map(|(name, var)| (name.clone(), bytes(var.as_tensor())))
            .collect()
    }

    /// f32 with awkward values (NaN, -0, infinities, subnormals), bf16, u32, a zero-size one.
    fn sample_tensors() -> Vec<(String, Tensor)> {
        let awkward = tensor(
            &[
                f32::NAN,
                -0.0,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::MIN_POSITIVE / 3.0,
                1.0e-30,
            ],
            &[2, 3],
        );
        let ids = Tensor::from_slice(&[0u32, 7, u32::MAX], &[3], &Device::Cpu).unwrap();
        vec![
            ("base.decoder.w".into(), ramp(&[4, 3], 0.0)),
            ("base.decoder.b".into(), awkward),
            ("ft.decoder.w".into(), ramp(&[4, 3], 1.0)),
            (
                "embodiment.table".into(),
                ramp(&[3, 5], 2.0).to_dtype(DType::BF16).unwrap(),
            ),
            ("encoder.ids".into(), ids),
            (
                "critic.empty".into(),
                Tensor::zeros(&[0, 3], DType::F32, &Device::Cpu).unwrap(),
            ),
            (
                "step_scale".into(),
                ramp(&[1], 3.0).to_dtype(DType::F64).unwrap(),
            ),
        ]
    }

    fn extras() -> BTreeMap<String, String> {
        BTreeMap::from([
            ("learner_steps".to_string(), "1200".to_string()),
            ("note".to_string(), "ünïcode ✓".to_string()),
        ])
    }

    /// Rewrites a checkpoint's `__metadata__`, keeping its tensors (and so its hash).
    fn rewrite_metadata(path: &Path, edit: impl FnOnce(&mut HashMap<String, String>)) {
        let bytes = fs::read(path).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let (_, metadata) = SafeTensors::read_metadata(&bytes).unwrap();
        let mut entries = metadata.metadata().clone().unwrap_or_default();
        edit(&mut entries);
        let out = safetensors::serialize(file.tensors(), Some(entries)).unwrap();
        fs::write(path, out).unwrap();
    }

    #[test]
    fn fnv1a128_matches_the_published_test_vectors() {
        let hex = |input: &[u8]| {
            let mut hash = Fnv1a128::new();
            hash.write(input);
            format!("{:032x}", hash.0)
        };
        assert_eq!(hex(b""), "6c62272e07bb014262b821756295c58d");
        assert_eq!(hex(b"a"), "d228cb696f1a8caf78912b704e4a8964");
        assert_eq!(hex(b"foobar"), "343e1662793c64bf6f0d3597ba446f18");
    }

    #[test]
    fn round_trip_is_bit_exact_and_keeps_the_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let tensors = sample_tensors();
        let saved = save(&path, &tensors, CONFIG, &extras()).unwrap();
        assert_eq!(saved.format_version, 1);
        assert_eq!(saved.model_config, CONFIG);
        assert_eq!(
            saved.parts,
            [
                "base",
                "critic",
                "embodiment",
                "encoder",
                "ft",
                "step_scale"
            ]
        );
        assert_eq!(saved.content_hash.len(), 32);
        assert_eq!(saved.extra, extras());

        assert_eq!(read_meta(&path).unwrap(), saved);
        let (meta, loaded) = load(&path, &Device::Cpu).unwrap();
        assert_eq!(meta, saved);
        let mut expected = tensors.clone();
        expected.sort_by(|a, b| a.0.cmp(&b.0));
        assert_eq!(loaded.len(), expected.len());
        for ((name, want), (got_name, got)) in expected.iter().zip(&loaded) {
            assert_eq!(name, got_name);
            assert_eq!(want.dtype(), got.dtype(), "{name}");
            assert_eq!(want.dims(), got.dims(), "{name}");
            assert_eq!(bytes(want), bytes(got), "{name}");
        }

        // Saving the loaded tensors again gives the same hash: it depends on content only.
        let again = dir.path().join("again.safetensors");
        let resaved = save(&again, &loaded, CONFIG, &extras()).unwrap();
        assert_eq!(resaved.content_hash, saved.content_hash);
    }

    #[test]
    fn load_into_fills_a_fresh_varmap_with_identical_values() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let trained = varmap(&sample_tensors());
        save_varmap(&path, &trained, CONFIG, &extras()).unwrap();

        let fresh_tensors: Vec<(String, Tensor)> = sample_tensors()
            .into_iter()
            .map(|(name, t)| {
                let zeros = t.zeros_like().unwrap();
                (name, zeros)
            })
            .collect();
        let fresh = varmap(&fresh_tensors);
        assert_ne!(varmap_bytes(&fresh), varmap_bytes(&trained));
        let meta = load_into(&path, &fresh, &["base", "ft"]).unwrap();
        assert_eq!(meta.extra, extras());
        assert_eq!(varmap_bytes(&fresh), varmap_bytes(&trained));
    }

    #[test]
    fn load_parts_into_touches_only_the_listed_parts() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pretrained.safetensors");
        let pretrained = vec![
            ("base.w".to_string(), ramp(&[2, 2], 0.0)),
            ("encoder.w".to_string(), ramp(&[3], 1.0)),
            ("critic.w".to_string(), ramp(&[5], 2.0)),
        ];
        save(&path, &pretrained, CONFIG, &BTreeMap::new()).unwrap();

        let model = varmap(&[
            ("base.w".to_string(), ramp(&[2, 2], 9.0)),
            ("encoder.w".to_string(), ramp(&[3], 9.0)),
            ("ft.w".to_string(), ramp(&[2, 2], 9.0)),
        ]);
        let before = varmap_bytes(&model);
        // The exact load refuses: the model has `ft.w`, the file has `critic.w`.
        let err = load_into(&path, &model, &[]).unwrap_err();
        assert!(matches!(err, CheckpointError::Mismatch { .. }), "{err}");
        assert_eq!(varmap_bytes(&model), before);

        load_parts_into(&path, &model, &["base", "encoder"]).unwrap();
        let after = varmap_bytes(&model);
        assert_eq!(after["base.w"], bytes(&pretrained[0].1));
        assert_eq!(after["encoder.w"], bytes(&pretrained[1].1));
        assert_eq!(after["ft.w"], before["ft.w"]);

        let err = load_parts_into(&path, &model, &["base", "embodiment"]).unwrap_err();
        assert!(err.to_string().contains("embodiment"), "{err}");
    }

    #[test]
    fn a_mismatched_varmap_gets_one_error_naming_every_problem_and_stays_unchanged() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let file = vec![
            ("encoder.w".to_string(), ramp(&[2], 0.0)),
            ("base.a".to_string(), ramp(&[2, 3], 0.0)),
            ("base.b".to_string(), ramp(&[4], 0.0)),
            ("ft.c".to_string(), ramp(&[3], 0.0)),
            ("critic.d".to_string(), ramp(&[2, 2], 0.0)),
        ];
        save(&path, &file, CONFIG, &BTreeMap::new()).unwrap();
        let model = varmap(&[
            ("encoder.w".to_string(), ramp(&[2], 5.0)),
            // dtype differs
            (
                "base.a".to_string(),
                ramp(&[2, 3], 5.0).to_dtype(DType::BF16).unwrap(),
            ),
            // renamed from base.b
            ("base.b_renamed".to_string(), ramp(&[4], 5.0)),
            // wrong shape
            ("ft.c".to_string(), ramp(&[1, 3], 5.0)),
            // not in the file
            ("ft.new".to_string(), ramp(&[5], 5.0)),
        ]);
        let before = varmap_bytes(&model);
        let err = load_into(&path, &model, &["base", "embodiment"]).unwrap_err();
        let CheckpointError::Mismatch { details, .. } = &err else {
            panic!("expected Mismatch, got {err}");
        };
        for needle in [
            "base.b_renamed [4]",
            "ft.new [5]",
            "base.b [4]",
            "critic.d [2, 2]",
            "ft.c: checkpoint [3], model [1, 3]",
            "base.a: checkpoint F32, model BF16",
            "embodiment",
        ] {
            assert!(
                details.contains(needle),
                "{needle:?} missing from:\n{details}"
            );
        }
        assert!(!details.contains("encoder.w"), "{details}");
        assert_eq!(varmap_bytes(&model), before);
    }

    #[test]
    fn long_mismatch_lists_are_cut_at_ten_names() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        save(&path, &[], CONFIG, &BTreeMap::new()).unwrap();
        let model: Vec<(String, Tensor)> = (0..25)
            .map(|i| (format!("base.w{i:02}"), ramp(&[1], 0.0)))
            .collect();
        let err = load_into(&path, &varmap(&model), &[]).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("25 model tensor(s) missing"), "{text}");
        assert!(
            text.contains("base.w09") && !text.contains("base.w10"),
            "{text}"
        );
        assert!(text.contains("and 15 more"), "{text}");
    }

    #[test]
    fn a_truncated_file_is_not_safetensors_at_every_cut() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        save(&path, &sample_tensors(), CONFIG, &extras()).unwrap();
        let full = fs::read(&path).unwrap();
        let header_end = 8 + u64::from_le_bytes(full[..8].try_into().unwrap()) as usize;
        let cut_path = dir.path().join("cut.safetensors");
        let cuts = [
            0,
            1,
            7,
            8,
            9,
            header_end / 2,
            header_end - 1,
            header_end,
            header_end + 1,
            full.len() - 1,
        ];
        for cut in cuts {
            fs::write(&cut_path, &full[..cut]).unwrap();
            let meta = read_meta(&cut_path);
            assert!(
                matches!(meta, Err(CheckpointError::NotSafetensors { .. })),
                "read_meta at cut {cut}: {meta:?}"
            );
            let loaded = load(&cut_path, &Device::Cpu);
            assert!(
                matches!(loaded, Err(CheckpointError::NotSafetensors { .. })),
                "load at cut {cut}: {:?}",
                loaded.map(|(meta, _)| meta)
            );
        }
    }

    #[test]
    fn foreign_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();

        // Random bytes (a fixed linear congruential sequence), with a huge and a small
        // header length.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut random: Vec<u8> = (0..4096)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                (state >> 56) as u8
            })
            .collect();
        let path = dir.path().join("random.bin");
        fs::write(&path, &random).unwrap();
        assert!(matches!(
            read_meta(&path),
            Err(CheckpointError::NotSafetensors { .. })
        ));
        assert!(matches!(
            load(&path, &Device::Cpu),
            Err(CheckpointError::NotSafetensors { .. })
        ));
        random[..8].copy_from_slice(&100u64.to_le_bytes());
        fs::write(&path, &random).unwrap();
        assert!(matches!(
            read_meta(&path),
            Err(CheckpointError::NotSafetensors { .. })
        ));
        assert!(matches!(
            load(&path, &Device::Cpu),
            Err(CheckpointError::NotSafetensors { .. })
        ));

        let path = dir.path().join("config.json");
        fs::write(&path, br#"{"d_model": 32, "layers": 2}"#).unwrap();
        let err = read_meta(&path).unwrap_err();
        assert!(
            matches!(err, CheckpointError::NotSafetensors { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("config.json"), "{err}");

        // A valid safetensors file without our metadata, and one of another format.
        let path = dir.path().join("plain.safetensors");
        let plain = [("w", ramp(&[2], 0.0))];
        fs::write(&path, safetensors::serialize(plain.clone(), None).unwrap()).unwrap();
        let err = read_meta(&path).unwrap_err();
        assert!(
            matches!(&err, CheckpointError::NotACheckpoint { found: None, .. }),
            "{err}"
        );
        assert!(matches!(
            load(&path, &Device::Cpu),
            Err(CheckpointError::NotACheckpoint { .. })
        ));
        let other = HashMap::from([("format".to_string(), "pt".to_string())]);
        fs::write(&path, safetensors::serialize(plain, Some(other)).unwrap()).unwrap();
        let err = load(&path, &Device::Cpu).unwrap_err();
        assert!(
            matches!(&err, CheckpointError::NotACheckpoint { found: Some(f), .. } if f == "pt"),
            "{err}"
        );
        assert!(err.to_string().contains("\"pt\""), "{err}");

        let missing = dir.path().join("missing.safetensors");
        assert!(matches!(
            read_meta(&missing),
            Err(CheckpointError::Io { .. })
        ));
        assert!(matches!(
            load(&missing, &Device::Cpu),
            Err(CheckpointError::Io { .. })
        ));
    }

    #[test]
    fn another_format_version_is_a_version_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        save(&path, &sample_tensors(), CONFIG, &extras()).unwrap();
        rewrite_metadata(&path, |entries| {
            entries.insert("format_version".into(), "2".into());
        });
        for result in [
            read_meta(&path),
            load(&path, &Device::Cpu).map(|(meta, _)| meta),
        ] {
            match result {
                Err(CheckpointError::Version {
                    found, expected, ..
                }) => {
                    assert_eq!((found.as_str(), expected), ("2", 1));
                }
                other => panic!("expected Version, got {other:?}"),
            }
        }
    }

    #[test]
    fn inconsistent_metadata_is_malformed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        save(&path, &sample_tensors(), CONFIG, &extras()).unwrap();
        rewrite_metadata(&path, |entries| {
            entries.insert("parts".into(), r#"["base"]"#.into());
        });
        let err = read_meta(&path).unwrap_err();
        assert!(matches!(err, CheckpointError::Malformed { .. }), "{err}");
        rewrite_metadata(&path, |entries| {
            entries.remove("model_config");
        });
        let err = read_meta(&path).unwrap_err();
        assert!(err.to_string().contains("model_config"), "{err}");
    }

    #[test]
    fn a_flipped_tensor_byte_is_a_hash_mismatch() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let saved = save(&path, &sample_tensors(), CONFIG, &extras()).unwrap();
        let mut data = fs::read(&path).unwrap();
        let last = data.len() - 1;
        data[last] ^= 0x01;
        fs::write(&path, &data).unwrap();
        // The header alone still reads; loading verifies the content.
        assert_eq!(read_meta(&path).unwrap(), saved);
        match load(&path, &Device::Cpu) {
            Err(CheckpointError::HashMismatch {
                expected, found, ..
            }) => {
                assert_eq!(expected, saved.content_hash);
                assert_ne!(found, expected);
            }
            other => panic!("expected HashMismatch, got {:?}", other.map(|(m, _)| m)),
        }
        let model = varmap(&sample_tensors());
        assert!(matches!(
            load_into(&path, &model, &[]),
            Err(CheckpointError::HashMismatch { .. })
        ));
    }

    #[test]
    fn bad_save_inputs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let reserved = BTreeMap::from([("parts".to_string(), "[]".to_string())]);
        let err = save(&path, &sample_tensors(), CONFIG, &reserved).unwrap_err();
        assert!(matches!(err, CheckpointError::InvalidInput(_)), "{err}");
        let twice = vec![
            ("base.w".to_string(), ramp(&[1], 0.0)),
            ("base.w".to_string(), ramp(&[1], 1.0)),
        ];
        let err = save(&path, &twice, CONFIG, &BTreeMap::new()).unwrap_err();
        assert!(err.to_string().contains("base.w"), "{err}");
        assert!(!path.exists() && !tmp_path(&path).exists());
    }

    #[test]
    fn writes_are_atomic_and_leave_no_tmp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let tmp = tmp_path(&path);
        let first = save(&path, &sample_tensors(), CONFIG, &extras()).unwrap();
        assert!(!tmp.exists());
        let listing: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|entry| entry.unwrap().file_name())
            .collect();
        assert_eq!(listing, ["ckpt.safetensors"]);

        // A failed save leaves the existing checkpoint as it was.
        let original = fs::read(&path).unwrap();
        let reserved = BTreeMap::from([("format".to_string(), "x".to_string())]);
        assert!(save(&path, &[], CONFIG, &reserved).is_err());
        fs::create_dir(&tmp).unwrap();
        let err = save(&path, &[], CONFIG, &BTreeMap::new()).unwrap_err();
        assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
        assert_eq!(fs::read(&path).unwrap(), original);
        assert_eq!(read_meta(&path).unwrap(), first);
        fs::remove_dir(&tmp).unwrap();

        // A stale partial `.tmp` from a crashed save is overwritten, and the new checkpoint
        // replaces the old one.
        fs::write(&tmp, &original[..original.len() / 2]).unwrap();
        let second_tensors = vec![("base.w".to_string(), ramp(&[2], 4.0))];
        let second = save(&path, &second_tensors, CONFIG, &BTreeMap::new()).unwrap();
        assert!(!tmp.exists());
        assert_eq!(read_meta(&path).unwrap(), second);
        let (_, loaded) = load(&path, &Device::Cpu).unwrap();
        assert_eq!(bytes(&loaded[0].1), bytes(&second_tensors[0].1));
    }
}
