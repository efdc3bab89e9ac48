//! `synth openvla-oft`: a seeded OpenVLA-OFT checkpoint in the official file layout
//! (sharded `model-*.safetensors` + index, `action_head--150000_checkpoint`,
//! `proprio_projector--150000_checkpoint` with `module.` keys, `dataset_statistics.json`,
//! a Llama-style `tokenizer.json`), sizes in `timm_model_args` / `text_config`.

use std::path::Path;

use candle_core::{DType, Tensor};
use serde_json::{json, Value};

use super::stream::{self, PlannedFile};
use super::{create_dir, llama_tokenizer_vocab, write_llama_tokenizer, write_sharded, LayerShape, Size, TensorSet};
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
    /// Llama-2-7B.
    pub(crate) const FULL_7B: Self = Self { d: 4096, layers: 32, heads: 32, inter: 11008 };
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
        // `vit_large_patch14_reg4_dinov2.lvd142m` and `vit_so400m_patch14_siglip_224` as timm
        // builds them (So400M: int(1152 · 3.7362) = 4304), and Llama-2-7B.
        Size::Full7b => Sizes {
            dino: VitSize { embed: 1024, depth: 24, heads: 16, mlp_ratio: 4.0 },
            siglip: VitSize { embed: 1152, depth: 27, heads: 16, mlp_ratio: 3.7362 },
            llm: LlamaSize::FULL_7B,
            min_vocab: 32064,
        },
    }
}

/// The largest model shard a streamed size writes (the full 7B: 8 shards). Smaller than
/// transformers' 5 GB default so that a loader that maps a whole shard while it copies
/// (safetensors' `load_file`) adds less to its peak.
pub const STREAMED_SHARD_BYTES: usize = 2 << 30;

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

/// What a streamed synth writes, planned without drawing a value: the model shards (their
/// index follows from them), the head files, the statistics and config.
pub struct Plan {
    pub shards: Vec<PlannedFile>,
    /// `action_head--…` (the served dtype) and `proprio_projector--…` (f32, as the official).
    pub heads: Vec<PlannedFile>,
    pub statistics: Value,
    pub config: Value,
}

impl Plan {
    /// The model index (`model.safetensors.index.json`).
    pub fn index(&self) -> Value {
        stream::index(&self.shards)
    }

    /// Data bytes of every file: the shards and the heads.
    pub fn bytes(&self) -> usize {
        self.shards.iter().chain(&self.heads).map(PlannedFile::bytes).sum()
    }
}

/// The checkpoint `synth` streams at `size`: the same tensors, names and order as the in-memory
/// sizes, in shards of at most `max_shard_bytes`.
pub fn plan(size: Size, dtype: DType, max_shard_bytes: usize) -> Result<Plan> {
    let s = sizes(size);
    let tokens = llama_tokenizer_vocab().len();
    let vocab = (tokens + 1).div_ceil(64).max(1) * 64;
    let vocab = vocab.max(s.min_vocab);
    let mut ts = TensorSet::deferred(dtype);
    tensors(&mut ts, &s, vocab)?;
    let mut model = ts.take_specs_prefixed("vision_backbone.");
    model.extend(ts.take_specs_prefixed("projector."));
    model.extend(ts.take_specs_prefixed("language_model."));
    let proprio = ts.take_specs_prefixed("module.fc").into_iter().map(|t| stream::Spec { dtype: DType::F32, ..t }).collect();
    let head = ts.take_specs_prefixed("module.model.");
    let heads = vec![
        PlannedFile { name: format!("action_head--{STEP}_checkpoint.safetensors"), tensors: head },
        PlannedFile { name: format!("proprio_projector--{STEP}_checkpoint.safetensors"), tensors: proprio },
    ];
    let statistics = statistics();
    let config = config(&s, vocab, tokens, &statistics);
    Ok(Plan { shards: stream::shards(model, max_shard_bytes), heads, statistics, config })
}

/// Writes the checkpoint of [`plan`] into `dir` (created if needed), one tensor in memory at a
/// time; [`synth`] takes this way for `Size::Full7b`.
pub fn synth_streamed(dir: &Path, size: Size, seed: u64, dtype: DType, max_shard_bytes: usize) -> Result<Plan> {
    create_dir(dir)?;
    let plan = plan(size, dtype, max_shard_bytes)?;
    write_llama_tokenizer(dir)?;
    stream::write_all(dir, &plan.shards, &plan.heads, seed)?;
    write_json(&dir.join("dataset_statistics.json"), &plan.statistics)?;
    write_json(&dir.join("config.json"), &plan.config)?;
    Ok(plan)
}

/// Every tensor of the checkpoint, in order: the two ViTs, the projector, the LLM, the heads.
fn tensors(ts: &mut TensorSet, s: &Sizes, vocab: usize) -> Result<()> {
    vit(ts, "vision_backbone.featurizer.", &s.dino, true)?;
    vit(ts, "vision_backbone.fused_featurizer.", &s.siglip, false)?;
    let vd = s.dino.embed + s.siglip.embed;
    ts.linear("projector.fc1", vd, 4 * vd, true)?;
    ts.linear("projector.fc2", 4 * vd, s.llm.d, true)?;
    ts.linear("projector.fc3", s.llm.d, s.llm.d, true)?;
    llama(ts, "language_model.", &s.llm, vocab)?;
    heads(ts, s.llm.d)
}

/// Writes the checkpoint into `dir` (created if needed); the full-size `7b` streamed
/// ([`synth_streamed`]).
pub fn synth(dir: &Path, size: Size, seed: u64, dtype: DType) -> Result<()> {
    if size == Size::Full7b {
        return synth_streamed(dir, size, seed, dtype, STREAMED_SHARD_BYTES).map(|_| ());
    }
    create_dir(dir)?;
    let s = sizes(size);
    let tokens = write_llama_tokenizer(dir)?;
    // OFT adds `<PAD>` after the tokenizer's vocabulary, then pads to a multiple of 64.
    let vocab = (tokens + 1).div_ceil(64).max(1) * 64;
    let vocab = vocab.max(s.min_vocab);
    let mut ts = TensorSet::new(seed, dtype);
    tensors(&mut ts, &s, vocab)?;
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

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;
    use crate::Error;

    fn scratch(tag: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("vla-synth-{tag}-{}-{:x}", std::process::id(), crate::rng::random_seed()))
    }

    fn remove(dir: &Path) -> Result<()> {
        std::fs::remove_dir_all(dir).map_err(|source| Error::Io { path: dir.into(), source })
    }

    /// Parameters of one timm ViT as the synth writes it, counted from the architecture.
    fn vit_params(d: usize, depth: usize, hidden: usize, dino: bool) -> usize {
        let block = 2 * d + (3 * d * d + 3 * d) + (d * d + d) + 2 * d + (hidden * d + hidden) + (d * hidden + d) + if dino { 2 * d } else { 0 };
        let stem = 256 * d + d * 3 * 14 * 14 + d + if dino { d + 4 * d } else { 0 };
        let pool = if dino { 0 } else { d + (d * d + d) + (2 * d * d + 2 * d) + (d * d + d) + 2 * d + (hidden * d + hidden) + (d * hidden + d) };
        stem + depth * block + 2 * d + pool
    }

    /// `synth openvla-oft --size 7b` planned, never written (15 GB): every shape of the spec
    /// (`shared/spec/models/openvla-oft.md` §2), the shards, the index and the byte count.
    #[test]
    fn the_7b_plan_has_the_real_shapes_in_bf16_shards() -> Result<()> {
        let plan = plan(Size::Full7b, DType::BF16, STREAMED_SHARD_BYTES)?;
        let all: HashMap<&str, &stream::Spec> = plan.shards.iter().chain(&plan.heads).flat_map(|f| &f.tensors).map(|t| (t.name.as_str(), t)).collect();
        let shape = |k: &str| all.get(k).map(|t| t.shape.clone());
        let v = "vision_backbone.featurizer.";
        let f = "vision_backbone.fused_featurizer.";
        let l = "language_model.model.";
        let want: &[(String, &[usize])] = &[
            (format!("{v}cls_token"), &[1, 1, 1024]),
            (format!("{v}reg_token"), &[1, 4, 1024]),
            (format!("{v}pos_embed"), &[1, 256, 1024]),
            (format!("{v}patch_embed.proj.weight"), &[1024, 3, 14, 14]),
            (format!("{v}blocks.23.attn.qkv.weight"), &[3072, 1024]),
            (format!("{v}blocks.23.mlp.fc1.weight"), &[4096, 1024]),
            (format!("{v}blocks.23.ls2.scale_factor"), &[1024]),
            (format!("{f}pos_embed"), &[1, 256, 1152]),
            (format!("{f}blocks.26.attn.qkv.weight"), &[3456, 1152]),
            (format!("{f}blocks.26.mlp.fc1.weight"), &[4304, 1152]),
            (format!("{f}blocks.26.mlp.fc2.weight"), &[1152, 4304]),
            ("projector.fc1.weight".into(), &[8704, 2176]),
            ("projector.fc2.weight".into(), &[4096, 8704]),
            ("projector.fc3.weight".into(), &[4096, 4096]),
            (format!("{l}embed_tokens.weight"), &[32064, 4096]),
            (format!("{l}layers.31.self_attn.q_proj.weight"), &[4096, 4096]),
            (format!("{l}layers.31.mlp.gate_proj.weight"), &[11008, 4096]),
            (format!("{l}layers.31.mlp.down_proj.weight"), &[4096, 11008]),
            (format!("{l}norm.weight"), &[4096]),
            ("language_model.lm_head.weight".into(), &[32064, 4096]),
            ("module.model.layer_norm1.weight".into(), &[28672]),
            ("module.model.fc1.weight".into(), &[4096, 28672]),
            ("module.model.mlp_resnet_blocks.1.ffn.1.weight".into(), &[4096, 4096]),
            ("module.model.fc2.weight".into(), &[7, 4096]),
            ("module.fc1.weight".into(), &[4096, 8]),
            ("module.fc2.weight".into(), &[4096, 4096]),
        ];
        for (k, s) in want {
            assert_eq!(shape(k).as_deref(), Some(*s), "{k}");
        }
        for absent in [format!("{v}blocks.24.norm1.weight"), format!("{f}blocks.27.norm1.weight"), format!("{l}layers.32.input_layernorm.weight")] {
            assert!(!all.contains_key(absent.as_str()), "{absent}");
        }
        assert_eq!(all.len(), plan.shards.iter().chain(&plan.heads).map(|f| f.tensors.len()).sum::<usize>(), "names are unique");

        // Parameters counted from the architecture, against the plan.
        let llama = 2 * 32064 * 4096 + 32 * (4 * 4096 * 4096 + 3 * 4096 * 11008 + 2 * 4096) + 4096;
        let projector = (2176 * 8704 + 8704) + (8704 * 4096 + 4096) + (4096 * 4096 + 4096);
        let model = vit_params(1024, 24, 4096, true) + vit_params(1152, 27, 4304, false) + projector + llama;
        let head = 2 * 28672 + (28672 * 4096 + 4096) + 2 * (2 * 4096 + 4096 * 4096 + 4096) + 2 * 4096 + (4096 * 7 + 7);
        let proprio = (8 * 4096 + 4096) + (4096 * 4096 + 4096);
        let elements = |files: &[PlannedFile]| files.iter().flat_map(|f| &f.tensors).map(stream::Spec::elements).sum::<usize>();
        assert_eq!(elements(&plan.shards), model);
        assert!((7_500_000_000..7_600_000_000).contains(&model), "{model}");
        assert_eq!(elements(&plan.heads[..1]), head);
        assert_eq!(elements(&plan.heads[1..]), proprio);

        // bf16 model and action head, f32 proprio projector; ~15 GB in 8 shards of ≤ 2 GiB.
        assert!(plan.shards.iter().chain(&plan.heads[..1]).flat_map(|f| &f.tensors).all(|t| t.dtype == DType::BF16));
        assert!(plan.heads[1].tensors.iter().all(|t| t.dtype == DType::F32));
        assert_eq!(plan.shards.len(), 8);
        assert!(plan.shards.iter().all(|s| s.bytes() <= STREAMED_SHARD_BYTES));
        assert_eq!(plan.shards[7].name, "model-00008-of-00008.safetensors");
        let index = plan.index();
        assert_eq!(index["metadata"]["total_size"], serde_json::json!(2 * model));
        assert_eq!(index["weight_map"].as_object().map(|m| m.len()), Some(plan.shards.iter().map(|s| s.tensors.len()).sum()));
        assert_eq!(index["weight_map"]["language_model.lm_head.weight"], serde_json::json!("model-00008-of-00008.safetensors"));
        assert_eq!(plan.heads[0].name, "action_head--150000_checkpoint.safetensors");
        assert_eq!(plan.bytes(), 2 * model + 2 * head + 4 * proprio);

        // The config the loaders read the sizes from.
        let c = &plan.config;
        let t = &c["text_config"];
        for (k, v) in [("vocab_size", 32064), ("hidden_size", 4096), ("intermediate_size", 11008), ("num_hidden_layers", 32), ("num_attention_heads", 32)] {
            assert_eq!(t[k], serde_json::json!(v), "{k}");
        }
        for (i, (d, depth, heads, mlp)) in [(1024, 24, 16, 4096), (1152, 27, 16, 4304)].into_iter().enumerate() {
            let a = &c["timm_model_args"][i];
            assert_eq!((a["embed_dim"].as_u64(), a["depth"].as_u64(), a["num_heads"].as_u64()), (Some(d), Some(depth), Some(heads)));
            let ratio = a["mlp_ratio"].as_f64().unwrap_or(0.0);
            assert_eq!((d as f64 * ratio) as u64, mlp, "timm's int(embed_dim × mlp_ratio)");
        }
        Ok(())
    }

    /// The streamed writer at the tiny size: the same tensor names as the in-memory synth, and a
    /// checkpoint the ordinary loader serves (the 7B takes this path with the shapes above).
    #[test]
    fn a_streamed_checkpoint_has_the_eager_names_and_loads_and_answers() -> Result<()> {
        use crate::policies::openvla_oft::{OftOptions, OpenVlaOft};
        use crate::policies::{Observation, Policy, PredictOptions};
        let (eager, streamed) = (scratch("eager"), scratch("streamed"));
        synth(&eager, Size::Tiny, 0, DType::BF16)?;
        let plan = synth_streamed(&streamed, Size::Tiny, 0, DType::BF16, 64 << 10)?;
        assert!(plan.shards.len() > 2, "{} shards", plan.shards.len());
        let keys = |d: &Path| -> Result<Vec<String>> { Ok(crate::checkpoint::Weights::open(d)?.keys().map(String::from).collect()) };
        assert_eq!(keys(&streamed)?, keys(&eager)?);
        let head = |d: &Path| -> Result<Vec<String>> {
            let mut k: Vec<String> = crate::checkpoint::load_state_dict(crate::checkpoint::find_oft_head(d, "action_head")?.path)?.into_keys().collect();
            k.sort();
            Ok(k)
        };
        assert_eq!(head(&streamed)?, head(&eager)?);
        let proprio = crate::checkpoint::load_state_dict(crate::checkpoint::find_oft_head(&streamed, "proprio_projector")?.path)?;
        assert!(proprio.values().all(|t| t.dtype() == DType::F32));
        for dtype in [DType::F32, DType::BF16] {
            let policy = OpenVlaOft::load(&streamed, OftOptions { dtype, ..OftOptions::default() })?;
            let image = crate::image::RgbImage::new(224, 224, (0..224 * 224 * 3).map(|i| (i * 7 % 251) as u8).collect())?;
            let obs = Observation { images: vec![image.clone(), image], proprio: Some(vec![0.1; 8]), instruction: "pick up the bowl".into() };
            let pred = policy.predict(&[(obs, PredictOptions::default())])?;
            let actions = &pred[0].actions;
            assert_eq!((actions.len(), actions[0].len()), (8, 7));
            assert!(actions.iter().flatten().all(|a| a.is_finite()), "{dtype:?}: {actions:?}");
        }
        remove(&eager)?;
        remove(&streamed)
    }
}
