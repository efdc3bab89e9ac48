//! The model safetensors of a checkpoint directory, validated on open and read tensor by
//! tensor with positioned reads straight into each tensor's own buffer.
//!
//! Not mmap: a mapped checkpoint's pages stay resident while the converted copies are built,
//! so loading peaked at file + weights (1.5× the f32 weights, 2× in bf16). Here the peak is
//! the weights plus one tensor in flight, and a tensor stored in the served dtype is read once
//! with no copy at all.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

use super::strict::WeightUse;
use crate::{Error, Result};

/// The single-file name.
pub const SINGLE_FILE: &str = "model.safetensors";
/// `dir/name` for a file that `source` (an index) names, only if it stays inside `dir`: a
/// relative path of plain components that, symlinks resolved, still lies under `dir`. An
/// untrusted checkpoint (`hf://` from anyone) must not make the loader read other files, and
/// the error names the entry, not what lies outside.
pub(crate) fn inside(dir: &Path, name: &str, source: &Path) -> Result<PathBuf> {
    use std::path::Component;
    let refuse = |why: &str| Error::Checkpoint {
        path: dir.to_path_buf(),
        message: format!(
            "{} names `{name}`, which {why}",
            source.file_name().map_or_else(|| source.display().to_string(), |f| f.to_string_lossy().into_owned())
        ),
    };
    let plain = Path::new(name).components().all(|c| matches!(c, Component::Normal(_)));
    if name.is_empty() || !plain {
        return Err(refuse("is not a relative path inside the checkpoint directory"));
    }
    let path = dir.join(name);
    if !resolves_inside(dir, &path) {
        return Err(refuse("leads out of the checkpoint directory"));
    }
    Ok(path)
}

/// Whether `path`, symlinks resolved, lies inside checkpoint `dir`. A Hugging Face cache
/// snapshot (`models--org--name/snapshots/<rev>/`) holds symlinks into the repo's own
/// `blobs/`, so there the repo folder is the boundary. A missing file is the caller's error
/// to report, so it passes here.
pub(crate) fn resolves_inside(dir: &Path, path: &Path) -> bool {
    let (Ok(real), Ok(root)) = (path.canonicalize(), dir.canonicalize()) else { return true };
    let hub_repo = root.parent().filter(|p| p.file_name().is_some_and(|n| n == "snapshots")).and_then(Path::parent);
    real.starts_with(hub_repo.unwrap_or(&root))
}

/// The shard index (`{"weight_map": {tensor: shard file}}`).
pub const INDEX_FILE: &str = "model.safetensors.index.json";

/// What a safetensors header says about one tensor.
#[derive(Debug, Clone, PartialEq, Eq)]
struct TensorMeta {
    dtype: String,
    shape: Vec<usize>,
    /// Index into `Weights::files`.
    file: usize,
    /// Absolute byte offset of the data in that file.
    offset: u64,
}

/// The model weights of a checkpoint: one `model.safetensors`, or the shards named by
/// `model.safetensors.index.json`. Every file's header is parsed and checked against its size on
/// open, so a truncated or corrupt file is reported by name before any tensor is read.
pub struct Weights {
    dir: PathBuf,
    files: Vec<PathBuf>,
    reader: Reader,
}

/// The open files and the tensor table; cheap to clone into a `VarBuilder` backend.
#[derive(Clone)]
struct Reader {
    handles: Arc<Vec<File>>,
    tensors: Arc<BTreeMap<String, TensorMeta>>,
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights").field("dir", &self.dir).field("files", &self.files).field("tensors", &self.reader.tensors.len()).finish()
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
            .map_err(|source| Error::Io { path: dir.to_path_buf(), source })?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".safetensors"))
            .collect();
        let message = if shards.is_empty() {
            format!("no {SINGLE_FILE} and no {INDEX_FILE}")
        } else {
            format!("no {SINGLE_FILE} and no {INDEX_FILE} (found safetensors files {shards:?} but no index naming them)")
        };
        Err(Error::Checkpoint { path: dir.to_path_buf(), message })
    }

    /// Open the shards named by an index file; every named shard must exist, and every tensor
    /// of the `weight_map` must be in the shard it is mapped to.
    pub fn from_index(index_path: impl AsRef<Path>) -> Result<Self> {
        let index_path = index_path.as_ref();
        let dir = index_path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let text = std::fs::read_to_string(index_path).map_err(|source| Error::Io { path: index_path.to_path_buf(), source })?;
        #[derive(serde::Deserialize)]
        struct Index {
            weight_map: BTreeMap<String, String>,
        }
        let index: Index = serde_json::from_str(&text).map_err(|source| Error::Json { path: index_path.to_path_buf(), source })?;
        let mut names: Vec<&String> = index.weight_map.values().collect();
        names.sort();
        names.dedup();
        let mut files = Vec::with_capacity(names.len());
        for name in &names {
            let path = inside(&dir, name, index_path)?;
            if !path.is_file() {
                return Err(Error::Checkpoint { path, message: format!("shard named by {} is missing", index_path.display()) });
            }
            files.push(path);
        }
        let weights = Self::from_files(&dir, files)?;
        for (tensor, shard) in &index.weight_map {
            let in_shard = weights.reader.tensors.get(tensor).map(|m| weights.files[m.file].file_name() == Some(std::ffi::OsStr::new(shard)));
            if in_shard != Some(true) {
                return Err(Error::Checkpoint {
                    path: dir.join(shard),
                    message: format!("{} maps tensor `{tensor}` to this shard, which does not contain it", index_path.display()),
                });
            }
        }
        Ok(weights)
    }

    /// Open an explicit list of safetensors files (the directory is used for messages only).
    pub fn from_files(dir: impl AsRef<Path>, files: Vec<PathBuf>) -> Result<Self> {
        let mut tensors = BTreeMap::new();
        let mut handles = Vec::with_capacity(files.len());
        for (i, file) in files.iter().enumerate() {
            handles.push(File::open(file).map_err(|source| Error::Io { path: file.clone(), source })?);
            for (name, (dtype, shape, offset)) in read_header(file)? {
                if let Some(prev) = tensors.insert(name.clone(), TensorMeta { dtype, shape, file: i, offset }) {
                    return Err(Error::Checkpoint { path: file.clone(), message: format!("tensor `{name}` is also in {}", files[prev.file].display()) });
                }
            }
        }
        Ok(Self { dir: dir.as_ref().to_path_buf(), files, reader: Reader { handles: Arc::new(handles), tensors: Arc::new(tensors) } })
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
        self.reader.tensors.keys().map(String::as_str)
    }

    /// The number of tensors.
    pub fn len(&self) -> usize {
        self.reader.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.reader.tensors.is_empty()
    }

    /// Whether a tensor of that exact name exists.
    pub fn contains(&self, name: &str) -> bool {
        self.reader.tensors.contains_key(name)
    }

    /// Whether any tensor name starts with `prefix` (layout detection, e.g.
    /// `model.paligemma_with_expert.` for a LeRobot π0 checkpoint).
    pub fn has_prefix(&self, prefix: &str) -> bool {
        self.reader.tensors.range(prefix.to_string()..).next().is_some_and(|(k, _)| k.starts_with(prefix))
    }

    /// The names starting with `prefix`, sorted.
    pub fn keys_with_prefix<'a>(&'a self, prefix: &'a str) -> impl Iterator<Item = &'a str> + 'a {
        self.reader.tensors.range(prefix.to_string()..).map(|(k, _)| k.as_str()).take_while(move |k| k.starts_with(prefix))
    }

    /// The first of `names` that exists (tied weights stored under either name).
    pub fn first_present<'a>(&self, names: &[&'a str]) -> Option<&'a str> {
        names.iter().copied().find(|n| self.contains(n))
    }

    /// The stored shape of a tensor, from the header.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.reader.tensors.get(name).map(|m| m.shape.as_slice())
    }

    /// The stored dtype of a tensor as the header names it (`BF16`, `F32`, ...).
    pub fn stored_dtype(&self, name: &str) -> Option<&str> {
        self.reader.tensors.get(name).map(|m| m.dtype.as_str())
    }

    /// The file holding a tensor.
    pub fn file_of(&self, name: &str) -> Option<&Path> {
        self.reader.tensors.get(name).map(|m| self.files[m.file].as_path())
    }

    /// Load a tensor, checking its shape against `expected` before reading data: missing →
    /// [`Error::MissingTensor`], other shape → [`Error::ShapeMismatch`]. Converted to `dtype`,
    /// placed on `device`.
    pub fn get(&self, name: &str, expected: &[usize], dtype: DType, device: &Device) -> Result<Tensor> {
        let meta = self.reader.tensors.get(name).ok_or_else(|| Error::MissingTensor { name: name.to_string(), expected: expected.to_vec() })?;
        if meta.shape != expected {
            return Err(Error::ShapeMismatch { name: name.to_string(), expected: expected.to_vec(), found: meta.shape.clone() });
        }
        self.get_unchecked(name, dtype, device)
    }

    /// Load a tensor of any shape (still [`Error::MissingTensor`] when absent).
    pub fn get_unchecked(&self, name: &str, dtype: DType, device: &Device) -> Result<Tensor> {
        Ok(self.load_stored(name, device)?.to_dtype(dtype)?)
    }

    /// Load every tensor (small checkpoints, tests).
    pub fn load_all(&self, dtype: DType, device: &Device) -> Result<HashMap<String, Tensor>> {
        self.keys().map(|k| Ok((k.to_string(), self.get_unchecked(k, dtype, device)?))).collect()
    }

    /// Load every tensor in its stored dtype.
    pub fn load_all_stored(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        self.keys().map(|k| Ok((k.to_string(), self.load_stored(k, device)?))).collect()
    }

    /// Load a tensor in its stored dtype.
    pub fn load_stored(&self, name: &str, device: &Device) -> Result<Tensor> {
        let meta = self.reader.tensors.get(name).ok_or_else(|| Error::MissingTensor { name: name.to_string(), expected: vec![] })?;
        let t = self
            .reader
            .read(name, None)
            .map_err(|e| Error::Checkpoint { path: self.files[meta.file].clone(), message: format!("reading tensor `{name}`: {e}") })?;
        Ok(t.to_device(device)?)
    }

    /// A candle `VarBuilder` over these files producing `dtype` on `device`.
    /// Use [`get_checked`] on it for typed missing/shape errors.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
        Ok(VarBuilder::from_backend(Box::new(self.reader.clone()), dtype, device.clone()))
    }

    /// [`var_builder`](Self::var_builder) logging every tensor read, with the
    /// [`WeightUse`] that, once the model is built, refuses the tensors it never read.
    pub fn logged_var_builder(&self, dtype: DType, device: &Device) -> (VarBuilder<'static>, WeightUse) {
        WeightUse::logged(self.reader.clone(), self.keys().map(str::to_string).collect(), &self.dir, dtype, device)
    }
}

impl Reader {
    /// One tensor from its file, converted to `dtype` (default: as stored) on the CPU.
    fn read(&self, name: &str, dtype: Option<DType>) -> candle_core::Result<Tensor> {
        let meta = self.tensors.get(name).ok_or_else(|| candle_core::Error::CannotFindTensor { path: name.to_string() })?;
        let file = &self.handles[meta.file];
        let n: usize = meta.shape.iter().product();
        let shape = meta.shape.as_slice();
        let dev = &Device::Cpu;
        match (meta.dtype.as_str(), dtype) {
            // The checkpoints' usual case served in f32: convert in parallel, SIMD, one pass.
            // Each worker reads a chunk into its own small buffer and widens it into place:
            // no full-size bf16 staging copy to fault in and free.
            ("BF16", Some(DType::F32)) => {
                let mut out: Vec<f32> = zeroed(n);
                out.par_chunks_mut(CHUNK).enumerate().try_for_each_init(
                    || vec![half::bf16::ZERO; CHUNK],
                    |raw, (i, o)| {
                        let raw = &mut raw[..o.len()];
                        read_at(file, meta.offset + (i * CHUNK * 2) as u64, raw)?;
                        raw.convert_to_f32_slice(o);
                        Ok::<_, candle_core::Error>(())
                    },
                )?;
                Tensor::from_vec(out, shape, dev)
            }
            (stored, want) => {
                let t = match stored {
                    "F32" => Tensor::from_vec(read_vec::<f32>(file, meta.offset, n)?, shape, dev)?,
                    "BF16" => Tensor::from_vec(read_vec::<half::bf16>(file, meta.offset, n)?, shape, dev)?,
                    "F16" => Tensor::from_vec(read_vec::<half::f16>(file, meta.offset, n)?, shape, dev)?,
                    "F64" => Tensor::from_vec(read_vec::<f64>(file, meta.offset, n)?, shape, dev)?,
                    "U8" | "BOOL" => Tensor::from_vec(read_vec::<u8>(file, meta.offset, n)?, shape, dev)?,
                    "U32" => Tensor::from_vec(read_vec::<u32>(file, meta.offset, n)?, shape, dev)?,
                    "I64" => Tensor::from_vec(read_vec::<i64>(file, meta.offset, n)?, shape, dev)?,
                    other => candle_core::bail!("tensor `{name}`: stored dtype {other} is not supported"),
                };
                match want {
                    Some(d) => t.to_dtype(d),
                    None => Ok(t),
                }
            }
        }
    }
}

/// `t` in `dtype`; bf16 → f32 (the checkpoints' usual case) widened in parallel SIMD chunks
/// into huge pages, where candle's `to_dtype` is one scalar pass.
pub fn convert(t: Tensor, dtype: DType) -> candle_core::Result<Tensor> {
    if !(t.dtype() == DType::BF16 && dtype == DType::F32 && t.device().is_cpu()) {
        return t.to_dtype(dtype);
    }
    let src = t.flatten_all()?.to_vec1::<half::bf16>()?;
    let mut out: Vec<f32> = zeroed(src.len());
    out.par_chunks_mut(CHUNK).zip(src.par_chunks(CHUNK)).for_each(|(o, r)| r.convert_to_f32_slice(o));
    Tensor::from_vec(out, t.shape(), t.device())
}

/// Plain numeric element types whose little-endian bytes safetensors stores; all-zero bits
/// are a valid value of each.
trait Pod: Copy + Default + Send {}
impl Pod for f32 {}
impl Pod for f64 {}
impl Pod for u8 {}
impl Pod for u32 {}
impl Pod for i64 {}
impl Pod for half::bf16 {}
impl Pod for half::f16 {}

/// Elements per parallel read (256 KiB of bf16).
const CHUNK: usize = 1 << 17;

/// A zero-filled vector whose pages are not touched yet (fresh, zeroed memory from the
/// allocator), faulted in 2 MiB pages where the kernel's THP mode is `madvise`: a 3.4 GB
/// model is otherwise 830 k page faults, a large part of its load time.
fn zeroed<T: Pod>(n: usize) -> Vec<T> {
    let Ok(layout) = std::alloc::Layout::array::<T>(n) else { return vec![T::default(); n] };
    if layout.size() == 0 {
        return Vec::new();
    }
    // SAFETY: a non-zero layout; the memory is zeroed, a valid `T` pattern (`Pod`), and it is
    // handed to `Vec` with the global allocator and the layout `Vec<T>` uses for `n` elements.
    let mut v = unsafe {
        let p = std::alloc::alloc_zeroed(layout) as *mut T;
        if p.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Vec::from_raw_parts(p, n, n)
    };
    advise_huge_pages(&mut v);
    v
}

/// [`zeroed`] for f32 buffers built outside this module (the LM head's panels).
pub(crate) fn zeroed_f32(n: usize) -> Vec<f32> {
    zeroed(n)
}

#[cfg(target_os = "linux")]
fn advise_huge_pages<T>(v: &mut [T]) {
    const HUGE: usize = 2 << 20;
    let start = v.as_mut_ptr() as usize;
    let (lo, hi) = ((start + HUGE - 1) & !(HUGE - 1), (start + std::mem::size_of_val(v)) & !(HUGE - 1));
    if hi > lo {
        // SAFETY: advice on whole pages inside this allocation; it changes no contents.
        unsafe { libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE) };
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages<T>(_: &mut [T]) {}

/// Fills `v` from the file at `offset` (one positioned read, no staging copy).
fn read_at<T: Pod>(file: &File, offset: u64, v: &mut [T]) -> candle_core::Result<()> {
    #[cfg(target_endian = "big")]
    compile_error!("safetensors data is little-endian; this reader assumes a little-endian host");
    // SAFETY: `T` is a plain numeric type (every bit pattern valid), so its buffer may be
    // viewed as `size_of_val(v)` bytes and filled from the file.
    let bytes = unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut u8, std::mem::size_of_val(v)) };
    file.read_exact_at(bytes, offset).map_err(|e| candle_core::Error::Msg(format!("read of {} bytes at {offset}: {e}", bytes.len())))
}

/// `n` elements read at `offset` into a fresh vector, in parallel chunks.
fn read_vec<T: Pod>(file: &File, offset: u64, n: usize) -> candle_core::Result<Vec<T>> {
    let mut v: Vec<T> = zeroed(n);
    let size = std::mem::size_of::<T>();
    v.par_chunks_mut(CHUNK).enumerate().try_for_each(|(i, c)| read_at(file, offset + (i * CHUNK * size) as u64, c))?;
    Ok(v)
}

impl candle_nn::var_builder::SimpleBackend for Reader {
    fn get(&self, s: Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let found = self.tensors.get(name).map(|m| m.shape.clone());
        if let Some(found) = found.filter(|f| f.as_slice() != s.dims()) {
            return Err(candle_core::Error::UnexpectedShape { msg: format!("shape mismatch for {name}"), expected: s, got: found.into() }.bt());
        }
        self.get_unchecked(name, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.read(name, Some(dtype))?.to_device(dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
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
        return Err(Error::MissingTensor { name: full, expected: shape.dims().to_vec() });
    }
    let t = vb.get_unchecked_dtype(name, vb.dtype())?;
    if t.shape() != &shape {
        return Err(Error::ShapeMismatch { name: full, expected: shape.dims().to_vec(), found: t.dims().to_vec() });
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

/// Per tensor: dtype, shape and the absolute offset of its data.
type Header = Vec<(String, (String, Vec<usize>, u64))>;

/// Parse and check a safetensors header against the file size: every tensor's byte range must
/// match its dtype × shape and lie inside the data section.
fn read_header(path: &Path) -> Result<Header> {
    let err = |message: String| Error::Checkpoint { path: path.to_path_buf(), message };
    let io = |source| Error::Io { path: path.to_path_buf(), source };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let file_len = file.metadata().map_err(io)?.len();
    if file_len < 8 {
        return Err(err(format!("not a safetensors file: {file_len} bytes, shorter than the 8-byte header length")));
    }
    let mut len_bytes = [0u8; 8];
    file.read_exact(&mut len_bytes).map_err(io)?;
    let header_len = u64::from_le_bytes(len_bytes);
    if header_len > file_len - 8 || header_len > 100 * 1024 * 1024 {
        return Err(err(format!("corrupt or truncated safetensors file: header length {header_len} but the file has {file_len} bytes")));
    }
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header).map_err(io)?;
    let value: serde_json::Value = serde_json::from_slice(&header).map_err(|e| err(format!("corrupt safetensors header: {e}")))?;
    let entries = value.as_object().ok_or_else(|| err("corrupt safetensors header: not a JSON object".into()))?;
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
        let e: Entry = serde_json::from_value(entry.clone()).map_err(|e| err(format!("corrupt safetensors header entry `{name}`: {e}")))?;
        let size = dtype_size(&e.dtype).ok_or_else(|| err(format!("tensor `{name}`: unknown dtype `{}`", e.dtype)))?;
        let (begin, end) = e.data_offsets;
        let want = e.shape.iter().product::<usize>() as u64 * size as u64;
        if end < begin || end - begin != want {
            return Err(err(format!("corrupt safetensors header: tensor `{name}` ({} {:?}) needs {want} bytes but spans {begin}..{end}", e.dtype, e.shape)));
        }
        if end > data_len {
            return Err(err(format!("truncated safetensors file: tensor `{name}` ends at data byte {end} but the data section has {data_len} bytes")));
        }
        out.push((name.clone(), (e.dtype, e.shape, 8 + header_len + begin)));
    }
    Ok(out)
}
