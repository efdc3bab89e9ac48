//! One-pass CPU kernels for the decoder's element-wise steps, in HF's order of roundings:
//! RMSNorm (f32 statistics, then the weight) and the gated MLP's `act(gate) · up`. Candle's
//! op-by-op versions make four to six full passes over each activation, each into a fresh
//! buffer; in bf16 they also widen and narrow at every step. Other devices and dtypes keep
//! the op-by-op form.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use half::bf16;
use rayon::prelude::*;

use super::blas::dense as slice;

/// Rows per parallel task.
const ROWS: usize = 16;

/// `x · rsqrt(mean(x²) + eps)` in f32, then `· w` after rounding to x's dtype (Llama, Qwen2),
/// or `· w` in f32 before it (Gemma, whose `w` is then `1 + weight` in f32). `None` when the
/// input is not a CPU f32/bf16 tensor with a matching weight.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f64, weight_in_f32: bool) -> candle_core::Result<Option<Tensor>> {
    let supported = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::BF16);
    let weight_ok = if weight_in_f32 { w.dtype() == DType::F32 } else { w.dtype() == x.dtype() };
    if !supported || !weight_ok {
        return Ok(None);
    }
    Ok(Some(x.contiguous()?.apply_op2_no_bwd(&w.contiguous()?, &RmsNorm { eps: eps as f32, weight_in_f32 })?))
}

struct RmsNorm {
    eps: f32,
    weight_in_f32: bool,
}

/// `1 / sqrt(mean(x²) + eps)` of one row, summed in f32 in order (as candle's mean).
fn inv_rms(row: impl Iterator<Item = f32>, n: usize, eps: f32) -> f32 {
    let sum: f32 = row.map(|v| v * v).sum();
    (sum / n as f32 + eps).sqrt().recip()
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = l1.shape().dims().last().copied().unwrap_or(1).max(1);
        if l2.shape().elem_count() != d {
            return Err(candle_core::Error::Msg(format!("rms norm: weight of {} for rows of {d}", l2.shape().elem_count())));
        }
        let eps = self.eps;
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(w)) => {
                let (x, w) = (slice(x, l1)?, slice(w, l2)?);
                let mut out = vec![0f32; x.len()];
                out.par_chunks_mut(d * ROWS).zip(x.par_chunks(d * ROWS)).for_each(|(o, x)| {
                    for (o, x) in o.chunks_mut(d).zip(x.chunks(d)) {
                        let inv = inv_rms(x.iter().copied(), d, eps);
                        for ((o, &x), &w) in o.iter_mut().zip(x).zip(w) {
                            *o = w * (x * inv);
                        }
                    }
                });
                CpuStorage::F32(out)
            }
            (CpuStorage::BF16(x), w) => {
                let x = slice(x, l1)?;
                let w: Vec<f32> = match w {
                    CpuStorage::F32(w) if self.weight_in_f32 => slice(w, l2)?.to_vec(),
                    CpuStorage::BF16(w) if !self.weight_in_f32 => slice(w, l2)?.iter().map(|v| v.to_f32()).collect(),
                    _ => return Err(candle_core::Error::Msg("rms norm: weight dtype".into())),
                };
                let in_f32 = self.weight_in_f32;
                let mut out = vec![bf16::ZERO; x.len()];
                out.par_chunks_mut(d * ROWS).zip(x.par_chunks(d * ROWS)).for_each(|(o, x)| {
                    for (o, x) in o.chunks_mut(d).zip(x.chunks(d)) {
                        let inv = inv_rms(x.iter().map(|v| v.to_f32()), d, eps);
                        for ((o, x), &w) in o.iter_mut().zip(x).zip(&w) {
                            let normed = x.to_f32() * inv;
                            // Llama rounds the normed row to bf16 before the (bf16) weight.
                            let normed = if in_f32 { normed } else { bf16::from_f32(normed).to_f32() };
                            *o = bf16::from_f32(normed * w);
                        }
                    }
                });
                CpuStorage::BF16(out)
            }
            _ => return Err(candle_core::Error::Msg("rms norm: f32 or bf16 only".into())),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// `silu(gate) · up` in one pass (each product rounded once in bf16 after the activation is
/// rounded, as torch's two ops do). `None` off the CPU or for other dtypes.
pub fn silu_mul(gate: &Tensor, up: &Tensor) -> candle_core::Result<Option<Tensor>> {
    if !gate.device().is_cpu() || gate.dtype() != up.dtype() || !matches!(gate.dtype(), DType::F32 | DType::BF16) || gate.dims() != up.dims() {
        return Ok(None);
    }
    Ok(Some(gate.contiguous()?.apply_op2_no_bwd(&up.contiguous()?, &SiluMul)?))
}

struct SiluMul;

/// Elements per parallel task.
const SPAN: usize = 1 << 14;

impl CustomOp2 for SiluMul {
    fn name(&self) -> &'static str {
        "fused-silu-mul"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(u)) => {
                let (g, u) = (slice(g, l1)?, slice(u, l2)?);
                let mut out = vec![0f32; g.len()];
                out.par_chunks_mut(SPAN).zip(g.par_chunks(SPAN).zip(u.par_chunks(SPAN))).for_each(|(o, (g, u))| super::simd::silu_mul(g, u, o));
                CpuStorage::F32(out)
            }
            (CpuStorage::BF16(g), CpuStorage::BF16(u)) => {
                let (g, u) = (slice(g, l1)?, slice(u, l2)?);
                let mut out = vec![bf16::ZERO; g.len()];
                out.par_chunks_mut(SPAN).zip(g.par_chunks(SPAN).zip(u.par_chunks(SPAN))).for_each(|(o, (g, u))| {
                    for ((o, g), u) in o.iter_mut().zip(g).zip(u) {
                        let a = bf16::from_f32(silu(g.to_f32())).to_f32();
                        *o = bf16::from_f32(a * u.to_f32());
                    }
                });
                CpuStorage::BF16(out)
            }
            _ => return Err(candle_core::Error::Msg("silu·mul: f32 or bf16 only".into())),
        };
        Ok((out, l1.shape().clone()))
    }
}

fn silu(x: f32) -> f32 {
    x / (1.0 + super::simd::exp(-x))
}

/// timm's exact GELU in one vectorized pass on CPU f32 tensors; candle's `gelu_erf` (a
/// scalar `erf` per element) elsewhere.
pub fn gelu_erf(x: &Tensor) -> candle_core::Result<Tensor> {
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        return x.gelu_erf();
    }
    let mut v = x.flatten_all()?.to_vec1::<f32>()?;
    v.par_chunks_mut(SPAN).for_each(super::simd::gelu_erf_inplace);
    Tensor::from_vec(v, x.shape(), x.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, D};

    /// Two bf16 ulps (2 · 2⁻⁷) of the largest value: the fused and op-by-op forms may round one
    /// product to neighbouring bf16 values.
    const BF16_TOL: f32 = 1.6e-2;

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let (a, b) = (a.to_dtype(DType::F32).unwrap(), b.to_dtype(DType::F32).unwrap());
        let err = (&a - &b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        err / b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// HF's RMSNorm written op by op: f32 statistics, Llama rounds before the weight.
    fn reference_rms(x: &Tensor, w: &Tensor, eps: f64, weight_in_f32: bool) -> Tensor {
        let xf = x.to_dtype(DType::F32).unwrap();
        let inv = (xf.sqr().unwrap().mean_keepdim(D::Minus1).unwrap() + eps).unwrap().sqrt().unwrap().recip().unwrap();
        let normed = xf.broadcast_mul(&inv).unwrap();
        if weight_in_f32 {
            normed.broadcast_mul(w).unwrap().to_dtype(x.dtype()).unwrap()
        } else {
            normed.to_dtype(x.dtype()).unwrap().broadcast_mul(w).unwrap()
        }
    }

    #[test]
    fn rms_norm_matches_the_op_by_op_form() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        // 37 rows: not a multiple of the task size; 129 columns.
        let x = (Tensor::randn(0f32, 1.0, (37, 129), &dev)? * 3.0)?;
        let w = Tensor::randn(1f32, 0.2, 129, &dev)?;
        let got = rms_norm(&x, &w, 1e-6, false)?.expect("f32 CPU is fused");
        assert!(max_rel(&got, &reference_rms(&x, &w, 1e-6, false)) < 1e-6);
        let got = rms_norm(&x, &w, 1e-6, true)?.expect("f32 CPU is fused");
        assert!(max_rel(&got, &reference_rms(&x, &w, 1e-6, true)) < 1e-6);
        // bf16: Llama's rounding order (bf16 weight) and Gemma's (f32 weight).
        let (xb, wb) = (x.to_dtype(DType::BF16)?, w.to_dtype(DType::BF16)?);
        let got = rms_norm(&xb, &wb, 1e-6, false)?.expect("bf16 CPU is fused");
        assert_eq!(got.dtype(), DType::BF16);
        assert!(max_rel(&got, &reference_rms(&xb, &wb, 1e-6, false)) < BF16_TOL);
        let got = rms_norm(&xb, &w, 1e-6, true)?.expect("bf16 with an f32 weight is fused");
        assert!(max_rel(&got, &reference_rms(&xb, &w, 1e-6, true)) < BF16_TOL);
        // A weight of the wrong width is an error, an unsupported dtype the op-by-op path.
        assert!(rms_norm(&x, &Tensor::ones(128, DType::F32, &dev)?, 1e-6, false).is_err());
        assert!(rms_norm(&x.to_dtype(DType::F16)?, &w.to_dtype(DType::F16)?, 1e-6, false)?.is_none());
        Ok(())
    }

    #[test]
    fn silu_mul_and_gelu_match_candle() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let g = (Tensor::randn(0f32, 1.0, (3, 41, 67), &dev)? * 4.0)?;
        let u = Tensor::randn(0f32, 1.0, (3, 41, 67), &dev)?;
        let want = (candle_nn::ops::silu(&g)? * &u)?;
        assert!(max_rel(&silu_mul(&g, &u)?.expect("fused"), &want) < 1e-6);
        let (gb, ub) = (g.to_dtype(DType::BF16)?, u.to_dtype(DType::BF16)?);
        let want = (candle_nn::ops::silu(&g)?.to_dtype(DType::BF16)? * &ub)?;
        assert!(max_rel(&silu_mul(&gb, &ub)?.expect("fused"), &want) < BF16_TOL);
        assert!(silu_mul(&g, &u.narrow(2, 0, 66)?)?.is_none(), "mismatched shapes take the op-by-op path");
        assert!(max_rel(&gelu_erf(&g)?, &g.gelu_erf()?) < 1e-6);
        assert_eq!(gelu_erf(&g)?.dims(), g.dims());
        Ok(())
    }
}
