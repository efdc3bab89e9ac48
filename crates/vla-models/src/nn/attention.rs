//! Scaled dot-product attention, one function for every module (decoder, ViTs, DiT).
//!
//! The plain path is candle's tensor ops. When the opt-in system BLAS is active and
//! everything is CPU f32, a fused path runs each head as two `sgemm`s around an in-place
//! masked softmax: no score tensor per op, no copies of grouped K/V, no candle GEMM.

use candle_core::cpu::kernels::VecOps;
use candle_core::{CpuStorage, DType, Storage, Tensor};
use rayon::prelude::*;

use super::blas::{self, Blas};
use crate::Result;

/// `softmax(q·kᵀ·scale + mask)·v` per head.
///
/// `q` is `[B, H, S, hd]`, `k`/`v` `[B, Hkv, T, hd]` with `H` a multiple of `Hkv` (grouped
/// queries), `mask` additive and broadcastable to `[B, H, S, T]`. With `f32_softmax` the
/// scores are cast to f32 before the mask and the softmax and the probabilities back to `v`'s
/// dtype (HF's eager attention); otherwise everything stays in the inputs' dtype.
/// Returns `[B, H, S, hd]`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>, f32_softmax: bool) -> Result<Tensor> {
    if let (Ok((b, h, s, hd)), Ok(t)) = (q.dims4(), k.dim(2)) {
        super::count_matmul(2 * b * h * s, t, hd);
    }
    if let Some(b) = blas::get() {
        if fused_applies(q, k, v, mask) {
            return fused(b, q, k, v, scale, mask);
        }
        // bf16 with an f32 softmax: the same fused f32 core, between casts. Scores are not
        // rounded to bf16 before the softmax as eager torch does, so this is closer to exact.
        if f32_softmax && q.dtype() == DType::BF16 && q.device().is_cpu() {
            let (q, k, v) = (q.to_dtype(DType::F32)?, k.to_dtype(DType::F32)?, v.to_dtype(DType::F32)?);
            if fused_applies(&q, &k, &v, mask) {
                return Ok(fused(b, &q, &k, &v, scale, mask)?.to_dtype(DType::BF16)?);
            }
        }
    }
    let groups = q.dim(1)? / k.dim(1)?;
    let (k, v) = (repeat_kv(k, groups)?, repeat_kv(v, groups)?);
    let scores = (q.matmul(&k.t()?)? * scale)?;
    let scores = if f32_softmax { scores.to_dtype(DType::F32)? } else { scores };
    let scores = match mask {
        Some(m) => scores.broadcast_add(m)?,
        None => scores,
    };
    let probs = candle_nn::ops::softmax_last_dim(&scores)?;
    let probs = if f32_softmax { probs.to_dtype(v.dtype())? } else { probs };
    Ok(probs.matmul(&v)?)
}

/// `[B, Hkv, T, hd]` → `[B, Hkv·groups, T, hd]`, each KV head repeated for its query group.
pub fn repeat_kv(x: &Tensor, groups: usize) -> Result<Tensor> {
    if groups == 1 {
        return Ok(x.clone());
    }
    let (b, kv, t, hd) = x.dims4()?;
    Ok(x.unsqueeze(2)?.expand((b, kv, groups, t, hd))?.reshape((b, kv * groups, t, hd))?)
}

fn fused_applies(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> bool {
    let all_f32 = [q, k, v].iter().chain(mask.iter()).all(|t| t.dtype() == DType::F32 && t.device().is_cpu());
    let shapes = match (q.dims4(), k.dims4(), v.dims4()) {
        (Ok((b, h, _, hd)), Ok((bk, hk, t, hdk)), Ok(vd)) => {
            b == bk && hk > 0 && h % hk == 0 && hd == hdk && vd == (bk, hk, t, hdk)
        }
        _ => false,
    };
    all_f32 && shapes && mask.is_none_or(|m| m.rank() == 4)
}

/// Raw f32 values of a contiguous CPU tensor (copied out of candle's storage lock).
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let (Storage::Cpu(CpuStorage::F32(data)), Some((start, end))) = (&*storage, layout.contiguous_offsets()) else {
        return Err(crate::Error::Config("fused attention: expected contiguous CPU f32".into()));
    };
    Ok(f(&data[start..end]))
}

fn fused(b: &'static Blas, q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>) -> Result<Tensor> {
    let ((nb, h, s, hd), (_, hk, t, _)) = (q.dims4()?, k.dims4()?);
    // The mask as one [S, T] block per (batch, head), broadcast by index.
    let mask = match mask {
        Some(m) => {
            let (mb, mh, ms, mt) = m.dims4()?;
            if (mb != 1 && mb != nb) || (mh != 1 && mh != h) || (ms != 1 && ms != s) || (mt != 1 && mt != t) {
                return Err(crate::Error::Config(format!("attention mask {:?} does not broadcast to [{nb}, {h}, {s}, {t}]", m.dims())));
            }
            Some((m.broadcast_as((mb, mh, s, t))?.contiguous()?.flatten_all()?.to_vec1::<f32>()?, mb, mh))
        }
        None => None,
    };
    let mut out = vec![0f32; nb * h * s * hd];
    with_f32(q, |q| {
        with_f32(k, |k| {
            with_f32(v, |v| {
                let mut scores = vec![0f32; s * t];
                out.chunks_mut(s * hd).enumerate().try_for_each(|(bh, out)| {
                    let (bi, hi) = (bh / h, bh % h);
                    let kvh = bi * hk + hi / (h / hk);
                    let (qh, kh, vh) = (&q[bh * s * hd..][..s * hd], &k[kvh * t * hd..][..t * hd], &v[kvh * t * hd..][..t * hd]);
                    b.sgemm(false, true, s, t, hd, scale as f32, qh, kh, 0.0, &mut scores)?;
                    let block = mask.as_ref().map(|(m, mb, mh)| {
                        let idx = (if *mb == 1 { 0 } else { bi }) * mh + if *mh == 1 { 0 } else { hi };
                        &m[idx * s * t..][..s * t]
                    });
                    softmax_rows(&mut scores, t, block);
                    b.sgemm(false, false, s, hd, t, 1.0, &scores, vh, 0.0, out)
                })
            })
        })
    })????;
    Ok(Tensor::from_vec(out, (nb, h, s, hd), q.device())?)
}

/// Row-wise `softmax(x + mask)` in place, as candle's `softmax_last_dim` computes it.
fn softmax_rows(x: &mut [f32], width: usize, mask: Option<&[f32]>) {
    let body = |(row, m): (&mut [f32], Option<&[f32]>)| {
        if let Some(m) = m {
            row.iter_mut().zip(m).for_each(|(x, m)| *x += m);
        }
        let mut max = f32::NEG_INFINITY;
        // SAFETY: `row` holds `width` values.
        unsafe { f32::vec_reduce_max(row.as_ptr(), &mut max, width) };
        super::simd::exp_shifted_inplace(row, max);
        let mut sum = 0f32;
        // SAFETY: as above.
        unsafe { f32::vec_reduce_sum(row.as_ptr(), &mut sum, width) };
        row.iter_mut().for_each(|x| *x /= sum);
    };
    match mask {
        Some(m) => x.par_chunks_mut(width).zip(m.par_chunks(width)).for_each(|(r, m)| body((r, Some(m)))),
        None => x.par_chunks_mut(width).for_each(|r| body((r, None))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The fused path against the plain one (run only when VLA_SERVE_BLAS is set; CI's plain
    /// run covers the plain path through every parity suite).
    #[test]
    fn fused_attention_matches_plain_ops() -> Result<()> {
        let Some(b) = blas::get() else {
            eprintln!("notice: VLA_SERVE_BLAS is unset or unloadable; the fused attention is not exercised");
            return Ok(());
        };
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (2, 4, 5, 8), &dev)?;
        let k = Tensor::randn(0f32, 1.0, (2, 2, 7, 8), &dev)?;
        let v = Tensor::randn(0f32, 1.0, (2, 2, 7, 8), &dev)?;
        // A causal-looking mask for batch 0 and an open one for batch 1.
        let m: Vec<f32> = (0..2 * 5 * 7).map(|i| if (i / 35) == 0 && (i % 7) > (i / 7) % 5 + 2 { f32::NEG_INFINITY } else { 0.0 }).collect();
        let mask = Tensor::from_vec(m, (2, 1, 5, 7), &dev)?;
        let plain = {
            let (k2, v2) = (repeat_kv(&k, 2)?, repeat_kv(&v, 2)?);
            let scores = (q.matmul(&k2.t()?)? * 0.3)?.broadcast_add(&mask)?;
            candle_nn::ops::softmax_last_dim(&scores)?.matmul(&v2)?
        };
        let got = fused(b, &q, &k, &v, 0.3, Some(&mask))?;
        let err = (got - plain)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(err < 1e-5, "max abs error {err}");
        Ok(())
    }
}
