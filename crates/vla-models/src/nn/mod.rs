//! Layer constructors whose load errors name the tensor with its expected and found shape
//! (candle's own say only `cannot find tensor <name>`).

pub mod attention;
pub mod blas;
pub mod fused;
pub mod panels;
pub mod simd;

pub use attention::{attention, attention_ops, repeat_kv};

use std::sync::atomic::{AtomicU64, Ordering};

/// Multiply-add FLOPs (2 per MAC) run by every `Linear` and [`attention`] of the process, for
/// benchmarks' achieved-GFLOP/s figures; one relaxed add per call.
static MATMUL_FLOPS: AtomicU64 = AtomicU64::new(0);

pub fn matmul_flops() -> u64 {
    MATMUL_FLOPS.load(Ordering::Relaxed)
}

pub(crate) fn count_matmul(m: usize, n: usize, k: usize) {
    MATMUL_FLOPS.fetch_add(2 * (m * n * k) as u64, Ordering::Relaxed);
}

use candle_core::{DType, Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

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

/// `a · bᵀ` as a bias-free [`Linear`] with weight `b`: counted, and on the system BLAS where
/// that serves Linears (UaOR's retrieval runs on the model's kernels).
pub fn matmul_t(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    Linear::new(b.clone(), None).forward(a)
}

/// torch `LayerNorm` (weight and bias).
pub fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm::new(get(&vb, &[size], "weight")?, get(&vb, &[size], "bias")?, eps))
}

/// torch's `Linear` (`x · wᵀ + b`): candle's, or the opt-in system BLAS ([`blas`]) for CPU f32.
#[derive(Clone, Debug)]
pub struct Linear {
    inner: candle_nn::Linear,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { inner: candle_nn::Linear::new(weight, bias) }
    }

    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.inner.bias()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let w = self.inner.weight();
        if let (Some(&k), Ok(n)) = (x.dims().last(), w.dim(0)) {
            count_matmul(x.elem_count() / k.max(1), n, k);
        }
        match blas::get() {
            Some(b) if x.device().is_cpu() && x.dtype() == w.dtype() && (x.dtype() == DType::F32 || (x.dtype() == DType::BF16 && b.has_bf16())) => {
                let y = b.linear(x, w)?;
                match self.inner.bias() {
                    Some(bias) => y.broadcast_add(bias),
                    None => Ok(y),
                }
            }
            _ => self.inner.forward(x),
        }
    }
}

/// A large projection read a few rows at a time: the LM head, for UaOR's logit lens and
/// next-token logits. Its weight is packed once and the plain copy dropped, since a GEMM would
/// otherwise re-pack all of it on every call: by the system BLAS where one can ([`blas`]),
/// else, for CPU f32 with AVX2 + FMA, in our panels ([`panels`]); otherwise a plain [`Linear`].
#[derive(Debug)]
pub enum Head {
    Plain(Linear),
    Packed(blas::PackedWeight),
    Panels(panels::PanelWeight),
}

/// `VLA_SERVE_PANEL_HEAD=off` keeps the LM head a plain Linear on candle's GEMM (to measure the
/// panels against it; the outputs differ only in f32 rounding).
fn panels_enabled() -> bool {
    !matches!(std::env::var("VLA_SERVE_PANEL_HEAD").as_deref(), Ok("off" | "0"))
}

impl Head {
    /// Packs `weight` `[out, in]` when a loaded BLAS can (CPU, f32), or in panels (CPU f32).
    pub fn new(weight: Tensor) -> candle_core::Result<Self> {
        let cpu_f32 = weight.device().is_cpu() && weight.dtype() == DType::F32;
        match blas::get() {
            Some(b) if weight.device().is_cpu() && b.can_pack(weight.dtype()) => Ok(Self::Packed(b.pack(&weight)?)),
            None if cpu_f32 && panels_enabled() && panels::PanelWeight::supported() => Ok(Self::Panels(panels::PanelWeight::pack(&weight)?)),
            _ => Ok(Self::Plain(Linear::new(weight, None))),
        }
    }

    /// Unpacked, whatever the BLAS (a head that shares the embedding matrix).
    pub fn plain(weight: Tensor) -> Self {
        Self::Plain(Linear::new(weight, None))
    }

    pub fn dtype(&self) -> DType {
        match self {
            Self::Plain(l) => l.weight().dtype(),
            Self::Packed(p) => p.dtype(),
            Self::Panels(p) => p.dtype(),
        }
    }
}

impl Module for Head {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let count = |(n, k): (usize, usize)| count_matmul(x.elem_count() / k.max(1), n, k);
        match self {
            Self::Plain(l) => l.forward(x),
            Self::Packed(p) => {
                count(p.dims());
                p.forward(x)
            }
            Self::Panels(p) => {
                count(p.dims());
                p.forward(x)
            }
        }
    }
}
