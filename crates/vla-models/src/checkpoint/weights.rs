//! The model safetensors of a checkpoint directory, validated on open and memory-mapped.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;

use crate::{Error, Result};

/// The single-file name.
pub const SINGLE_FILE: &str = "model.safetensors";
/// The shard index (`{"weight_map": {tensor: shard file}}`).
pub const INDEX_FILE: &str = "model.safetensors.index.json";

/// What a safetensors header says about one tensor.
#[derive(Debug, Clone, PartialEq, Eq)]
struct TensorMeta {
    dtype: String,
    shape: Vec<usize>,
    /// Index into `Weights::files`.
    file: usize,
}

/// The model weights of a checkpoint: one `model.safetensors`, or the shards named by
/// `model.safetensors.index.json`. Every file's header is parsed and checked against its size on
/// open, so a truncated or corrupt file is reported by name before any tensor is read.
pub struct Weights {
    dir: PathBuf,
    files: Vec<PathBuf>,
    tensors: BTreeMap<String, TensorMeta>,
    st: MmapedSafetensors,
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights")
            .field("dir", &self.dir)
            .field("files", &self.files)
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

impl Weights {
    /// Open the model safetensors of checkpoint directory `dir`: `model.safetensors` if present
    /// (as transformers does), else the shards of `model.safetensors.index.json`.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let single = dir.join(SINGLE_FILE);
        let index = dir.join(INDEX_FILE);
        if single.is_file() {
            return Self::from_files(dir, vec![single]);
        }
        if index.is_file() {
            return Self::from_index(&index);
        }
        let shards: Vec<String> = std::fs::read_dir(dir)
            .map_err(|source| Error::Io {
                path: dir.to_path_buf(),
                source,
            })?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".safetensors"))
            .collect();
        let message = if shards.is_empty() {
            format!("no {SINGLE_FILE} and no {INDEX_FILE}")
        } else {
            format!("no {SINGLE_FILE} and no {INDEX_FILE} (found safetensors files {shards:?} but no index naming them)")
        };
        Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            message,
        })
    }

    /// Open the shards named by an index file; every named shard must exist, and every tensor
    /// of the `weight_map` must be in the shard it is mapped to.
    pub fn from_index(index_path: impl AsRef<Path>) -> Result<Self> {
        let index_path = index_path.as_ref();
        let dir = index_path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let text = std::fs::read_to_string(index_path).map_err(|source| Error::Io {
            path: index_path.to_path_buf(),
            source,
        })?;
        #[derive(serde::Deserialize)]
        struct Index {
            weight_map: BTreeMap<String, String>,
        }
        let index: Index = serde_json::from_str(&text).map_err(|source| Error::Json {
            path: index_path.to_path_buf(),
            source,
        })?;
        let mut names: Vec<&String> = index.weight_map.values().collect();
        names.sort();
        names.dedup();
        let mut files = Vec::with_capacity(names.len());
        for name in &names {
            let path = dir.join(name);
            if !path.is_file() {
                return Err(Error::Checkpoint {
                    path,
                    message: format!("shard named by {} is missing", index_path.display()),
                });
            }
            files.push(path);
        }
        let weights = Self::from_files(&dir, files)?;
        for (tensor, shard) in &index.weight_map {
            let in_shard = weights
                .tensors
                .get(tensor)
                .map(|m| weights.files[m.file].file_name() == Some(std::ffi::OsStr::new(shard)));
            if in_shard != Some(true) {
                return Err(Error::Checkpoint {
                    path: dir.join(shard),
                    message: format!(
                        "{} maps tensor `{tensor}` to this shard, which does not contain it",
                        index_path.display()
                    ),
                });
            }
        }
        Ok(weights)
    }

    /// Open an explicit list of safetensors files (the directory is used for messages only).
    pub fn from_files(dir: impl AsRef<Path>, files: Vec<PathBuf>) -> Result<Self> {
        let mut tensors = BTreeMap::new();
        for (i, file) in files.iter().enumerate() {
            for (name, (dtype, shape)) in read_header(file)? {
                if let Some(prev) = tensors.insert(
                    name.clone(),
                    TensorMeta {
                        dtype,
                        shape,
                        file: i,
                    },
                ) {
                    return Err(Error::Checkpoint {
                        path: file.clone(),
                        message: format!(
                            "tensor `{name}` is also in {}",
                            files[prev.file].display()
                        ),
                    });
                }
            }
        }
        // SAFETY: the files are mapped read-only; as with every mmapped checkpoint loader, they
        // must not be modified while this `Weights` (or a VarBuilder made from it) is alive.
        let st = unsafe { MmapedSafetensors::multi(&files) }.map_err(|e| Error::Checkpoint {
            path: dir.as_ref().to_path_buf(),
            message: format!("cannot map safetensors files: {e}"),
        })?;
        Ok(Self {
            dir: dir.as_ref().to_path_buf(),
            files,
            tensors,
            st,
        })
    }

    /// The checkpoint directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The safetensors files, in shard order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// All tensor names, sorted.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Whether a tensor of that exact name exists.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Whether any tensor name starts with `prefix` (layout detection, e.g.
    /// `model.paligemma_with_expert.` for a LeRobot π0 checkpoint).
    pub fn has_prefix(&self, prefix: &str) -> bool {
        self.tensors
            .range(prefix.to_string()..)
            .next()
            .is_some_and(|(k, _)| k.starts_with(prefix))
    }

    /// The names starting with `prefix`, sorted.
    pub fn keys_with_prefix<'a>(&'a self, prefix: &'a str) -> impl Iterator<Item = &'a str> + 'a {
        self.tensors
            .range(prefix.to_string()..)
            .map(|(k, _)| k.as_str())
            .take_while(move |k| k.starts_with(prefix))
    }

    /// The first of `names` that exists (tied weights stored under either name).
    pub fn first_present<'a>(&self, names: &[&'a str]) -> Option<&'a str> {
        names.iter().copied().find(|n| self.contains(n))
    }

    /// The stored shape of a tensor, from the header.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|m| m.shape.as_slice())
    }

    /// The stored dtype of a tensor as the header names it (`BF16`, `F32`, ...).
    pub fn stored_dtype(&self, name: &str) -> Option<&str> {
        self.tensors.get(name).map(|m| m.dtype.as_str())
    }

    /// The file holding a tensor.
    pub fn file_of(&self, name: &str) -> Option<&Path> {
        self.tensors.get(name).map(|m| self.files[m.file].as_path())
    }

    /// Load a tensor, checking its shape against `expected` before reading data: missing →
    /// [`Error::MissingTensor`], other shape → [`Error::ShapeMismatch`]. Converted to `dtype`,
    /// placed on `device`.
    pub fn get(
        &self,
        name: &str,
        expected: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        let meta = self.tensors.get(name).ok_or_else(|| Error::MissingTensor {
            name: name.to_string(),
            expected: expected.to_vec(),
        })?;
        if meta.shape != expected {
            return Err(Error::ShapeMismatch {
                name: name.to_string(),
                expected: expected.to_vec(),
                found: meta.shape.clone(),
            });
        }
        self.get_unchecked(name, dtype, device)
    }

    /// Load a tensor of any shape (still [`Error::MissingTensor`] when absent).
    pub fn get_unchecked(&self, name: &str, dtype: DType, device: &Device) -> Result<Tensor> {
        Ok(self.load_stored(name, device)?.to_dtype(dtype)?)
    }

    /// Load every tensor (small checkpoints, tests).
    pub fn load_all(&self, dtype: DType, device: &Device) -> Result<HashMap<String, Tensor>> {
        self.keys()
            .map(|k| Ok((k.to_string(), self.get_unchecked(k, dtype, device)?)))
            .collect()
    }

    /// Load every tensor in its stored dtype.
    pub fn load_all_stored(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        self.keys()
            .map(|k| Ok((k.to_string(), self.load_stored(k, device)?)))
            .collect()
    }

    /// Load a tensor in its stored dtype.
    pub fn load_stored(&self, name: &str, device: &Device) -> Result<Tensor> {
        let meta = self.tensors.get(name).ok_or_else(|| Error::MissingTensor {
            name: name.to_string(),
            expected: vec![],
        })?;
        self.st.load(name, device).map_err(|e| Error::Checkpoint {
            path: self.files[meta.file].clone(),
            message: format!("reading tensor `{name}`: {e}"),
        })
    }

    /// A candle `VarBuilder` over these files (its own mmaps) producing `dtype` on `device`.
    /// Use [`get_checked`] on it for typed missing/shape errors.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
        // SAFETY: see `from_files`.
        let st =
            unsafe { MmapedSafetensors::multi(&self.files) }.map_err(|e| Error::Checkpoint {
                path: self.dir.clone(),
                message: format!("cannot map safetensors files: {e}"),
            })?;
        Ok(VarBuilder::from_backend(
            Box::new(st),
            dtype,
            device.clone(),
        ))
    }
}

/// `vb.get(shape, name)` with typed errors: a missing tensor → [`Error::MissingTensor`] and a
/// mis-shaped one → [`Error::ShapeMismatch`], both with the full dotted name (prefix included).
///
/// candle's own messages are `cannot find tensor <name>` (no expected shape) and
/// `shape mismatch for <name>, expected: .., got: ..`.
pub fn get_checked(vb: &VarBuilder, shape: impl Into<Shape>, name: &str) -> Result<Tensor> {
    let shape: Shape = shape.into();
    let full = match vb.prefix() {
        p if p.is_empty() => name.to_string(),
        p => format!("{p}.{name}"),
    };
    if !vb.contains_tensor(name) {
        return Err(Error::MissingTensor {
            name: full,
            expected: shape.dims().to_vec(),
        });
    }
    let t = vb.get_unchecked_dtype(name, vb.dtype())?;
    if t.shape() != &shape {
        return Err(Error::ShapeMismatch {
            name: full,
            expected: shape.dims().to_vec(),
            found: t.dims().to_vec(),
        });
    }
    Ok(t)
}

/// Bytes per element of a safetensors dtype name.
fn dtype_size(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "BOOL" | "U8" | "I8" | "F8_E4M3" | "F8_E5M2" | "F8_E8M0" => 1,
        "U16" | "I16" | "F16" | "BF16" => 2,
        "U32" | "I32" | "F32" => 4,
        "U64" | "I64" | "F64" => 8,
        _ => return None,
    })
}

type Header = Vec<(String, (String, Vec<usize>))>;

/// Parse and check a safetensors header against the file size: every tensor's byte range must
/// match its dtype × shape and lie inside the data section.
fn read_header(path: &Path) -> Result<Header> {
    let err = |message: String| Error::Checkpoint {
        path: path.to_path_buf(),
        message,
    };
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let file_len = file.metadata().map_err(io)?.len();
    if file_len < 8 {
        return Err(err(format!(
            "not a safetensors file: {file_len} bytes, shorter than the 8-byte header length"
        )));
    }
    let mut len_bytes = [0u8; 8];
    file.read_exact(&mut len_bytes).map_err(io)?;
    let header_len = u64::from_le_bytes(len_bytes);
    if header_len > file_len - 8 || header_len > 100 * 1024 * 1024 {
        return Err(err(format!(
            "corrupt or truncated safetensors file: header length {header_len} but the file has {file_len} bytes"
        )));
    }
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header).map_err(io)?;
    let value: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| err(format!("corrupt safetensors header: {e}")))?;
    let entries = value
        .as_object()
        .ok_or_else(|| err("corrupt safetensors header: not a JSON object".into()))?;
    let data_len = file_len - 8 - header_len;
    #[derive(serde::Deserialize)]
    struct Entry {
        dtype: String,
        shape: Vec<usize>,
        data_offsets: (u64, u64),
    }
    let mut out = Vec::with_capacity(entries.len());
    for (name, entry) in entries {
        if name == "__metadata__" {
            continue;
        }
        let e: Entry = serde_json::from_value(entry.clone())
            .map_err(|e| err(format!("corrupt safetensors header entry `{name}`: {e}")))?;
        let size = dtype_size(&e.dtype)
            .ok_or_else(|| err(format!("tensor `{name}`: unknown dtype `{}`", e.dtype)))?;
        let (begin, end) = e.data_offsets;
        let want = e.shape.iter().product::<usize>() as u64 * size as u64;
        if end < begin || end - begin != want {
            return Err(err(format!(
                "corrupt safetensors header: tensor `{name}` ({} {:?}) needs {want} bytes but spans {begin}..{end}",
                e.dtype, e.shape
            )));
        }
        if end > data_len {
            return Err(err(format!(
                "truncated safetensors file: tensor `{name}` ends at data byte {end} but the data section has {data_len} bytes"
            )));
        }
        out.push((name.clone(), (e.dtype, e.shape)));
    }
    Ok(out)
}
