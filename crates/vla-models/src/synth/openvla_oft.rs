//! `synth openvla-oft`: a seeded OpenVLA-OFT checkpoint in the official file layout
//! (sharded `model-*.safetensors` + index, `action_head--150000_checkpoint`,
//! `proprio_projector--150000_checkpoint` with `module.` keys, `dataset_statistics.json`,
//! a Llama-style `tokenizer.json`), sizes in `timm_model_args` / `text_config`.

use std::path::Path;

use candle_core::{DType, Tensor};
use serde_json::{json, Value};

use super::{create_dir, write_llama_tokenizer, write_sharded, LayerShape, Size, TensorSet};
use crate::checkpoint::write_json;
use crate::Result;

pub(crate) struct VitSize {
    pub embed: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
}

/// Llama-2-shaped decoder sizes.
pub(crate) struct LlamaSize {
    pub d: usize,
    pub layers: usize,
    pub heads: usize,
    pub inter: usize,
}

impl LlamaSize {
    /// The benchmark decoder: 8 layers, d 1024, 8 heads, MLP 2752.
    pub(crate) const BENCH: Self = Self { d: 1024, layers: 8, heads: 8, inter: 2752 };
    pub(crate) const TINY: Self = Self { d: 64, layers: 4, heads: 4, inter: 128 };
    /// Llama-2-7B's layer on 2 layers.
    pub(crate) const WIDTH_7B: Self = Self { d: 4096, layers: 2, heads: 32, inter: 11008 };
}

pub(crate) struct Sizes {
    pub dino: VitSize,
    pub siglip: VitSize,
    pub llm: LlamaSize,
    pub min_vocab: usize,
}

pub(crate) fn sizes(size: Size) -> Sizes {
    match size {
        Size::Tiny => Sizes {
            dino: VitSize { embed: 32, depth: 3, heads: 2, mlp_ratio: 4.0 },
            siglip: VitSize { embed: 48, depth: 3, heads: 2, mlp_ratio: 3.7362 },
            llm: LlamaSize::TINY,
            min_vocab: 0,
        },
        Size::Bench | Size::Width7b => Sizes {
            dino: VitSize { embed: 384, depth: 6, heads: 6, mlp_ratio: 4.0 },
            siglip: VitSize { embed: 384, depth: 6, heads: 6, mlp_ratio: 3.7362 },
            llm: if size == Size::Bench { LlamaSize::BENCH } else { LlamaSize::WIDTH_7B },
            min_vocab: 32064,
        },
    }
}

const PATCH: usize = 14;
const IMG: usize = 224;
const ACTION_DIM: usize = 7;
const PROPRIO_DIM: usize = 8;
const STEP: u32 = 150_000;

pub(crate) fn vit_args(v: &VitSize, dino: bool) -> Value {
    json!({
        "img_size": IMG, "patch_size": PATCH, "embed_dim": v.embed, "depth": v.depth,
        "num_heads": v.heads, "mlp_ratio": v.mlp_ratio,
        "init_values": if dino { json!(1e-5) } else { Value::Null },
        "reg_tokens": if dino { 4 } else { 0 }, "class_token": dino, "no_embed_class": dino,
        "global_pool": if dino { "token" } else { "map" }, "qkv_bias": true
    })
}

/// timm tensors of one ViT (including the blocks and heads inference never reads).
pub(crate) fn vit(ts: &mut TensorSet, p: &str, v: &VitSize, dino: bool) -> Result<()> {
    let (d, hidden) = (v.embed, (v.embed as f64 * v.mlp_ratio) as usize);
    let patches = (IMG / PATCH) * (IMG / PATCH);
    if dino {
        ts.normal(format!("{p}cls_token"), &[1, 1, d], 0.0, 0.5)?;
        ts.normal(format!("{p}reg_token"), &[1, 4, d], 0.0, 0.5)?;
    }
    ts.normal(format!("{p}pos_embed"), &[1, patches, d], 0.0, 0.5)?;
    ts.normal(format!("{p}patch_embed.proj.weight"), &[d, 3, PATCH, PATCH], 0.0, 1.0 / ((3 * PATCH * PATCH) as f32).sqrt())?;
    ts.normal(format!("{p}patch_embed.proj.bias"), &[d], 0.0, 0.02)?;
    for i in 0..v.depth {
        let b = format!("{p}blocks.{i}.");
        ts.norm(&format!("{b}norm1"), d, 1.0, true)?;
        ts.linear(&format!("{b}attn.qkv"), d, 3 * d, true)?;
        ts.linear(&format!("{b}attn.proj"), d, d, true)?;
        ts.norm(&format!("{b}norm2"), d, 1.0, true)?;
        ts.linear(&format!("{b}mlp.fc1"), d, hidden, true)?;
        ts.linear(&format!("{b}mlp.fc2"), hidden, d, true)?;
        if dino {
            ts.normal(format!("{b}ls1.scale_factor"), &[d], 0.3, 0.1)?;
            ts.normal(format!("{b}ls2.scale_factor"), &[d], 0.3, 0.1)?;
        }
    }
    ts.norm(&format!("{p}norm"), d, 1.0, true)?;
    if !dino {
        ts.normal(format!("{p}attn_pool.latent"), &[1, 1, d], 0.0, 0.02)?;
        ts.linear(&format!("{p}attn_pool.q"), d, d, true)?;
        ts.linear(&format!("{p}attn_pool.kv"), d, 2 * d, true)?;
        ts.linear(&format!("{p}attn_pool.proj"), d, d, true)?;
        ts.norm(&format!("{p}attn_pool.norm"), d, 1.0, true)?;
        ts.linear(&format!("{p}attn_pool.mlp.fc1"), d, hidden, true)?;
        ts.linear(&format!("{p}attn_pool.mlp.fc2"), hidden, d, true)?;
    }
    Ok(())
}

/// Llama tensors under `root` (`language_model.` here, empty for a plain HF causal LM).
pub(crate) fn llama(ts: &mut TensorSet, root: &str, s: &LlamaSize, vocab: usize) -> Result<()> {
    let d = s.d;
    let p = format!("{root}model.");
    ts.normal(format!("{p}embed_tokens.weight"), &[vocab, d], 0.0, 1.0)?;
    let shape = LayerShape { width: d, q_width: d, kv_width: d, mlp: s.inter, qkv_bias: false, norm_mean: 1.0 };
    for i in 0..s.layers {
        ts.decoder_layer(&format!("{p}layers.{i}."), &shape)?;
    }
    ts.norm(&format!("{p}norm"), d, 1.0, false)?;
    // A wide LM head spreads the per-layer Action Entropy instead of pinning it near 1.
    ts.normal(format!("{root}lm_head.weight"), &[vocab, d], 0.0, 4.0 / (d as f32).sqrt())
}

fn heads(ts: &mut TensorSet, d: usize) -> Result<()> {
    let m = "module.model.";
    ts.norm(&format!("{m}layer_norm1"), ACTION_DIM * d, 1.0, true)?;
    ts.linear(&format!("{m}fc1"), ACTION_DIM * d, d, true)?;
    for i in 0..2 {
        ts.norm(&format!("{m}mlp_resnet_blocks.{i}.ffn.0"), d, 1.0, true)?;
        ts.linear(&format!("{m}mlp_resnet_blocks.{i}.ffn.1"), d, d, true)?;
    }
    ts.norm(&format!("{m}layer_norm2"), d, 1.0, true)?;
    ts.linear(&format!("{m}fc2"), d, ACTION_DIM, true)?;
    ts.linear("module.fc1", PROPRIO_DIM, d, true)?;
    ts.linear("module.fc2", d, d, true)
}

fn statistics() -> Value {
    let stat = |lo: f64, hi: f64, n: usize| {
        json!({"mean": vec![0.0; n], "std": vec![(hi - lo) / 4.0; n], "min": vec![lo * 1.2; n], "max": vec![hi * 1.2; n],
               "q01": vec![lo; n], "q99": vec![hi; n]})
    };
    let mut action = stat(-0.9375, 0.9375, ACTION_DIM);
    action["min"][ACTION_DIM - 1] = json!(-1.0);
    action["max"][ACTION_DIM - 1] = json!(1.0);
    action["mask"] = json!([true, true, true, true, true, true, false]);
    json!({"libero_spatial_no_noops": {"action": action, "proprio": stat(-0.5, 0.5, PROPRIO_DIM),
        "num_transitions": 52970, "num_trajectories": 432}})
}

fn config(s: &Sizes, vocab: usize, pad: usize, stats: &Value) -> Value {
    json!({
        "model_type": "openvla", "architectures": ["OpenVLAForActionPrediction"],
        "vision_backbone_id": "dinosiglip-vit-so-224px", "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp", "use_fused_vision_backbone": true,
        "image_resize_strategy": "resize-naive", "llm_max_length": 2048,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [null, null], "image_sizes": [IMG, IMG],
        "timm_model_args": [vit_args(&s.dino, true), vit_args(&s.siglip, false)],
        "pad_token_id": pad, "pad_to_multiple_of": 64, "n_action_bins": 256, "output_projector_states": false,
        "norm_stats": stats, "torch_dtype": "bfloat16",
        "text_config": llama_config(&s.llm, vocab, pad)
    })
}

/// An HF `LlamaConfig` dict.
pub(crate) fn llama_config(s: &LlamaSize, vocab: usize, pad: usize) -> Value {
    json!({"model_type": "llama", "architectures": ["LlamaForCausalLM"], "vocab_size": vocab,
        "hidden_size": s.d, "intermediate_size": s.inter, "num_hidden_layers": s.layers,
        "num_attention_heads": s.heads, "num_key_value_heads": s.heads, "hidden_act": "silu",
        "max_position_embeddings": 2048, "rms_norm_eps": 1e-6, "rope_theta": 10000.0,
        "rope_scaling": null, "attention_bias": false, "tie_word_embeddings": false,
        "bos_token_id": 1, "eos_token_id": 2, "pad_token_id": pad, "torch_dtype": "bfloat16"})
}

/// Writes the checkpoint into `dir` (created if needed).
pub fn synth(dir: &Path, size: Size, seed: u64, dtype: DType) -> Result<()> {
    create_dir(dir)?;
    let s = sizes(size);
    let tokens = write_llama_tokenizer(dir)?;
    // OFT adds `<PAD>` after the tokenizer's vocabulary, then pads to a multiple of 64.
    let vocab = (tokens + 1).div_ceil(64).max(1) * 64;
    let vocab = vocab.max(s.min_vocab);
    let mut ts = TensorSet::new(seed, dtype);
    vit(&mut ts, "vision_backbone.featurizer.", &s.dino, true)?;
    vit(&mut ts, "vision_backbone.fused_featurizer.", &s.siglip, false)?;
    let vd = s.dino.embed + s.siglip.embed;
    ts.linear("projector.fc1", vd, 4 * vd, true)?;
    ts.linear("projector.fc2", 4 * vd, s.llm.d, true)?;
    ts.linear("projector.fc3", s.llm.d, s.llm.d, true)?;
    llama(&mut ts, "language_model.", &s.llm, vocab)?;
    heads(&mut ts, s.llm.d)?;
    let vision = ts.take_prefixed("vision_backbone.");
    let mut rest = ts.take_prefixed("projector.");
    rest.extend(ts.take_prefixed("language_model."));
    write_sharded(dir, vec![vision, rest])?;
    let proprio: std::collections::HashMap<String, Tensor> = ts.take_prefixed("module.fc");
    // The official proprio projector is stored in fp32.
    let proprio = proprio.into_iter().map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?))).collect::<Result<std::collections::HashMap<_, _>>>()?;
    candle_core::safetensors::save(&proprio, dir.join(format!("proprio_projector--{STEP}_checkpoint.safetensors")))?;
    let head = ts.take_prefixed("module.model.");
    candle_core::safetensors::save(&head, dir.join(format!("action_head--{STEP}_checkpoint.safetensors")))?;
    let stats = statistics();
    write_json(&dir.join("dataset_statistics.json"), &stats)?;
    write_json(&dir.join("config.json"), &config(&s, vocab, tokens, &stats))
}
