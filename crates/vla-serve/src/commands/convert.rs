//! `vla-serve convert`: writes a CogACT `.pt` checkpoint's inference tensors once as sharded
//! safetensors (+ index) beside it or into `--out`; later loads mmap them instead of
//! unpickling the `.pt`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

#[derive(Args)]
pub struct ConvertArgs {
    /// CogACT checkpoint directory (`config.json`, `checkpoints/*.pt`) or `hf://org/repo`.
    #[arg(long)]
    checkpoint: String,
    /// Where to write the converted checkpoint (default: into the checkpoint directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Largest shard, in MiB.
    #[arg(long, default_value_t = 4096)]
    max_shard_mib: usize,
}

pub fn run(a: ConvertArgs) -> anyhow::Result<()> {
    let dir = vla_models::checkpoint::resolve(&a.checkpoint)?;
    let out = a.out.clone().unwrap_or_else(|| dir.clone());
    let t = std::time::Instant::now();
    let shards = vla_models::checkpoint::convert_checkpoint(&dir, &out, &vla_models::policies::cogact::TORCH_LAYOUT, a.max_shard_mib << 20)
        .with_context(|| format!("converting {}", dir.display()))?;
    let bytes: u64 = shards.iter().filter_map(|p| std::fs::metadata(p).ok()).map(|m| m.len()).sum();
    tracing::info!(out = %out.display(), shards = shards.len(), mib = bytes >> 20, secs = t.elapsed().as_secs_f64(), "converted");
    for s in &shards {
        println!("{}", s.display());
    }
    Ok(())
}
