//! `vla-serve synth FAMILY --size tiny|bench --out DIR`.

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
    match a.family {
        Family::OpenvlaOft => synth::openvla_oft::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::Cogact => synth::cogact::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::LlavaVla => synth::llava_vla::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::Pi0 => synth::pi0::synth(&a.out, size, a.seed, a.dtype.dtype())?,
        Family::Llama => synth::llama::synth(&a.out, size, a.seed, a.dtype.dtype())?,
    }
    tracing::info!(out = %a.out.display(), "synthesized checkpoint (random weights: its actions are meaningless)");
    Ok(())
}
