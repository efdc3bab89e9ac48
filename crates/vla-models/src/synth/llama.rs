//! `synth llama`: a plain HF `LlamaForCausalLM` checkpoint (`config.json` +
//! `model.safetensors`), the decoder benchmark's model; PyTorch loads it unchanged.

use std::path::Path;

use candle_core::DType;

use super::openvla_oft::{llama, llama_config, LlamaSize};
use super::{create_dir, Size, TensorSet};
use crate::checkpoint::write_json;
use crate::Result;

pub fn synth(dir: &Path, size: Size, seed: u64, dtype: DType) -> Result<()> {
    create_dir(dir)?;
    let (s, vocab) = match size {
        Size::Tiny => (LlamaSize::TINY, 512),
        Size::Bench => (LlamaSize::BENCH, 32064),
        Size::Width7b => (LlamaSize::WIDTH_7B, 32000),
        Size::Full7b => return Err(super::full_7b_unsupported()),
    };
    let mut ts = TensorSet::new(seed, dtype);
    llama(&mut ts, "", &s, vocab)?;
    let tensors = ts.take_prefixed("");
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;
    write_json(&dir.join("config.json"), &llama_config(&s, vocab, 0))
}
