//! Writing checkpoints: the converted (safetensors) form of a torch `.pt` checkpoint, and the
//! sharded safetensors + HF index layout both it and `synth` write.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde_json::Value;

use super::torch::{find_single_file, TorchArchive};
use super::weights::INDEX_FILE;
use crate::{Error, Result};

/// Where a family keeps its inference tensors in a `torch.save` checkpoint: the one `*.pt`
/// in `dir`, the nested state dicts `root.<component>.*` (CogACT: `checkpoints/`, `model`,
/// its four components).
#[derive(Clone, Copy, Debug)]
pub struct TorchLayout {
    pub dir: &'static str,
    pub root: &'static str,
    /// The components inference reads (others, e.g. an EMA copy, are left out).
    pub components: &'static [&'static str],
}

/// Pretty JSON to `path`.
pub fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|source| Error::Json { path: path.into(), source })?;
    std::fs::write(path, text).map_err(|source| Error::Io { path: path.into(), source })
}

/// Writes `model-0000i-of-0000n.safetensors` shards one at a time (so only one shard's tensors
/// need be in memory), then the HF index naming each tensor's shard.
pub struct ShardWriter {
    dir: PathBuf,
    count: usize,
    paths: Vec<PathBuf>,
    weight_map: serde_json::Map<String, Value>,
    total: usize,
}

impl ShardWriter {
    /// `count` shards into `dir`, which must exist.
    pub fn new(dir: &Path, count: usize) -> Self {
        Self { dir: dir.into(), count, paths: Vec::with_capacity(count), weight_map: serde_json::Map::new(), total: 0 }
    }

    /// Writes the next shard; its names enter the index sorted, so the index does not depend
    /// on the map's order.
    pub fn write(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let name = format!("model-{:05}-of-{:05}.safetensors", self.paths.len() + 1, self.count);
        let path = self.dir.join(&name);
        candle_core::safetensors::save(tensors, &path)?;
        let mut keys: Vec<&String> = tensors.keys().collect();
        keys.sort();
        self.weight_map.extend(keys.into_iter().map(|k| (k.clone(), Value::from(name.clone()))));
        self.total += tensors.values().map(|t| t.elem_count() * t.dtype().size_in_bytes()).sum::<usize>();
        self.paths.push(path);
        Ok(())
    }

    /// Writes the index; returns the shard paths.
    pub fn finish(self) -> Result<Vec<PathBuf>> {
        if self.paths.len() != self.count {
            return Err(Error::Checkpoint { path: self.dir, message: format!("{} of {} shards written", self.paths.len(), self.count) });
        }
        let index = serde_json::json!({"metadata": {"total_size": self.total}, "weight_map": self.weight_map});
        write_json(&self.dir.join(INDEX_FILE), &index)?;
        Ok(self.paths)
    }
}

/// Writes the converted form of `dir`'s `.pt` checkpoint (as `layout` places it) into
/// `out_dir`: the tensors of the inference components, named `<component>.<name>`, in their
/// stored dtypes, as shards of at most `max_shard_bytes` plus the HF index, with
/// `config.json`, the statistics and tokenizer files copied when `out_dir` is another
/// directory. A loader that reads the same names (CogACT's) prefers it over the `.pt` once
/// present. Returns the shard paths.
pub fn convert_checkpoint(dir: &Path, out_dir: &Path, layout: &TorchLayout, max_shard_bytes: usize) -> Result<Vec<PathBuf>> {
    let pt = find_single_file(dir.join(layout.dir), "pt")?;
    let archive = TorchArchive::open(&pt)?;
    let root = format!("{}.", layout.root);
    let keys: Vec<(String, usize)> = archive
        .tensor_infos()
        .iter()
        .filter_map(|(k, info)| {
            let name = k.strip_prefix(&root)?;
            let keep = layout.components.iter().any(|c| name.starts_with(&format!("{c}.")));
            keep.then(|| (name.to_string(), info.shape.iter().product::<usize>() * info.dtype.size_in_bytes()))
        })
        .collect();
    let shards = plan_shards(&keys, max_shard_bytes);
    std::fs::create_dir_all(out_dir).map_err(|source| Error::Io { path: out_dir.into(), source })?;
    let mut writer = ShardWriter::new(out_dir, shards.len());
    for shard in &shards {
        let tensors = shard.iter().map(|k| Ok((k.clone(), archive.get(&format!("{root}{k}"), &Device::Cpu)?))).collect::<Result<HashMap<_, _>>>()?;
        writer.write(&tensors)?;
    }
    let paths = writer.finish()?;
    copy_metadata(dir, out_dir)?;
    Ok(paths)
}

/// Makes a separate output directory loadable on its own (config, statistics, tokenizer).
fn copy_metadata(dir: &Path, out_dir: &Path) -> Result<()> {
    let same = dir.canonicalize().ok().zip(out_dir.canonicalize().ok()).is_some_and(|(a, b)| a == b);
    if same {
        return Ok(());
    }
    for f in ["config.json", "dataset_statistics.json", "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json"] {
        let src = dir.join(f);
        if src.is_file() {
            std::fs::copy(&src, out_dir.join(f)).map_err(|source| Error::Io { path: src.clone(), source })?;
        }
    }
    Ok(())
}

/// Consecutive keys grouped so that each shard stays under `max_bytes` (a larger tensor gets
/// its own shard).
fn plan_shards(keys: &[(String, usize)], max_bytes: usize) -> Vec<Vec<String>> {
    let mut shards: Vec<Vec<String>> = Vec::new();
    let mut size = 0usize;
    for (k, bytes) in keys {
        if shards.is_empty() || (size + bytes > max_bytes && size > 0) {
            shards.push(Vec::new());
            size = 0;
        }
        if let Some(last) = shards.last_mut() {
            last.push(k.clone());
        }
        size += bytes;
    }
    shards
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_respect_the_limit() {
        let keys: Vec<(String, usize)> = [("a", 4), ("b", 4), ("c", 9), ("d", 1)].iter().map(|(k, b)| (k.to_string(), *b)).collect();
        assert_eq!(plan_shards(&keys, 8), vec![vec!["a", "b"], vec!["c"], vec!["d"]]);
    }
}
