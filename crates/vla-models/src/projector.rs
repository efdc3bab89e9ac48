//! Prismatic projectors: vision features and OpenVLA-OFT's proprio into the LLM's input
//! embedding space. Exact (erf) GELU between linears, as `nn.GELU()` computes.

use crate::nn::Linear;
use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use crate::nn::linear;

use crate::{Error, Result};

/// A stack of linears `fc1 … fcN` with GELU between them.
#[derive(Clone, Debug)]
pub struct GeluMlp {
    layers: Vec<Linear>,
}

impl GeluMlp {
    /// Loads `fc1 … fcN`, sizes read from the tensors (`fc1` input must be `in_dim`).
    pub fn new(in_dim: usize, num_layers: usize, vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::with_capacity(num_layers);
        let mut width = in_dim;
        for i in 1..=num_layers {
            let name = format!("fc{i}");
            let w = vb.pp(&name).get_unchecked("weight")?;
            let (out, inp) = w.dims2()?;
            if inp != width {
                return Err(Error::ShapeMismatch { name: format!("{}.weight", vb.pp(&name).prefix()), expected: vec![out, width], found: vec![out, inp] });
            }
            layers.push(linear(inp, out, vb.pp(&name))?);
            width = out;
        }
        Ok(Self { layers })
    }

    /// Prismatic's vision projector from its `arch_specifier`: `fused-gelu-mlp` has three
    /// linears, `gelu-mlp` two.
    pub fn vision(arch_specifier: &str, in_dim: usize, vb: VarBuilder) -> Result<Self> {
        let n = if arch_specifier.ends_with("fused-gelu-mlp") {
            3
        } else if arch_specifier.ends_with("gelu-mlp") {
            2
        } else {
            return Err(Error::Config(format!("arch_specifier `{arch_specifier}` is not supported (gelu-mlp, fused-gelu-mlp)")));
        };
        Self::new(in_dim, n, vb)
    }

    pub fn out_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.dims().0)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            if i > 0 {
                x = crate::nn::fused::gelu_erf(&x)?;
            }
            x = layer.forward(&x)?;
        }
        Ok(x)
    }
}
