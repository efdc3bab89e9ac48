//! oneDNN's row-major GEMMs, `dnnl_sgemm` and `dnnl_gemm_bf16bf16f32`, from the library named
//! in `VLA_BENCH_ONEDNN` (`libdnnl.so.3`; `tools/onednn/fetch.sh` gets one), loaded at run time
//! as `nn::blas` loads MKL, so builds need nothing installed. The weight is used as it is
//! (`transb = 'T'`): oneDNN's C API has no packed-operand form.

use std::ffi::{c_char, c_int, OsStr};

use half::bf16;
use half::slice::HalfFloatSliceExt;

use super::source::{Prepared, Shape, Source};

/// The environment variable naming the library.
pub(crate) const ENV: &str = "VLA_BENCH_ONEDNN";

/// `dnnl_sgemm(transa, transb, M, N, K, alpha, A, lda, B, ldb, beta, C, ldc)`, row-major,
/// `dnnl_dim_t` = i64; returns a `dnnl_status_t` (0: success).
type Sgemm = unsafe extern "C" fn(c_char, c_char, i64, i64, i64, f32, *const f32, i64, *const f32, i64, f32, *mut f32, i64) -> c_int;
/// `dnnl_gemm_bf16bf16f32`: the same with bf16 `A` and `B` (16 plain bits), f32 `C`.
type GemmBf16 = unsafe extern "C" fn(c_char, c_char, i64, i64, i64, f32, *const u16, i64, *const u16, i64, f32, *mut f32, i64) -> c_int;

/// `dnnl_version_t`.
#[repr(C)]
struct Version {
    major: c_int,
    minor: c_int,
    patch: c_int,
    hash: *const c_char,
    _cpu_runtime: u32,
    _gpu_runtime: u32,
}

pub(crate) struct OneDnn {
    sgemm: Sgemm,
    gemm_bf16: GemmBf16,
    /// The bf16 GEMM's status on a 1×1×1 product: oneDNN answers 3 (`dnnl_unimplemented`)
    /// where it has no bf16 kernel for the CPU (oneDNN 3.2 on an AVX2-only Zen 1).
    bf16_status: c_int,
    version: String,
    /// Keeps the symbols valid.
    _lib: libloading::Library,
}

impl OneDnn {
    /// The library `VLA_BENCH_ONEDNN` names, or why there is none. `threads`: the OpenMP
    /// thread count to start it with (`OMP_NUM_THREADS`, where unset).
    pub(crate) fn from_env(threads: Option<usize>) -> Result<Self, String> {
        let path = std::env::var_os(ENV).ok_or_else(|| format!("{ENV} unset (tools/onednn/fetch.sh DIR fetches libdnnl.so.3)"))?;
        with_omp_env(threads, || Self::load(&path)).map_err(|e| format!("{ENV}={}: {e}", path.to_string_lossy()))
    }

    fn load(path: &OsStr) -> Result<Self, libloading::Error> {
        // SAFETY: loading runs the library's initialisers, which have no preconditions; the
        // symbol types are oneDNN's C API (dnnl.h).
        unsafe {
            let lib = libloading::Library::new(path)?;
            let sgemm = *lib.get::<Sgemm>(b"dnnl_sgemm\0")?;
            let gemm_bf16 = *lib.get::<GemmBf16>(b"dnnl_gemm_bf16bf16f32\0")?;
            let version = lib.get::<unsafe extern "C" fn() -> *const Version>(b"dnnl_version\0").ok().and_then(|f| f().as_ref()).map(describe);
            let (one, mut c) = (half::bf16::ONE.to_bits(), 0f32);
            // A 1×1×1 product: both operands and `c` hold one element.
            let bf16_status = gemm_bf16(b'N' as c_char, b'T' as c_char, 1, 1, 1, 1.0, &one, 1, &one, 1, 0.0, &mut c, 1);
            Ok(Self { sgemm, gemm_bf16, bf16_status, version: version.unwrap_or_default(), _lib: lib })
        }
    }

    /// `major.minor.patch (hash)`.
    pub(crate) fn version(&self) -> &str {
        &self.version
    }

    /// `c [m, n] = a [m, k] · bᵀ` for `b [n, k]`, row-major, f32.
    fn sgemm(&self, a: &[f32], b: &[f32], s: Shape) -> anyhow::Result<Vec<f32>> {
        let (m, k, n, mut c) = checked(a.len(), b.len(), s)?;
        // SAFETY: `checked` verified that `a` holds `m · k`, `b` `n · k` and `c` `m · n`
        // elements, what the row-major shapes and leading dimensions address.
        let status = unsafe { (self.sgemm)(b'N' as c_char, b'T' as c_char, m, n, k, 1.0, a.as_ptr(), k, b.as_ptr(), k, 0.0, c.as_mut_ptr(), n) };
        anyhow::ensure!(status == 0, "dnnl_sgemm returned status {status}");
        Ok(c)
    }

    /// As [`Self::sgemm`] with bf16 operands, accumulated and written in f32.
    fn gemm_bf16(&self, a: &[bf16], b: &[bf16], s: Shape) -> anyhow::Result<Vec<f32>> {
        let (m, k, n, mut c) = checked(a.len(), b.len(), s)?;
        let (a, b) = (a.as_ptr() as *const u16, b.as_ptr() as *const u16);
        // SAFETY: as for `sgemm`; bf16 is 16 plain bits, oneDNN's `uint16_t` bf16.
        let status = unsafe { (self.gemm_bf16)(b'N' as c_char, b'T' as c_char, m, n, k, 1.0, a, k, b, k, 0.0, c.as_mut_ptr(), n) };
        anyhow::ensure!(status == 0, "dnnl_gemm_bf16bf16f32 returned status {status}");
        Ok(c)
    }
}

fn describe(v: &Version) -> String {
    // SAFETY: oneDNN's hash is a NUL-terminated static string (or null).
    let hash = if v.hash.is_null() { String::new() } else { unsafe { std::ffi::CStr::from_ptr(v.hash) }.to_string_lossy().into_owned() };
    format!("{}.{}.{} ({hash})", v.major, v.minor, v.patch)
}

/// The shape as `dnnl_dim_t`s and a zeroed `[m, n]` output, once the operand lengths match.
fn checked(a: usize, b: usize, (m, k, n): Shape) -> anyhow::Result<(i64, i64, i64, Vec<f32>)> {
    anyhow::ensure!(a == m * k && b == n * k, "onednn: operands of {a} and {b} elements for [{m}, {k}] x [{n}, {k}]ᵀ");
    Ok((i64::try_from(m)?, i64::try_from(k)?, i64::try_from(n)?, vec![0f32; m * n]))
}

/// Runs `f` (the library's load, which starts libgomp, which reads its settings once) with
/// `OMP_NUM_THREADS` = `threads` and `OMP_WAIT_POLICY` = `PASSIVE` where unset, as `nn::blas`
/// starts MKL: between calls its threads sleep rather than spin against candle's. The
/// variables are removed afterwards, so child processes keep their defaults.
fn with_omp_env<T>(threads: Option<usize>, f: impl FnOnce() -> T) -> T {
    let vars = [("OMP_NUM_THREADS", threads.map(|t| t.to_string())), ("OMP_WAIT_POLICY", threads.map(|_| "PASSIVE".to_string()))];
    let ours: Vec<&str> = vars
        .iter()
        .filter_map(|(k, v)| {
            let v = v.as_ref().filter(|_| std::env::var_os(k).is_none())?;
            std::env::set_var(k, v);
            Some(*k)
        })
        .collect();
    let out = f();
    for k in ours {
        std::env::remove_var(k);
    }
    out
}

impl Source for OneDnn {
    fn unsupported(&self, bf16: bool) -> Option<String> {
        let s = self.bf16_status;
        (bf16 && s != 0).then(|| format!("oneDNN {}: dnnl_gemm_bf16bf16f32 answers status {s} (3: unimplemented) on this CPU", self.version))
    }

    fn prepare(&self, w: &[f32], (_, k, n): Shape, bf16: bool) -> anyhow::Result<Box<dyn Prepared + '_>> {
        anyhow::ensure!(w.len() == n * k, "onednn: a weight of {} elements for [{n}, {k}]", w.len());
        let w = match bf16 {
            true => Weight::Bf16(w.iter().map(|&v| half::bf16::from_f32(v)).collect()),
            false => Weight::F32(w.to_vec()),
        };
        Ok(Box::new(Plain { lib: self, w, k, n }))
    }
}

enum Weight {
    F32(Vec<f32>),
    Bf16(Vec<bf16>),
}

/// The weight as oneDNN reads it: plain row-major `[n, k]`, in f32 or bf16.
struct Plain<'a> {
    lib: &'a OneDnn,
    w: Weight,
    k: usize,
    n: usize,
}

impl Prepared for Plain<'_> {
    fn forward(&mut self, x: &[f32], m: usize) -> anyhow::Result<Vec<f32>> {
        let s = (m, self.k, self.n);
        match &self.w {
            Weight::F32(w) => self.lib.sgemm(x, w, s),
            // The f32 rows rounded to bf16 on every call, as our bf16 kernels take f32 rows
            // and round them inside: the conversion is timed with the product.
            Weight::Bf16(w) => {
                let mut xb = vec![bf16::ZERO; x.len()];
                xb.convert_from_f32_slice(x);
                self.lib.gemm_bf16(&xb, w, s)
            }
        }
    }

    fn kernel(&self) -> Option<String> {
        None
    }
}
