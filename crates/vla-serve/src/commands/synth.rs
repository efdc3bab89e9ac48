//! `vla-serve synth FAMILY --size tiny|bench|7b-width|7b --out DIR`.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use vla_models::synth::{self, Size};

use crate::config::DtypeName;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Family {
    #[value(name = "openvla-oft")]
    OpenvlaOft,
    #[value(name = "cogact")]
    Cogact,
    #[value(name = "llava-vla")]
    LlavaVla,
    #[value(name = "pi0")]
    Pi0,
    /// A plain HF Llama causal LM (the decoder benchmark's model).
    Llama,
}

#[derive(Args)]
pub struct SynthArgs {
    family: Family,
    /// `tiny`, `bench`, `7b-width` (Llama-2-7B's layer width on 2 layers; llama, openvla-oft,
    /// cogact) or `7b` (every layer at the real shapes, ~15 GB in bf16, written one tensor at
    /// a time; openvla-oft).
    #[arg(long, default_value = "tiny")]
    size: String,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Stored dtype (the official checkpoints are bf16).
    #[arg(long, value_enum, default_value = "bf16")]
    dtype: DtypeName,
}

pub fn run(a: SynthArgs) -> anyhow::Result<()> {
    let size: Size = a.size.parse()?;
    let t0 = std::time::Instant::now();
    match a.family {
        Family::OpenvlaOft => synth::openvla_oft::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::Cogact => synth::cogact::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::LlavaVla => synth::llava_vla::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::Pi0 => synth::pi0::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::Llama => synth::llama::synth(&a.out, size, a.seed, a.dtype.dtype())?,
    }
    tracing::info!(out = %a.out.display(), seconds = t0.elapsed().as_secs_f64(), "synthesized checkpoint (random weights: its actions are meaningless)");
    Ok(())
}
