//! Scaled dot-product attention, one function for every module (decoder, ViTs, DiT).
//!
//! The plain path is candle's tensor ops (any device). On the CPU a fused path runs each head
//! as two GEMMs around an in-place masked softmax: no score tensor per op, no copies of
//! grouped K/V. Its GEMM is the opt-in system BLAS when one is loaded, else the `gemm` crate
//! that candle's own matmul runs on.

use candle_core::{DType, Tensor};
use rayon::prelude::*;

use super::bf16::Bf16Weight;
use super::blas::{self, Blas};
use super::panels::PanelWeight;
use super::with_cpu_f32;
use crate::Result;

/// `softmax(q·kᵀ·scale + mask)·v` per head.
///
/// `q` is `[B, H, S, hd]`, `k`/`v` `[B, Hkv, T, hd]` with `H` a multiple of `Hkv` (grouped
/// queries), `mask` additive and broadcastable to `[B, H, S, T]`. With `f32_softmax` the
/// scores are cast to f32 before the mask and the softmax and the probabilities back to `v`'s
/// dtype (HF's eager attention); otherwise everything stays in the inputs' dtype.
/// Returns `[B, H, S, hd]`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>, f32_softmax: bool) -> Result<Tensor> {
    attention_in(q, k, v, scale, mask, f32_softmax, q.dtype())
}

/// [`attention`] with its two products in `products`: `BF16` rounds f32 queries, keys,
/// values and probabilities to bf16 as the CPU's bf16 kernels consume them (sums in f32, the
/// softmax in f32), for a model whose matrices are bf16 (pass a projection's dtype).
pub fn attention_in(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>, f32_softmax: bool, products: DType) -> Result<Tensor> {
    let bf16 = products == DType::BF16 && super::tier::Tier::chosen().is_bf16_native();
    if let (Ok((b, h, s, hd)), Ok(t)) = (q.dims4(), k.dim(2)) {
        crate::probe::count_matmul(2 * b * h * s, t, hd);
        // Neither path takes empty rows (candle's softmax panics on them): no queries or
        // no head width is an empty answer; queries over no keys have no softmax at all.
        if s == 0 || hd == 0 {
            return Ok(Tensor::zeros((b, h, s, hd), q.dtype(), q.device())?);
        }
        if t == 0 {
            return Err(crate::Error::Config(format!("attention of {s} queries over no keys")));
        }
    }
    let core = Core::get();
    if fused_applies(q, k, v, mask) {
        return fused(core, q, k, v, scale, mask, bf16);
    }
    // bf16 with an f32 softmax: the same fused f32 core, between casts. Scores are not
    // rounded to bf16 before the softmax as eager torch does, so this is closer to exact.
    if f32_softmax && q.dtype() == DType::BF16 && q.device().is_cpu() {
        let (q, k, v) = (q.to_dtype(DType::F32)?, k.to_dtype(DType::F32)?, v.to_dtype(DType::F32)?);
        if fused_applies(&q, &k, &v, mask) {
            return Ok(fused(core, &q, &k, &v, scale, mask, bf16)?.to_dtype(DType::BF16)?);
        }
    }
    attention_ops(q, k, v, scale, mask, f32_softmax)
}

/// [`attention`] as candle's tensor ops, on any device (the fused core's reference).
pub fn attention_ops(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>, f32_softmax: bool) -> Result<Tensor> {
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

/// The fused core's GEMM.
#[derive(Clone, Copy)]
enum Core {
    Blas(&'static Blas),
    /// candle's own kernel (the `gemm` crate): on candle's thread count, or on the calling
    /// thread alone (`serial`) where the caller already runs one task per core.
    Gemm {
        serial: bool,
    },
}

impl Core {
    fn get() -> Self {
        blas::get().map_or(Core::Gemm { serial: false }, Core::Blas)
    }

    /// Row-major `c = alpha · op(a) · op(b)` for `op(a)` `[m, k]`, `op(b)` `[k, n]` (`trans_*`:
    /// the slice holds the transpose), all densely packed; `c` is overwritten.
    #[allow(clippy::too_many_arguments)]
    fn sgemm(self, trans_a: bool, trans_b: bool, m: usize, n: usize, k: usize, alpha: f32, a: &[f32], b: &[f32], c: &mut [f32]) -> candle_core::Result<()> {
        match self {
            Core::Blas(blas) => blas.sgemm(trans_a, trans_b, m, n, k, alpha, a, b, 0.0, c),
            Core::Gemm { serial } => {
                blas::check_lengths(m, n, k, (a.len(), b.len(), c.len()))?;
                // (row stride, column stride) of op(a) and op(b) in their slices.
                let (a_rs, a_cs) = if trans_a { (1, m) } else { (k, 1) };
                let (b_rs, b_cs) = if trans_b { (1, k) } else { (n, 1) };
                let threads = candle_core::utils::get_num_threads();
                let par = if threads > 1 && !serial { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
                // SAFETY: the lengths were checked against every index the strides address;
                // with `read_dst` false the kernel writes `c` without reading it. (The crate's
                // `alpha` scales the old `c`, its `beta` the product.)
                unsafe {
                    gemm::gemm(
                        m,
                        n,
                        k,
                        c.as_mut_ptr(),
                        1,
                        n as isize,
                        false,
                        a.as_ptr(),
                        a_cs as isize,
                        a_rs as isize,
                        b.as_ptr(),
                        b_cs as isize,
                        b_rs as isize,
                        0.0,
                        alpha,
                        false,
                        false,
                        false,
                        par,
                    )
                };
                Ok(())
            }
        }
    }
}

fn fused_applies(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> bool {
    let all_f32 = [q, k, v].iter().chain(mask.iter()).all(|t| t.dtype() == DType::F32 && t.device().is_cpu());
    let shapes = match (q.dims4(), k.dims4(), v.dims4()) {
        (Ok((b, h, _, hd)), Ok((bk, hk, t, hdk)), Ok(vd)) => b == bk && hk > 0 && h % hk == 0 && hd == hdk && vd == (bk, hk, t, hdk),
        _ => false,
    };
    all_f32 && shapes && mask.is_none_or(|m| m.rank() == 4)
}

fn fused(core: Core, q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>, bf16: bool) -> Result<Tensor> {
    let ((nb, h, s, hd), (_, hk, t, _)) = (q.dims4()?, k.dims4()?);
    let run = |mask: Option<(&[f32], usize, usize)>| -> Result<Vec<f32>> {
        let mut out = vec![0f32; nb * h * s * hd];
        let heads = Heads { h, hk, s, t, hd, scale: scale as f32, mask, bf16 };
        with_cpu_f32(q, |q| {
            with_cpu_f32(k, |k| {
                with_cpu_f32(v, |v| match core {
                    Core::Gemm { .. } => heads.in_query_blocks(q, k, v, &mut out),
                    Core::Blas(_) => heads.one_by_one(core, q, k, v, &mut out),
                })
            })
        })????;
        Ok(out)
    };
    let out = match mask {
        // One [S, T] block per (batch, head), broadcast by index; borrowed where the mask
        // already has that shape (a decoder's), copied only to expand an S or T of 1.
        Some(m) => {
            let (mb, mh, ms, mt) = m.dims4()?;
            if (mb != 1 && mb != nb) || (mh != 1 && mh != h) || (ms != 1 && ms != s) || (mt != 1 && mt != t) {
                return Err(crate::Error::Config(format!("attention mask {:?} does not broadcast to [{nb}, {h}, {s}, {t}]", m.dims())));
            }
            with_cpu_f32(&m.broadcast_as((mb, mh, s, t))?, |m| run(Some((m, mb, mh))))??
        }
        None => run(None)?,
    };
    Ok(Tensor::from_vec(out, (nb, h, s, hd), q.device())?)
}

/// Query rows per task of [`Heads::in_query_blocks`]. Whole heads at the bench size (702):
/// `bench gemm`'s attention row took 0.039 / 0.027 / 0.020 / 0.018 / 0.016 / 0.015 s at blocks
/// of 16 / 32 / 64 / 128 / 256 / 512, the single-threaded GEMM's per-call packing outweighing
/// the smaller blocks' cache reuse; longer sequences still split into several tasks.
const Q_BLOCK: usize = 512;

/// Queries from which a head's products run in panels ([`PanelWeight`], each head's keys and
/// values packed once): packing costs about one pass over them, which a decode step's few
/// queries would not repay.
const PANEL_QUERIES: usize = 64;

/// The per-head geometry of one fused attention call over contiguous `[B, H, S, hd]` queries
/// and `[B, Hkv, T, hd]` keys and values.
struct Heads<'m> {
    h: usize,
    hk: usize,
    s: usize,
    t: usize,
    hd: usize,
    scale: f32,
    /// `[mb, mh, S, T]` additive mask values, broadcast over batch and head where 1.
    mask: Option<(&'m [f32], usize, usize)>,
    /// The products on bf16 panels ([`HeadPanels::Bf16`]).
    bf16: bool,
}

/// A head's keys and values packed once for all its query blocks.
enum HeadPanels {
    F32(PanelWeight, PanelWeight),
    Bf16(Bf16Weight, Bf16Weight),
}

impl HeadPanels {
    fn new(k: &[f32], v: &[f32], t: usize, hd: usize, bf16: bool) -> Self {
        match bf16 {
            true => Self::Bf16(Bf16Weight::from_f32_rows(k, t, hd), Bf16Weight::from_f32_columns(v, t, hd)),
            false => Self::F32(PanelWeight::from_rows(k, t, hd), PanelWeight::from_columns(v, t, hd)),
        }
    }

    /// `scores [rows, t] = q · kᵀ`.
    fn scores(&self, q: &[f32], rows: usize, scores: &mut [f32]) -> candle_core::Result<()> {
        match self {
            Self::F32(keys, _) => keys.forward_serial(q, rows, scores),
            Self::Bf16(keys, _) => keys.forward_serial(q, rows, scores),
        }
    }

    /// `out [rows, hd] = probs · v`.
    fn values(&self, probs: &[f32], rows: usize, out: &mut [f32]) -> candle_core::Result<()> {
        match self {
            Self::F32(_, values) => values.forward_serial(probs, rows, out),
            Self::Bf16(_, values) => values.forward_serial(probs, rows, out),
        }
    }
}

/// One head's queries, keys, values and mask block.
type HeadSlices<'a> = (&'a [f32], &'a [f32], &'a [f32], Option<&'a [f32]>);

impl Heads<'_> {
    /// `(q, k, v, mask)` of head `bh` (batch-major), each its own `[S|T, ·]` block.
    fn head<'a>(&'a self, bh: usize, q: &'a [f32], k: &'a [f32], v: &'a [f32]) -> HeadSlices<'a> {
        let (s, t, hd) = (self.s, self.t, self.hd);
        let (bi, hi) = (bh / self.h, bh % self.h);
        let kvh = bi * self.hk + hi / (self.h / self.hk);
        let mask = self.mask.map(|(m, mb, mh)| {
            let idx = (if mb == 1 { 0 } else { bi }) * mh + if mh == 1 { 0 } else { hi };
            &m[idx * s * t..][..s * t]
        });
        (&q[bh * s * hd..][..s * hd], &k[kvh * t * hd..][..t * hd], &v[kvh * t * hd..][..t * hd], mask)
    }

    /// Every (head, query block) a task on one core, each GEMM single-threaded: an
    /// S × T × hd GEMM split over the threads (0.7 k × 0.7 k × 128 at the bench size) spends
    /// much of its time synchronizing, and the softmax between them is a third parallel pass
    /// (0.020–0.024 → 0.015 s per bench-size layer).
    fn in_query_blocks(&self, q: &[f32], k: &[f32], v: &[f32], out: &mut [f32]) -> candle_core::Result<()> {
        let (t, hd) = (self.t, self.hd);
        let core = Core::Gemm { serial: true };
        let panels = self.s >= PANEL_QUERIES && (self.bf16 || PanelWeight::supported());
        out.par_chunks_mut(self.s * hd).enumerate().try_for_each(|(bh, out)| {
            let (qh, kh, vh, mask) = self.head(bh, q, k, v);
            // The head's keys and values packed once for all its query blocks.
            let packed = panels.then(|| HeadPanels::new(kh, vh, t, hd, self.bf16));
            out.par_chunks_mut(Q_BLOCK * hd).enumerate().try_for_each_init(Vec::new, |scores: &mut Vec<f32>, (blk, out)| {
                let rows = out.len() / hd;
                let qb = &qh[blk * Q_BLOCK * hd..][..rows * hd];
                scores.resize(rows * t, 0.0);
                let scale = match &packed {
                    Some(p) => p.scores(qb, rows, scores).map(|_| self.scale)?,
                    None => core.sgemm(false, true, rows, t, hd, self.scale, qb, kh, scores).map(|_| 1.0)?,
                };
                let mask = mask.map(|m| &m[blk * Q_BLOCK * t..][..rows * t]);
                for (i, row) in scores.chunks_mut(t).enumerate() {
                    softmax_row(row, scale, mask.map(|m| &m[i * t..][..t]));
                }
                match &packed {
                    Some(p) => p.values(scores, rows, out),
                    None => core.sgemm(false, false, rows, hd, t, 1.0, scores, vh, out),
                }
            })
        })
    }

    /// Head after head, each GEMM on the BLAS's own threads.
    fn one_by_one(&self, core: Core, q: &[f32], k: &[f32], v: &[f32], out: &mut [f32]) -> candle_core::Result<()> {
        let (s, t, hd) = (self.s, self.t, self.hd);
        let mut scores = vec![0f32; s * t];
        out.chunks_mut(s * hd).enumerate().try_for_each(|(bh, out)| {
            let (qh, kh, vh, mask) = self.head(bh, q, k, v);
            core.sgemm(false, true, s, t, hd, self.scale, qh, kh, &mut scores)?;
            softmax_rows(&mut scores, t, mask);
            core.sgemm(false, false, s, hd, t, 1.0, &scores, vh, out)
        })
    }
}

/// `softmax(row · scale + mask)` in place, in three passes (scale, mask and maximum; exp and
/// sum; division) where five (candle's `softmax_last_dim` after a scale) took 0.54 ms per
/// 512 × 702 block against 0.31 for its exps alone.
fn softmax_row(row: &mut [f32], scale: f32, mask: Option<&[f32]>) {
    let (mut max, mut sum) = (f32::NEG_INFINITY, 0f32);
    // No mask is an empty one (adding 0 leaves every score as it was).
    super::simd::scale_mask_max(row, scale, mask.map_or(&[][..], |m| &m[..row.len()]), &mut max);
    super::simd::exp_shifted_sum(row, max, &mut sum);
    row.iter_mut().for_each(|x| *x /= sum);
}

/// [`softmax_row`] over every `width`-long row, in parallel.
fn softmax_rows(x: &mut [f32], width: usize, mask: Option<&[f32]>) {
    match mask {
        Some(m) => x.par_chunks_mut(width).zip(m.par_chunks(width)).for_each(|(r, m)| softmax_row(r, 1.0, Some(m))),
        None => x.par_chunks_mut(width).for_each(|r| softmax_row(r, 1.0, None)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The fused path, on candle's GEMM and (when VLA_SERVE_BLAS is set) the system BLAS,
    /// against candle's op-by-op attention.
    #[test]
    fn fused_attention_matches_plain_ops() -> Result<()> {
        let cores: Vec<Core> = std::iter::once(Core::Gemm { serial: false }).chain(blas::get().map(Core::Blas)).collect();
        for core in cores {
            fused_matches_plain(core)?;
        }
        Ok(())
    }

    /// bf16 products (where the CPU has them) match the f32 attention to bf16 rounding of
    /// the operands: well under 1e-2 of unit-scale outputs over 200 keys.
    #[test]
    fn bf16_products_match_the_f32_attention() -> Result<()> {
        if !crate::nn::tier::Tier::chosen().is_bf16_native() {
            vla_testkit::skip("bf16 attention products", "this CPU has no bf16 tier (AMX, AVX512-BF16)", vla_testkit::Missing::Environment);
            return Ok(());
        }
        if blas::get().is_some() {
            // A loaded BLAS runs the attention core in f32 whatever the products' dtype.
            vla_testkit::skip("bf16 attention products", "a system BLAS runs the attention core", vla_testkit::Missing::Environment);
            return Ok(());
        }
        let dev = Device::Cpu;
        let (q, k, v) = (
            Tensor::randn(0f32, 1.0, (1, 4, 70, 32), &dev)?,
            Tensor::randn(0f32, 1.0, (1, 2, 200, 32), &dev)?,
            Tensor::randn(0f32, 1.0, (1, 2, 200, 32), &dev)?,
        );
        let f32 = attention(&q, &k, &v, 0.2, None, true)?;
        let bf16 = attention_in(&q, &k, &v, 0.2, None, true, DType::BF16)?;
        assert_eq!(bf16.dims(), f32.dims());
        let d = (bf16 - &f32)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(d > 0.0 && d < 1e-2, "{d}");
        Ok(())
    }

    /// No queries give an empty answer, queries over no keys an error: never a panic.
    #[test]
    fn empty_sequences_do_not_panic() -> Result<()> {
        let dev = Device::Cpu;
        for (s, t) in [(0, 5), (3, 0), (0, 0)] {
            let q = Tensor::zeros((1, 2, s, 8), DType::F32, &dev)?;
            let kv = Tensor::zeros((1, 2, t, 8), DType::F32, &dev)?;
            match attention(&q, &kv, &kv, 0.3, None, false) {
                Ok(out) => assert_eq!((s, out.dims()), (0, &[1, 2, s, 8][..]), "T {t}"),
                Err(e) => assert!(s > 0 && t == 0 && e.to_string().contains("no keys"), "S {s}, T {t}: {e}"),
            }
        }
        Ok(())
    }

    #[test]
    fn gemm_core_handles_every_transpose() -> Result<()> {
        let dev = Device::Cpu;
        let (m, n, k) = (5, 7, 3);
        let a = Tensor::randn(0f32, 1.0, (m, k), &dev)?;
        let b = Tensor::randn(0f32, 1.0, (k, n), &dev)?;
        let want = (a.matmul(&b)? * 0.5)?.flatten_all()?.to_vec1::<f32>()?;
        for (ta, tb) in [(false, false), (false, true), (true, false), (true, true)] {
            let slice = |t: &Tensor, tr: bool| -> Result<Vec<f32>> { Ok(if tr { t.t()?.contiguous()? } else { t.clone() }.flatten_all()?.to_vec1::<f32>()?) };
            let mut c = vec![f32::NAN; m * n];
            Core::Gemm { serial: false }.sgemm(ta, tb, m, n, k, 0.5, &slice(&a, ta)?, &slice(&b, tb)?, &mut c)?;
            let err = c.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            assert!(err < 1e-5, "trans ({ta}, {tb}): max abs error {err}");
        }
        assert!(Core::Gemm { serial: false }.sgemm(false, false, m, n, k, 1.0, &[0.0; 3], &[0.0; 21], &mut [0.0; 35]).is_err());
        Ok(())
    }

    fn fused_matches_plain(core: Core) -> Result<()> {
        let dev = Device::Cpu;
        // Queries within one block, and over two with a remainder (512 + 88); masks per
        // batch and per head, and one key-padding row broadcast over the queries (copied
        // out, where the others are borrowed); grouped K/V throughout.
        for (s, t, mask_dims) in [(5, 7, (2, 1, 5)), (600, 90, (1, 4, 600)), (600, 90, (2, 4, 600)), (600, 90, (2, 1, 1))] {
            let q = Tensor::randn(0f32, 1.0, (2, 4, s, 8), &dev)?;
            let k = Tensor::randn(0f32, 1.0, (2, 2, t, 8), &dev)?;
            let v = Tensor::randn(0f32, 1.0, (2, 2, t, 8), &dev)?;
            let (mb, mh, ms) = mask_dims;
            // Every fifth score masked out by a scattered pattern, never a row's first.
            let m: Vec<f32> = (0..mb * mh * ms * t).map(|i| if i % t != 0 && (i * 7919) % 5 == 0 { f32::NEG_INFINITY } else { 0.0 }).collect();
            let mask = Tensor::from_vec(m, (mb, mh, ms, t), &dev)?;
            let plain = attention_ops(&q, &k, &v, 0.3, Some(&mask), false)?;
            let got = fused(core, &q, &k, &v, 0.3, Some(&mask), false)?;
            let err = (got - plain)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(err < 1e-5, "S {s}, T {t}, mask {mask_dims:?}: max abs error {err}");
        }
        Ok(())
    }
}
