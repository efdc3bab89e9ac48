//! Loading any supported checkpoint: its family from `config.json`, then that family's loader
//! with the serving choices mapped onto its options.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};

use super::cogact::{CogAct, CogactOptions};
use super::llava_vla::{LlavaOptions, LlavaVla};
use super::openvla_oft::{OftOptions, OpenVlaOft};
use super::pi0::{Pi0, Pi0Options};
use super::Policy;
use crate::{Error, Result};

/// Serving choices that apply to every family (each family reads the ones it knows).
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
    pub device: Device,
    /// The process's CPU kernels (checked against any earlier load's; see [`crate::nn::kernels`]).
    pub kernels: crate::nn::kernels::CpuKernels,
    /// Load a checkpoint holding tensors its config does not use (deliberate truncation), with
    /// a warning; off: an error naming them ([`crate::checkpoint::WeightUse::check`]).
    pub allow_unused_weights: bool,
}

impl LoadChoices {
    /// Every choice at its default, on the CPU in `dtype`, under the process's chosen kernels.
    pub fn cpu(dtype: DType) -> Self {
        Self {
            dtype,
            unnorm_key: None,
            num_images: None,
            center_crop: None,
            default_uaor: None,
            libero_gripper: false,
            statistics: None,
            tokenizer: None,
            action_model_type: None,
            lens_dtype: None,
            device: Device::Cpu,
            kernels: crate::nn::kernels::chosen().clone(),
            allow_unused_weights: false,
        }
    }
}

/// The family key of a checkpoint: its `model_type`, `cogact` for CogACT's config (which has
/// none but a `vla` recipe object), `pi0` for openpi's converter config (none either,
/// but `paligemma_variant`) or LeRobot's (`"type": "pi0"`).
fn model_type(dir: &Path) -> Result<String> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|source| Error::Json { path: path.clone(), source })?;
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

/// Resolves `spec` (a directory or `hf://org/repo[@revision]`), loads the policy its
/// `config.json` names, and applies the choices every family shares (the lens dtype).
pub fn load(spec: &str, choices: &LoadChoices) -> Result<Box<dyn Policy>> {
    crate::nn::select_kernels(choices.kernels.clone()).map_err(|message| Error::InvalidInput { field: "kernels".into(), message })?;
    let mut policy = load_family(spec, choices)?;
    if let Some(dtype) = choices.lens_dtype {
        policy.decoder_mut().set_lens_dtype(dtype)?;
        tracing::info!(?dtype, "UaOR's logit lens reads a lower-precision copy of the LM head (approximate)");
    }
    Ok(policy)
}

fn load_family(spec: &str, choices: &LoadChoices) -> Result<Box<dyn Policy>> {
    let dir = crate::checkpoint::resolve(spec)?;
    let context = |family: &'static str| {
        let path = dir.clone();
        move |e: Error| Error::Load { family, path, source: Box::new(e) }
    };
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
                allow_unused_weights: choices.allow_unused_weights,
                ..d
            };
            Ok(Box::new(OpenVlaOft::load(&dir, opts).map_err(context("OpenVLA-OFT"))?))
        }
        "llava_qwen" => {
            let opts = LlavaOptions {
                dtype: choices.dtype,
                device: choices.device.clone(),
                statistics: choices.statistics.clone(),
                default_uaor: choices.default_uaor.clone(),
                allow_unused_weights: choices.allow_unused_weights,
                ..LlavaOptions::default()
            };
            Ok(Box::new(LlavaVla::load(&dir, opts).map_err(context("LLaVA-VLA"))?))
        }
        "cogact" => {
            let opts = CogactOptions {
                dtype: choices.dtype,
                device: choices.device.clone(),
                unnorm_key: choices.unnorm_key.clone(),
                tokenizer: choices.tokenizer.clone(),
                default_uaor: choices.default_uaor.clone(),
                action_model_type: choices.action_model_type.clone(),
                allow_unused_weights: choices.allow_unused_weights,
                ..CogactOptions::default()
            };
            Ok(Box::new(CogAct::load(&dir, opts).map_err(context("CogACT"))?))
        }
        "pi0" => {
            let opts = Pi0Options {
                dtype: choices.dtype,
                device: choices.device.clone(),
                asset_id: choices.unnorm_key.clone(),
                tokenizer: choices.tokenizer.clone(),
                default_uaor: choices.default_uaor.clone(),
                allow_unused_weights: choices.allow_unused_weights,
            };
            Ok(Box::new(Pi0::load(&dir, opts).map_err(context("π0"))?))
        }
        other => Err(Error::Checkpoint { path: dir.clone(), message: format!("model_type `{other}` is not a supported policy family") }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir_with(config: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("vla-family-{}-{:x}", std::process::id(), crate::rng::random_seed()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("config.json"), config).unwrap();
        dir
    }

    #[test]
    fn families_come_from_model_type_or_the_config_shape() {
        for (config, want) in [
            (r#"{"model_type": "openvla"}"#, "openvla"),
            (r#"{"vla": {"base_vlm": "x"}}"#, "cogact"),
            (r#"{"action_model_type": "DiT-S"}"#, "cogact"),
            (r#"{"paligemma_variant": "gemma_2b"}"#, "pi0"),
            (r#"{"type": "pi0"}"#, "pi0"),
            (r#"{"vla": "not an object"}"#, ""),
        ] {
            let dir = dir_with(config);
            assert_eq!(model_type(&dir).unwrap(), want, "{config}");
            std::fs::remove_dir_all(dir).unwrap();
        }
    }

    #[test]
    fn an_unknown_family_is_a_typed_error_naming_the_directory() {
        let dir = dir_with(r#"{"model_type": "bert"}"#);
        let choices = LoadChoices::cpu(DType::F32);
        let spec = dir.to_str().unwrap();
        let e = load(spec, &choices).err().unwrap();
        assert!(matches!(&e, Error::Checkpoint { path, .. } if path == &dir), "{e}");
        assert!(e.to_string().contains("model_type `bert` is not a supported policy family"), "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
