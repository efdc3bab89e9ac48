//! `synth llava-vla`: a seeded LLaVA-VLA checkpoint in the official HF layout (`config.json`
//! with `model_type` llava_qwen and the `mm_vision_tower_config` size extension, one
//! `model.safetensors` with `model.*` keys, the last SigLIP layer absent, tied embeddings), a
//! Qwen2-style byte-level `tokenizer.json`, and CALVIN's `statistics.yaml`.

use std::path::Path;

use candle_core::DType;
use serde_json::{json, Value};

use super::{create_dir, LayerShape, Size, TensorSet};
use crate::checkpoint::write_json;
use crate::{Error, Result};

/// Qwen2's pre-tokenizer split.
const QWEN_SPLIT: &str = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";
const SPECIALS: [&str; 3] = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"];
const IMAGE: usize = 384;
const PATCH: usize = 14;

struct Sizes {
    vit: [usize; 4],
    lm: [usize; 5],
    base_vocab: usize,
}

/// `vit` = [hidden, intermediate, configured layers, heads]; `lm` = [hidden, intermediate, layers, heads, kv heads].
fn sizes(size: Size) -> Result<Sizes> {
    Ok(match size {
        Size::Tiny => Sizes { vit: [32, 64, 3, 2], lm: [64, 128, 4, 4, 2], base_vocab: 256 },
        // Qwen2-0.5B's width, vocabulary and head layout on 8 layers; a 6-layer SigLIP.
        Size::Bench => Sizes { vit: [384, 1536, 6, 6], lm: [896, 4864, 8, 14, 2], base_vocab: 151_643 },
        Size::Width7b => return Err(super::width_7b_unsupported()),
        Size::Full7b => return Err(super::full_7b_unsupported()),
    })
}

/// GPT-2's byte → printable character table (byte-level BPE).
fn byte_chars() -> Vec<char> {
    let direct = |b: u32| (33..=126).contains(&b) || (161..=172).contains(&b) || (174..=255).contains(&b);
    let mut next = 256;
    (0u32..256)
        .map(|b| {
            let code = if direct(b) {
                b
            } else {
                next += 1;
                next - 1
            };
            char::from_u32(code).unwrap_or('?')
        })
        .collect()
}

/// The 256 byte tokens, filler entries up to `base` (never produced: no merges), then the
/// chat specials as added tokens.
fn tokenizer(base: usize) -> Value {
    let mut vocab = serde_json::Map::new();
    for (i, c) in byte_chars().into_iter().enumerate() {
        vocab.insert(c.to_string(), json!(i));
    }
    for i in 256..base {
        vocab.insert(format!("<|fill_{i}|>"), json!(i));
    }
    let added: Vec<Value> = SPECIALS
        .iter()
        .enumerate()
        .map(|(i, s)| json!({"id": base + i, "content": s, "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}))
        .collect();
    let byte_level = |prefix: bool, trim: bool, regex: bool| json!({"type": "ByteLevel", "add_prefix_space": prefix, "trim_offsets": trim, "use_regex": regex});
    json!({"version": "1.0", "truncation": null, "padding": null, "added_tokens": added,
        "normalizer": {"type": "NFC"},
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": QWEN_SPLIT}, "behavior": "Isolated", "invert": false},
            byte_level(false, false, false)]},
        "post_processor": byte_level(false, false, false),
        "decoder": byte_level(false, false, false),
        "model": {"type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null,
            "end_of_word_suffix": null, "fuse_unk": false, "byte_fallback": false, "ignore_merges": false,
            "vocab": vocab, "merges": []}})
}

fn vision(ts: &mut TensorSet, s: &Sizes) -> Result<()> {
    let [d, i, layers, _] = s.vit;
    let p = "model.vision_tower.vision_tower.vision_model.";
    let n = (IMAGE / PATCH).pow(2);
    ts.normal(format!("{p}embeddings.patch_embedding.weight"), &[d, 3, PATCH, PATCH], 0.0, 1.0 / ((3 * PATCH * PATCH) as f32).sqrt())?;
    ts.normal(format!("{p}embeddings.patch_embedding.bias"), &[d], 0.0, 0.02)?;
    ts.normal(format!("{p}embeddings.position_embedding.weight"), &[n, d], 0.0, 0.5)?;
    // The last configured layer is deleted upstream, so it is not stored.
    for l in 0..layers - 1 {
        let b = format!("{p}encoder.layers.{l}.");
        ts.norm(&format!("{b}layer_norm1"), d, 1.0, true)?;
        for name in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            ts.linear(&format!("{b}self_attn.{name}"), d, d, true)?;
        }
        ts.norm(&format!("{b}layer_norm2"), d, 1.0, true)?;
        ts.linear(&format!("{b}mlp.fc1"), d, i, true)?;
        ts.linear(&format!("{b}mlp.fc2"), i, d, true)?;
    }
    ts.norm(&format!("{p}post_layernorm"), d, 1.0, true)
}

fn language(ts: &mut TensorSet, s: &Sizes, rows: usize) -> Result<()> {
    let [d, inter, layers, heads, kv] = s.lm;
    let hd = d / heads;
    // Small tied embeddings keep the logit spread, hence the Action Entropy, mid-range.
    ts.normal("model.embed_tokens.weight", &[rows, d], 0.0, 0.25)?;
    let shape = LayerShape { width: d, q_width: heads * hd, kv_width: kv * hd, mlp: inter, qkv_bias: true, norm_mean: 1.0 };
    for l in 0..layers {
        ts.decoder_layer(&format!("model.layers.{l}."), &shape)?;
    }
    ts.norm("model.norm", d, 1.0, false)?;
    ts.linear("model.mm_projector.0", s.vit[0], d, true)?;
    ts.linear("model.mm_projector.2", d, d, true)?;
    ts.normal("model.image_newline", &[d], 0.0, 1.0)
}

fn config(s: &Sizes, rows: usize) -> Value {
    let [d, inter, layers, heads, kv] = s.lm;
    let [vd, vi, vl, vh] = s.vit;
    json!({"architectures": ["LlavaQwenForCausalLM"], "model_type": "llava_qwen", "vocab_size": rows,
        "hidden_size": d, "intermediate_size": inter, "num_hidden_layers": layers, "num_attention_heads": heads,
        "num_key_value_heads": kv, "hidden_act": "silu", "max_position_embeddings": 32768, "rms_norm_eps": 1e-6,
        "rope_theta": 1e6, "tie_word_embeddings": true, "use_sliding_window": false, "torch_dtype": "bfloat16",
        "bos_token_id": s.base_vocab, "eos_token_id": s.base_vocab + 2,
        "image_aspect_ratio": "square", "mm_patch_merge_type": "spatial_unpad", "mm_projector_type": "mlp2x_gelu",
        "mm_vision_select_layer": -2, "mm_vision_select_feature": "patch", "mm_hidden_size": vd,
        "mm_vision_tower": "google/siglip-so400m-patch14-384",
        "mm_vision_tower_config": {"hidden_size": vd, "intermediate_size": vi, "num_hidden_layers": vl,
            "num_attention_heads": vh, "patch_size": PATCH, "image_size": IMAGE, "layer_norm_eps": 1e-6,
            "hidden_act": "gelu_pytorch_tanh", "num_channels": 3, "vision_use_head": false},
        "mm_use_im_start_end": false, "mm_use_im_patch_token": false})
}

/// CALVIN's `statistics.yaml` shape, with plausible `robot_obs` scales.
fn statistics() -> String {
    let list = |v: &[f64]| format!("[{}]", v.iter().map(|x| format!("{x:.6}")).collect::<Vec<_>>().join(", "));
    let mean: Vec<f64> = (0..15).map(|i| 0.05 * (i as f64 - 7.0)).collect();
    let std: Vec<f64> = (0..15).map(|i| 0.1 + 0.02 * i as f64).collect();
    format!(
        "robot_obs:\n  - _target_: calvin_agent.utils.transforms.NormalizeVector\n    mean: {}\n    std: {}\nact_min_bound: {}\nact_max_bound: {}\n",
        list(&mean),
        list(&std),
        list(&[-1.0; 7]),
        list(&[1.0; 7])
    )
}

/// Writes the checkpoint into `dir` (created if needed).
pub fn synth(dir: &Path, size: Size, seed: u64, dtype: DType) -> Result<()> {
    create_dir(dir)?;
    let s = sizes(size)?;
    let rows = (s.base_vocab + SPECIALS.len()).div_ceil(64) * 64;
    write_json(&dir.join("tokenizer.json"), &tokenizer(s.base_vocab))?;
    write_json(
        &dir.join("tokenizer_config.json"),
        &json!({"model_max_length": 32768, "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>", "tokenizer_class": "Qwen2Tokenizer"}),
    )?;
    let mut ts = TensorSet::new(seed, dtype);
    vision(&mut ts, &s)?;
    language(&mut ts, &s, rows)?;
    let tensors = ts.take_prefixed("");
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;
    let stats = dir.join("statistics.yaml");
    std::fs::write(&stats, statistics()).map_err(|source| Error::Io { path: stats, source })?;
    write_json(&dir.join("config.json"), &config(&s, rows))
}
