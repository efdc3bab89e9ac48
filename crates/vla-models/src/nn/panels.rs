//! An f32 weight (every checkpoint Linear and the LM head) re-laid once in 16-column panels for
//! `x · wᵀ`, with an AVX2 + FMA kernel. candle's GEMM packs the whole weight on every call,
//! which costs most at a few rows (UaOR's logit lens: 56 action rows through a 32k vocabulary,
//! at 0.6–0.75 of the cores' peak; decode steps; action experts); here the weight is packed at
//! load, in place of the plain copy; a call packs its rows only when they are few (the lens)
//! and reads more in place. Every output sums its products in the same order whatever the row
//! count, so a batch's rows equal the same rows run alone, bit for bit.

use candle_core::{DType, Device, Tensor};

use super::with_cpu_f32;
use rayon::prelude::*;

/// Output columns per panel: two 8-lane registers.
const NR: usize = 16;
/// Rows per micro-kernel: 6 × 2 accumulators, 2 panel loads and a broadcast fill 15 of the 16
/// AVX registers.
const MR: usize = 6;
/// Depth per pass: a row block's `6 × 1024` f32 (24 KiB) stays in L1 while the panel's
/// `1024 × 16` (64 KiB) streams from L2; 128–512 measured slower on Zen 3 (`bench gemm`).
const KC: usize = 1024;
/// Panels a row block read in place serves in turn: their `4 × 1024 × 16` f32 (256 KiB) stay
/// in L2 while the block stays in L1.
const GROUP: usize = 4;

/// `w [N, K]` as panels: `data[p·16K + k·16 + j] = w[16p + j, k]`, the last panel zero-padded.
pub struct PanelWeight {
    data: Vec<f32>,
    n: usize,
    k: usize,
}

impl std::fmt::Debug for PanelWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PanelWeight").field("n", &self.n).field("k", &self.k).finish()
    }
}

fn err(msg: String) -> candle_core::Error {
    candle_core::Error::Msg(format!("panels: {msg}"))
}

impl PanelWeight {
    /// Whether this CPU runs the kernel (x86-64 with AVX2 and FMA).
    pub fn supported() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// Packs a CPU f32 weight `w [N, K]`.
    pub fn pack(w: &Tensor) -> candle_core::Result<Self> {
        if !Self::supported() {
            return Err(err("this CPU has no AVX2 + FMA".into()));
        }
        let (n, k) = w.dims2()?;
        let mut data = crate::checkpoint::zeroed_f32(n.div_ceil(NR) * NR * k);
        with_cpu_f32(w, |src| data.par_chunks_mut((NR * k).max(1)).enumerate().for_each(|(p, panel)| fill_panel(panel, src, p, n, k)))?;
        Ok(Self { data, n, k })
    }

    /// Packs `w [n, k]` (row-major) on the calling thread: a product made inside a parallel
    /// task (an attention head's keys).
    pub(crate) fn from_rows(w: &[f32], n: usize, k: usize) -> Self {
        let mut data = vec![0f32; n.div_ceil(NR) * NR * k];
        data.chunks_mut((NR * k).max(1)).enumerate().for_each(|(p, panel)| fill_panel(panel, w, p, n, k));
        Self { data, n, k }
    }

    /// Packs `vᵀ` for `v [k, n]` (row-major) on the calling thread: panel `p`'s depth `kk`
    /// is `v[kk, 16p .. 16p + 16]`, a plain copy (an attention head's values).
    pub(crate) fn from_columns(v: &[f32], k: usize, n: usize) -> Self {
        let mut data = vec![0f32; n.div_ceil(NR) * NR * k];
        for (p, panel) in data.chunks_mut((NR * k).max(1)).enumerate() {
            let cols = NR.min(n - p * NR);
            for (kk, out) in panel.chunks_exact_mut(NR).enumerate() {
                out[..cols].copy_from_slice(&v[kk * n + p * NR..][..cols]);
            }
        }
        Self { data, n, k }
    }

    /// `c [m, n] = a [m, k] · wᵀ` on the calling thread, for `a` row-major.
    pub(crate) fn forward_serial(&self, a: &[f32], m: usize, c: &mut [f32]) -> candle_core::Result<()> {
        let (n, k) = (self.n, self.k);
        if a.len() != m * k || c.len() != m * n {
            return Err(err(format!("serial product of a {} (m {m}, k {k}) into c {} (n {n})", a.len(), c.len())));
        }
        if k == 0 {
            c.fill(0.0);
            return Ok(());
        }
        // SAFETY: `a` holds `m × k`, `c` `m · n`.
        unsafe { self.product(a, m, None, Threads::Caller, c.as_mut_ptr()) };
        Ok(())
    }

    /// `c = a · wᵀ (+ bias)` for `a` `m × k` row-major, its rows in the layout [`Rows::of`]
    /// picks.
    ///
    /// # Safety
    /// As [`Self::multiply`]; `a` holds `m × k`.
    unsafe fn product(&self, a: &[f32], m: usize, bias: Option<&[f32]>, threads: Threads, c: *mut f32) {
        match Rows::of(m) {
            Rows::Packed => self.multiply(&pack_rows(a, m, self.k), m, Rows::Packed, bias, threads, c),
            Rows::InPlace => self.multiply(a, m, Rows::InPlace, bias, threads, c),
        }
    }

    pub fn dtype(&self) -> DType {
        DType::F32
    }

    /// `[N, K]` of the packed weight.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// Rows `ids` of `w`, `[len · K]` row-major: an embedding lookup on a matrix kept only in
    /// panels (a tied LM head). Row `r` is column `r % 16` of panel `r / 16`, one value in 16.
    pub fn rows(&self, ids: &[u32]) -> candle_core::Result<Vec<f32>> {
        let (n, k) = (self.n, self.k);
        let mut out = Vec::with_capacity(ids.len() * k);
        for &r in ids {
            let r = r as usize;
            if r >= n {
                return Err(err(format!("row {r} of a [{n}, {k}] weight")));
            }
            let panel = &self.data[(r / NR) * NR * k..(r / NR + 1) * NR * k];
            out.extend(panel.iter().skip(r % NR).step_by(NR));
        }
        Ok(out)
    }

    /// `x [.., K] · wᵀ` → `[.., N]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_biased(x, None)
    }

    /// `x · wᵀ + bias`, the bias (`[N]`) added as each output is stored: candle's
    /// `broadcast_add` after the product wrote a second 3 MB tensor for a ViT's fc1
    /// (522 × 1536 × 384), 1.1 ms on top of its 4.7 (best of 30, alternating in one process).
    pub fn forward_biased(&self, x: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let (n, k) = (self.n, self.k);
        let dims = x.dims().to_vec();
        if dims.last() != Some(&k) || x.dtype() != DType::F32 || !x.device().is_cpu() {
            return Err(err(format!("x {dims:?} {:?} on {:?} vs an f32 w [{n}, {k}]", x.dtype(), x.device())));
        }
        if let Some(b) = bias.filter(|b| b.dims() != [n] || b.dtype() != DType::F32 || !b.device().is_cpu()) {
            return Err(err(format!("bias {:?} {:?} on {:?} vs an f32 w [{n}, {k}]", b.dims(), b.dtype(), b.device())));
        }
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = n;
        }
        if k == 0 {
            let zeros = Tensor::zeros(out, DType::F32, &Device::Cpu)?;
            return match bias {
                Some(b) => zeros.broadcast_add(b),
                None => Ok(zeros),
            };
        }
        let m = x.elem_count() / k;
        let x = x.reshape((m, k))?;
        // Not zero-filled: a fresh 7 MB buffer per lens call would cost its page faults and
        // clearing, and every element is stored before it is read.
        let mut c = Vec::<f32>::with_capacity(m * n);
        // SAFETY: `a` is `m × k`; `c` has room for `m · n`; with `k ≥ 1` the first depth pass
        // stores every one of them (later passes add to stored values), so all are set before
        // `set_len`; `bias` holds `n`.
        let mut run = |a: &[f32], bias: Option<&[f32]>| unsafe {
            self.product(a, m, bias, Threads::Pool, c.as_mut_ptr());
            c.set_len(m * n);
        };
        with_cpu_f32(&x, |a| match bias {
            // Borrowed, not copied: a decode step's q/k/v biases are read every token.
            Some(b) => with_cpu_f32(b, |b| run(a, Some(b))),
            None => {
                run(a, None);
                Ok(())
            }
        })??;
        Tensor::from_vec(c, out, &Device::Cpu)
    }

    /// `c [m, n] = a · wᵀ`, the panels split over the thread pool.
    ///
    /// # Safety
    /// `c` is valid for `m · n` writes; `a` holds `m × k` laid out as `rows` says; `bias`,
    /// added to every row, holds `n`.
    unsafe fn multiply(&self, a: &[f32], m: usize, rows_layout: Rows, bias: Option<&[f32]>, threads: Threads, c: *mut f32) {
        let (n, k) = (self.n, self.k);
        let panels = n.div_ceil(NR);
        let tasks = match threads {
            Threads::Pool => (rayon::current_num_threads() * 8).clamp(1, panels.max(1)),
            Threads::Caller => 1,
        };
        let per = panels.div_ceil(tasks);
        let c_ptr = SendPtr(c);
        // The row blocks, once for every panel and depth pass.
        let blocks: Vec<(usize, usize)> = row_blocks(m).collect();
        // Read in place, a row block serves several panels while it is in L1: each panel
        // otherwise streamed the whole input (2.9 MB at 702 rows) from L3 or DRAM again.
        let group = match rows_layout {
            Rows::Packed => 1,
            Rows::InPlace => GROUP,
        };
        let task = |t: usize| {
            let c_ptr = &c_ptr;
            let mine = t * per..((t + 1) * per).min(panels);
            for g0 in mine.clone().step_by(group) {
                let group = g0..(g0 + group).min(mine.end);
                for k0 in (0..k).step_by(KC) {
                    let kl = KC.min(k - k0);
                    for (bi, &(r0, rows)) in blocks.iter().enumerate() {
                        let a_blk = match rows_layout {
                            Rows::Packed => &a[r0 * k + k0 * rows..r0 * k + (k0 + kl) * rows],
                            Rows::InPlace => &a[r0 * k + k0..(r0 + rows - 1) * k + k0 + kl],
                        };
                        for p in group.clone() {
                            let cols = NR.min(n - p * NR);
                            let b = &self.data[p * NR * k + k0 * NR..p * NR * k + (k0 + kl) * NR];
                            let prefetch = self.ahead(p, k0, kl, bi, blocks.len());
                            // After the last pass's sum, as the plain path adds it.
                            let bias = bias.filter(|_| k0 + kl == k).map(|b| &b[p * NR..p * NR + cols]);
                            // SAFETY: `supported()` was checked in `pack`; `a_blk` holds `rows`
                            // rows of `kl` depths in `rows_layout`, `b` `kl × 16`; task `t`
                            // alone writes columns `[16p, 16p + cols)` of rows
                            // `[r0, r0 + rows)` of `c` (`m × n`).
                            unsafe {
                                let c_blk = c_ptr.0.add(r0 * n + p * NR);
                                tile(Tile { rows, kl, a: a_blk, layout: rows_layout, lda: k, b, prefetch, c: c_blk, ldc: n, cols, accumulate: k0 > 0, bias });
                            }
                        }
                    }
                }
            }
        };
        match threads {
            Threads::Pool => (0..tasks).into_par_iter().for_each(task),
            Threads::Caller => (0..tasks).for_each(task),
        }
    }

    /// Row block `bi`'s (of `blocks`) share of what follows panel `p`'s depth pass at `k0`
    /// in memory (its next pass, or the next panel): the row blocks prefetch it into L2, each
    /// its share of the lines spread over its depths, so no block waits on DRAM. All of it
    /// from the first block asked for 64 B every few cycles: the lens ran at 149 against 177
    /// GFLOP/s (median of best-of-30, 56 × 1024 × 32064; 161 vs 174 at d 4096).
    fn ahead(&self, p: usize, k0: usize, kl: usize, bi: usize, blocks: usize) -> &[f32] {
        let after = (p * NR * self.k + (k0 + kl) * NR).min(self.data.len());
        let ahead = &self.data[after..(after + kl * NR).min(self.data.len())];
        let lines = ahead.len() / NR;
        let per = lines.div_ceil(blocks.max(1));
        &ahead[(bi * per).min(lines) * NR..((bi + 1) * per).min(lines) * NR]
    }
}

/// Panel `p` of `w [n, k]` (row-major) into `panel` (`16 × k`, depth-major, zero past row
/// `n`). Depth blocks of 64: the 4 KiB being written stays in L1 while each of the panel's
/// rows fills its column, and every output line is written whole (a row-at-a-time transpose
/// strode over the whole panel: 1–3 GB/s at load).
fn fill_panel(panel: &mut [f32], w: &[f32], p: usize, n: usize, k: usize) {
    let rows = &w[p * NR * k..((p + 1) * NR).min(n) * k];
    for k0 in (0..k).step_by(64) {
        let kl = 64.min(k - k0);
        let out = &mut panel[k0 * NR..(k0 + kl) * NR];
        for (j, row) in rows.chunks_exact(k).enumerate() {
            for (kk, v) in row[k0..k0 + kl].iter().enumerate() {
                out[kk * NR + j] = *v;
            }
        }
    }
}

/// Who runs a product's panels.
#[derive(Clone, Copy, PartialEq)]
enum Threads {
    Pool,
    /// The calling thread alone (it already is one task of a parallel loop).
    Caller,
}

/// A raw output pointer shared by tasks that write disjoint parts.
struct SendPtr(*mut f32);
// SAFETY: every task writes its own panels' columns only.
unsafe impl Sync for SendPtr {}

/// `(first row, rows)` of the row blocks of `m` rows: 6 at a time, except that a remainder of
/// 1 or 2 is merged with the block before into two of 3–4. A block of `R` rows keeps `2R`
/// independent accumulators, and FMA's latency (4 cycles, 2 per cycle on Zen 3) needs 8 to
/// keep the units busy: the lens' 56 rows as 6·8 + 4 + 4 instead of 6·9 + 2.
fn row_blocks(m: usize) -> impl Iterator<Item = (usize, usize)> {
    let full = m / MR;
    let (split, tail) = match m % MR {
        r @ (1 | 2) if full > 0 => (full - 1, MR + r),
        r => (full, r),
    };
    let halves = if split < full || tail > MR { [tail.div_ceil(2), tail / 2] } else { [tail, 0] };
    let head = (0..split).map(|b| (b * MR, MR));
    let tail = halves.into_iter().scan(split * MR, |r0, rows| {
        let block = (*r0, rows);
        *r0 += rows;
        Some(block)
    });
    head.chain(tail.filter(|&(_, rows)| rows > 0))
}

/// How a product reads its input rows. Packing them (each row block depth-major, its rows'
/// values for one depth side by side) is a sequential copy of the whole input per call: at
/// 702 × 1024 it held the other core idle, and reading in place ran 8–30 % faster (best of 30:
/// 702 × 1024 × 1024 170 → 183 GFLOP/s, 522 × 384 × 1536 146 → 190). At a few rows through a
/// wide weight (the lens) the copy is small and the packed block 3 % faster (194 vs 188).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rows {
    Packed,
    InPlace,
}

impl Rows {
    fn of(m: usize) -> Self {
        match m <= 64 {
            true => Self::Packed,
            false => Self::InPlace,
        }
    }
}

/// `a [m, k]` as row blocks of up to 6 ([`row_blocks`]), each depth-major: block `r0` stores
/// `a[r0 + i, kk]` at `r0·k + kk·rows + i`.
fn pack_rows(a: &[f32], m: usize, k: usize) -> Vec<f32> {
    let mut out = vec![0f32; m * k];
    for (r0, rows) in row_blocks(m) {
        let blk = &mut out[r0 * k..(r0 + rows) * k];
        for i in 0..rows {
            for (kk, v) in a[(r0 + i) * k..(r0 + i + 1) * k].iter().enumerate() {
                blk[kk * rows + i] = *v;
            }
        }
    }
    out
}

/// One row block against one panel at one depth pass.
struct Tile<'a> {
    rows: usize,
    /// Depths in this pass.
    kl: usize,
    /// `rows` rows of `kl` depths: row `i`, depth `kk` at `kk·rows + i` when packed, at
    /// `i·lda + kk` in place.
    a: &'a [f32],
    layout: Rows,
    lda: usize,
    /// `kl × 16`, depth-major.
    b: &'a [f32],
    /// Panel data to pull into L2, its 16-value lines spread evenly over the depths (may be
    /// empty).
    prefetch: &'a [f32],
    /// The `rows × cols` output block, row stride `ldc`.
    c: *mut f32,
    ldc: usize,
    cols: usize,
    /// Add to `c` (a later depth pass) instead of storing.
    accumulate: bool,
    /// Added to each row's `cols` outputs (on the last depth pass).
    bias: Option<&'a [f32]>,
}

/// Runs `t` with the kernel for its row count.
///
/// # Safety
/// AVX2 and FMA are available; `a` and `b` hold `kl` depths; `c` points at a `rows × cols`
/// block with row stride `ldc`, this caller's alone.
unsafe fn tile(t: Tile) {
    #[cfg(target_arch = "x86_64")]
    // The layout a compile-time choice: a decode step's one row runs 2 FMAs per depth, and a
    // run-time depth stride there cost 15 % of a LLaVA-VLA token (0.037 → 0.043 s).
    match (t.rows, t.layout == Rows::Packed) {
        (6, true) => kernel::<6, true>(t),
        (5, true) => kernel::<5, true>(t),
        (4, true) => kernel::<4, true>(t),
        (3, true) => kernel::<3, true>(t),
        (2, true) => kernel::<2, true>(t),
        (6, false) => kernel::<6, false>(t),
        (5, false) => kernel::<5, false>(t),
        (4, false) => kernel::<4, false>(t),
        (3, false) => kernel::<3, false>(t),
        (2, false) => kernel::<2, false>(t),
        (_, true) => kernel::<1, true>(t),
        (_, false) => kernel::<1, false>(t),
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = t;
}

/// `R` rows × 16 columns over `kl` depths in registers, then stored (or added, after the first
/// pass) into `c`: the columns past `cols` (the padded panel's tail) are dropped.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel<const R: usize, const PACKED: bool>(t: Tile) {
    use std::arch::x86_64::*;
    // Depths `a` holds for all `R` rows (in place, the last row's values end the slice).
    let in_a = if PACKED { t.a.len() / R } else { t.a.len().saturating_sub((R - 1) * t.lda) };
    let (b, kl) = (t.b.as_ptr(), t.kl.min(in_a).min(t.b.len() / NR));
    let a: [*const f32; R] = std::array::from_fn(|i| if PACKED { t.a.as_ptr().add(i) } else { t.a.as_ptr().add(i * t.lda) });
    let mut s = [[_mm256_setzero_ps(); 2]; R];
    let step = |s: &mut [[__m256; 2]; R], kk: usize| {
        let b0 = _mm256_loadu_ps(b.add(kk * NR));
        let b1 = _mm256_loadu_ps(b.add(kk * NR + 8));
        for (i, si) in s.iter_mut().enumerate() {
            let av = _mm256_broadcast_ss(&*if PACKED { a[i].add(kk * R) } else { a[i].add(kk) });
            si[0] = _mm256_fmadd_ps(av, b0, si[0]);
            si[1] = _mm256_fmadd_ps(av, b1, si[1]);
        }
    };
    let lines = (t.prefetch.len() / NR).min(kl);
    let every = kl.checked_div(lines).unwrap_or(0);
    let mut kk = 0;
    for line in 0..lines {
        _mm_prefetch::<_MM_HINT_T1>(t.prefetch.as_ptr().add(line * NR) as *const i8);
        for _ in 0..every {
            step(&mut s, kk);
            kk += 1;
        }
    }
    while kk < kl {
        step(&mut s, kk);
        kk += 1;
    }
    for (i, si) in s.iter().enumerate() {
        let mut tile = [0f32; NR];
        _mm256_storeu_ps(tile.as_mut_ptr(), si[0]);
        _mm256_storeu_ps(tile.as_mut_ptr().add(8), si[1]);
        let row = std::slice::from_raw_parts_mut(t.c.add(i * t.ldc), t.cols);
        if t.accumulate {
            row.iter_mut().zip(&tile).for_each(|(o, v)| *o += v);
        } else {
            row.copy_from_slice(&tile[..t.cols]);
        }
        if let Some(bias) = t.bias {
            row.iter_mut().zip(bias).for_each(|(o, b)| *o += b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `x · wᵀ` in f64, the truth the f32 kernels round from.
    fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f64> {
        (0..m * n).map(|o| (0..k).map(|kk| x[(o / n) * k + kk] as f64 * w[(o % n) * k + kk] as f64).sum()).collect()
    }

    /// A row gathered from the panels is the weight's row, bit for bit, in every panel
    /// position (the partial last panel included); a row past the end is an error.
    #[test]
    fn rows_gather_the_weights_rows() -> candle_core::Result<()> {
        if !PanelWeight::supported() {
            return Ok(());
        }
        let (n, k) = (37, 70);
        let w = Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?;
        let packed = PanelWeight::pack(&w)?;
        let ids: Vec<u32> = vec![0, 15, 16, 36, 5, 5, 31, 32];
        let got = packed.rows(&ids)?;
        let want = w.index_select(&Tensor::new(ids.as_slice(), &Device::Cpu)?, 0)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(got, want);
        assert!(packed.rows(&[37]).is_err());
        assert!(packed.rows(&[]).map(|r| r.is_empty())?);
        Ok(())
    }

    #[test]
    fn matches_an_f64_product_at_ragged_shapes() -> candle_core::Result<()> {
        if !PanelWeight::supported() {
            return Ok(());
        }
        // Rows past one block and a remainder, a partial last panel, depths that end
        // within the first pass and one over three passes (the accumulating stores); up to
        // 64 rows packed, more read in place.
        for (m, n, k) in [(1, 1, 1), (7, 17, 300), (13, 40, 513), (56, 100, 256), (6, 16, 1), (5, 33, 2100), (8, 20, 64), (65, 17, 300), (131, 40, 2100)] {
            let x = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?;
            let w = Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?;
            let got = PanelWeight::pack(&w)?.forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
            let truth = reference(&x.flatten_all()?.to_vec1()?, &w.flatten_all()?.to_vec1()?, m, n, k);
            assert_eq!(got.len(), m * n);
            for (g, t) in got.iter().zip(&truth) {
                // f32 accumulation over k terms of unit variance: error ~ k · eps · |terms|.
                assert!((*g as f64 - t).abs() <= 1e-6 * k as f64 * 4.0, "{m}x{n}x{k}: {g} vs {t}");
            }
        }
        Ok(())
    }

    /// The bias is added after each output's whole sum (the plain Linear's order), packed or
    /// read in place, over one depth pass or three; a bias of the wrong shape is an error.
    #[test]
    fn a_bias_is_added_to_the_finished_sum() -> candle_core::Result<()> {
        if !PanelWeight::supported() {
            return Ok(());
        }
        for (m, n, k) in [(5, 37, 300), (70, 37, 2100), (3, 4, 0)] {
            let x = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?;
            let w = PanelWeight::pack(&Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?)?;
            let bias = Tensor::randn(0f32, 10.0, n, &Device::Cpu)?;
            let got = w.forward_biased(&x, Some(&bias))?;
            let want = w.forward(&x)?.broadcast_add(&bias)?;
            assert_eq!(got.to_vec2::<f32>()?, want.to_vec2::<f32>()?, "{m}x{n}x{k}");
        }
        let w = PanelWeight::pack(&Tensor::zeros((4, 8), DType::F32, &Device::Cpu)?)?;
        let x = Tensor::zeros((2, 8), DType::F32, &Device::Cpu)?;
        assert!(w.forward_biased(&x, Some(&Tensor::zeros(5, DType::F32, &Device::Cpu)?)).is_err());
        assert!(w.forward_biased(&x, Some(&Tensor::zeros(4, DType::BF16, &Device::Cpu)?)).is_err());
        Ok(())
    }

    #[test]
    fn a_row_gives_the_same_bits_alone_and_in_a_batch() -> candle_core::Result<()> {
        if !PanelWeight::supported() {
            return Ok(());
        }
        let (n, k) = (50, 700);
        let w = PanelWeight::pack(&Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?)?;
        // 90 rows, read in place; one row alone is packed.
        let x = Tensor::randn(0f32, 1.0, (3, 30, k), &Device::Cpu)?;
        assert_eq!(Rows::of(90), Rows::InPlace);
        let batch = w.forward(&x)?;
        assert_eq!(batch.dims(), &[3, 30, n]);
        for (b, r) in [(0, 0), (1, 5), (2, 29)] {
            let solo = w.forward(&x.get(b)?.get(r)?.unsqueeze(0)?)?.squeeze(0)?;
            let from_batch = batch.get(b)?.get(r)?;
            assert_eq!(solo.to_vec1::<f32>()?, from_batch.to_vec1::<f32>()?, "row ({b}, {r})");
        }
        Ok(())
    }

    /// The output is not zero-filled, so every element must be stored: over a NaN-filled
    /// buffer (ragged rows, a partial panel, three depth passes) nothing NaN may remain.
    #[test]
    fn stores_every_output_over_garbage() -> candle_core::Result<()> {
        if !PanelWeight::supported() {
            return Ok(());
        }
        let (m, n, k) = (13, 37, 2100);
        let w = PanelWeight::pack(&Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?)?;
        let x = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?;
        let a = x.flatten_all()?.to_vec1::<f32>()?;
        for (rows, a) in [(Rows::InPlace, a.clone()), (Rows::Packed, pack_rows(&a, m, k))] {
            let mut c = vec![f32::NAN; m * n];
            // SAFETY: `c` holds `m · n`, `a` is `m × k` in the layout `rows`.
            unsafe { w.multiply(&a, m, rows, None, Threads::Pool, c.as_mut_ptr()) };
            assert_eq!(c, w.forward(&x)?.flatten_all()?.to_vec1::<f32>()?, "{rows:?}");
        }
        Ok(())
    }

    /// Row blocks tile `0..m` in order, none over 6 rows, none under 3 once `m ≥ 3`.
    #[test]
    fn row_blocks_tile_the_rows_without_small_remainders() {
        assert_eq!(row_blocks(56).collect::<Vec<_>>(), [(0, 6), (6, 6), (12, 6), (18, 6), (24, 6), (30, 6), (36, 6), (42, 6), (48, 4), (52, 4)]);
        assert_eq!(row_blocks(7).collect::<Vec<_>>(), [(0, 4), (4, 3)]);
        assert_eq!(row_blocks(0).count(), 0);
        for m in 1..200 {
            let blocks: Vec<_> = row_blocks(m).collect();
            let mut next = 0;
            for &(r0, rows) in &blocks {
                assert_eq!(r0, next, "m {m}: {blocks:?}");
                assert!(rows <= MR && (rows >= 3 || m < 3), "m {m}: {blocks:?}");
                next += rows;
            }
            assert_eq!(next, m, "m {m}: {blocks:?}");
        }
    }

    #[test]
    fn rejects_inputs_it_cannot_take() -> candle_core::Result<()> {
        if !PanelWeight::supported() {
            return Ok(());
        }
        let w = PanelWeight::pack(&Tensor::zeros((4, 8), DType::F32, &Device::Cpu)?)?;
        assert!(w.forward(&Tensor::zeros((2, 7), DType::F32, &Device::Cpu)?).is_err());
        assert!(w.forward(&Tensor::zeros((2, 8), DType::BF16, &Device::Cpu)?).is_err());
        assert!(PanelWeight::pack(&Tensor::zeros((4, 8), DType::BF16, &Device::Cpu)?).is_err());
        // No depth: every output is the empty sum.
        let empty = PanelWeight::pack(&Tensor::zeros((4, 0), DType::F32, &Device::Cpu)?)?;
        let y = empty.forward(&Tensor::zeros((3, 0), DType::F32, &Device::Cpu)?)?;
        assert_eq!(y.dims(), &[3, 4]);
        assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, vec![0.0; 12]);
        Ok(())
    }
}
