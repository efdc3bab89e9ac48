//! PyTorch zip-pickle files (`torch.save`, format of torch ≥ 1.6): flat state dicts
//! (OpenVLA-OFT heads, keys under `module.`) and nested ones (CogACT: `model` → component →
//! tensor name).
//!
//! candle's `pickle::read_all` / `PthTensors` only see tensors that are direct values of the
//! top-level dict (or of one named entry) and return nothing for deeper nesting; they also refuse
//! non-contiguous views. This module keeps candle's unpickler ([`Stack`]) and its tensor-record
//! decoding ([`Object::into_tensor_info`]), walks the whole object tree to flat `a.b.c` names,
//! and reads the storages straight from the memory-mapped archive (torch stores them
//! uncompressed), strided views included.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Tensor};

use super::strict::WeightUse;
use super::weights::Weights;
use crate::{Error, Result};

/// Where one tensor of a torch archive lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TorchTensorInfo {
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// In elements.
    pub strides: Vec<usize>,
    /// Offset into the storage, in elements.
    pub storage_offset: usize,
    /// The storage's zip entry, e.g. `archive/data/3`.
    pub storage: String,
}

#[derive(Debug, Clone, Copy)]
struct Entry {
    start: usize,
    size: usize,
}

/// An opened `torch.save` archive: tensor records walked out of `data.pkl` (all nesting
/// flattened with `.`), storages read lazily from the mmapped file.
pub struct TorchArchive {
    path: PathBuf,
    mmap: memmap2::Mmap,
    entries: HashMap<String, Entry>,
    tensors: BTreeMap<String, TorchTensorInfo>,
    skipped: BTreeMap<String, String>,
}

impl std::fmt::Debug for TorchArchive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TorchArchive").field("path", &self.path).field("tensors", &self.tensors.len()).field("skipped", &self.skipped).finish()
    }
}

impl TorchArchive {
    /// Open and index a `.pt` file. A file that is not a zip archive, is truncated, or whose
    /// pickle cannot be read → [`Error::Checkpoint`] naming it.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let err = |message: String| Error::Checkpoint { path: path.clone(), message };
        let file = std::fs::File::open(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        // SAFETY: mapped read-only; the file must not be modified while the archive is open
        // (the same contract as every mmapped checkpoint loader).
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| Error::Io { path: path.clone(), source })?;
        let mut zip = zip::ZipArchive::new(std::io::Cursor::new(&mmap[..])).map_err(|e| {
            err(format!(
                "not a readable PyTorch zip archive (torch.save format of torch >= 1.6; \
                 corrupt or truncated?): {e}"
            ))
        })?;
        let mut entries = HashMap::with_capacity(zip.len());
        for i in 0..zip.len() {
            let f = zip.by_index(i).map_err(|e| err(format!("corrupt zip entry #{i}: {e}")))?;
            let name = f.name().map_err(|e| err(format!("zip entry #{i}: {e}")))?.into_owned();
            if f.compression() != zip::CompressionMethod::Stored {
                return Err(err(format!("zip entry `{name}` is compressed ({:?}); torch.save writes stored entries", f.compression())));
            }
            let start = f.data_start().ok_or_else(|| err(format!("zip entry `{name}`: no data offset")))?;
            let (start, size) = (start as usize, f.size() as usize);
            if start.checked_add(size).is_none_or(|end| end > mmap.len()) {
                return Err(err(format!("truncated archive: entry `{name}` needs bytes {start}..{} of {}", start.saturating_add(size), mmap.len())));
            }
            entries.insert(name, Entry { start, size });
        }
        drop(zip);

        let mut pickles: Vec<&String> = entries.keys().filter(|n| n.ends_with("data.pkl")).collect();
        pickles.sort();
        let pkl = match pickles.as_slice() {
            [one] => (*one).clone(),
            [] => return Err(err("no `data.pkl` in the archive: not a torch.save file".into())),
            many => return Err(err(format!("several pickles in the archive: {many:?}"))),
        };
        let archive_dir = pkl.strip_suffix("data.pkl").unwrap_or_default().to_string();
        if let Some(e) = entries.get(&format!("{archive_dir}byteorder")) {
            let order = &mmap[e.start..e.start + e.size];
            if order != b"little" {
                return Err(err(format!("byte order `{}` is not supported (little-endian only)", String::from_utf8_lossy(order))));
            }
        }
        let e = entries[&pkl];
        let mut reader = std::io::Cursor::new(&mmap[e.start..e.start + e.size]);
        let mut stack = Stack::empty();
        stack.read_loop(&mut reader).map_err(|e| err(format!("cannot unpickle `{pkl}`: {e}")))?;
        let root = stack.finalize().map_err(|e| err(format!("cannot unpickle `{pkl}`: {e}")))?;

        // candle's tensor records name their storage `<dir>/<key>` with dir = `<archive>/data`.
        let data_dir = PathBuf::from(format!("{archive_dir}data"));
        let mut walker = Walker { data_dir: &data_dir, tensors: BTreeMap::new(), skipped: BTreeMap::new(), duplicate: None };
        walker.walk(root, String::new());
        if let Some(name) = walker.duplicate {
            return Err(err(format!("tensor name `{name}` occurs twice after flattening")));
        }
        for (name, why) in &walker.skipped {
            tracing::warn!(file = %path.display(), tensor = %name, %why, "skipping tensor");
        }
        Ok(Self { path, mmap, entries, tensors: walker.tensors, skipped: walker.skipped })
    }

    /// The archive's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// All tensor names (flattened, sorted).
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The tensor records.
    pub fn tensor_infos(&self) -> &BTreeMap<String, TorchTensorInfo> {
        &self.tensors
    }

    /// Tensors found but not readable (unsupported storage type, ...), with the reason.
    pub fn skipped(&self) -> &BTreeMap<String, String> {
        &self.skipped
    }

    /// Whether any tensor name starts with `prefix`.
    pub fn has_prefix(&self, prefix: &str) -> bool {
        self.tensors.range(prefix.to_string()..).next().is_some_and(|(k, _)| k.starts_with(prefix))
    }

    /// Read one tensor onto `device`, in its stored dtype.
    pub fn get(&self, name: &str, device: &Device) -> Result<Tensor> {
        let info = self.tensors.get(name).ok_or_else(|| match self.skipped.get(name) {
            Some(why) => Error::Checkpoint { path: self.path.clone(), message: format!("tensor `{name}` cannot be read: {why}") },
            None => Error::MissingTensor { name: name.to_string(), expected: vec![] },
        })?;
        let err = |message: String| Error::Checkpoint { path: self.path.clone(), message: format!("tensor `{name}`: {message}") };
        let entry = self.entries.get(&info.storage).ok_or_else(|| err(format!("storage `{}` is missing from the archive", info.storage)))?;
        let storage = &self.mmap[entry.start..entry.start + entry.size];
        let esz = info.dtype.size_in_bytes();
        let numel: usize = info.shape.iter().product();
        if numel == 0 {
            return Ok(Tensor::zeros(info.shape.as_slice(), info.dtype, device)?);
        }
        // Last element's offset, in elements, must lie inside the storage.
        let last = info.storage_offset + info.shape.iter().zip(&info.strides).map(|(d, s)| (d - 1) * s).sum::<usize>();
        if (last + 1) * esz > storage.len() {
            return Err(err(format!("needs {} bytes of storage `{}`, which has {}", (last + 1) * esz, info.storage, storage.len())));
        }
        let start = info.storage_offset * esz;
        if is_row_major(&info.shape, &info.strides) {
            let bytes = &storage[start..start + numel * esz];
            return Ok(Tensor::from_raw_buffer(bytes, info.dtype, &info.shape, device)?);
        }
        // Strided view (transpose, column, ...): gather element by element.
        let mut out = Vec::with_capacity(numel * esz);
        let mut index = vec![0usize; info.shape.len()];
        for _ in 0..numel {
            let off: usize = info.storage_offset + index.iter().zip(&info.strides).map(|(i, s)| i * s).sum::<usize>();
            out.extend_from_slice(&storage[off * esz..(off + 1) * esz]);
            for d in (0..index.len()).rev() {
                index[d] += 1;
                if index[d] < info.shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        Ok(Tensor::from_raw_buffer(&out, info.dtype, &info.shape, device)?)
    }

    /// Read every tensor whose name satisfies `keep`.
    pub fn load_where(&self, device: &Device, mut keep: impl FnMut(&str) -> bool) -> Result<HashMap<String, Tensor>> {
        self.keys().filter(|k| keep(k)).map(|k| Ok((k.to_string(), self.get(k, device)?))).collect()
    }

    /// Read every tensor.
    pub fn load_all(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        self.load_where(device, |_| true)
    }

    /// The distinct first components of the tensor names (for messages).
    fn top_level(&self) -> Vec<String> {
        let mut tops: Vec<String> = self.keys().map(|k| k.split('.').next().unwrap_or(k).to_string()).collect();
        tops.dedup();
        tops
    }
}

fn is_row_major(shape: &[usize], strides: &[usize]) -> bool {
    let mut expected = 1;
    for (d, s) in shape.iter().zip(strides).rev() {
        if *d != 1 && *s != expected {
            return false;
        }
        expected *= d;
    }
    true
}

struct Walker<'a> {
    data_dir: &'a Path,
    tensors: BTreeMap<String, TorchTensorInfo>,
    skipped: BTreeMap<String, String>,
    duplicate: Option<String>,
}

impl Walker<'_> {
    fn walk(&mut self, obj: Object, name: String) {
        match obj {
            Object::Dict(items) => {
                for (key, value) in items {
                    let key = match key {
                        Object::Unicode(s) => s,
                        Object::Int(i) => i.to_string(),
                        Object::Long(i) => i.to_string(),
                        _ => continue,
                    };
                    let full = if name.is_empty() { key } else { format!("{name}.{key}") };
                    self.walk(value, full);
                }
            }
            // A dict rebuilt with a non-dict state: the items are still in the dict.
            Object::Build { callable, .. } if matches!(*callable, Object::Dict(_)) => self.walk(*callable, name),
            // Only reduce records can be tensors; everything else (ints, strings, lists, the
            // `_metadata` version dicts' leaves) is not a tensor and is ignored.
            obj @ Object::Reduce { .. } if !name.is_empty() => {
                match obj.into_tensor_info(Object::Unicode(name.clone()), self.data_dir) {
                    Ok(Some(ti)) => {
                        let esz = ti.dtype.size_in_bytes();
                        let info = TorchTensorInfo {
                            dtype: ti.dtype,
                            shape: ti.layout.dims().to_vec(),
                            strides: ti.layout.stride().to_vec(),
                            // candle's record keeps the offset in bytes (offset × element size).
                            storage_offset: ti.layout.start_offset() / esz,
                            storage: ti.path,
                        };
                        if self.tensors.insert(name.clone(), info).is_some() {
                            self.duplicate.get_or_insert(name);
                        }
                    }
                    Ok(None) => {}
                    Err(e) => {
                        let why = e.to_string();
                        let why = if why.chars().count() > 200 { why.chars().take(200).chain(['…']).collect() } else { why };
                        self.skipped.insert(name, why);
                    }
                }
            }
            _ => {}
        }
    }
}

/// A [`VarBuilder`](candle_nn::VarBuilder) backend reading tensors lazily from an archive,
/// named relative to `root` (e.g. CogACT's `model`): only the tensors a module asks for are
/// ever read, so unused components (`ema_diffusion`) and blocks cost nothing.
struct ArchiveBackend {
    archive: TorchArchive,
    prefix: String,
}

impl ArchiveBackend {
    fn load(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let full = format!("{}{name}", self.prefix);
        let t = self.archive.get(&full, &Device::Cpu).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        t.to_dtype(dtype)?.to_device(dev)
    }
}

impl candle_nn::var_builder::SimpleBackend for ArchiveBackend {
    fn get(&self, s: candle_core::Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.load(name, dtype, dev)?;
        if t.shape() != &s {
            return Err(candle_core::Error::UnexpectedShape { msg: format!("shape mismatch for {name}"), expected: s, got: t.shape().clone() }.bt());
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.archive.tensors.contains_key(&format!("{}{name}", self.prefix))
    }
}

impl TorchArchive {
    /// A var builder over the tensors under `root` (`None` = all), read on demand, and the
    /// [`WeightUse`] of those tensors (named relative to `root`) for the strict-weights check.
    pub fn into_var_builder(self, root: Option<&str>, dtype: DType, device: &Device) -> Result<(candle_nn::VarBuilder<'static>, WeightUse)> {
        let prefix = root.map(|r| format!("{r}.")).unwrap_or_default();
        if !prefix.is_empty() && !self.has_prefix(&prefix) {
            return Err(Error::Checkpoint {
                path: self.path.clone(),
                message: format!("no tensors under `{}`; top-level entries with tensors: {:?}", &prefix[..prefix.len() - 1], self.top_level()),
            });
        }
        let names = self.keys().filter_map(|k| k.strip_prefix(&prefix)).map(str::to_string).collect();
        let path = self.path.clone();
        Ok(WeightUse::logged(ArchiveBackend { archive: self, prefix }, names, &path, dtype, device))
    }
}

/// Read a torch archive's tensors with nested dicts flattened to dotted names. With
/// `root = Some("model")` only the tensors under the top-level `model` entry, named relative to
/// it (CogACT: `llm_backbone.llm.model.layers.0...`, `projector.0.weight`, ...). CPU tensors in
/// their stored dtypes.
pub fn read_nested_state_dict(path: impl AsRef<Path>, root: Option<&str>) -> Result<HashMap<String, Tensor>> {
    let archive = TorchArchive::open(path.as_ref())?;
    let Some(root) = root else {
        return archive.load_all(&Device::Cpu);
    };
    let prefix = format!("{root}.");
    if !archive.has_prefix(&prefix) {
        return Err(Error::Checkpoint {
            path: path.as_ref().to_path_buf(),
            message: format!("no tensors under `{root}`; top-level entries with tensors: {:?}", archive.top_level()),
        });
    }
    let all = archive.load_where(&Device::Cpu, |k| k.starts_with(&prefix))?;
    Ok(all.into_iter().map(|(k, v)| (k[prefix.len()..].to_string(), v)).collect())
}

/// A flat state dict from a `.pt` (torch zip-pickle) or `.safetensors` file, with a leading
/// `module.` (DDP wrapper) stripped from every key. CPU tensors in their stored dtypes.
pub fn load_state_dict(path: impl AsRef<Path>) -> Result<HashMap<String, Tensor>> {
    let path = path.as_ref();
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    let tensors = if is_safetensors {
        let dir = path.parent().unwrap_or(Path::new("."));
        Weights::from_files(dir, vec![path.to_path_buf()])?.load_all_stored(&Device::Cpu)?
    } else {
        TorchArchive::open(path)?.load_all(&Device::Cpu)?
    };
    if tensors.is_empty() {
        return Err(Error::Checkpoint { path: path.to_path_buf(), message: "contains no tensors (not a state dict?)".into() });
    }
    strip_prefix(tensors, "module.")
        .map_err(|name| Error::Checkpoint { path: path.to_path_buf(), message: format!("both `module.{name}` and `{name}` present") })
}

/// Remove `prefix` from every key that starts with it; `Err(name)` when that makes two keys equal.
pub fn strip_prefix(tensors: HashMap<String, Tensor>, prefix: &str) -> std::result::Result<HashMap<String, Tensor>, String> {
    let mut out = HashMap::with_capacity(tensors.len());
    for (k, v) in tensors {
        let k = k.strip_prefix(prefix).map(str::to_string).unwrap_or(k);
        if out.contains_key(&k) {
            return Err(k);
        }
        out.insert(k, v);
    }
    Ok(out)
}

/// An OpenVLA-OFT component file found by [`find_oft_head`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeadFile {
    pub path: PathBuf,
    pub step: u64,
}

/// Find `<stem>--<step>_checkpoint.pt` (or `.safetensors`) in `dir`, e.g. `stem` =
/// `action_head` or `proprio_projector`. Several steps → the largest (logged); at equal steps a
/// `.safetensors` file is preferred.
pub fn find_oft_head(dir: impl AsRef<Path>, stem: &str) -> Result<HeadFile> {
    let dir = dir.as_ref();
    let start = format!("{stem}--");
    let mut found: Vec<(u64, bool, PathBuf)> = Vec::new();
    let read = std::fs::read_dir(dir).map_err(|source| Error::Io { path: dir.to_path_buf(), source })?;
    for entry in read.filter_map(|e| e.ok()) {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix(&start) else {
            continue;
        };
        let (step, safetensors) = if let Some(s) = rest.strip_suffix("_checkpoint.safetensors") {
            (s, true)
        } else if let Some(s) = rest.strip_suffix("_checkpoint.pt") {
            (s, false)
        } else {
            continue;
        };
        if let Ok(step) = step.parse::<u64>() {
            found.push((step, safetensors, contained(dir, entry.path())?));
        }
    }
    found.sort();
    let Some((step, _, path)) = found.last().cloned() else {
        return Err(Error::Checkpoint { path: dir.to_path_buf(), message: format!("no `{stem}--<step>_checkpoint.pt` (or `.safetensors`) file") });
    };
    let mut steps: Vec<u64> = found.iter().map(|f| f.0).collect();
    steps.dedup();
    if steps.len() > 1 {
        tracing::info!(
            component = stem,
            ?steps,
            chosen = step,
            file = %path.display(),
            "several checkpoint steps found; using the largest"
        );
    }
    Ok(HeadFile { path, step })
}

/// `path`, a file found in checkpoint folder `dir`, unless a symlink leads it out of the folder.
fn contained(dir: &Path, path: PathBuf) -> Result<PathBuf> {
    if crate::checkpoint::weights::resolves_inside(dir, &path) {
        return Ok(path);
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Err(Error::Checkpoint { path: dir.to_path_buf(), message: format!("`{name}` is a symlink leading out of the checkpoint directory") })
}

/// The one file with extension `ext` in `dir` (CogACT: `checkpoints/*.pt`); none or several →
/// [`Error::Checkpoint`] listing what was found.
pub fn find_single_file(dir: impl AsRef<Path>, ext: &str) -> Result<PathBuf> {
    let dir = dir.as_ref();
    let read = std::fs::read_dir(dir).map_err(|source| Error::Io { path: dir.to_path_buf(), source })?;
    let mut found: Vec<PathBuf> = read
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == ext))
        .map(|p| contained(dir, p))
        .collect::<Result<_>>()?;
    found.sort();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(Error::Checkpoint { path: dir.to_path_buf(), message: format!("no `*.{ext}` file") }),
        _ => Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            message: format!(
                "several `*.{ext}` files, expected exactly one: {:?}",
                found.iter().filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned())).collect::<Vec<_>>()
            ),
        }),
    }
}
