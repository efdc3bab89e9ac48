//! Action heads: OpenVLA-OFT's L1 MLPResNet (more families add theirs here).

mod mlp_resnet;

pub use mlp_resnet::MlpResNetHead;
