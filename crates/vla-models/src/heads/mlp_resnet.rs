//! OpenVLA-OFT's L1-regression action head (`L1RegressionActionHead.model`, an MLPResNet).
//!
//! Per chunk step: LayerNorm(A·d) → Linear → ReLU → blocks of `x + ReLU(Linear(LN x))` →
//! LayerNorm → Linear → A. LayerNorm eps is torch's default 1e-5.

use crate::nn::Linear;
use candle_core::{Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

use crate::nn::{layer_norm, linear};

use crate::{Error, Result};

const LN_EPS: f64 = 1e-5;

#[derive(Clone, Debug)]
struct ResBlock {
    norm: LayerNorm,
    fc: Linear,
}

#[derive(Clone, Debug)]
pub struct MlpResNetHead {
    layer_norm1: LayerNorm,
    fc1: Linear,
    blocks: Vec<ResBlock>,
    layer_norm2: LayerNorm,
    fc2: Linear,
    action_dim: usize,
    hidden: usize,
}

fn ln(size: usize, vb: VarBuilder) -> Result<LayerNorm> {
    layer_norm(size, LN_EPS, vb)
}

impl MlpResNetHead {
    /// `vb` at the head's `model.` (after the `module.` prefix is stripped); sizes from the
    /// tensors: `fc1` is `[d, A·d]`, `fc2` is `[A, d]`, blocks counted by name.
    pub fn new(llm_dim: usize, vb: VarBuilder) -> Result<Self> {
        let fc2_w = vb.pp("fc2").get_unchecked("weight")?;
        let (action_dim, hidden) = fc2_w.dims2()?;
        let input = action_dim * llm_dim;
        let mut blocks = Vec::new();
        while vb.contains_tensor(&format!("mlp_resnet_blocks.{}.ffn.1.weight", blocks.len())) {
            let b = vb.pp(format!("mlp_resnet_blocks.{}.ffn", blocks.len()));
            blocks.push(ResBlock { norm: ln(hidden, b.pp("0"))?, fc: linear(hidden, hidden, b.pp("1"))? });
        }
        if blocks.is_empty() {
            return Err(Error::MissingTensor { name: "model.mlp_resnet_blocks.0.ffn.1.weight".into(), expected: vec![hidden, hidden] });
        }
        Ok(Self {
            layer_norm1: ln(input, vb.pp("layer_norm1"))?,
            fc1: linear(input, hidden, vb.pp("fc1"))?,
            blocks,
            layer_norm2: ln(hidden, vb.pp("layer_norm2"))?,
            fc2: linear(hidden, action_dim, vb.pp("fc2"))?,
            action_dim,
            hidden,
        })
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    pub fn hidden_dim(&self) -> usize {
        self.hidden
    }

    /// Action read-out states `[B, chunk·A, d]` → normalized actions `[B, chunk, A]`.
    pub fn forward(&self, states: &Tensor) -> Result<Tensor> {
        let (b, rows, d) = states.dims3()?;
        let chunk = rows / self.action_dim;
        if chunk * self.action_dim != rows {
            return Err(Error::Config(format!("{rows} action states are not a multiple of {}", self.action_dim)));
        }
        // Row-major: step t takes rows 7t..7t+6, concatenated.
        let x = states.reshape((b, chunk, self.action_dim * d))?;
        let mut x = self.fc1.forward(&self.layer_norm1.forward(&x)?)?.relu()?;
        for block in &self.blocks {
            x = (&x + block.fc.forward(&block.norm.forward(&x)?)?.relu()?)?;
        }
        Ok(self.fc2.forward(&self.layer_norm2.forward(&x)?)?)
    }
}
