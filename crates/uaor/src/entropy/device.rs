//! Action Entropy where the logits live (issue 21, item 10): on a GPU the lens' logits (7 MB
//! per layer at 56 × 32k) never reach the host; only one float per sample does. Plain candle
//! ops, so the same code runs, and is tested, on the CPU.
//!
//! Top-K without a full-row sort (candle's CUDA sort holds a whole row in shared memory, so
//! 32k columns do not fit): the `K` largest of a row are the `K` largest of the union of each
//! chunk's `K` largest, so chunks of [`CHUNK`] are sorted and cut to `K` until one chunk is
//! left.

use candle_core::{DType, Tensor, D};

use crate::Result;

/// Columns per sort: 4 KiB of shared memory per row on CUDA, and a 4× cut at K = 256.
const CHUNK: usize = 1024;

/// The largest `K` served here, so each round at least halves a row; a larger `K` takes the
/// host path (a bigger chunk would need more shared memory than a CUDA block has).
pub(crate) const MAX_K: usize = CHUNK / 2;

/// Normalized top-`k` entropy of each row of `logits` `[R, V]`, as an f32 tensor `[R]` on
/// the logits' device; the same definition as [`super::normalized_topk_entropy`].
pub(crate) fn row_entropies(logits: &Tensor, k: usize) -> Result<Tensor> {
    let (rows, v) = logits.dims2()?;
    let k = k.min(v);
    if k <= 1 || rows == 0 {
        return Ok(Tensor::zeros(rows, DType::F32, logits.device())?);
    }
    let x = logits.to_dtype(DType::F32)?;
    // NaN carries no probability: as -inf (NaN is the one value unequal to itself).
    let x = x.ne(&x)?.where_cond(&Tensor::full(f32::NEG_INFINITY, (rows, v), x.device())?, &x)?;
    let top = top_k(&x, k)?;
    Ok((entropy_of(&top)? / (k as f64).ln())?.to_dtype(DType::F32)?)
}

/// The `k` largest values of each row of `x` `[R, V]` (no NaN), `[R, k]` in no fixed order.
fn top_k(x: &Tensor, k: usize) -> Result<Tensor> {
    let rows = x.dim(0)?;
    let mut x = x.clone();
    while x.dim(1)? > k {
        let width = x.dim(1)?;
        let chunk = width.min(CHUNK);
        let pad = width.next_multiple_of(chunk) - width;
        if pad > 0 {
            x = Tensor::cat(&[&x, &Tensor::full(f32::NEG_INFINITY, (rows, pad), x.device())?], 1)?;
        }
        let chunks = (width + pad) / chunk;
        let (sorted, _) = x.reshape((rows * chunks, chunk))?.sort_last_dim(false)?;
        x = sorted.narrow(1, 0, k)?.reshape((rows, chunks * k))?;
    }
    Ok(x)
}

/// Unnormalized entropy (nats) of `softmax` over each row of `t` `[R, K]`, in f64, with the
/// host path's cases: all `-inf` → 0, some `+inf` → `ln(count of +inf)`.
fn entropy_of(t: &Tensor) -> Result<Tensor> {
    let t = t.to_dtype(DType::F64)?;
    let max = t.max_keepdim(D::Minus1)?;
    let finite = max.abs()?.lt(f64::INFINITY)?;
    let zero = max.zeros_like()?;
    let shift = finite.where_cond(&max, &zero)?;
    let d = t.broadcast_sub(&shift)?;
    let e = d.exp()?;
    // e · d with e = 0 (a -inf logit) adds nothing, as 0 · ln 0 must.
    let ed = e.gt(0.0)?.where_cond(&(&e * &d)?, &e.zeros_like()?)?;
    let sum = e.sum_keepdim(D::Minus1)?;
    let h = (sum.log()? - (ed.sum_keepdim(D::Minus1)? / &sum)?)?.clamp(0.0, f64::MAX)?;
    let n_inf = t.eq(f64::INFINITY)?.to_dtype(DType::F64)?.sum_keepdim(D::Minus1)?;
    let case = max.eq(f64::INFINITY)?.where_cond(&n_inf.log()?, &zero)?;
    Ok(finite.where_cond(&h, &case)?.squeeze(D::Minus1)?)
}
