//! The building blocks of one decoder layer, on HF tensor names.

use crate::checkpoint::get_checked;
use crate::nn::Linear;
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;

use crate::nn::linear_b;

use super::config::{Activation, Arch, DecoderConfig};
use crate::Result;

/// RMSNorm computed in f32. Llama/Qwen2 cast back, then multiply by `w`; Gemma multiplies by
/// `1 + w` in f32, then casts (as HF does: the order matters in bf16).
#[derive(Clone, Debug)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
    gemma: bool,
}

impl RmsNorm {
    pub fn new(size: usize, eps: f64, arch: Arch, vb: VarBuilder) -> Result<Self> {
        let gemma = arch == Arch::Gemma;
        let w = get_checked(&vb, &[size], "weight")?;
        let weight = if gemma { (w.to_dtype(DType::F32)? + 1.0)? } else { w };
        Ok(Self { weight, eps, gemma })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(y) = crate::nn::fused::rms_norm(x, &self.weight, self.eps, self.gemma)? {
            return Ok(y);
        }
        let dtype = x.dtype();
        let xf = x.to_dtype(DType::F32)?;
        let inv = (xf.sqr()?.mean_keepdim(D::Minus1)? + self.eps)?.sqrt()?.recip()?;
        let normed = xf.broadcast_mul(&inv)?;
        if self.gemma {
            Ok(normed.broadcast_mul(&self.weight)?.to_dtype(dtype)?)
        } else {
            Ok(normed.to_dtype(dtype)?.broadcast_mul(&self.weight)?)
        }
    }
}

/// Rotate-half RoPE tables for explicit per-sample positions.
#[derive(Clone, Debug)]
pub struct Rotary {
    inv_freq: Vec<f32>,
}

impl Rotary {
    pub fn new(head_dim: usize, theta: f64) -> Self {
        let inv_freq = (0..head_dim).step_by(2).map(|i| (1.0 / theta.powf(i as f64 / head_dim as f64)) as f32).collect();
        Self { inv_freq }
    }

    /// `(cos, sin)`, each `[B, S, head_dim / 2]` in `dtype`, for positions `[B][S]`.
    pub fn tables(&self, positions: &[Vec<u32>], dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
        let (b, s, h) = (positions.len(), positions.first().map_or(0, Vec::len), self.inv_freq.len());
        let mut cos = Vec::with_capacity(b * s * h);
        let mut sin = Vec::with_capacity(b * s * h);
        for &p in positions.iter().flatten() {
            for &f in &self.inv_freq {
                let angle = p as f32 * f;
                cos.push(angle.cos());
                sin.push(angle.sin());
            }
        }
        let cos = Tensor::from_vec(cos, (b, s, h), dev)?.to_dtype(dtype)?;
        let sin = Tensor::from_vec(sin, (b, s, h), dev)?.to_dtype(dtype)?;
        Ok((cos, sin))
    }
}

/// Self-attention with grouped / multi-query heads.
#[derive(Clone, Debug)]
pub struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    pub fn new(cfg: &DecoderConfig, vb: VarBuilder) -> Result<Self> {
        let (d, hd) = (cfg.hidden_size, cfg.head_dim());
        let (heads, kv_heads) = (cfg.num_attention_heads, cfg.num_kv_heads());
        let qkv_bias = cfg.qkv_bias()?;
        Ok(Self {
            q_proj: linear_b(d, heads * hd, qkv_bias, vb.pp("q_proj"))?,
            k_proj: linear_b(d, kv_heads * hd, qkv_bias, vb.pp("k_proj"))?,
            v_proj: linear_b(d, kv_heads * hd, qkv_bias, vb.pp("v_proj"))?,
            o_proj: linear_b(heads * hd, d, cfg.o_bias()?, vb.pp("o_proj"))?,
            heads,
            kv_heads,
            head_dim: hd,
        })
    }

    fn split_heads(&self, x: &Tensor, heads: usize) -> Result<Tensor> {
        let (b, s, _) = x.dims3()?;
        Ok(x.reshape((b, s, heads, self.head_dim))?.transpose(1, 2)?.contiguous()?)
    }

    /// The new keys and values `[B, kv_heads, S, hd]` after RoPE, for `x` (already normed).
    pub fn keys_values(&self, x: &Tensor, rope: &(Tensor, Tensor)) -> Result<(Tensor, Tensor)> {
        let k = self.split_heads(&self.k_proj.forward(x)?, self.kv_heads)?;
        let k = candle_nn::rotary_emb::rope(&k, &rope.0, &rope.1)?;
        let v = self.split_heads(&self.v_proj.forward(x)?, self.kv_heads)?;
        Ok((k, v))
    }

    /// Attention output (after `o_proj`) of queries from `x` over all keys/values `kv`.
    pub fn attend(&self, x: &Tensor, rope: &(Tensor, Tensor), kv: &(Tensor, Tensor), mask: Option<&Tensor>) -> Result<Tensor> {
        let (b, s, _) = x.dims3()?;
        let q = self.split_heads(&self.q_proj.forward(x)?, self.heads)?;
        let q = candle_nn::rotary_emb::rope(&q, &rope.0, &rope.1)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let out = crate::nn::attention_in(&q, &kv.0, &kv.1, scale, mask, true, self.q_proj.dtype())?;
        let out = out.transpose(1, 2)?.reshape((b, s, self.heads * self.head_dim))?;
        Ok(self.o_proj.forward(&out)?)
    }
}

/// Gated MLP: `down(act(gate(x)) * up(x))`.
#[derive(Clone, Debug)]
pub struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    act: Activation,
}

impl Mlp {
    pub fn new(cfg: &DecoderConfig, vb: VarBuilder) -> Result<Self> {
        let (d, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate_proj: linear_b(d, i, false, vb.pp("gate_proj"))?,
            up_proj: linear_b(d, i, false, vb.pp("up_proj"))?,
            down_proj: linear_b(i, d, false, vb.pp("down_proj"))?,
            act: cfg.activation()?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let gate = self.gate_proj.forward(x)?;
        let up = self.up_proj.forward(x)?;
        if self.act == Activation::Silu {
            if let Some(h) = crate::nn::fused::silu_mul(&gate, &up)? {
                return Ok(self.down_proj.forward(&h)?);
            }
        }
        let gate = match self.act {
            Activation::Silu => candle_nn::ops::silu(&gate)?,
            Activation::GeluTanh => gate.gelu()?,
            Activation::GeluErf => crate::nn::fused::gelu_erf(&gate)?,
        };
        Ok(self.down_proj.forward(&(gate * up)?)?)
    }
}

/// One pre-norm decoder layer.
#[derive(Clone, Debug)]
pub struct DecoderLayer {
    pub input_layernorm: RmsNorm,
    pub self_attn: Attention,
    pub post_attention_layernorm: RmsNorm,
    pub mlp: Mlp,
}

impl DecoderLayer {
    pub fn new(cfg: &DecoderConfig, vb: VarBuilder) -> Result<Self> {
        let (d, eps, arch) = (cfg.hidden_size, cfg.rms_norm_eps, cfg.arch()?);
        Ok(Self {
            input_layernorm: RmsNorm::new(d, eps, arch, vb.pp("input_layernorm"))?,
            self_attn: Attention::new(cfg, vb.pp("self_attn"))?,
            post_attention_layernorm: RmsNorm::new(d, eps, arch, vb.pp("post_attention_layernorm"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }
}
