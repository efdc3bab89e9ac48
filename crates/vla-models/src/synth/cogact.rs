//! `synth cogact`: a seeded CogACT checkpoint in the converted layout the loader mmaps (the
//! official `.pt`'s component names, `vision_backbone.*`, `projector.*`, `llm_backbone.*`,
//! `action_model.*`, in two safetensors shards + index), `config.json` with CogACT's `vla`
//! section and the size fields (`timm_model_args`, `text_config`, `action_model_args`),
//! `dataset_statistics.json` (`fractal20220817_data`) and a Llama-style `tokenizer.json`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Tensor};
use serde_json::{json, Value};

use super::openvla_oft::{llama, llama_config, sizes, vit, vit_args};
use super::{create_dir, write_llama_tokenizer, write_sharded, Size, TensorSet};
use crate::checkpoint::write_json;
use crate::heads::DitConfig;
use crate::Result;

/// Learned-vocabulary padding of Prismatic's Llama-2 (`<PAD>` added, multiple of 64).
const VOCAB_MULTIPLE: usize = 64;
const UNNORM_KEY: &str = "fractal20220817_data";

/// The action model: tiny for tests, the official DiT-S sizes for benchmarks.
fn dit_config(size: Size, token_size: usize) -> (String, DitConfig) {
    match size {
        Size::Tiny => ("DiT-tiny".into(), DitConfig { depth: 2, hidden_size: 32, num_heads: 2, token_size, ..DitConfig::default() }),
        Size::Bench | Size::Width7b | Size::Full7b => {
            ("DiT-S".into(), DitConfig { depth: 6, hidden_size: 384, num_heads: 4, token_size, ..DitConfig::default() })
        }
    }
}

/// `action_model.net.*`, including the history embedder inference never reads.
fn action_model(ts: &mut TensorSet, c: &DitConfig) -> Result<()> {
    let (d, a, p) = (c.hidden_size, c.in_channels, "action_model.net.");
    ts.linear(&format!("{p}x_embedder.linear"), a, d, true)?;
    ts.linear(&format!("{p}history_embedder.linear"), a, d, true)?;
    ts.linear(&format!("{p}t_embedder.mlp.0"), 256, d, true)?;
    ts.linear(&format!("{p}t_embedder.mlp.2"), d, d, true)?;
    ts.linear(&format!("{p}z_embedder.linear"), c.token_size, d, true)?;
    ts.normal(format!("{p}z_embedder.uncondition"), &[1, c.token_size], 0.0, 1.0)?;
    ts.normal(format!("{p}positional_embedding"), &[c.num_positions(), d], 0.0, (d as f32).powf(-0.5))?;
    for i in 0..c.depth {
        let b = format!("{p}blocks.{i}.");
        ts.linear(&format!("{b}attn.qkv"), d, 3 * d, true)?;
        ts.linear(&format!("{b}attn.proj"), d, d, true)?;
        ts.linear(&format!("{b}mlp.fc1"), d, c.mlp_hidden(), true)?;
        ts.linear(&format!("{b}mlp.fc2"), c.mlp_hidden(), d, true)?;
    }
    ts.linear(&format!("{p}final_layer.linear"), d, a, true)
}

/// Google-robot-like magnitudes; the gripper passes through (mask false). The rotation bounds
/// are the dataset's ±1.5707/8 (about π/2), data rather than the constant.
#[allow(clippy::approx_constant)]
fn statistics() -> Value {
    let action = json!({
        "mean": [0.0069, 0.0060, -0.0127, -0.0119, 0.0119, 0.0101, 0.4558],
        "std": [0.0694, 0.0588, 0.0744, 0.1311, 0.0859, 0.1341, 0.4974],
        "max": [2.9984, 22.0909, 2.7507, 1.5707, 1.5386, 1.5707, 1.0],
        "min": [-2.0204, -5.4973, -2.0316, -1.5697, -1.5696, -1.5708, 0.0],
        "q01": [-0.2249, -0.1490, -0.2231, -0.3525, -0.4197, -0.4368, 0.0],
        "q99": [0.1788, 0.1432, 0.2187, 0.5837, 0.3524, 0.4473, 1.0],
        "mask": [true, true, true, true, true, true, false]
    });
    json!({UNNORM_KEY: {"action": action, "num_transitions": 3786400, "num_trajectories": 87212}})
}

fn config(vits: [Value; 2], text: Value, dit_name: &str, dit: &DitConfig) -> Result<Value> {
    let args = serde_json::to_value(dit).map_err(|e| crate::Error::Config(format!("action_model_args: {e}")))?;
    Ok(json!({
        "vla": {"vla_id": "prism-dinosiglip-224px+oxe+diffusion", "base_vlm": "prism-dinosiglip-224px+7b"},
        "future_action_window_size": dit.future_action_window_size,
        "past_action_window_size": dit.past_action_window_size,
        "action_model_type": dit_name, "use_ema": false,
        "timm_model_args": vits, "text_config": text, "action_model_args": args
    }))
}

/// CogACT keeps timm's LayerScale name `gamma` (OFT's HF export renames it `scale_factor`).
fn timm_names(tensors: HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    tensors.into_iter().map(|(k, v)| (k.replace(".scale_factor", ".gamma"), v)).collect()
}

/// Writes the checkpoint into `dir` (created if needed).
pub fn synth(dir: &Path, size: Size, seed: u64, dtype: DType) -> Result<()> {
    if size == Size::Full7b {
        return Err(super::full_7b_unsupported());
    }
    create_dir(dir)?;
    let s = sizes(size);
    let tokens = write_llama_tokenizer(dir)?;
    let vocab = ((tokens + 1).div_ceil(VOCAB_MULTIPLE) * VOCAB_MULTIPLE).max(s.min_vocab);
    let (dit_name, dit) = dit_config(size, s.llm.d);
    let mut ts = TensorSet::new(seed, dtype);
    vit(&mut ts, "vision_backbone.dino_featurizer.", &s.dino, true)?;
    vit(&mut ts, "vision_backbone.siglip_featurizer.", &s.siglip, false)?;
    let vd = s.dino.embed + s.siglip.embed;
    ts.linear("projector.projector.0", vd, 4 * vd, true)?;
    ts.linear("projector.projector.2", 4 * vd, s.llm.d, true)?;
    ts.linear("projector.projector.4", s.llm.d, s.llm.d, true)?;
    llama(&mut ts, "llm_backbone.llm.", &s.llm, vocab)?;
    action_model(&mut ts, &dit)?;
    let vision = timm_names(ts.take_prefixed("vision_backbone."));
    let rest = ts.take_prefixed("");
    write_sharded(dir, vec![vision, rest])?;
    write_json(&dir.join("dataset_statistics.json"), &statistics())?;
    let vits = [vit_args(&s.dino, true), vit_args(&s.siglip, false)];
    write_json(&dir.join("config.json"), &config(vits, llama_config(&s.llm, vocab, tokens), &dit_name, &dit)?)
}
