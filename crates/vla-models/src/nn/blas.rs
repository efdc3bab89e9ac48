//! An opt-in system BLAS for the CPU matmuls of every `Linear` (f32, and bf16 where the
//! library has MKL's `cblas_gemm_bf16bf16f32`, which runs on AMX / AVX512-BF16) and of the
//! fused attention: set `VLA_SERVE_BLAS` to a `cblas_sgemm` library (Intel MKL's
//! `libmkl_rt.so`, or OpenBLAS for f32). It is loaded once, at run time, so builds need
//! nothing installed. Candle's own GEMM stays the default: a BLAS may pick kernels by row
//! count, so batched answers then equal solo ones to f32 rounding, not bit for bit.

use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
#[cfg(test)]
use candle_core::DType;

/// `cblas_sgemm(order, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)`.
type Sgemm = unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, f32, *const f32, i32, *const f32, i32, f32, *mut f32, i32);
/// MKL's `cblas_gemm_bf16bf16f32`: bf16 operands, f32 accumulation and output (AMX or
/// AVX512-BF16 where the CPU has them).
type GemmBf16 = unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, f32, *const u16, i32, *const u16, i32, f32, *mut f32, i32);

const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;
/// MKL's GNU OpenMP threading layer (libgomp ships with gcc; Intel's libiomp5 may be absent).
const MKL_THREADING_GNU: i32 = 3;

pub struct Blas {
    sgemm: Sgemm,
    gemm_bf16: Option<GemmBf16>,
    /// Keeps the symbols valid for the process.
    _lib: libloading::Library,
}

static BLAS: OnceLock<Option<Blas>> = OnceLock::new();

/// Set when loading the BLAS set `OMP_WAIT_POLICY` itself: child processes (the benchmarks'
/// PyTorch baseline) must not inherit it, or their OpenMP threads sleep between ops too.
static SET_WAIT_POLICY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether this process set `OMP_WAIT_POLICY` (see [`SET_WAIT_POLICY`]).
pub fn set_wait_policy() -> bool {
    SET_WAIT_POLICY.load(std::sync::atomic::Ordering::Relaxed)
}

/// The library named by `VLA_SERVE_BLAS`, loaded on first use; `None` when unset or unloadable
/// (logged once).
pub fn get() -> Option<&'static Blas> {
    BLAS.get_or_init(|| {
        let path = std::env::var("VLA_SERVE_BLAS").ok().filter(|p| !p.is_empty())?;
        match Blas::load(&path) {
            Ok(b) => {
                tracing::info!(library = %path, "CPU f32 matmuls use the system BLAS");
                Some(b)
            }
            Err(e) => {
                tracing::warn!(library = %path, error = %e, "VLA_SERVE_BLAS could not be loaded; using candle's GEMM");
                None
            }
        }
    })
    .as_ref()
}

impl Blas {
    fn load(path: &str) -> Result<Self, libloading::Error> {
        // libgomp reads its wait policy when MKL's threading layer loads it: between calls its
        // threads should sleep, not spin against candle's own worker threads on the same cores.
        if std::env::var_os("OMP_WAIT_POLICY").is_none() {
            std::env::set_var("OMP_WAIT_POLICY", "PASSIVE");
            SET_WAIT_POLICY.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        // SAFETY: loading a BLAS runs its initialisers, which have no preconditions; the
        // symbol types are the CBLAS / MKL service ABI.
        unsafe {
            let lib = libloading::Library::new(path)?;
            if let Ok(layer) = lib.get::<unsafe extern "C" fn(i32) -> i32>(b"MKL_Set_Threading_Layer\0") {
                layer(MKL_THREADING_GNU);
            }
            let sgemm = *lib.get::<Sgemm>(b"cblas_sgemm\0")?;
            let gemm_bf16 = lib.get::<GemmBf16>(b"cblas_gemm_bf16bf16f32\0").ok().map(|f| *f);
            Ok(Self { sgemm, gemm_bf16, _lib: lib })
        }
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
}

impl Blas {
    /// Row-major `c = alpha · op(a) · op(b) + beta · c` for `op(a)` `[m, k]`, `op(b)` `[k, n]`
    /// (`trans_*`: the slice holds the transpose), all densely packed.
    #[allow(clippy::too_many_arguments)]
    pub fn sgemm(&self, trans_a: bool, trans_b: bool, m: usize, n: usize, k: usize, alpha: f32, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) -> candle_core::Result<()> {
        if a.len() < m * k || b.len() < k * n || c.len() < m * n {
            return Err(candle_core::Error::Msg(format!("sgemm: slices shorter than [{m}, {k}] x [{k}, {n}]")));
        }
        let (lda, ldb) = (if trans_a { m } else { k }, if trans_b { k } else { n });
        let t = |yes: bool| if yes { TRANS } else { NO_TRANS };
        let i = |v: usize| i32::try_from(v).unwrap_or(i32::MAX);
        // SAFETY: the slices hold at least the values their shapes and leading dimensions
        // address (asserted above; the dims fit i32 for any tensor candle can allocate here).
        unsafe {
            (self.sgemm)(ROW_MAJOR, t(trans_a), t(trans_b), i(m), i(n), i(k), alpha, a.as_ptr(), i(lda), b.as_ptr(), i(ldb), beta, c.as_mut_ptr(), i(n))
        };
        Ok(())
    }
}

/// The custom op: row-major `x [M, K]` times the transpose of `w [N, K]`.
struct XwT(&'static Blas);

impl CustomOp2 for XwT {
    fn name(&self) -> &'static str {
        "blas-sgemm-xwt"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        if let (CpuStorage::BF16(x), CpuStorage::BF16(w)) = (s1, s2) {
            return self.bf16(x, l1, w, l2);
        }
        let (x, w) = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(w)) => (x, w),
            _ => return Err(candle_core::Error::Msg("blas linear: f32 or bf16 only".into())),
        };
        let (Some((x0, x1)), Some((w0, w1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            return Err(candle_core::Error::Msg("blas linear: contiguous inputs only".into()));
        };
        let ((m, k), (n, k2)) = (l1.shape().dims2()?, l2.shape().dims2()?);
        if k != k2 {
            return Err(candle_core::Error::Msg(format!("blas linear: x [{m}, {k}] vs w [{n}, {k2}]")));
        }
        let (x, w) = (&x[x0..x1], &w[w0..w1]);
        let mut c = vec![0f32; m * n];
        let int = |v: usize| i32::try_from(v).map_err(|_| candle_core::Error::Msg(format!("blas linear: {v} exceeds i32")));
        let (mi, ni, ki) = (int(m)?, int(n)?, int(k)?);
        // SAFETY: the slices hold exactly m·k, n·k and m·n f32 values in row-major order, as
        // the leading dimensions k, k and n say.
        unsafe { (self.0.sgemm)(ROW_MAJOR, NO_TRANS, TRANS, mi, ni, ki, 1.0, x.as_ptr(), ki, w.as_ptr(), ki, 0.0, c.as_mut_ptr(), ni) };
        Ok((CpuStorage::F32(c), Shape::from((m, n))))
    }
}

impl XwT {
    /// bf16 · bf16ᵀ accumulated in f32, rounded to bf16 once at the end (as torch's bf16
    /// Linear and candle's own bf16 matmul do).
    fn bf16(&self, x: &[half::bf16], l1: &Layout, w: &[half::bf16], l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        use half::slice::HalfFloatSliceExt;
        let gemm = self.0.gemm_bf16.ok_or_else(|| candle_core::Error::Msg("blas linear: this library has no bf16 GEMM".into()))?;
        let (Some((x0, x1)), Some((w0, w1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            return Err(candle_core::Error::Msg("blas linear: contiguous inputs only".into()));
        };
        let ((m, k), (n, k2)) = (l1.shape().dims2()?, l2.shape().dims2()?);
        if k != k2 {
            return Err(candle_core::Error::Msg(format!("blas linear: x [{m}, {k}] vs w [{n}, {k2}]")));
        }
        let (x, w) = (&x[x0..x1], &w[w0..w1]);
        let mut c = vec![0f32; m * n];
        let int = |v: usize| i32::try_from(v).map_err(|_| candle_core::Error::Msg(format!("blas linear: {v} exceeds i32")));
        let (mi, ni, ki) = (int(m)?, int(n)?, int(k)?);
        // SAFETY: as for sgemm; bf16 is 16 plain bits, the layout MKL's MKL_BF16 expects.
        unsafe {
            gemm(ROW_MAJOR, NO_TRANS, TRANS, mi, ni, ki, 1.0, x.as_ptr() as *const u16, ki, w.as_ptr() as *const u16, ki, 0.0, c.as_mut_ptr(), ni)
        };
        let mut out = vec![half::bf16::ZERO; m * n];
        {
            use rayon::prelude::*;
            out.par_chunks_mut(1 << 16).zip(c.par_chunks(1 << 16)).for_each(|(o, c)| o.convert_from_f32_slice(c));
        }
        Ok((CpuStorage::BF16(out), Shape::from((m, n))))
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

    #[test]
    fn blas_linear_matches_candle_to_f32_rounding() -> candle_core::Result<()> {
        let Some(b) = get() else {
            eprintln!("notice: VLA_SERVE_BLAS is unset or unloadable; the BLAS path is not exercised");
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

    #[test]
    fn blas_bf16_linear_matches_an_f32_product_to_bf16_rounding() -> candle_core::Result<()> {
        let Some(b) = get().filter(|b| b.has_bf16()) else {
            eprintln!("notice: no BLAS with a bf16 GEMM; the bf16 path is not exercised");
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
}
