//! The built-in demo policy: a tiny OpenVLA-OFT-architecture checkpoint with seeded random
//! weights, synthesized once into a cache directory and loaded by the ordinary loader.

use std::path::{Path, PathBuf};

use anyhow::Context;
use vla_models::synth::{openvla_oft, Size};

/// Fixed so every machine serves the same demo answers.
const DEMO_SEED: u64 = 0;
const DEMO_DIR: &str = "demo-openvla-oft-tiny-seed0";

/// `$XDG_CACHE_HOME/vla-serve`, else `~/.cache/vla-serve`, else the temp dir.
fn cache_root() -> PathBuf {
    let var = |n: &str| std::env::var_os(n).filter(|v| !v.is_empty()).map(PathBuf::from);
    var("XDG_CACHE_HOME").or_else(|| var("HOME").map(|h| h.join(".cache"))).unwrap_or_else(std::env::temp_dir).join("vla-serve")
}

/// The demo checkpoint directory, synthesized on first use.
pub fn checkpoint() -> anyhow::Result<PathBuf> {
    let dir = cache_root().join(DEMO_DIR);
    if !dir.is_dir() {
        synthesize(&dir)?;
    }
    Ok(dir)
}

/// Writes beside `dir` and renames, so concurrent servers never see a half-written one.
fn synthesize(dir: &Path) -> anyhow::Result<()> {
    let parent = dir.parent().context("demo directory has no parent")?;
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let tmp = parent.join(format!(".{DEMO_DIR}.{}", std::process::id()));
    openvla_oft::synth(&tmp, Size::Tiny, DEMO_SEED, candle_core::DType::F32).context("synthesizing the demo checkpoint")?;
    if let Err(e) = std::fs::rename(&tmp, dir) {
        let _ = std::fs::remove_dir_all(&tmp);
        // Another process won the race: its copy is identical.
        if !dir.is_dir() {
            return Err(e).with_context(|| format!("moving the demo checkpoint to {}", dir.display()));
        }
    }
    tracing::info!(dir = %dir.display(), "synthesized the demo checkpoint");
    Ok(())
}
