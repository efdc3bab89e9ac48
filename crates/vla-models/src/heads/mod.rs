//! Action heads: OpenVLA-OFT's L1 MLPResNet and CogACT's DiT with its diffusion samplers.

pub mod dit;
mod mlp_resnet;

pub use dit::{Dit, DitConfig, SamplerKind, SamplingConfig, SamplingPlan};
pub use mlp_resnet::MlpResNetHead;
