//! A bf16 weight (a checkpoint Linear, the LM head, a tied embedding) packed once at load for
//! `x · wᵀ` with f32 activations: products of bf16 × bf16 summed in f32, as GPUs do. The input
//! rows are rounded to bf16 only as the product consumes them; the output is f32.
//!
//! One layout serves every tier ([`Tier`]): panels of 16 output columns, each depth pair side
//! by side (`w[j, 2r]`, `w[j, 2r + 1]`) — an AMX B tile, one `vdpbf16ps` operand, or two f32
//! registers after a shift. Columns are padded to blocks of two panels (what every kernel
//! computes at once) and depth to 32 (an AMX tile's), with zeros. Each output sums its whole
//! depth in registers in one fixed order per tier, so a batch's rows equal the same rows run
//! alone, bit for bit.

use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;

use super::simd::round_bf16;
use super::tier::Tier;

/// Output columns per panel.
const NR: usize = 16;
/// Output columns per block: two panels.
const NB: usize = 32;
/// Depths per AMX tile row (64 bytes of bf16); depth is padded to it.
const KB: usize = 32;
/// Rows the input buffer is padded to: an AMX block's two 16-row tiles.
const MB: usize = 32;
/// Column blocks a row block serves in turn, while their weights stay in L2.
const GROUP: usize = 4;

/// `w [N, K]` in bf16 panels: `data[q·16·kp + r·32 + 2j + h] = w[16q + j, 2r + h]`.
pub struct Bf16Weight {
    data: Vec<u16>,
    n: usize,
    k: usize,
    /// `k` rounded up to [`KB`].
    kp: usize,
}

impl std::fmt::Debug for Bf16Weight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bf16Weight").field("n", &self.n).field("k", &self.k).finish()
    }
}

fn err(msg: String) -> candle_core::Error {
    candle_core::Error::Msg(format!("bf16 panels: {msg}"))
}

#[inline(always)]
fn widen(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// A CPU tensor's values as bf16 bits (f32 rounded, bf16 as stored).
/// `f` on `t`'s row-major bf16 bits: a contiguous CPU bf16 tensor's read in place (a 7B
/// checkpoint's tensors are packed without a second whole copy of each), an f32 one rounded.
fn with_bf16_bits<R>(t: &Tensor, f: impl FnOnce(&[u16]) -> R) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    match t.dtype() {
        DType::BF16 => {
            let (storage, layout) = t.storage_and_layout();
            match &*storage {
                candle_core::Storage::Cpu(candle_core::CpuStorage::BF16(data)) => {
                    Ok(f(half::slice::HalfFloatSliceExt::reinterpret_cast(super::blas::dense(data, layout)?)))
                }
                _ => Err(err(format!("a bf16 weight on {:?}", t.device()))),
            }
        }
        DType::F32 => super::with_cpu_f32(&t, |v| f(&v.par_iter().map(|x| round_bf16(*x)).collect::<Vec<u16>>())),
        other => Err(err(format!("a {other:?} weight"))),
    }
}

impl Bf16Weight {
    /// Packs a CPU weight `w [N, K]`, bf16 or f32 (rounded to bf16).
    pub fn pack(w: &Tensor) -> candle_core::Result<Self> {
        if !w.device().is_cpu() {
            return Err(err(format!("a weight on {:?}", w.device())));
        }
        let (n, k) = w.dims2()?;
        with_bf16_bits(w, |src| Self::from_bits(src, n, k))
    }

    /// Packs `w [n, k]` given as row-major bf16 bits.
    pub fn from_bits(src: &[u16], n: usize, k: usize) -> Self {
        let kp = k.div_ceil(KB).max(1) * KB;
        let panels = n.div_ceil(NB) * 2;
        let mut data = vec![0u16; panels * NR * kp];
        data.par_chunks_mut(NR * kp).enumerate().for_each(|(q, panel)| fill_panel(panel, src, q, n, k));
        Self { data, n, k, kp }
    }

    pub fn dtype(&self) -> DType {
        DType::BF16
    }

    /// `[N, K]` of the packed weight.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// Bytes the packed weight holds.
    pub fn bytes(&self) -> usize {
        self.data.len() * 2
    }

    /// Rows `ids` of `w` in f32, `[len · K]` row-major: the lookup of an embedding kept only
    /// here (a tied LM head).
    pub fn rows(&self, ids: &[u32]) -> candle_core::Result<Vec<f32>> {
        let (n, k, kp) = (self.n, self.k, self.kp);
        let mut out = Vec::with_capacity(ids.len() * k);
        for &r in ids {
            let r = r as usize;
            if r >= n {
                return Err(err(format!("row {r} of a [{n}, {k}] weight")));
            }
            let panel = &self.data[(r / NR) * NR * kp..];
            out.extend((0..k).map(|kk| widen(panel[(kk / 2) * 2 * NR + (r % NR) * 2 + kk % 2])));
        }
        Ok(out)
    }

    /// `x [.., K] · wᵀ` → `[.., N]` on the chosen tier.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_on(Tier::chosen(), x, None)
    }

    /// `x · wᵀ + bias` on the chosen tier; the output is f32 for f32 `x`, bf16 for bf16 `x`.
    pub fn forward_biased(&self, x: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Tensor> {
        self.forward_on(Tier::chosen(), x, bias)
    }

    /// As [`Self::forward_biased`], on `tier` (which must be available).
    pub fn forward_on(&self, tier: Tier, x: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let (n, k) = (self.n, self.k);
        let dims = x.dims().to_vec();
        if dims.last() != Some(&k) || !matches!(x.dtype(), DType::F32 | DType::BF16) || !x.device().is_cpu() {
            return Err(err(format!("x {dims:?} {:?} on {:?} vs a bf16 w [{n}, {k}]", x.dtype(), x.device())));
        }
        if !tier.available() {
            return Err(err(format!("this CPU has no {} tier", tier.name())));
        }
        let bias = match bias {
            Some(b) if b.dims() != [n] || !b.device().is_cpu() => {
                return Err(err(format!("bias {:?} on {:?} vs w [{n}, {k}]", b.dims(), b.device())));
            }
            Some(b) => Some(b.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            None => None,
        };
        let m: usize = dims[..dims.len() - 1].iter().product();
        let x = x.flatten_all()?;
        let c = match x.dtype() {
            DType::BF16 => self.product(tier, Src::Bf16(&x.to_vec1::<half::bf16>()?), m, bias.as_deref(), Threads::Pool),
            _ => super::with_cpu_f32(&x, |a| self.product(tier, Src::F32(a), m, bias.as_deref(), Threads::Pool))?,
        };
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = n;
        }
        let y = Tensor::from_vec(c, out, &Device::Cpu)?;
        match x.dtype() {
            DType::BF16 => y.to_dtype(DType::BF16),
            _ => Ok(y),
        }
    }

    /// `c [m, n] = a [m, k] · wᵀ` on the calling thread and the chosen tier: a product made
    /// inside a parallel task (an attention head's scores or values).
    pub(crate) fn forward_serial(&self, a: &[f32], m: usize, c: &mut [f32]) -> candle_core::Result<()> {
        if a.len() != m * self.k || c.len() != m * self.n {
            return Err(err(format!("serial product of a {} (m {m}, k {}) into c {} (n {})", a.len(), self.k, c.len(), self.n)));
        }
        c.copy_from_slice(&self.product(Tier::chosen(), Src::F32(a), m, None, Threads::Caller));
        Ok(())
    }

    /// Packs `w [n, k]` (row-major f32, rounded) on the calling thread: an attention head's keys.
    pub(crate) fn from_f32_rows(w: &[f32], n: usize, k: usize) -> Self {
        let bits: Vec<u16> = w.iter().map(|v| round_bf16(*v)).collect();
        Self::from_bits(&bits, n, k)
    }

    /// Packs `vᵀ` for `v [k, n]` (row-major f32, rounded): an attention head's values.
    pub(crate) fn from_f32_columns(v: &[f32], k: usize, n: usize) -> Self {
        let mut bits = vec![0u16; n * k];
        for (kk, row) in v.chunks_exact(n.max(1)).enumerate().take(k) {
            row.iter().enumerate().for_each(|(j, x)| bits[j * k + kk] = round_bf16(*x));
        }
        Self::from_bits(&bits, n, k)
    }

    /// `a [m, k] · wᵀ (+ bias)` → `[m, n]` row-major.
    fn product(&self, tier: Tier, a: Src, m: usize, bias: Option<&[f32]>, threads: Threads) -> Vec<f32> {
        let n = self.n;
        let a = self.pack_rows(a, m, tier == Tier::Amx, threads);
        // AMX stores whole tiles in place: rows padded to its blocks, columns to the panels'.
        let (rows, ldc) = match tier {
            Tier::Amx => (m.div_ceil(MB) * MB, n.div_ceil(NB) * NB),
            _ => (m, n),
        };
        // Not zero-filled (a fresh buffer per call costs its clearing): every element of the
        // first `m` rows is stored before `set_len` (AMX: whole 32-column blocks, `ldc` wide).
        let mut c = Vec::<f32>::with_capacity(rows * ldc);
        // SAFETY: `c` has room for `rows × ldc ≥ m × ldc`; see above for what is stored.
        unsafe {
            self.multiply(tier, &a, m, bias, c.as_mut_ptr(), ldc, threads);
            c.set_len(if n == 0 { 0 } else { m * ldc });
        }
        match ldc == n {
            true => {
                c.truncate(m * n);
                c
            }
            false => c.chunks_exact(ldc).take(m).flat_map(|row| &row[..n]).copied().collect(),
        }
    }

    /// The `m` rows of `a` as bf16 bits, `kp` per row, zero-padded to a multiple of [`MB`]
    /// rows; `tiled`: each 32-row block as AMX A tiles, 32 rows × 32 depths contiguous per
    /// depth step (row-major rows lie `2·kp` bytes apart: 32 rows at a 4 KiB multiple share
    /// one L1 set, and a tile load of them missed L1 every time).
    fn pack_rows(&self, src: Src, m: usize, tiled: bool, threads: Threads) -> Vec<u16> {
        let (k, kp) = (self.k, self.kp);
        let mut a = vec![0u16; m.div_ceil(MB).max(1) * MB * kp];
        if k == 0 {
            return a;
        }
        // Each block of 32 rows on its own: rounded a row at a time, then placed.
        let block = |(blk, dst): (usize, &mut [u16])| {
            let mut row = vec![0u16; kp];
            for i in 0..MB.min(m.saturating_sub(blk * MB)) {
                let r = blk * MB + i;
                match src {
                    Src::F32(v) => super::simd::round_to_bf16(&v[r * k..(r + 1) * k], &mut row[..k]),
                    Src::Bf16(v) => row.iter_mut().zip(&v[r * k..(r + 1) * k]).for_each(|(d, s)| *d = s.to_bits()),
                }
                match tiled {
                    true => row.chunks_exact(KB).enumerate().for_each(|(kb, d)| dst[kb * MB * KB + i * KB..][..KB].copy_from_slice(d)),
                    false => dst[i * kp..(i + 1) * kp].copy_from_slice(&row),
                }
            }
        };
        match threads {
            Threads::Pool => a.par_chunks_mut(MB * kp).enumerate().for_each(block),
            Threads::Caller => a.chunks_mut(MB * kp).enumerate().for_each(block),
        }
        a
    }

    /// `c [m, n] = a · wᵀ (+ bias)`: column-block groups × row chunks split over the pool.
    /// # Safety
    /// `c` is valid for writes of `m` rows of `ldc` (padded to the tier's blocks for AMX).
    #[allow(clippy::too_many_arguments)]
    unsafe fn multiply(&self, tier: Tier, a: &[u16], m: usize, bias: Option<&[f32]>, c: *mut f32, ldc: usize, threads: Threads) {
        let n = self.n;
        if m == 0 || n == 0 {
            return;
        }
        let kern = kernel(tier);
        let rb = kern.rows();
        let col_blocks = n.div_ceil(NB);
        let groups = col_blocks.div_ceil(GROUP);
        let row_blocks = m.div_ceil(rb);
        // Enough tasks for the pool to balance, splitting rows only where columns are few.
        let want = match threads {
            Threads::Pool => rayon::current_num_threads() * 4,
            Threads::Caller => 1,
        };
        let chunks = want.div_ceil(groups).clamp(1, row_blocks);
        let per_chunk = row_blocks.div_ceil(chunks);
        let c_ptr = SendPtr(c);
        let task = |t: usize| {
            let (g, ch, c_ptr) = (t / chunks, t % chunks, &c_ptr);
            let rows = (ch * per_chunk * rb).min(m)..((ch + 1) * per_chunk * rb).min(m);
            let cbs = g * GROUP..((g + 1) * GROUP).min(col_blocks);
            let share = Share { w: self, a, m, rows, cbs, bias, c: c_ptr.0, ldc };
            // SAFETY: the tier is available (checked by the caller); tasks write disjoint
            // rows × columns of `c` (`m × n`).
            unsafe { kern.task(&share) };
        };
        match threads {
            Threads::Pool => (0..groups * chunks).into_par_iter().for_each(task),
            Threads::Caller => (0..groups * chunks).for_each(task),
        }
    }
}

/// The input rows of a product.
#[derive(Clone, Copy)]
enum Src<'a> {
    F32(&'a [f32]),
    Bf16(&'a [half::bf16]),
}

/// Who runs a product's tasks.
#[derive(Clone, Copy)]
enum Threads {
    Pool,
    /// The calling thread alone (it already is one task of a parallel loop).
    Caller,
}

/// One task's share of a product: rows × column blocks of `c`.
struct Share<'a> {
    w: &'a Bf16Weight,
    /// All `m` input rows (bf16 bits, `kp` apart, zero-padded to [`MB`] rows).
    a: &'a [u16],
    m: usize,
    /// Rows of `c`, starting at a multiple of the kernel's rows.
    rows: std::ops::Range<usize>,
    cbs: std::ops::Range<usize>,
    bias: Option<&'a [f32]>,
    /// `c`: `m` rows (or more) of `ldc`.
    c: *mut f32,
    ldc: usize,
}

impl Share<'_> {
    /// Row block `r0`'s (`rows` rows) against column block `cb`.
    fn block(&self, r0: usize, rows: usize, cb: usize) -> Block<'_> {
        let (n, kp) = (self.w.n, self.w.kp);
        let col0 = cb * NB;
        let cols = NB.min(n - col0);
        Block {
            a: &self.a[r0 * kp..],
            lda: kp,
            rows,
            b: &self.w.data[2 * cb * NR * kp..(2 * cb + 2) * NR * kp],
            kp,
            // SAFETY: in bounds: `r0 < m`, `col0 < n ≤ ldc`.
            c: unsafe { self.c.add(r0 * self.ldc + col0) },
            ldc: self.ldc,
            cols,
            bias: self.bias.map(|b| &b[col0..col0 + cols]),
        }
    }
}

/// Panel `q` of `src [n, k]` (row-major bf16 bits) into `panel` (`16 × kp`, pairs side by side,
/// zero past row `n` and depth `k`). Depth blocks of 128: the 4 KiB being written stays in L1
/// while each of the panel's rows fills its column.
fn fill_panel(panel: &mut [u16], src: &[u16], q: usize, n: usize, k: usize) {
    if q * NR >= n || k == 0 {
        return;
    }
    let rows = &src[q * NR * k..((q + 1) * NR).min(n) * k];
    for k0 in (0..k).step_by(128) {
        let kl = 128.min(k - k0);
        for (j, row) in rows.chunks_exact(k).enumerate() {
            for (kk, v) in (k0..k0 + kl).zip(&row[k0..k0 + kl]) {
                panel[(kk / 2) * 2 * NR + j * 2 + kk % 2] = *v;
            }
        }
    }
}

/// A raw output pointer shared by tasks that write disjoint parts.
struct SendPtr(*mut f32);
// SAFETY: every task writes its own rows × columns only.
unsafe impl Sync for SendPtr {}

/// One row block against one column block, over the whole depth.
struct Block<'a> {
    /// Rows from the block's first, `lda` apart (bf16 bits, zero-padded to [`MB`] rows).
    a: &'a [u16],
    lda: usize,
    rows: usize,
    /// The block's two panels, `16 × kp` each.
    b: &'a [u16],
    kp: usize,
    /// The `rows × cols` output, row stride `ldc`.
    c: *mut f32,
    ldc: usize,
    cols: usize,
    bias: Option<&'a [f32]>,
}

impl Block<'_> {
    /// Stores `acc` (row `i`'s 32 sums at `acc[i]`) into `c`, dropping padded columns, the
    /// bias added after each whole sum.
    ///
    /// # Safety
    /// `c` is valid for this block's `rows × cols` at row stride `ldc`.
    unsafe fn store(&self, acc: &[[f32; NB]]) {
        for (i, sums) in acc.iter().take(self.rows).enumerate() {
            let row = std::slice::from_raw_parts_mut(self.c.add(i * self.ldc), self.cols);
            row.copy_from_slice(&sums[..self.cols]);
            if let Some(bias) = self.bias {
                row.iter_mut().zip(bias).for_each(|(o, b)| *o += b);
            }
        }
    }
}

/// A tier's micro-kernel (tract-linalg's shape: one trait, an implementation per ISA, the
/// one for the chosen tier picked once per product).
trait Kernel: Sync {
    /// Rows per block.
    fn rows(&self) -> usize;

    /// # Safety
    /// The CPU runs the kernel's tier; `blk`'s slices hold what [`Block`] says.
    unsafe fn block(&self, blk: &Block);

    /// A task's share, block by block, each over the whole depth.
    ///
    /// # Safety
    /// As [`Self::block`]; this task alone writes its share of `c`.
    unsafe fn task(&self, s: &Share) {
        for r0 in s.rows.clone().step_by(self.rows()) {
            for cb in s.cbs.clone() {
                self.block(&s.block(r0, self.rows().min(s.m - r0), cb));
            }
        }
    }
}

fn kernel(tier: Tier) -> &'static dyn Kernel {
    match tier {
        #[cfg(target_arch = "x86_64")]
        Tier::Amx => &x86::Amx,
        #[cfg(target_arch = "x86_64")]
        Tier::Avx512Bf16 => &x86::Dpbf16,
        #[cfg(target_arch = "x86_64")]
        Tier::Avx512 => &x86::Avx512,
        #[cfg(target_arch = "x86_64")]
        Tier::Avx2 => &x86::Avx2,
        _ => &Scalar,
    }
}

/// Plain Rust: the f32 widening path, one row at a time.
struct Scalar;

impl Kernel for Scalar {
    fn rows(&self) -> usize {
        1
    }

    unsafe fn block(&self, blk: &Block) {
        let mut acc = [[0f32; NB]; 1];
        for (j, sum) in acc[0].iter_mut().enumerate() {
            let panel = &blk.b[(j / NR) * NR * blk.kp..];
            for r in 0..blk.kp / 2 {
                let w = &panel[r * 2 * NR + (j % NR) * 2..];
                *sum += widen(blk.a[2 * r]) * widen(w[0]);
                *sum += widen(blk.a[2 * r + 1]) * widen(w[1]);
            }
        }
        blk.store(&acc);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Block, Kernel, Share, NB, NR};
    use std::arch::asm;
    use std::arch::x86_64::*;

    /// Runs `$f::<R>` for the block's row count (1 ..= `$max`).
    macro_rules! by_rows {
        ($blk:expr, $f:ident, [$($r:literal),*]) => {
            match $blk.rows {
                $($r => $f::<$r>($blk),)*
                _ => {}
            }
        };
        ($blk:expr, $f:ident, [$($r:literal),*], $k0:expr, $depth:expr) => {
            match $blk.rows {
                $($r => $f::<$r>($blk, $k0, $depth),)*
                _ => {}
            }
        };
    }

    /// Depths per pass of the zmm kernels, their sums kept in `c` between passes: a group's
    /// panels for one pass (4 × 64 KiB) stay in L2 for every row block of the task, a row
    /// block's slice (8 rows, 16 KiB) in L1 for the group's column blocks, whatever the depth
    /// (Llama-7B's 11008-deep down projection would need 2.8 MiB of L2 per group at once).
    /// On the Zen 4 VM `bench gemm` could not tell 512, 1024 and the whole depth apart at the
    /// bench shapes (run-to-run noise ±30 %, BENCHMARKS.md).
    const ZMM_KC: usize = 1024;

    /// A task's share pass by pass (depth outermost), `$f::<R>(blk, k0, depth)` per block.
    macro_rules! zmm_task {
        ($s:expr, $rb:expr, $f:ident, [$($r:literal),*]) => {{
            let kp = $s.w.kp;
            for k0 in (0..kp).step_by(ZMM_KC) {
                let depth = ZMM_KC.min(kp - k0);
                for r0 in $s.rows.clone().step_by($rb) {
                    for cb in $s.cbs.clone() {
                        let blk = $s.block(r0, ($rb).min($s.m - r0), cb);
                        by_rows!(&blk, $f, [$($r),*], k0, depth);
                    }
                }
            }
        }};
    }

    /// Row `i`'s two panels' masks for a block of `cols` columns.
    fn col_masks(cols: usize) -> (__mmask16, __mmask16) {
        let bits = |n: usize| if n >= 16 { 0xffff } else { ((1u32 << n) - 1) as u16 };
        (bits(cols), bits(cols.saturating_sub(NR)))
    }

    /// The sums of a pass starting at depth `k0`: zero on the first, else what the previous
    /// pass stored in `c` (so each output still sums its depth in one order).
    #[target_feature(enable = "avx512f")]
    unsafe fn zmm_resume<const R: usize>(blk: &Block, k0: usize) -> [[__m512; 2]; R] {
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        if k0 > 0 {
            let (m0, m1) = col_masks(blk.cols);
            for (i, acc) in acc.iter_mut().enumerate() {
                let row = blk.c.add(i * blk.ldc);
                *acc = [_mm512_maskz_loadu_ps(m0, row), _mm512_maskz_loadu_ps(m1, row.add(NR))];
            }
        }
        acc
    }

    /// Stores a pass's sums into `c` (padded columns dropped), with the bias after the last.
    #[target_feature(enable = "avx512f")]
    unsafe fn zmm_store<const R: usize>(blk: &Block, acc: &[[__m512; 2]; R], last: bool) {
        let (m0, m1) = col_masks(blk.cols);
        let bias = match (last, blk.bias) {
            (true, Some(b)) => Some([_mm512_maskz_loadu_ps(m0, b.as_ptr()), _mm512_maskz_loadu_ps(m1, b.as_ptr().add(NR.min(b.len())))]),
            _ => None,
        };
        for (i, acc) in acc.iter().enumerate() {
            let row = blk.c.add(i * blk.ldc);
            let (mut v0, mut v1) = (acc[0], acc[1]);
            if let Some(b) = bias {
                (v0, v1) = (_mm512_add_ps(v0, b[0]), _mm512_add_ps(v1, b[1]));
            }
            _mm512_mask_storeu_ps(row, m0, v0);
            _mm512_mask_storeu_ps(row.add(NR), m1, v1);
        }
    }

    /// AVX2 + FMA: bf16 widened to f32 by a shift, 4 rows × one panel at a time.
    pub(super) struct Avx2;

    impl Kernel for Avx2 {
        fn rows(&self) -> usize {
            4
        }

        unsafe fn block(&self, blk: &Block) {
            by_rows!(blk, avx2, [1, 2, 3, 4]);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2<const R: usize>(blk: &Block) {
        let mut out = [[0f32; NB]; R];
        let hi_mask = _mm256_set1_epi32(0xffff_0000u32 as i32);
        for half in 0..2 {
            let b = blk.b.as_ptr().add(half * NR * blk.kp);
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            for r in 0..blk.kp / 2 {
                let u0 = _mm256_loadu_si256(b.add(r * 2 * NR) as *const __m256i);
                let u1 = _mm256_loadu_si256(b.add(r * 2 * NR + NR) as *const __m256i);
                let (lo0, hi0) = (_mm256_castsi256_ps(_mm256_slli_epi32(u0, 16)), _mm256_castsi256_ps(_mm256_and_si256(u0, hi_mask)));
                let (lo1, hi1) = (_mm256_castsi256_ps(_mm256_slli_epi32(u1, 16)), _mm256_castsi256_ps(_mm256_and_si256(u1, hi_mask)));
                for (i, acc) in acc.iter_mut().enumerate() {
                    let pair = (blk.a.as_ptr().add(i * blk.lda + 2 * r) as *const u32).read_unaligned();
                    let (a0, a1) = (_mm256_set1_ps(f32::from_bits(pair << 16)), _mm256_set1_ps(f32::from_bits(pair & 0xffff_0000)));
                    acc[0] = _mm256_fmadd_ps(a1, hi0, _mm256_fmadd_ps(a0, lo0, acc[0]));
                    acc[1] = _mm256_fmadd_ps(a1, hi1, _mm256_fmadd_ps(a0, lo1, acc[1]));
                }
            }
            for (o, acc) in out.iter_mut().zip(&acc) {
                _mm256_storeu_ps(o.as_mut_ptr().add(half * NR), acc[0]);
                _mm256_storeu_ps(o.as_mut_ptr().add(half * NR + 8), acc[1]);
            }
        }
        blk.store(&out);
    }

    /// AVX-512F: bf16 widened to f32 by a shift, 6 rows × two panels.
    pub(super) struct Avx512;

    impl Kernel for Avx512 {
        fn rows(&self) -> usize {
            6
        }

        unsafe fn block(&self, blk: &Block) {
            by_rows!(blk, avx512, [1, 2, 3, 4, 5, 6], 0, blk.kp);
        }

        unsafe fn task(&self, s: &Share) {
            zmm_task!(s, 6, avx512, [1, 2, 3, 4, 5, 6]);
        }
    }

    /// Depths `k0 .. k0 + depth` of a block.
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512<const R: usize>(blk: &Block, k0: usize, depth: usize) {
        let (b0, a) = (blk.b.as_ptr().add(k0 * NR), blk.a.as_ptr().add(k0));
        let b1 = b0.add(NR * blk.kp);
        let hi_mask = _mm512_set1_epi32(0xffff_0000u32 as i32);
        let mut acc = zmm_resume::<R>(blk, k0);
        for r in 0..depth / 2 {
            let u0 = _mm512_loadu_si512(b0.add(r * 2 * NR) as *const _);
            let u1 = _mm512_loadu_si512(b1.add(r * 2 * NR) as *const _);
            let (lo0, hi0) = (_mm512_castsi512_ps(_mm512_slli_epi32(u0, 16)), _mm512_castsi512_ps(_mm512_and_si512(u0, hi_mask)));
            let (lo1, hi1) = (_mm512_castsi512_ps(_mm512_slli_epi32(u1, 16)), _mm512_castsi512_ps(_mm512_and_si512(u1, hi_mask)));
            for (i, acc) in acc.iter_mut().enumerate() {
                let pair = (a.add(i * blk.lda + 2 * r) as *const u32).read_unaligned();
                let (a0, a1) = (_mm512_set1_ps(f32::from_bits(pair << 16)), _mm512_set1_ps(f32::from_bits(pair & 0xffff_0000)));
                acc[0] = _mm512_fmadd_ps(a1, hi0, _mm512_fmadd_ps(a0, lo0, acc[0]));
                acc[1] = _mm512_fmadd_ps(a1, hi1, _mm512_fmadd_ps(a0, lo1, acc[1]));
            }
        }
        zmm_store(blk, &acc, k0 + depth == blk.kp);
    }

    /// AVX512-BF16: `vdpbf16ps`, a depth pair per lane per instruction, 8 rows × two panels.
    pub(super) struct Dpbf16;

    impl Kernel for Dpbf16 {
        fn rows(&self) -> usize {
            8
        }

        unsafe fn block(&self, blk: &Block) {
            by_rows!(blk, dpbf16, [1, 2, 3, 4, 5, 6, 7, 8], 0, blk.kp);
        }

        unsafe fn task(&self, s: &Share) {
            zmm_task!(s, 8, dpbf16, [1, 2, 3, 4, 5, 6, 7, 8]);
        }
    }

    /// Depths `k0 .. k0 + depth` of a block.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn dpbf16<const R: usize>(blk: &Block, k0: usize, depth: usize) {
        let (b0, a) = (blk.b.as_ptr().add(k0 * NR), blk.a.as_ptr().add(k0));
        let b1 = b0.add(NR * blk.kp);
        let mut acc = zmm_resume::<R>(blk, k0);
        for r in 0..depth / 2 {
            let w0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b0.add(r * 2 * NR) as *const _));
            let w1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b1.add(r * 2 * NR) as *const _));
            for (i, acc) in acc.iter_mut().enumerate() {
                let pair = (a.add(i * blk.lda + 2 * r) as *const u32).read_unaligned();
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair as i32));
                acc[0] = _mm512_dpbf16_ps(acc[0], av, w0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, w1);
            }
        }
        zmm_store(blk, &acc, k0 + depth == blk.kp);
    }

    /// AMX-BF16: tiles 0–3 hold a 32 × 32 block's sums (rows 0–15 / 16–31 × panel 0 / 1),
    /// 4–5 the input rows' 32-depth slices, 6–7 the panels' — 8 `tdpbf16ps` of 16 × 16 × 32
    /// per 32 depths. A block of 16 rows or fewer skips the second row tile.
    pub(super) struct Amx;

    /// `ldtilecfg`'s 64-byte operand: palette 1, eight tiles of 16 rows × 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        _reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    const CONFIG: TileConfig = TileConfig {
        palette: 1,
        start_row: 0,
        _reserved: [0; 14],
        colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
    };

    /// `op tmmX, [base + stride]`.
    macro_rules! tile_load {
        ($t:literal, $p:expr, $s:expr) => {
            asm!(concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"), p = in(reg) $p, s = in(reg) $s, options(nostack, readonly, preserves_flags))
        };
    }
    macro_rules! tile_store {
        ($t:literal, $p:expr, $s:expr) => {
            asm!(concat!("tilestored [{p} + {s}*1], tmm", $t), p = in(reg) $p, s = in(reg) $s, options(nostack, preserves_flags))
        };
    }
    macro_rules! dp {
        ($c:literal, $a:literal, $b:literal) => {
            asm!(concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b), options(nostack, nomem, preserves_flags))
        };
    }

    /// Depths per pass, the sums stored in place between passes: 1024 ran 1.1–1.9× faster than
    /// 128–512 at the prefill shapes (a pass's tile loads and stores of the sums cost more than
    /// the operands' reuse in L1 gained), and like the whole depth at once (`bench gemm`).
    const KC: usize = 1024;

    impl Kernel for Amx {
        fn rows(&self) -> usize {
            32
        }

        unsafe fn block(&self, _: &Block) {}

        unsafe fn task(&self, s: &Share) {
            let kp = s.w.kp;
            let ldc = s.ldc * 4;
            asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly, preserves_flags));
            for k0 in (0..kp).step_by(KC) {
                let passes = KC.min(kp - k0) / 32;
                for cb in s.cbs.clone() {
                    let b0 = s.w.data.as_ptr().add(2 * cb * NR * kp + k0 * NR);
                    let b1 = b0.add(NR * kp);
                    for r0 in s.rows.clone().step_by(32) {
                        let a = s.a.as_ptr().add(r0 * kp + k0 * 32);
                        let c = s.c.add(r0 * s.ldc + cb * NB);
                        pass(a, b0, b1, passes, c, ldc, s.m - r0 > 16, k0 > 0);
                    }
                }
            }
            asm!("tilerelease", options(nostack, nomem, preserves_flags));
            if let Some(bias) = s.bias {
                let cols = s.cbs.start * NB..(s.cbs.end * NB).min(s.w.n);
                for r in s.rows.clone() {
                    let row = std::slice::from_raw_parts_mut(s.c.add(r * s.ldc + cols.start), cols.len());
                    row.iter_mut().zip(&bias[cols.clone()]).for_each(|(o, b)| *o += b);
                }
            }
        }
    }

    /// One depth pass of a 32 × 32 block (16 × 32 when not `two`): the sums in tiles 0–3
    /// (zeroed on the first pass, else loaded from `c`), `passes` steps of 32 depths, stored
    /// back to `c` (row stride `ldc` bytes).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn pass(a: *const u16, b0: *const u16, b1: *const u16, passes: usize, c: *mut f32, ldc: usize, two: bool, load: bool) {
        let (c01, c10, c11) = (c.add(NR), c.add(16 * ldc / 4), c.add(16 * ldc / 4 + NR));
        if load {
            tile_load!("0", c, ldc);
            tile_load!("1", c01, ldc);
            if two {
                tile_load!("2", c10, ldc);
                tile_load!("3", c11, ldc);
            }
        } else {
            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem, preserves_flags));
        }
        for p in 0..passes {
            // `a` in tiled steps (32 rows × 32 depths), the panels 16 depth pairs a step.
            let (a, b0, b1) = (a.add(p * 32 * 32), b0.add(p * 16 * 2 * NR), b1.add(p * 16 * 2 * NR));
            tile_load!("6", b0, 64usize);
            tile_load!("7", b1, 64usize);
            tile_load!("4", a, 64usize);
            dp!("0", "4", "6");
            dp!("1", "4", "7");
            if two {
                tile_load!("5", a.add(16 * 32), 64usize);
                dp!("2", "5", "6");
                dp!("3", "5", "7");
            }
        }
        tile_store!("0", c, ldc);
        tile_store!("1", c01, ldc);
        if two {
            tile_store!("2", c10, ldc);
            tile_store!("3", c11, ldc);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `x · wᵀ` in f64 over the bf16-rounded operands: the exact sums every tier rounds from.
    fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f64> {
        let r = |v: f32| widen(round_bf16(v)) as f64;
        (0..m * n).map(|o| (0..k).map(|kk| r(x[(o / n) * k + kk]) * r(w[(o % n) * k + kk])).sum()).collect()
    }

    fn tiers() -> Vec<Tier> {
        let (have, lack): (Vec<Tier>, Vec<Tier>) = Tier::ALL.into_iter().partition(|t| t.available());
        for t in lack {
            vla_testkit::skip(&format!("bf16 kernel, {} tier", t.name()), "this CPU lacks the tier", vla_testkit::Missing::Environment);
        }
        have
    }

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(round_bf16(1.0), 0x3f80);
        // 1 + 2⁻⁸ is halfway between 1 and 1 + 2⁻⁷: ties to the even (1.0).
        assert_eq!(round_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(round_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(round_bf16(f32::INFINITY), 0x7f80);
        assert!(widen(round_bf16(f32::NAN)).is_nan());
        assert_eq!(round_bf16(-2.5), half::bf16::from_f32(-2.5).to_bits());
        for x in [0.1f32, -3.3e-5, 65504.0, 1e30, -7.77] {
            assert_eq!(round_bf16(x), half::bf16::from_f32(x).to_bits(), "{x}");
        }
    }

    /// Every available tier gives the f64 sum of the bf16 products to f32 rounding, at ragged
    /// shapes: a partial block of rows and columns, depth not a multiple of 32, one row.
    #[test]
    fn every_tier_matches_an_f64_product_at_ragged_shapes() -> candle_core::Result<()> {
        for tier in tiers() {
            for (m, n, k) in [(1, 1, 1), (7, 17, 300), (13, 40, 513), (33, 65, 64), (56, 100, 256), (70, 33, 1000), (3, 5, 31), (9, 50, 2500)] {
                let x = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?;
                let w = Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?;
                let bias = Tensor::randn(0f32, 1.0, n, &Device::Cpu)?;
                let packed = Bf16Weight::pack(&w)?;
                let got = packed.forward_on(tier, &x, Some(&bias))?.flatten_all()?.to_vec1::<f32>()?;
                let truth = reference(&x.flatten_all()?.to_vec1()?, &w.flatten_all()?.to_vec1()?, m, n, k);
                let b = bias.to_vec1::<f32>()?;
                assert_eq!(got.len(), m * n);
                for (o, (g, t)) in got.iter().zip(&truth).enumerate() {
                    let t = t + b[o % n] as f64;
                    assert!((*g as f64 - t).abs() <= 1e-6 * k as f64 * 4.0 + 1e-6, "{} {m}x{n}x{k} [{o}]: {g} vs {t}", tier.name());
                }
            }
        }
        Ok(())
    }

    /// A row gives the same bits alone as in a batch, on every tier; bf16 inputs give bf16
    /// outputs equal to the f32 product rounded.
    #[test]
    fn a_row_gives_the_same_bits_alone_and_in_a_batch() -> candle_core::Result<()> {
        // Deeper than one pass of the zmm kernels.
        let (n, k) = (70, 1100);
        let w = Bf16Weight::pack(&Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?.to_dtype(DType::BF16)?)?;
        let x = Tensor::randn(0f32, 1.0, (3, 30, k), &Device::Cpu)?;
        for tier in tiers() {
            let batch = w.forward_on(tier, &x, None)?;
            assert_eq!(batch.dims(), &[3, 30, n]);
            for (b, r) in [(0, 0), (1, 5), (2, 29)] {
                let solo = w.forward_on(tier, &x.get(b)?.get(r)?.unsqueeze(0)?, None)?.squeeze(0)?;
                assert_eq!(solo.to_vec1::<f32>()?, batch.get(b)?.get(r)?.to_vec1::<f32>()?, "{} row ({b}, {r})", tier.name());
            }
            let xb = x.to_dtype(DType::BF16)?;
            let yb = w.forward_on(tier, &xb, None)?;
            assert_eq!(yb.dtype(), DType::BF16);
            assert_eq!(
                yb.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?,
                batch.to_dtype(DType::BF16)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?
            );
        }
        Ok(())
    }

    /// Rows gathered from the panels are the weight's rows (as bf16) in every panel position.
    #[test]
    fn rows_gather_the_weights_rows() -> candle_core::Result<()> {
        let (n, k) = (37, 71);
        let w = Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?.to_dtype(DType::BF16)?;
        let packed = Bf16Weight::pack(&w)?;
        let ids: Vec<u32> = vec![0, 15, 16, 36, 5, 5, 31, 32];
        let want = w.to_dtype(DType::F32)?.index_select(&Tensor::new(ids.as_slice(), &Device::Cpu)?, 0)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(packed.rows(&ids)?, want);
        assert!(packed.rows(&[37]).is_err());
        Ok(())
    }

    #[test]
    fn rejects_inputs_it_cannot_take() -> candle_core::Result<()> {
        let w = Bf16Weight::pack(&Tensor::zeros((4, 8), DType::F32, &Device::Cpu)?)?;
        assert!(w.forward(&Tensor::zeros((2, 7), DType::F32, &Device::Cpu)?).is_err());
        assert!(w.forward(&Tensor::zeros((2, 8), DType::F16, &Device::Cpu)?).is_err());
        assert!(w.forward_biased(&Tensor::zeros((2, 8), DType::F32, &Device::Cpu)?, Some(&Tensor::zeros(5, DType::F32, &Device::Cpu)?)).is_err());
        let empty = Bf16Weight::pack(&Tensor::zeros((4, 0), DType::F32, &Device::Cpu)?)?;
        let y = empty.forward(&Tensor::zeros((3, 0), DType::F32, &Device::Cpu)?)?;
        assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, vec![0.0; 12]);
        Ok(())
    }
}
