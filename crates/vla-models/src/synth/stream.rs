//! Streamed checkpoints: the full-size sizes do not fit in memory twice (a 7B model is ~15 GB
//! in bf16), so their tensors are planned first ([`TensorSet::deferred`](super::TensorSet::deferred):
//! names, shapes, dtypes, distributions), grouped into shards, and each safetensors file is
//! written with its header from the plan and then one tensor at a time, drawn just before it
//! is written. The peak memory is one tensor (the 32064 × 4096 embedding: 263 MB in bf16).
//!
//! The draws are seeded per tensor and per chunk of [`CHUNK`] elements, so a tensor's values
//! depend on the seed and its place in the plan only, not on the thread count: the chunks are
//! drawn in parallel. Each value is `mean + std · z`, with `z` the standardized sum of four
//! 16-bit uniforms (Irwin–Hall, bounded at ±3.46; 3 ns a value against Box–Muller's ~25),
//! which is all random weights for timing and memory need. The small sizes keep
//! [`Rng`](crate::rng::Rng)'s Box–Muller stream, which fixtures and the PyTorch port share.

use std::io::Write;
use std::path::Path;

use candle_core::DType;
use rayon::prelude::*;
use serde_json::{json, Value};
use uaor::SplitMix64;

use crate::checkpoint::{write_json, INDEX_FILE};
use crate::{Error, Result};

/// Elements per independently seeded chunk.
pub const CHUNK: usize = 1 << 16;

/// One planned tensor: what [`draw`] makes of it.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
    pub mean: f32,
    pub std: f32,
    /// Its place in the plan (the order the tensors were asked for): with the seed, its stream.
    pub index: u64,
}

impl Spec {
    pub fn elements(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn bytes(&self) -> usize {
        self.elements() * self.dtype.size_in_bytes()
    }
}

/// One planned safetensors file: its name in the checkpoint directory and its tensors in the
/// order they are written.
#[derive(Clone, Debug, PartialEq)]
pub struct PlannedFile {
    pub name: String,
    pub tensors: Vec<Spec>,
}

impl PlannedFile {
    /// Bytes of tensor data (the file adds its header).
    pub fn bytes(&self) -> usize {
        self.tensors.iter().map(Spec::bytes).sum()
    }
}

/// `specs`, in order, as `model-0000i-of-0000n.safetensors` shards of at most `max_bytes` each
/// (a larger tensor gets a shard of its own).
pub fn shards(specs: Vec<Spec>, max_bytes: usize) -> Vec<PlannedFile> {
    let mut groups: Vec<Vec<Spec>> = Vec::new();
    let mut size = 0usize;
    for s in specs {
        let bytes = s.bytes();
        if groups.is_empty() || (size + bytes > max_bytes && size > 0) {
            groups.push(Vec::new());
            size = 0;
        }
        size += bytes;
        if let Some(last) = groups.last_mut() {
            last.push(s);
        }
    }
    let n = groups.len();
    groups.into_iter().enumerate().map(|(i, tensors)| PlannedFile { name: format!("model-{:05}-of-{n:05}.safetensors", i + 1), tensors }).collect()
}

/// The HF `model.safetensors.index.json` of `shards`.
pub fn index(shards: &[PlannedFile]) -> Value {
    let mut weight_map = serde_json::Map::new();
    for f in shards {
        for t in &f.tensors {
            weight_map.insert(t.name.clone(), Value::from(f.name.clone()));
        }
    }
    let total: usize = shards.iter().map(PlannedFile::bytes).sum();
    json!({"metadata": {"total_size": total}, "weight_map": weight_map})
}

fn dtype_name(dtype: DType) -> Result<&'static str> {
    match dtype {
        DType::BF16 => Ok("BF16"),
        DType::F16 => Ok("F16"),
        DType::F32 => Ok("F32"),
        other => Err(Error::Config(format!("synth: no streamed draws in {other:?}"))),
    }
}

/// The safetensors header of `file` (offsets in write order), padded with spaces to a multiple
/// of 8 bytes as the safetensors library writes it.
fn header(file: &PlannedFile) -> Result<Vec<u8>> {
    let mut map = serde_json::Map::new();
    map.insert("__metadata__".into(), json!({"format": "pt"}));
    let mut offset = 0usize;
    for t in &file.tensors {
        let end = offset + t.bytes();
        map.insert(t.name.clone(), json!({"dtype": dtype_name(t.dtype)?, "shape": t.shape, "data_offsets": [offset, end]}));
        offset = end;
    }
    let mut bytes = serde_json::to_vec(&Value::Object(map)).map_err(|e| Error::Config(format!("synth: header of {}: {e}", file.name)))?;
    bytes.resize(bytes.len().div_ceil(8) * 8, b' ');
    Ok(bytes)
}

/// Writes `file` into `dir`: the header, then each tensor drawn (from `seed`) and written in
/// turn, so only one tensor is in memory.
pub fn write_file(dir: &Path, file: &PlannedFile, seed: u64) -> Result<()> {
    let path = dir.join(&file.name);
    let io = |source| Error::Io { path: path.clone(), source };
    let mut out = std::io::BufWriter::with_capacity(8 << 20, std::fs::File::create(&path).map_err(io)?);
    let head = header(file)?;
    out.write_all(&(head.len() as u64).to_le_bytes()).map_err(io)?;
    out.write_all(&head).map_err(io)?;
    for t in &file.tensors {
        out.write_all(&draw(t, seed)?).map_err(io)?;
    }
    out.into_inner().map_err(|e| io(e.into_error()))?.sync_all().map_err(io)
}

/// Writes every file of the plan, then the index of `shards`.
pub fn write_all(dir: &Path, shards: &[PlannedFile], others: &[PlannedFile], seed: u64) -> Result<()> {
    for f in shards.iter().chain(others) {
        write_file(dir, f, seed)?;
    }
    write_json(&dir.join(INDEX_FILE), &index(shards))
}

/// The seed of chunk `chunk` of tensor `index`: SplitMix64 outputs, so that neighbouring
/// indices and chunks get unrelated streams.
fn chunk_seed(seed: u64, index: u64, chunk: u64) -> u64 {
    let a = SplitMix64::new(seed ^ 0x0FF7_5EED_7B00_0000).next_u64();
    let b = SplitMix64::new(a ^ index.wrapping_mul(0xD6E8_FEB8_6659_FD93)).next_u64();
    SplitMix64::new(b ^ chunk.wrapping_mul(0x9E37_79B9_7F4A_7C15)).next_u64()
}

/// A standard deviate from one 64-bit draw: the sum of its four 16-bit quarters, centered and
/// scaled to unit variance.
fn deviate(u: u64) -> f32 {
    const MEAN: f32 = 2.0 * 65535.0;
    // The sum's variance is 4 · (65536² − 1) / 12.
    const SCALE: f32 = 1.732_050_8 / 65536.0;
    let sum = (u & 0xFFFF) + ((u >> 16) & 0xFFFF) + ((u >> 32) & 0xFFFF) + (u >> 48);
    (sum as f32 - MEAN) * SCALE
}

/// `spec`'s values as the little-endian bytes of its dtype, drawn chunk by chunk in parallel.
pub fn draw(spec: &Spec, seed: u64) -> Result<Vec<u8>> {
    let elem = spec.dtype.size_in_bytes();
    let dtype = spec.dtype;
    dtype_name(dtype)?;
    let mut buf = vec![0u8; spec.bytes()];
    buf.par_chunks_mut(CHUNK * elem).enumerate().for_each(|(c, out)| {
        let mut rng = SplitMix64::new(chunk_seed(seed, spec.index, c as u64));
        for v in out.chunks_exact_mut(elem) {
            let x = spec.mean + spec.std * deviate(rng.next_u64());
            match dtype {
                DType::BF16 => v.copy_from_slice(&half::bf16::from_f32(x).to_bits().to_le_bytes()),
                DType::F16 => v.copy_from_slice(&half::f16::from_f32(x).to_bits().to_le_bytes()),
                _ => v.copy_from_slice(&x.to_le_bytes()),
            }
        }
    });
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(name: &str, n: usize, dtype: DType, index: u64) -> Spec {
        Spec { name: name.into(), shape: vec![n], dtype, mean: 0.5, std: 2.0, index }
    }

    #[test]
    fn draws_are_seeded_and_thread_independent_with_the_asked_moments() -> Result<()> {
        let s = spec("w", 3 * CHUNK + 17, DType::F32, 3);
        let a = draw(&s, 9)?;
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().map_err(|e| Error::Config(e.to_string()))?;
        assert_eq!(one.install(|| draw(&s, 9))?, a);
        assert_ne!(draw(&s, 10)?, a);
        assert_ne!(draw(&Spec { index: 4, ..s.clone() }, 9)?, a);
        let v: Vec<f32> = a.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64;
        assert!((mean - 0.5).abs() < 0.02 && (var.sqrt() - 2.0).abs() < 0.02, "mean {mean} std {}", var.sqrt());
        // bf16 draws are the f32 ones rounded.
        let b = draw(&Spec { dtype: DType::BF16, ..s }, 9)?;
        let want: Vec<u8> = v.iter().flat_map(|&x| half::bf16::from_f32(x).to_bits().to_le_bytes()).collect();
        assert_eq!(b, want);
        Ok(())
    }

    #[test]
    fn shards_keep_order_and_limit_and_the_file_reads_back() -> Result<()> {
        let specs = vec![spec("a", 4, DType::F32, 0), spec("b", 4, DType::BF16, 1), spec("c", 9, DType::F32, 2), spec("d", 1, DType::F32, 3)];
        let files = shards(specs, 24);
        let names: Vec<Vec<&str>> = files.iter().map(|f| f.tensors.iter().map(|t| t.name.as_str()).collect()).collect();
        assert_eq!(names, vec![vec!["a", "b"], vec!["c"], vec!["d"]]);
        assert_eq!(files[2].name, "model-00003-of-00003.safetensors");
        let idx = index(&files);
        assert_eq!(idx["metadata"]["total_size"], json!(16 + 8 + 36 + 4));
        assert_eq!(idx["weight_map"]["c"], json!("model-00002-of-00003.safetensors"));

        let dir = std::env::temp_dir().join(format!("vla-stream-{}-{:x}", std::process::id(), crate::rng::random_seed()));
        super::super::create_dir(&dir)?;
        write_all(&dir, &files, &[], 5)?;
        let w = crate::checkpoint::Weights::open(&dir)?;
        assert_eq!(w.keys().collect::<Vec<_>>(), ["a", "b", "c", "d"]);
        let tensors = candle_core::safetensors::load(dir.join(&files[0].name), &candle_core::Device::Cpu)?;
        let b = tensors.get("b").map(|t| t.to_dtype(DType::F32).and_then(|t| t.to_vec1::<f32>()));
        let want: Vec<f32> = draw(&files[0].tensors[1], 5)?.chunks_exact(2).map(|c| half::bf16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32()).collect();
        assert_eq!(b.transpose()?, Some(want));
        std::fs::remove_dir_all(&dir).map_err(|source| Error::Io { path: dir.clone(), source })?;
        Ok(())
    }
}
