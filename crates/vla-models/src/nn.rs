//! Layer constructors whose load errors name the tensor with its expected and found shape
//! (candle's own say only `cannot find tensor <name>`).

use candle_core::Tensor;
use candle_nn::{LayerNorm, Linear, VarBuilder};

use crate::checkpoint::get_checked;
use crate::Result;

pub fn get(vb: &VarBuilder, shape: &[usize], name: &str) -> Result<Tensor> {
    get_checked(vb, shape, name)
}

/// `Linear` from `weight` `[out, in]` and, when `bias`, `bias` `[out]`.
pub fn linear_b(inp: usize, out: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let w = get(&vb, &[out, inp], "weight")?;
    let b = if bias { Some(get(&vb, &[out], "bias")?) } else { None };
    Ok(Linear::new(w, b))
}

pub fn linear(inp: usize, out: usize, vb: VarBuilder) -> Result<Linear> {
    linear_b(inp, out, true, vb)
}

/// torch `LayerNorm` (weight and bias).
pub fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm::new(get(&vb, &[size], "weight")?, get(&vb, &[size], "bias")?, eps))
}
