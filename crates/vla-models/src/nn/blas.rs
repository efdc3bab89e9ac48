//! An opt-in system BLAS for the CPU matmuls of every `Linear` (f32, and bf16 where the
//! library has MKL's `cblas_gemm_bf16bf16f32`, which runs on AMX / AVX512-BF16) and of the
//! fused attention: set `VLA_SERVE_BLAS` to a `cblas_sgemm` library (Intel MKL's
//! `libmkl_rt.so`, or OpenBLAS for f32). It is loaded once, at run time, so builds need
//! nothing installed. Candle's own GEMM stays the default: a BLAS may pick kernels by row
//! count, so batched answers then equal solo ones to f32 rounding, not bit for bit.

use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};

/// `cblas_sgemm(order, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)`.
type Sgemm = unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, f32, *const f32, i32, *const f32, i32, f32, *mut f32, i32);
/// MKL's `cblas_gemm_bf16bf16f32`: bf16 operands, f32 accumulation and output (AMX or
/// AVX512-BF16 where the CPU has them).
type GemmBf16 = unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, f32, *const u16, i32, *const u16, i32, f32, *mut f32, i32);
/// MKL's `cblas_?gemm_pack_get_size(identifier, m, n, k)`: bytes of a packed operand.
type PackGetSize = unsafe extern "C" fn(i32, i32, i32, i32) -> usize;
/// `cblas_sgemm_pack(order, identifier, trans, m, n, k, alpha, src, ld, dest)`.
type SgemmPack = unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, f32, *const f32, i32, *mut f32);
/// `cblas_sgemm_compute(order, transa, transb, m, n, k, a, lda, b, ldb, beta, c, ldc)`.
type SgemmCompute = unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, *const f32, i32, *const f32, i32, f32, *mut f32, i32);

const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;
/// `CblasPacked`: the operand is a buffer from `*_pack`.
const PACKED: i32 = 151;
/// `CblasBMatrix`: pack the right-hand operand.
const B_MATRIX: i32 = 162;
/// The row count a weight is packed for; MKL's packed operand serves any row count (tested).
const PACK_ROWS: usize = 64;
/// MKL's GNU OpenMP threading layer (libgomp ships with gcc; Intel's libiomp5 may be absent).
const MKL_THREADING_GNU: i32 = 3;

pub struct Blas {
    sgemm: Sgemm,
    gemm_bf16: Option<GemmBf16>,
    pack_f32: Option<(PackGetSize, SgemmPack, SgemmCompute)>,
    /// Keeps the symbols valid for the process.
    _lib: libloading::Library,
}

static BLAS: OnceLock<Option<Blas>> = OnceLock::new();

/// The library the chosen [`super::kernels::CpuKernels`] name (`--blas`, default
/// `VLA_SERVE_BLAS`), loaded on first use; `None` when none is named or it cannot be loaded
/// (logged once).
pub fn get() -> Option<&'static Blas> {
    BLAS.get_or_init(|| {
        let path = super::kernels::chosen().blas.as_deref()?.to_str()?.to_string();
        match Blas::load(&path) {
            Ok(b) => {
                tracing::info!(library = %path, bf16 = b.has_bf16(), "CPU matmuls use the system BLAS");
                Some(b)
            }
            Err(e) => {
                tracing::warn!(library = %path, error = %e, "the BLAS could not be loaded; using candle's GEMM");
                None
            }
        }
    })
    .as_ref()
}

impl Blas {
    fn load(path: &str) -> Result<Self, libloading::Error> {
        // libgomp reads its wait policy once, when MKL's threading layer loads it: between
        // calls its threads should sleep, not spin against candle's own worker threads on the
        // same cores. The variable is ours only while loading, so child processes (the
        // benchmarks' PyTorch baseline) keep their own default.
        let ours = std::env::var_os("OMP_WAIT_POLICY").is_none();
        if ours {
            std::env::set_var("OMP_WAIT_POLICY", "PASSIVE");
        }
        // SAFETY: loading a BLAS runs its initialisers, which have no preconditions; the
        // symbol types are the CBLAS / MKL service ABI.
        let blas = unsafe {
            let lib = libloading::Library::new(path)?;
            if let Ok(layer) = lib.get::<unsafe extern "C" fn(i32) -> i32>(b"MKL_Set_Threading_Layer\0") {
                layer(MKL_THREADING_GNU);
            }
            let sgemm = *lib.get::<Sgemm>(b"cblas_sgemm\0")?;
            let gemm_bf16 = lib.get::<GemmBf16>(b"cblas_gemm_bf16bf16f32\0").ok().map(|f| *f);
            let pack_f32 = (|| {
                Some((
                    *lib.get::<PackGetSize>(b"cblas_sgemm_pack_get_size\0").ok()?,
                    *lib.get::<SgemmPack>(b"cblas_sgemm_pack\0").ok()?,
                    *lib.get::<SgemmCompute>(b"cblas_sgemm_compute\0").ok()?,
                ))
            })();
            Self { sgemm, gemm_bf16, pack_f32, _lib: lib }
        };
        // One call loads the threading layer (and libgomp) now, while the variable is set.
        let mut c = [0f32];
        let _ = blas.sgemm(false, false, 1, 1, 1, 1.0, &[1.0], &[1.0], 0.0, &mut c);
        if ours {
            std::env::remove_var("OMP_WAIT_POLICY");
        }
        Ok(blas)
    }

    /// Whether bf16 Linears can go through the library (MKL's bf16 GEMM).
    pub fn has_bf16(&self) -> bool {
        self.gemm_bf16.is_some()
    }

    /// `x [.., K] · wᵀ` for `w [N, K]` (a torch Linear's weight), both f32 (or both bf16, when
    /// [`Self::has_bf16`]) on the CPU.
    pub fn linear(&'static self, x: &Tensor, w: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let k = *dims.last().ok_or_else(|| candle_core::Error::Msg("linear of a scalar".into()))?;
        let m: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((m, k))?.contiguous()?.apply_op2_no_bwd(&w.contiguous()?, &XwT(self))?;
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = w.dim(0)?;
        }
        y.reshape(out)
    }

    /// Row-major `c = alpha · op(a) · op(b) + beta · c` for `op(a)` `[m, k]`, `op(b)` `[k, n]`
    /// (`trans_*`: the slice holds the transpose), all densely packed.
    #[allow(clippy::too_many_arguments)]
    pub fn sgemm(
        &self,
        trans_a: bool,
        trans_b: bool,
        m: usize,
        n: usize,
        k: usize,
        alpha: f32,
        a: &[f32],
        b: &[f32],
        beta: f32,
        c: &mut [f32],
    ) -> candle_core::Result<()> {
        let g = Gemm::new(trans_a, trans_b, m, n, k, (a.len(), b.len(), c.len()))?;
        // SAFETY: `Gemm::new` checked that the slices hold what the shapes and leading
        // dimensions address.
        unsafe { (self.sgemm)(ROW_MAJOR, g.ta, g.tb, g.m, g.n, g.k, alpha, a.as_ptr(), g.lda, b.as_ptr(), g.ldb, beta, c.as_mut_ptr(), g.n) };
        Ok(())
    }

    /// `op(a) · op(b)` into a fresh `[m, n]` vector, written once by the library (`beta` 0,
    /// so it reads nothing of `c`): no zeroing pass over the output.
    #[allow(clippy::too_many_arguments)]
    fn sgemm_new(&self, trans_a: bool, trans_b: bool, m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> candle_core::Result<Vec<f32>> {
        let mut c = Vec::<f32>::with_capacity(m * n);
        let g = Gemm::new(trans_a, trans_b, m, n, k, (a.len(), b.len(), c.capacity()))?;
        // SAFETY: as for `sgemm`; with beta 0 the library writes every element of the `m · n`
        // capacity without reading it, so the elements are initialized before `set_len`.
        unsafe {
            (self.sgemm)(ROW_MAJOR, g.ta, g.tb, g.m, g.n, g.k, 1.0, a.as_ptr(), g.lda, b.as_ptr(), g.ldb, 0.0, c.as_mut_ptr(), g.n);
            c.set_len(m * n);
        }
        Ok(c)
    }

    /// As [`Self::sgemm`] with bf16 operands, accumulated and written in f32 (`beta` 0).
    #[allow(clippy::too_many_arguments)]
    fn gemm_bf16(
        &self,
        trans_a: bool,
        trans_b: bool,
        m: usize,
        n: usize,
        k: usize,
        a: &[half::bf16],
        b: &[half::bf16],
        c: &mut [f32],
    ) -> candle_core::Result<()> {
        let gemm = self.gemm_bf16.ok_or_else(|| candle_core::Error::Msg("blas: this library has no bf16 GEMM".into()))?;
        let g = Gemm::new(trans_a, trans_b, m, n, k, (a.len(), b.len(), c.len()))?;
        // SAFETY: as for `sgemm`; bf16 is 16 plain bits, the layout MKL's MKL_BF16 expects.
        unsafe { gemm(ROW_MAJOR, g.ta, g.tb, g.m, g.n, g.k, 1.0, a.as_ptr() as *const u16, g.lda, b.as_ptr() as *const u16, g.ldb, 0.0, c.as_mut_ptr(), g.n) };
        Ok(())
    }
}

/// A GEMM call's CBLAS arguments, checked: every dimension fits `i32` and every slice holds
/// what its shape and leading dimension address.
struct Gemm {
    ta: i32,
    tb: i32,
    m: i32,
    n: i32,
    k: i32,
    lda: i32,
    ldb: i32,
}

impl Gemm {
    fn new(trans_a: bool, trans_b: bool, m: usize, n: usize, k: usize, lens: (usize, usize, usize)) -> candle_core::Result<Self> {
        check_lengths(m, n, k, lens)?;
        let int = |v: usize| i32::try_from(v).map_err(|_| candle_core::Error::Msg(format!("gemm: dimension {v} exceeds i32")));
        let t = |yes: bool| if yes { TRANS } else { NO_TRANS };
        let (lda, ldb) = (if trans_a { m } else { k }, if trans_b { k } else { n });
        Ok(Self { ta: t(trans_a), tb: t(trans_b), m: int(m)?, n: int(n)?, k: int(k)?, lda: int(lda)?, ldb: int(ldb)? })
    }
}

/// Errors unless slices of lengths `(a, b, c)` hold `[m, k]`, `[k, n]` and `[m, n]`.
pub(crate) fn check_lengths(m: usize, n: usize, k: usize, (a, b, c): (usize, usize, usize)) -> candle_core::Result<()> {
    if a < m * k || b < k * n || c < m * n {
        return Err(candle_core::Error::Msg(format!("gemm: slices shorter than [{m}, {k}] x [{k}, {n}]")));
    }
    Ok(())
}

/// The custom op: row-major `x [M, K]` times the transpose of `w [N, K]`.
struct XwT(&'static Blas);

/// The dense slice a contiguous layout covers.
pub(crate) fn dense<'a, T>(data: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    let (start, end) = l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg("blas linear: contiguous inputs only".into()))?;
    Ok(&data[start..end])
}

impl CustomOp2 for XwT {
    fn name(&self) -> &'static str {
        "blas-sgemm-xwt"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let ((m, k), (n, k2)) = (l1.shape().dims2()?, l2.shape().dims2()?);
        if k != k2 {
            return Err(candle_core::Error::Msg(format!("blas linear: x [{m}, {k}] vs w [{n}, {k2}]")));
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(w)) => CpuStorage::F32(self.0.sgemm_new(false, true, m, n, k, dense(x, l1)?, dense(w, l2)?)?),
            // bf16 · bf16ᵀ accumulated in f32, rounded to bf16 once at the end (as torch's
            // bf16 Linear and candle's own bf16 matmul do).
            (CpuStorage::BF16(x), CpuStorage::BF16(w)) => {
                use half::slice::HalfFloatSliceExt;
                use rayon::prelude::*;
                let mut c = vec![0f32; m * n];
                self.0.gemm_bf16(false, true, m, n, k, dense(x, l1)?, dense(w, l2)?, &mut c)?;
                let mut out = vec![half::bf16::ZERO; m * n];
                out.par_chunks_mut(1 << 16).zip(c.par_chunks(1 << 16)).for_each(|(o, c)| o.convert_from_f32_slice(c));
                CpuStorage::BF16(out)
            }
            _ => return Err(candle_core::Error::Msg("blas linear: f32 or bf16 only".into())),
        };
        Ok((out, Shape::from((m, n))))
    }
}

/// A weight `w [N, K]` packed once in the library's own GEMM layout, for `x · wᵀ` (the LM
/// head): at the logit lens' few rows MKL otherwise re-packs the whole weight on every call,
/// which costs as much as the product itself. The plain weight can be dropped afterwards.
pub struct PackedWeight {
    blas: &'static Blas,
    buf: std::ptr::NonNull<u8>,
    layout: std::alloc::Layout,
    n: usize,
    k: usize,
}

// SAFETY: the buffer is written once, in `pack`, and only read afterwards.
unsafe impl Send for PackedWeight {}
unsafe impl Sync for PackedWeight {}

impl std::fmt::Debug for PackedWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedWeight").field("n", &self.n).field("k", &self.k).finish()
    }
}

impl Drop for PackedWeight {
    fn drop(&mut self) {
        // SAFETY: allocated in `pack` with this layout.
        unsafe { std::alloc::dealloc(self.buf.as_ptr(), self.layout) }
    }
}

impl Blas {
    /// Whether [`Self::pack`] can take a weight of `dtype`: f32 only, since MKL's packed bf16
    /// operand measured no faster than its plain bf16 GEMM here, at 1.4–3.8× the bytes.
    pub fn can_pack(&self, dtype: DType) -> bool {
        dtype == DType::F32 && self.pack_f32.is_some()
    }

    /// Packs a CPU f32 weight `w [N, K]`.
    pub fn pack(&'static self, w: &Tensor) -> candle_core::Result<PackedWeight> {
        let (n, k) = w.dims2()?;
        let dtype = w.dtype();
        let Some((size, pack, _)) = self.pack_f32.filter(|_| self.can_pack(dtype) && w.device().is_cpu()) else {
            return Err(candle_core::Error::Msg(format!("blas: cannot pack a {dtype:?} weight on {:?}", w.device())));
        };
        let g = Gemm::new(false, true, PACK_ROWS, n, k, (PACK_ROWS * k, n * k, PACK_ROWS * n))?;
        // SAFETY: a size query with checked dimensions.
        let size = unsafe { size(B_MATRIX, g.m, g.n, g.k) };
        let layout = std::alloc::Layout::from_size_align(size.max(1), 64).map_err(|e| candle_core::Error::Msg(format!("blas pack: {e}")))?;
        // SAFETY: a non-zero size; null is handled.
        let buf = std::ptr::NonNull::new(unsafe { std::alloc::alloc(layout) })
            .ok_or_else(|| candle_core::Error::Msg(format!("blas pack: cannot allocate {size} bytes")))?;
        let packed = PackedWeight { blas: self, buf, layout, n, k };
        // SAFETY: `src` is the contiguous `[n, k]` weight, `buf` the size MKL asked for,
        // aligned as it recommends; `wᵀ` is op(B) `[K, N]` with ld = K.
        super::with_cpu_f32(w, |src| unsafe { pack(ROW_MAJOR, B_MATRIX, TRANS, g.m, g.n, g.k, 1.0, src.as_ptr(), g.ldb, buf.as_ptr() as *mut f32) })?;
        Ok(packed)
    }
}

impl PackedWeight {
    pub fn dtype(&self) -> DType {
        DType::F32
    }

    /// `[N, K]` of the packed weight.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// `x [.., K] · wᵀ`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let (n, k) = (self.n, self.k);
        if dims.last() != Some(&k) || x.dtype() != DType::F32 || !x.device().is_cpu() {
            return Err(candle_core::Error::Msg(format!("packed linear: x {dims:?} {:?} vs an f32 w [{n}, {k}]", x.dtype())));
        }
        let m = x.elem_count() / k.max(1);
        let g = Gemm::new(false, true, m, n, k, (m * k, n * k, m * n))?;
        let mut c = Vec::<f32>::with_capacity(m * n);
        let x = x.reshape((m, k))?.contiguous()?;
        let (storage, l) = x.storage_and_layout();
        let (candle_core::Storage::Cpu(CpuStorage::F32(a)), Some((_, _, compute))) = (&*storage, self.blas.pack_f32) else {
            return Err(candle_core::Error::Msg("packed linear: f32 only".into()));
        };
        let a = dense(a, l)?;
        if a.len() < m * k {
            return Err(candle_core::Error::Msg("packed linear: short input".into()));
        }
        // SAFETY: `a` holds `m · k` elements, `c` has `m · n` capacity, all written by the
        // library (beta 0, nothing read) before `set_len`; `buf` was packed for `[K, N]`.
        unsafe {
            compute(ROW_MAJOR, NO_TRANS, PACKED, g.m, g.n, g.k, a.as_ptr(), g.lda, self.buf.as_ptr() as *const f32, g.ldb, 0.0, c.as_mut_ptr(), g.n);
            c.set_len(m * n);
        }
        drop(storage);
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = n;
        }
        Tensor::from_vec(c, out, x.device())
    }
}

/// Whether CPU f32 matmuls go through the system BLAS (so batching is exact only to rounding).
pub fn active() -> bool {
    get().is_some()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// No BLAS in this pass: scripts/test's MKL pass runs the check. One named in
    /// `VLA_SERVE_BLAS` that does not load is a skip nothing covers.
    fn unloaded(check: &str) {
        match std::env::var("VLA_SERVE_BLAS") {
            Ok(path) => vla_testkit::skip(check, &format!("VLA_SERVE_BLAS={path} does not load"), vla_testkit::Missing::Environment),
            Err(_) => vla_testkit::skip(check, "VLA_SERVE_BLAS unset", vla_testkit::Missing::LaterPass("mkl")),
        }
    }

    #[test]
    fn blas_linear_matches_candle_to_f32_rounding() -> candle_core::Result<()> {
        let Some(b) = get() else {
            unloaded("BLAS linear parity");
            return Ok(());
        };
        let dev = Device::Cpu;
        // Odd sizes, a 3-D input and a strided (transposed) one.
        let x = Tensor::randn(0f32, 1.0, (3, 37, 129), &dev)?;
        let w = Tensor::randn(0f32, 1.0, (65, 129), &dev)?;
        let want = x.broadcast_matmul(&w.t()?)?;
        let got = b.linear(&x, &w)?;
        assert_eq!(got.dims(), [3, 37, 65]);
        let err = (got - &want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        let scale = want.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(err / scale < 1e-5, "relative error {}", err / scale);
        let xt = Tensor::randn(0f32, 1.0, (129, 5), &dev)?.t()?;
        let err = (b.linear(&xt, &w)? - xt.matmul(&w.t()?)?)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(err < 1e-3, "strided input: {err}");
        Ok(())
    }

    /// libgomp reads `OMP_WAIT_POLICY` only when it loads: that must happen inside
    /// `Blas::load`, while the variable is set (it is removed afterwards).
    #[test]
    fn mkl_threading_layer_loads_while_the_wait_policy_is_set() {
        if get().is_none() {
            unloaded("MKL threading-layer load order");
            return;
        }
        let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
        if maps.contains("libmkl_rt") {
            assert!(maps.contains("libgomp"), "MKL's GNU threading layer was not loaded by Blas::load");
        }
    }

    #[test]
    fn blas_bf16_linear_matches_an_f32_product_to_bf16_rounding() -> candle_core::Result<()> {
        let Some(b) = get().filter(|b| b.has_bf16()) else {
            vla_testkit::skip("BLAS bf16 parity", "the loaded BLAS has no bf16 GEMM", vla_testkit::Missing::Environment);
            return Ok(());
        };
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (37, 129), &dev)?.to_dtype(DType::BF16)?;
        let w = Tensor::randn(0f32, 1.0, (65, 129), &dev)?.to_dtype(DType::BF16)?;
        // The exact product of the bf16 inputs, rounded once: what the f32-accumulating GEMM gives.
        let want = x.to_dtype(DType::F32)?.matmul(&w.to_dtype(DType::F32)?.t()?)?;
        let got = b.linear(&x, &w)?;
        assert_eq!(got.dtype(), DType::BF16);
        let err = (got.to_dtype(DType::F32)? - &want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        let scale = want.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(err / scale < 8e-3, "relative error {}", err / scale);
        Ok(())
    }

    /// The packed head serves any row count (it is packed for `PACK_ROWS`) with the plain
    /// product's values to f32 rounding.
    #[test]
    fn packed_weight_matches_candle_at_any_row_count() -> candle_core::Result<()> {
        let Some(b) = get().filter(|b| b.can_pack(DType::F32)) else {
            vla_testkit::skip("BLAS packed head", "the loaded BLAS has no packed GEMM", vla_testkit::Missing::Environment);
            return Ok(());
        };
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (301, 129), &dev)?;
        let packed = b.pack(&w)?;
        for rows in [1, 3, 56, PACK_ROWS, 130] {
            let x = Tensor::randn(0f32, 1.0, (2, rows, 129), &dev)?;
            let want = x.broadcast_matmul(&w.t()?)?;
            let got = packed.forward(&x)?;
            assert_eq!(got.dims(), [2, rows, 301]);
            let err = (got - &want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            let scale = want.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(err / scale < 1e-5, "{rows} rows: relative error {}", err / scale);
        }
        assert!(packed.forward(&Tensor::zeros((1, 128), DType::F32, &dev)?).is_err(), "a wrong K must be an error");
        Ok(())
    }
}
