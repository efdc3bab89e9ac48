//! Loading a policy from a checkpoint directory by its `config.json`'s family.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::DType;
use vla_models::policies::cogact::{CogAct, CogactOptions};
use vla_models::policies::llava_vla::{LlavaOptions, LlavaVla};
use vla_models::policies::openvla_oft::{OftOptions, OpenVlaOft};
use vla_models::policies::pi0::{Pi0, Pi0Options};
use vla_models::policies::Policy;

/// Serving choices that apply to every family.
#[derive(Clone, Debug)]
pub struct LoadChoices {
    pub dtype: DType,
    pub unnorm_key: Option<String>,
    pub num_images: Option<usize>,
    pub center_crop: Option<bool>,
    pub default_uaor: Option<uaor::Params>,
    /// OpenVLA-OFT: apply LIBERO's gripper convention to the last action dimension.
    pub libero_gripper: bool,
    /// LLaVA-VLA: CALVIN `statistics.yaml` (default: inside the checkpoint).
    pub statistics: Option<PathBuf>,
    /// CogACT: a `tokenizer.json` when the checkpoint has none (the official repos ship none).
    pub tokenizer: Option<PathBuf>,
    /// CogACT: `DiT-S` / `DiT-B` / `DiT-L`, overriding `config.json`.
    pub action_model_type: Option<String>,
    /// Opt-in approximation: UaOR's logit lens through an LM-head copy in this dtype.
    pub lens_dtype: Option<DType>,
    pub device: candle_core::Device,
}

/// The family key of a checkpoint: its `model_type`, `cogact` for CogACT's config (which has
/// none but a `vla` recipe object), `pi0` for openpi's converter config (none either,
/// but `paligemma_variant`) or LeRobot's (`"type": "pi0"`).
fn model_type(dir: &Path) -> anyhow::Result<String> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if let Some(m) = v.get("model_type").and_then(|m| m.as_str()) {
        return Ok(m.to_string());
    }
    // Official CogACT configs hold only the training recipe under `vla` (the DiT size is the
    // caller's); small checkpoints also name `action_model_type`.
    let family = if v.get("action_model_type").is_some() || v.get("vla").is_some_and(|r| r.is_object()) {
        "cogact"
    } else if v.get("paligemma_variant").is_some() || v.get("type").and_then(|t| t.as_str()) == Some("pi0") {
        "pi0"
    } else {
        ""
    };
    Ok(family.to_string())
}

pub fn load_policy(spec: &str, choices: &LoadChoices) -> anyhow::Result<Box<dyn Policy>> {
    let mut policy = load_family(spec, choices)?;
    tracing::debug!(dtype = ?choices.dtype, cpu_f32_kernel = %vla_models::nn::f32_kernel(), "policy loaded");
    if let Some(dtype) = choices.lens_dtype {
        policy.decoder_mut().set_lens_dtype(dtype)?;
        tracing::info!(?dtype, "UaOR's logit lens reads a lower-precision copy of the LM head (approximate)");
    }
    Ok(policy)
}

fn load_family(spec: &str, choices: &LoadChoices) -> anyhow::Result<Box<dyn Policy>> {
    let dir = vla_models::checkpoint::resolve(spec)?;
    match model_type(&dir)?.as_str() {
        "openvla" => {
            let d = OftOptions::default();
            let opts = OftOptions {
                dtype: choices.dtype,
                device: choices.device.clone(),
                unnorm_key: choices.unnorm_key.clone(),
                num_images: choices.num_images.unwrap_or(d.num_images),
                center_crop: choices.center_crop.unwrap_or(d.center_crop),
                default_uaor: choices.default_uaor.clone(),
                libero_gripper: choices.libero_gripper,
                ..d
            };
            Ok(Box::new(OpenVlaOft::load(&dir, opts).with_context(|| format!("loading OpenVLA-OFT from {}", dir.display()))?))
        }
        "llava_qwen" => {
            let opts = LlavaOptions {
                dtype: choices.dtype,
                device: choices.device.clone(),
                statistics: choices.statistics.clone(),
                default_uaor: choices.default_uaor.clone(),
                ..LlavaOptions::default()
            };
            Ok(Box::new(LlavaVla::load(&dir, opts).with_context(|| format!("loading LLaVA-VLA from {}", dir.display()))?))
        }
        "cogact" => {
            let opts = CogactOptions {
                dtype: choices.dtype,
                device: choices.device.clone(),
                unnorm_key: choices.unnorm_key.clone(),
                tokenizer: choices.tokenizer.clone(),
                default_uaor: choices.default_uaor.clone(),
                action_model_type: choices.action_model_type.clone(),
                ..CogactOptions::default()
            };
            Ok(Box::new(CogAct::load(&dir, opts).with_context(|| format!("loading CogACT from {}", dir.display()))?))
        }
        "pi0" => {
            let opts = Pi0Options {
                dtype: choices.dtype,
                device: choices.device.clone(),
                asset_id: choices.unnorm_key.clone(),
                tokenizer: choices.tokenizer.clone(),
                default_uaor: choices.default_uaor.clone(),
            };
            Ok(Box::new(Pi0::load(&dir, opts).with_context(|| format!("loading π0 from {}", dir.display()))?))
        }
        other => anyhow::bail!("{}: model_type `{other}` is not a supported policy family", dir.display()),
    }
}
