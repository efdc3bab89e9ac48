//! Seeded random checkpoints in each family's official layout, for tests, demos and
//! benchmarks (no download). Sizes travel in the config fields of
//! `shared/spec/checkpoint-extensions.md`, so the ordinary loaders read them back.

pub mod cogact;
pub mod llama;
pub mod llava_vla;
pub mod openvla_oft;
pub mod pi0;
pub mod stream;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};

use crate::checkpoint::{write_json, ShardWriter};
use crate::rng::Rng;
use crate::{Error, Result};

/// Named preset sizes (`--size`: `tiny`, `bench`, `7b-width`, `7b`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Size {
    /// Seconds to load and run on a CPU; for tests and the demo server.
    Tiny,
    /// The benchmark size (decoder: 8 layers, d 1024, vocab 32064).
    Bench,
    /// Llama-2-7B's layer width on 2 layers (d 4096, 32 heads, MLP 11008) with the bench
    /// ViTs: where a 7B model's time goes, at a size this machine can hold (`synth llama`,
    /// `openvla-oft` and `cogact` only).
    Width7b,
    /// Every layer at the real shapes (OpenVLA-OFT only: DINOv2-L, SigLIP So400M, Llama-2-7B,
    /// the OFT heads), ~15 GB in bf16, generated and written one tensor at a time
    /// ([`stream`]), so that synthesizing it needs no more than a tensor's memory.
    Full7b,
}

/// The error of a family that has no `7b-width` checkpoint.
pub(crate) fn width_7b_unsupported() -> Error {
    Error::Config("size `7b-width` exists for llama, openvla-oft and cogact only".into())
}

/// The error of a family that has no full-size `7b` checkpoint.
pub(crate) fn full_7b_unsupported() -> Error {
    Error::Config("size `7b` exists for openvla-oft only".into())
}

impl std::str::FromStr for Size {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "tiny" => Ok(Size::Tiny),
            "bench" => Ok(Size::Bench),
            "7b-width" => Ok(Size::Width7b),
            "7b" => Ok(Size::Full7b),
            other => Err(Error::Config(format!("size `{other}` is not one of tiny, bench, 7b-width, 7b"))),
        }
    }
}

/// Collects named tensors as they are generated, or (deferred, [`TensorSet::deferred`]) only
/// what each would be: the plan a streamed checkpoint is written from.
pub struct TensorSet {
    pub rng: Rng,
    pub tensors: Vec<(String, Tensor)>,
    dtype: DType,
    /// Deferred: the tensors' specs, in the order they were asked for.
    specs: Option<Vec<stream::Spec>>,
}

impl TensorSet {
    pub fn new(seed: u64, dtype: DType) -> Self {
        Self { rng: Rng::new(seed), tensors: Vec::new(), dtype, specs: None }
    }

    /// Records each tensor's name, shape, dtype and distribution instead of drawing it (nothing
    /// is allocated); [`stream`] draws and writes them later, one at a time.
    pub fn deferred(dtype: DType) -> Self {
        Self { rng: Rng::new(0), tensors: Vec::new(), dtype, specs: Some(Vec::new()) }
    }

    pub fn normal(&mut self, name: impl Into<String>, shape: &[usize], mean: f32, std: f32) -> Result<()> {
        if let Some(specs) = self.specs.as_mut() {
            let index = specs.len() as u64;
            specs.push(stream::Spec { name: name.into(), shape: shape.to_vec(), dtype: self.dtype, mean, std, index });
            return Ok(());
        }
        let n = shape.iter().product();
        let t = Tensor::from_vec(self.rng.normal(n, mean, std), shape, &Device::Cpu)?.to_dtype(self.dtype)?;
        self.tensors.push((name.into(), t));
        Ok(())
    }

    /// A Linear `[out, in]` with 1/√in weights, and a small bias when asked.
    pub fn linear(&mut self, name: &str, inp: usize, out: usize, bias: bool) -> Result<()> {
        self.normal(format!("{name}.weight"), &[out, inp], 0.0, 1.0 / (inp as f32).sqrt())?;
        if bias {
            self.normal(format!("{name}.bias"), &[out], 0.0, 0.02)?;
        }
        Ok(())
    }

    /// A LayerNorm (`bias`) or RMSNorm weight near its identity.
    /// One HF decoder layer under `prefix` (`…layers.N.`): input norm, q/k/v/o attention,
    /// post-attention norm, gated MLP — the Llama/Qwen2/Gemma layout the generic decoder reads.
    pub fn decoder_layer(&mut self, prefix: &str, s: &LayerShape) -> Result<()> {
        let (d, q, kv) = (s.width, s.q_width, s.kv_width);
        self.norm(&format!("{prefix}input_layernorm"), d, s.norm_mean, false)?;
        self.linear(&format!("{prefix}self_attn.q_proj"), d, q, s.qkv_bias)?;
        self.linear(&format!("{prefix}self_attn.k_proj"), d, kv, s.qkv_bias)?;
        self.linear(&format!("{prefix}self_attn.v_proj"), d, kv, s.qkv_bias)?;
        self.linear(&format!("{prefix}self_attn.o_proj"), q, d, false)?;
        self.norm(&format!("{prefix}post_attention_layernorm"), d, s.norm_mean, false)?;
        self.linear(&format!("{prefix}mlp.gate_proj"), d, s.mlp, false)?;
        self.linear(&format!("{prefix}mlp.up_proj"), d, s.mlp, false)?;
        self.linear(&format!("{prefix}mlp.down_proj"), s.mlp, d, false)
    }

    pub fn norm(&mut self, name: &str, size: usize, mean: f32, bias: bool) -> Result<()> {
        self.normal(format!("{name}.weight"), &[size], mean, 0.1)?;
        if bias {
            self.normal(format!("{name}.bias"), &[size], 0.0, 0.02)?;
        }
        Ok(())
    }

    /// Deferred: the specs whose names start with `prefix`, in order (the rest stay).
    pub fn take_specs_prefixed(&mut self, prefix: &str) -> Vec<stream::Spec> {
        let Some(specs) = self.specs.as_mut() else { return Vec::new() };
        let (mine, rest): (Vec<_>, Vec<_>) = std::mem::take(specs).into_iter().partition(|s| s.name.starts_with(prefix));
        *specs = rest;
        mine
    }

    pub fn take_prefixed(&mut self, prefix: &str) -> HashMap<String, Tensor> {
        let (mine, rest): (Vec<_>, Vec<_>) = std::mem::take(&mut self.tensors).into_iter().partition(|(k, _)| k.starts_with(prefix));
        self.tensors = rest;
        mine.into_iter().collect()
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.into(), source }
}

/// Writes `shards` as `model-0000i-of-0000n.safetensors` plus the HF index.
pub fn write_sharded(dir: &Path, shards: Vec<HashMap<String, Tensor>>) -> Result<()> {
    let mut writer = ShardWriter::new(dir, shards.len());
    for shard in &shards {
        writer.write(shard)?;
    }
    writer.finish().map(|_| ())
}

/// A Llama-style (SentencePiece BPE, byte fallback) `tokenizer.json`: `<unk>`, `<s>`,
/// `</s>`, the 256 byte tokens, `▁` and printable ASCII, so any instruction tokenizes.
/// Returns the vocabulary size.
pub fn write_llama_tokenizer(dir: &Path) -> Result<usize> {
    let vocab = llama_tokenizer_vocab();
    let vmap: serde_json::Map<String, Value> = vocab.iter().enumerate().map(|(i, t)| (t.clone(), json!(i))).collect();
    let special =
        |id: usize, s: &str| json!({"id": id, "content": s, "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true});
    let tok = json!({
        "version": "1.0", "truncation": null, "padding": null,
        "added_tokens": [special(0, "<unk>"), special(1, "<s>"), special(2, "</s>")],
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "Prepend", "prepend": "\u{2581}"},
            {"type": "Replace", "pattern": {"String": " "}, "content": "\u{2581}"}]},
        "pre_tokenizer": null,
        "post_processor": {"type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                     {"SpecialToken": {"id": "<s>", "type_id": 1}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<s>": {"id": "<s>", "ids": [1], "tokens": ["<s>"]}}},
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "\u{2581}"}, "content": " "},
            {"type": "ByteFallback"}, {"type": "Fuse"},
            {"type": "Strip", "content": " ", "start": 1, "stop": 0}]},
        "model": {"type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
            "end_of_word_suffix": null, "fuse_unk": true, "byte_fallback": true, "ignore_merges": false,
            "vocab": vmap, "merges": []}
    });
    write_json(&dir.join("tokenizer.json"), &tok)?;
    let cfg = json!({"add_bos_token": true, "add_eos_token": false, "bos_token": "<s>", "eos_token": "</s>",
        "unk_token": "<unk>", "pad_token": "<PAD>", "legacy": true, "model_max_length": 2048,
        "tokenizer_class": "LlamaTokenizer"});
    write_json(&dir.join("tokenizer_config.json"), &cfg)?;
    write_json(&dir.join("special_tokens_map.json"), &json!({"bos_token": "<s>", "eos_token": "</s>", "unk_token": "<unk>", "pad_token": "<PAD>"}))?;
    Ok(vocab.len())
}

/// The tokens of [`write_llama_tokenizer`]'s vocabulary, in id order.
pub(crate) fn llama_tokenizer_vocab() -> Vec<String> {
    let mut vocab: Vec<String> = vec!["<unk>".into(), "<s>".into(), "</s>".into()];
    vocab.extend((0..=255u8).map(|b| format!("<0x{b:02X}>")));
    vocab.push("\u{2581}".into());
    vocab.extend((0x21u8..0x7f).map(|c| (c as char).to_string()));
    vocab
}

pub fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))
}

/// Sizes of a synthesized decoder layer.
pub struct LayerShape {
    pub width: usize,
    /// `heads × head_dim`.
    pub q_width: usize,
    /// `kv_heads × head_dim`.
    pub kv_width: usize,
    pub mlp: usize,
    pub qkv_bias: bool,
    /// Norm weights are drawn around this (1 for `w · x`, 0 for Gemma's `(1 + w) · x`).
    pub norm_mean: f32,
}
