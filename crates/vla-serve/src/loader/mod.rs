//! Loading one configured model, with a log line per stage (sizes, times).

pub mod demo;
pub mod policy;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use vla_models::policies::Policy;

use crate::config::{parse_device, DeviceName, Family, ModelConfig, DEMO_CHECKPOINT};
use crate::loader::policy::{load_policy, LoadChoices};

/// Resolves, checks and loads `cfg`; `stage` reports progress for `/readyz`. Errors do not name
/// the model: each caller names it once (the engine's state, `serve`'s exit message, the
/// `--model` of `trace` and `calibrate`).
pub fn load(cfg: &ModelConfig, stage: &dyn Fn(&str)) -> anyhow::Result<Box<dyn Policy>> {
    let name = cfg.name.as_str();
    let device = device_of(&cfg.device)?;
    check_family(cfg.family)?;
    stage("resolving checkpoint");
    let t = Instant::now();
    let dir = resolve(cfg)?;
    let (files, bytes) = dir_size(&dir);
    tracing::info!(model = name, dir = %dir.display(), files, mib = format_args!("{:.1}", bytes as f64 / (1 << 20) as f64), secs = format_args!("{:.2}", t.elapsed().as_secs_f64()), "checkpoint resolved");
    stage("loading weights");
    let t = Instant::now();
    let choices = LoadChoices {
        dtype: cfg.dtype.dtype(),
        unnorm_key: cfg.unnorm_key.clone(),
        num_images: cfg.num_images,
        center_crop: cfg.center_crop,
        default_uaor: cfg.default_uaor()?,
        libero_gripper: false,
        statistics: cfg.statistics.as_deref().map(|s| side_file("statistics", s)).transpose()?,
        tokenizer: cfg.tokenizer.as_deref().map(|s| side_file("tokenizer", s)).transpose()?,
        action_model_type: cfg.action_model_type.clone(),
        lens_dtype: cfg.lens_dtype.map(|d| d.dtype()),
        device,
        kernels: vla_models::nn::kernels::chosen().clone(),
        allow_unused_weights: cfg.allow_unused_weights,
    };
    let spec = dir.to_str().with_context(|| format!("{}: path is not UTF-8", dir.display()))?;
    let policy = load_policy(spec, &choices)?;
    let info = policy.info();
    // A config that names a family must get that family (catches a checkpoint path mix-up).
    if let Some(f) = cfg.family {
        anyhow::ensure!(f.as_str() == info.family, "the config names family `{}`, the checkpoint holds `{}`", f.as_str(), info.family);
    }
    tracing::info!(model = name, family = %info.family, layers = info.num_layers, horizon = info.horizon, action_dim = info.action_dim, dtype = ?choices.dtype, secs = format_args!("{:.2}", t.elapsed().as_secs_f64()), "model ready");
    Ok(policy)
}

fn resolve(cfg: &ModelConfig) -> anyhow::Result<PathBuf> {
    if cfg.checkpoint == DEMO_CHECKPOINT {
        tracing::warn!(model = %cfg.name, "serving the built-in demo policy: random weights, its actions are meaningless");
        return crate::loader::demo::checkpoint();
    }
    vla_models::checkpoint::resolve(&cfg.checkpoint).with_context(|| format!("checkpoint `{}`", cfg.checkpoint))
}

/// A file the checkpoint lacks: a local path as given, or an `hf://` repo's snapshot dir.
fn side_file(key: &str, spec: &str) -> anyhow::Result<PathBuf> {
    if spec.starts_with("hf://") {
        return vla_models::checkpoint::resolve(spec).with_context(|| format!("{key} `{spec}`"));
    }
    let path = PathBuf::from(spec);
    anyhow::ensure!(path.exists(), "{key} `{spec}` does not exist");
    Ok(path)
}

/// The candle device a config names (CUDA needs a `--features cuda` build).
pub fn device_of(device: &str) -> anyhow::Result<candle_core::Device> {
    match parse_device(device).map_err(anyhow::Error::msg)? {
        DeviceName::Cpu => Ok(candle_core::Device::Cpu),
        DeviceName::Cuda(i) => candle_core::Device::new_cuda(i).map_err(|e| anyhow::anyhow!("device `{device}`: {e}")),
    }
}

/// Fails before any download for families that have no loader yet (today every family has
/// one; the exhaustive match makes a new family decide here).
fn check_family(family: Option<Family>) -> anyhow::Result<()> {
    match family {
        None | Some(Family::OpenvlaOft | Family::Cogact | Family::LlavaVla | Family::Pi0) => Ok(()),
    }
}

fn dir_size(dir: &Path) -> (usize, u64) {
    let Ok(entries) = std::fs::read_dir(dir) else { return (0, 0) };
    entries
        // Hub snapshots hold symlinks into the blob store: follow them.
        .filter_map(|e| std::fs::metadata(e.ok()?.path()).ok())
        .filter(|m| m.is_file())
        .fold((0, 0), |(n, b), m| (n + 1, b + m.len()))
}
