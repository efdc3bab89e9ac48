//! Action heads: OpenVLA-OFT's L1 MLPResNet, CogACT's DiT with its diffusion samplers, π0's
//! flow-matching action expert.

pub mod dit;
pub mod flow_matching;
mod mlp_resnet;
pub mod rtc;

pub use dit::{Dit, DitConfig, SamplerKind, SamplingConfig, SamplingPlan};
pub use flow_matching::{FlowMatchingConfig, FlowMatchingExpert};
pub use mlp_resnet::MlpResNetHead;
