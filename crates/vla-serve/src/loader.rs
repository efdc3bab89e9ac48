//! Loading one configured model, with a log line per stage (sizes, times).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use vla_models::policies::Policy;

use crate::config::{parse_device, DeviceName, Family, ModelConfig, DEMO_CHECKPOINT};
use crate::load::{load_policy, LoadChoices};

/// Resolves, checks and loads `cfg`; `stage` reports progress for `/readyz`.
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
        statistics: None,
        tokenizer: None,
        device,
    };
    let spec = dir.to_str().with_context(|| format!("{}: path is not UTF-8", dir.display()))?;
    let policy = load_policy(spec, &choices)?;
    let info = policy.info();
    tracing::info!(model = name, family = %info.family, layers = info.num_layers, horizon = info.horizon, action_dim = info.action_dim, dtype = ?choices.dtype, secs = format_args!("{:.2}", t.elapsed().as_secs_f64()), "model ready");
    Ok(policy)
}

fn resolve(cfg: &ModelConfig) -> anyhow::Result<PathBuf> {
    if cfg.checkpoint == DEMO_CHECKPOINT {
        tracing::warn!(model = %cfg.name, "serving the built-in demo policy: random weights, its actions are meaningless");
        return crate::demo::checkpoint();
    }
    vla_models::checkpoint::resolve(&cfg.checkpoint).with_context(|| format!("model `{}`: checkpoint `{}`", cfg.name, cfg.checkpoint))
}

/// The loader places models on the CPU today; a GPU device fails early and clearly.
/// The candle device a config names (CUDA needs a `--features cuda` build).
fn device_of(device: &str) -> anyhow::Result<candle_core::Device> {
    match parse_device(device).map_err(anyhow::Error::msg)? {
        DeviceName::Cpu => Ok(candle_core::Device::Cpu),
        DeviceName::Cuda(i) => candle_core::Device::new_cuda(i).map_err(|e| anyhow::anyhow!("device `{device}`: {e}")),
    }
}

/// Fails before any download for families that have no loader yet.
fn check_family(family: Option<Family>) -> anyhow::Result<()> {
    match family {
        None | Some(Family::OpenvlaOft) | Some(Family::Cogact) | Some(Family::LlavaVla) => Ok(()),
        Some(f) => anyhow::bail!("family `{}` has no loader yet (openvla-oft, cogact, llava-vla)", f.as_str()),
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
