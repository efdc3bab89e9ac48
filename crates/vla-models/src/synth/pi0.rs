//! `synth pi0`: a seeded π0 checkpoint in openpi's PyTorch-converter layout (one
//! `model.safetensors` with `paligemma_with_expert.*` and the head names, the tied LM matrix
//! stored once as `paligemma.lm_head.weight`), `config.json` with custom `variants`,
//! `vision_config` and the other size fields of checkpoint-extensions.md §π0,
//! `assets/libero/norm_stats.json` and a Gemma-style `tokenizer.json`.

use std::path::Path;

use candle_core::DType;
use serde_json::{json, Value};

use super::{create_dir, LayerShape, Size, TensorSet};
use crate::checkpoint::write_json;
use crate::Result;

const ROOT: &str = "paligemma_with_expert.";
const ASSET: &str = "libero";
const ACTION_DIM: usize = 32;
const HORIZON: usize = 50;
const STATE_DIM: usize = 8;
const ROBOT_ACTION_DIM: usize = 7;
const PATCH: usize = 14;
const IMAGE: usize = 224;

/// A Gemma tower: [width, depth, mlp, heads, kv heads, head_dim].
type Tower = [usize; 6];

struct Sizes {
    /// [hidden, intermediate, layers, heads]
    vit: [usize; 4],
    vlm: Tower,
    expert: Tower,
    vocab: usize,
}

fn sizes(size: Size) -> Result<Sizes> {
    Ok(match size {
        Size::Tiny => Sizes { vit: [32, 64, 2, 2], vlm: [64, 2, 128, 4, 1, 16], expert: [32, 2, 64, 4, 1, 16], vocab: 384 },
        // Half of gemma_2b / gemma_300m's widths on 4 layers, a 4-layer SigLIP, a 32k vocabulary:
        // the prefix (816 tokens) and the 10 expert steps both cost enough to time on a CPU.
        Size::Bench => Sizes { vit: [384, 1536, 4, 6], vlm: [1024, 4, 4096, 8, 1, 128], expert: [512, 4, 2048, 8, 1, 128], vocab: 32_768 },
        Size::Width7b => return Err(super::width_7b_unsupported()),
        Size::Full7b => return Err(super::full_7b_unsupported()),
    })
}

fn variant(t: &Tower) -> Value {
    json!({"width": t[0], "depth": t[1], "mlp_dim": t[2], "num_heads": t[3], "num_kv_heads": t[4], "head_dim": t[5]})
}

fn vision(ts: &mut TensorSet, s: &Sizes) -> Result<()> {
    let [d, i, layers, _] = s.vit;
    let p = format!("{ROOT}paligemma.model.vision_tower.vision_model.");
    ts.normal(format!("{p}embeddings.patch_embedding.weight"), &[d, 3, PATCH, PATCH], 0.0, 1.0 / ((3 * PATCH * PATCH) as f32).sqrt())?;
    ts.normal(format!("{p}embeddings.patch_embedding.bias"), &[d], 0.0, 0.02)?;
    ts.normal(format!("{p}embeddings.position_embedding.weight"), &[(IMAGE / PATCH).pow(2), d], 0.0, 0.5)?;
    for l in 0..layers {
        let b = format!("{p}encoder.layers.{l}.");
        ts.norm(&format!("{b}layer_norm1"), d, 1.0, true)?;
        for name in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            ts.linear(&format!("{b}self_attn.{name}"), d, d, true)?;
        }
        ts.norm(&format!("{b}layer_norm2"), d, 1.0, true)?;
        ts.linear(&format!("{b}mlp.fc1"), d, i, true)?;
        ts.linear(&format!("{b}mlp.fc2"), i, d, true)?;
    }
    ts.norm(&format!("{p}post_layernorm"), d, 1.0, true)?;
    ts.linear(&format!("{ROOT}paligemma.model.multi_modal_projector.linear"), d, s.vlm[0], true)
}

/// Gemma layers: norms stored as `w` near 0 (applied as `1 + w`).
fn tower(ts: &mut TensorSet, prefix: &str, t: &Tower) -> Result<()> {
    let [w, depth, mlp, heads, kv, hd] = *t;
    let shape = LayerShape { width: w, q_width: heads * hd, kv_width: kv * hd, mlp, qkv_bias: false, norm_mean: 0.0 };
    for l in 0..depth {
        ts.decoder_layer(&format!("{prefix}layers.{l}."), &shape)?;
    }
    ts.norm(&format!("{prefix}norm"), w, 0.0, false)
}

fn heads(ts: &mut TensorSet, width: usize) -> Result<()> {
    ts.linear("state_proj", ACTION_DIM, width, true)?;
    ts.linear("action_in_proj", ACTION_DIM, width, true)?;
    ts.linear("action_time_mlp_in", 2 * width, width, true)?;
    ts.linear("action_time_mlp_out", width, width, true)?;
    ts.linear("action_out_proj", width, ACTION_DIM, true)
}

/// Gemma's tokenizer shape: `<pad> <eos> <bos> <unk>`, the byte pieces, `▁` and printable
/// ASCII; `Replace(" ", "▁")`, no pre-tokenizer, byte fallback, `<bos>` prepended.
fn tokenizer() -> Value {
    let mut vocab: Vec<String> = ["<pad>", "<eos>", "<bos>", "<unk>"].iter().map(|s| s.to_string()).collect();
    vocab.extend((0..=255u8).map(|b| format!("<0x{b:02X}>")));
    vocab.push("\u{2581}".into());
    vocab.extend((0x21u8..0x7f).map(|c| (c as char).to_string()));
    let vmap: serde_json::Map<String, Value> = vocab.iter().enumerate().map(|(i, t)| (t.clone(), json!(i))).collect();
    let special =
        |id: usize, s: &str| json!({"id": id, "content": s, "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true});
    json!({"version": "1.0", "truncation": null, "padding": null,
        "added_tokens": [special(0, "<pad>"), special(1, "<eos>"), special(2, "<bos>"), special(3, "<unk>")],
        "normalizer": {"type": "Replace", "pattern": {"String": " "}, "content": "\u{2581}"},
        "pre_tokenizer": null,
        "post_processor": {"type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<bos>": {"id": "<bos>", "ids": [2], "tokens": ["<bos>"]}}},
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "\u{2581}"}, "content": " "}, {"type": "ByteFallback"}, {"type": "Fuse"}]},
        "model": {"type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
            "end_of_word_suffix": null, "fuse_unk": true, "byte_fallback": true, "ignore_merges": false,
            "vocab": vmap, "merges": []}})
}

/// openpi `norm_stats.json` with LIBERO-like scales.
fn norm_stats() -> Value {
    let stats = |n: usize, m: f64, s: f64| {
        let mean: Vec<f64> = (0..n).map(|i| m * (i as f64 - n as f64 / 2.0)).collect();
        let std: Vec<f64> = (0..n).map(|i| s * (1.0 + 0.1 * i as f64)).collect();
        let q = |k: f64| mean.iter().zip(&std).map(|(a, b)| a + k * b).collect::<Vec<_>>();
        json!({"mean": mean, "std": std, "q01": q(-2.0), "q99": q(2.0)})
    };
    json!({"norm_stats": {"state": stats(STATE_DIM, 0.1, 0.3), "actions": stats(ROBOT_ACTION_DIM, 0.02, 0.25)}})
}

/// Writes the checkpoint into `dir` (created if needed).
pub fn synth(dir: &Path, size: Size, seed: u64, dtype: DType) -> Result<()> {
    create_dir(&dir.join("assets").join(ASSET))?;
    let s = sizes(size)?;
    let mut ts = TensorSet::new(seed, dtype);
    vision(&mut ts, &s)?;
    tower(&mut ts, &format!("{ROOT}paligemma.model.language_model."), &s.vlm)?;
    tower(&mut ts, &format!("{ROOT}gemma_expert.model."), &s.expert)?;
    // Stored once under the converter's name; embed_tokens is dropped, as its save does.
    ts.normal(format!("{ROOT}paligemma.lm_head.weight"), &[s.vocab, s.vlm[0]], 0.0, 0.25)?;
    heads(&mut ts, s.expert[0])?;
    candle_core::safetensors::save(&ts.take_prefixed(""), dir.join("model.safetensors"))?;
    let [vd, vi, vl, vh] = s.vit;
    let cfg = json!({"action_dim": ACTION_DIM, "action_horizon": HORIZON, "paligemma_variant": "synth_vlm",
        "action_expert_variant": "synth_expert", "precision": format!("{dtype:?}").to_lowercase(),
        "variants": {"synth_vlm": variant(&s.vlm), "synth_expert": variant(&s.expert)},
        "vision_config": {"hidden_size": vd, "intermediate_size": vi, "num_hidden_layers": vl, "num_attention_heads": vh,
            "patch_size": PATCH, "image_size": IMAGE, "layer_norm_eps": 1e-6, "hidden_act": "gelu_pytorch_tanh"},
        "vocab_size": s.vocab, "rms_norm_eps": 1e-6, "rope_theta": 10000.0, "max_token_len": 48,
        "asset_id": ASSET, "output_action_dim": ROBOT_ACTION_DIM});
    write_json(&dir.join("config.json"), &cfg)?;
    write_json(&dir.join("assets").join(ASSET).join("norm_stats.json"), &norm_stats())?;
    write_json(&dir.join("tokenizer.json"), &tokenizer())
}
