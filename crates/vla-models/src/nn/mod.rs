//! Layer constructors whose load errors name the tensor with its expected and found shape
//! (candle's own say only `cannot find tensor <name>`).

pub mod attention;
pub mod bf16;
pub mod blas;
pub mod fused;
pub mod kernels;
pub mod panels;
pub mod simd;
pub mod tier;

pub use attention::{attention, attention_in, attention_ops, repeat_kv};

use crate::probe::count_matmul;
use candle_core::{DType, Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

use crate::checkpoint::get_checked;
use crate::Result;

/// `f` on the dense f32 values of a CPU f32 tensor (made contiguous first), borrowed from its
/// storage: the fused kernels' way in, without candle's copy out.
pub(crate) fn with_cpu_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(data)) => Ok(f(blas::dense(data, layout)?)),
        _ => Err(candle_core::Error::Msg(format!("needs a CPU f32 tensor, got {:?} on {:?}", t.dtype(), t.device()))),
    }
}

thread_local! {
    /// The dtype checkpoint matrices are fetched in while a model is built (see
    /// [`with_matrices_in`]); `None`: the builder's own.
    static MATRICES: std::cell::Cell<Option<DType>> = const { std::cell::Cell::new(None) };
}

/// Runs `f`, a model's construction, with its checkpoint matrices (Linear weights, LM heads,
/// token embeddings) fetched in `dtype` whatever the builders' dtype: bf16 weights beside f32
/// activations. `None` inside restores the builders' own (a part upstream keeps in f32).
pub fn with_matrices_in<R>(dtype: Option<DType>, f: impl FnOnce() -> R) -> R {
    let before = MATRICES.replace(dtype);
    let out = f();
    MATRICES.set(before);
    out
}

/// The dtype `vb`'s matrices are fetched in: [`with_matrices_in`]'s, else its own.
pub(crate) fn matrix_dtype(vb: &VarBuilder) -> DType {
    MATRICES.get().unwrap_or(vb.dtype())
}

/// A checkpoint matrix (`[out, in]`) in [`matrix_dtype`], checked like [`get_checked`].
pub(crate) fn get_matrix(vb: &VarBuilder, shape: impl Into<candle_core::Shape>, name: &str) -> Result<Tensor> {
    get_checked(&vb.clone().set_dtype(matrix_dtype(vb)), shape, name)
}

/// Whether a bf16 model on the CPU runs with f32 activations and its matrices in bf16 panels
/// (the bf16 kernels on: panels not off, a CPU with bf16 products).
pub fn bf16_weights_f32_activations() -> bool {
    bf16_panels_enabled(false)
}

/// Runs `load` in the dtype a model's activations run in: a bf16 model on the CPU is served
/// with its matrices in bf16 panels and f32 activations between them (norms, softmax, the
/// lens' entropy and the UaOR blend stay f32) where the bf16 kernels are on; elsewhere (a GPU,
/// panels off) it runs in bf16 throughout.
pub fn served_as<R>(dtype: DType, device: &candle_core::Device, load: impl FnOnce(DType) -> R) -> R {
    match dtype == DType::BF16 && device.is_cpu() && bf16_weights_f32_activations() {
        true => with_matrices_in(Some(DType::BF16), || load(DType::F32)),
        false => load(dtype),
    }
}

/// `Linear` from `weight` `[out, in]` and, when `bias`, `bias` `[out]`.
pub fn linear_b(inp: usize, out: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let w = get_matrix(&vb, (out, inp), "weight")?;
    let b = if bias { Some(get_checked(&vb, out, "bias")?) } else { None };
    Ok(Linear::packed(w, b)?)
}

pub fn linear(inp: usize, out: usize, vb: VarBuilder) -> Result<Linear> {
    linear_b(inp, out, true, vb)
}

/// torch `LayerNorm` (weight and bias).
pub fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm::new(get_checked(&vb, size, "weight")?, get_checked(&vb, size, "bias")?, eps))
}

/// torch's `Linear` (`x · wᵀ + b`): candle's, the opt-in system BLAS ([`blas`]) for CPU f32,
/// or, for a checkpoint's CPU f32 weight without a BLAS, our panels ([`panels`]).
#[derive(Clone, Debug)]
pub struct Linear {
    inner: Inner,
}

#[derive(Clone, Debug)]
enum Inner {
    Plain(candle_nn::Linear),
    /// Packed at load in place of the plain copy (`Arc`: a clone shares it).
    Panels {
        w: std::sync::Arc<panels::PanelWeight>,
        bias: Option<Tensor>,
    },
    /// A bf16 weight in bf16 panels ([`bf16`]), run on the CPU's best tier.
    Bf16 {
        w: std::sync::Arc<bf16::Bf16Weight>,
        bias: Option<Tensor>,
    },
}

/// Fixes the process's CPU kernels ([`kernels::select`]) and loads the BLAS they name; call
/// it before starting worker threads (loading a BLAS may set its threading environment).
pub fn select_kernels(k: kernels::CpuKernels) -> std::result::Result<(), String> {
    kernels::select(k)?;
    blas::get();
    Ok(())
}

/// Whether the chosen [`kernels::Panels`] cover weights of this kind (`head`: the LM head).
fn panels_enabled(head: bool) -> bool {
    match kernels::chosen().panels {
        kernels::Panels::Off => false,
        kernels::Panels::Head => head,
        kernels::Panels::All => true,
    }
}

/// Whether CPU f32 weights of this kind (`head`: the LM head) go into panels: no BLAS loaded,
/// enabled, and a CPU that runs the kernel.
fn panels_apply(head: bool) -> bool {
    blas::get().is_none() && panels_enabled(head) && panels::PanelWeight::supported()
}

/// The CPU f32 GEMM that checkpoint Linears and the LM head run on, for benchmark reports.
pub fn f32_kernel() -> &'static str {
    match () {
        _ if blas::get().is_some() => "blas",
        _ if panels_apply(false) => "panels",
        _ if panels_apply(true) => "panels-head",
        _ => "candle",
    }
}

/// Whether `weight` goes into panels: a CPU f32 weight where [`panels_apply`].
fn takes_panels(weight: &Tensor, head: bool) -> bool {
    weight.device().is_cpu() && weight.dtype() == DType::F32 && panels_apply(head)
}

/// Whether `weight` goes into bf16 panels: a CPU bf16 weight, panels enabled for its kind.
/// No system BLAS is asked: our kernels on the CPU's best tier beat MKL's bf16 GEMM at the
/// policies' shapes (`bench gemm`, BENCHMARKS.md).
fn takes_bf16_panels(weight: &Tensor, head: bool) -> bool {
    weight.device().is_cpu() && weight.dtype() == DType::BF16 && bf16_panels_enabled(head)
}

/// Whether bf16 weights of this kind go into bf16 panels: panels on, on every CPU. Without
/// bf16 products in hardware the widening AVX2 / AVX-512F kernels serve: the OFT bench forward
/// on AVX2 took 3.11 / 3.63 s (UaOR off / entropy) against candle's all-bf16 2.80 / 3.79, and
/// candle's path moved an entropy 0.016 from PyTorch's bf16 one, enough to flip a decision.
fn bf16_panels_enabled(head: bool) -> bool {
    panels_enabled(head)
}

/// The CPU bf16 GEMM that checkpoint Linears and the LM head run on, for benchmark reports.
pub fn bf16_kernel() -> &'static str {
    match bf16_panels_enabled(false) {
        true => tier::Tier::chosen().name(),
        false => "candle",
    }
}

impl Linear {
    /// Plain: for a product built per call (packing would cost more than it saves).
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { inner: Inner::Plain(candle_nn::Linear::new(weight, bias)) }
    }

    /// A weight that serves many calls (a checkpoint's): in panels where [`takes_panels`].
    pub fn packed(weight: Tensor, bias: Option<Tensor>) -> candle_core::Result<Self> {
        Self::packed_as(weight, bias, false)
    }

    fn packed_as(weight: Tensor, bias: Option<Tensor>, head: bool) -> candle_core::Result<Self> {
        if takes_bf16_panels(&weight, head) {
            return Ok(Self { inner: Inner::Bf16 { w: std::sync::Arc::new(bf16::Bf16Weight::pack(&weight)?), bias } });
        }
        match takes_panels(&weight, head) {
            true => Ok(Self { inner: Inner::Panels { w: std::sync::Arc::new(panels::PanelWeight::pack(&weight)?), bias } }),
            false => Ok(Self::new(weight, bias)),
        }
    }

    /// `(out, in)` of the weight.
    pub fn dims(&self) -> (usize, usize) {
        match &self.inner {
            Inner::Plain(l) => l.weight().dims2().unwrap_or((0, 0)),
            Inner::Panels { w, .. } => w.dims(),
            Inner::Bf16 { w, .. } => w.dims(),
        }
    }

    pub fn dtype(&self) -> DType {
        match &self.inner {
            Inner::Plain(l) => l.weight().dtype(),
            Inner::Panels { w, .. } => w.dtype(),
            Inner::Bf16 { w, .. } => w.dtype(),
        }
    }

    /// Whether the weight is in panels, f32 or bf16 (for tests and the bench's report).
    pub fn is_panels(&self) -> bool {
        !matches!(self.inner, Inner::Plain(_))
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (n, k) = self.dims();
        count_matmul(x.elem_count() / k.max(1), n, k);
        let (y, bias) = match &self.inner {
            Inner::Panels { w, bias } => return w.forward_biased(x, bias.as_ref()),
            Inner::Bf16 { w, bias } if x.device().is_cpu() => return w.forward_biased(x, bias.as_ref()),
            Inner::Bf16 { .. } => return Err(candle_core::Error::Msg(format!("a CPU bf16 weight with an input on {:?}", x.device()))),
            Inner::Plain(l) => match blas::get() {
                Some(b)
                    if x.device().is_cpu() && x.dtype() == l.weight().dtype() && (x.dtype() == DType::F32 || (x.dtype() == DType::BF16 && b.has_bf16())) =>
                {
                    (b.linear(x, l.weight())?, l.bias())
                }
                _ => return l.forward(x),
            },
        };
        match bias {
            Some(bias) => y.broadcast_add(bias),
            None => Ok(y),
        }
    }
}

/// A large projection read a few rows at a time: the LM head, for UaOR's logit lens and
/// next-token logits. Its weight is packed once and the plain copy dropped, since a GEMM would
/// otherwise re-pack all of it on every call: by the system BLAS where one can ([`blas`]),
/// else in a [`Linear`] (in panels for CPU f32 with AVX2 + FMA, see [`panels`]).
#[derive(Debug)]
pub enum Head {
    Linear(Linear),
    Packed(blas::PackedWeight),
}

impl Head {
    /// Packs `weight` `[out, in]` when a loaded BLAS can (CPU, f32), or in panels (CPU f32).
    pub fn new(weight: Tensor) -> candle_core::Result<Self> {
        if takes_bf16_panels(&weight, true) {
            return Ok(Self::Linear(Linear::packed_as(weight, None, true)?));
        }
        match blas::get() {
            Some(b) if weight.device().is_cpu() && b.can_pack(weight.dtype()) => Ok(Self::Packed(b.pack(&weight)?)),
            _ => Ok(Self::Linear(Linear::packed_as(weight, None, true)?)),
        }
    }

    /// Unpacked, whatever the BLAS (a head that shares the embedding matrix).
    pub fn plain(weight: Tensor) -> Self {
        Self::Linear(Linear::new(weight, None))
    }

    pub fn dtype(&self) -> DType {
        match self {
            Self::Linear(l) => l.dtype(),
            Self::Packed(p) => p.dtype(),
        }
    }

    /// The dtype its input must come in, for activations in `act`: bf16 panels take f32 rows
    /// as they are (rounded as the product consumes them), everything else its own dtype.
    pub fn input_dtype(&self, act: DType) -> DType {
        match self {
            Self::Linear(Linear { inner: Inner::Bf16 { .. } }) if act == DType::F32 => DType::F32,
            _ => self.dtype(),
        }
    }
}

impl Module for Head {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Linear(l) => l.forward(x),
            Self::Packed(p) => {
                let (n, k) = p.dims();
                count_matmul(x.elem_count() / k.max(1), n, k);
                p.forward(x)
            }
        }
    }
}

/// A token-embedding matrix. Where it is also the LM head (tied: Qwen2, Gemma) and the head
/// takes panels, it is kept only in panels and the lookup gathers its rows there: one copy
/// serves both, and the lens reads a packed head instead of candle re-packing it per call.
#[derive(Clone, Debug)]
pub enum Embedding {
    Plain(candle_nn::Embedding),
    Panels(std::sync::Arc<panels::PanelWeight>),
    /// A bf16 matrix in bf16 panels; lookups come out in `dtype`.
    Bf16 {
        w: std::sync::Arc<bf16::Bf16Weight>,
        dtype: DType,
    },
}

impl Embedding {
    /// A matrix `[vocab, d]` for lookups only.
    pub fn new(weight: Tensor) -> candle_core::Result<Self> {
        let d = weight.dims2()?.1;
        Ok(Self::Plain(candle_nn::Embedding::new(weight, d)))
    }

    /// A matrix that is also the LM head: in panels where [`takes_panels`] for a head.
    pub fn tied(weight: Tensor) -> candle_core::Result<Self> {
        Self::tied_as(weight, DType::BF16)
    }

    /// [`Self::tied`], a bf16 matrix's lookups given in `dtype` (the model's activations').
    pub fn tied_as(weight: Tensor, dtype: DType) -> candle_core::Result<Self> {
        if takes_bf16_panels(&weight, true) {
            return Ok(Self::Bf16 { w: std::sync::Arc::new(bf16::Bf16Weight::pack(&weight)?), dtype });
        }
        match takes_panels(&weight, true) {
            true => Ok(Self::Panels(std::sync::Arc::new(panels::PanelWeight::pack(&weight)?))),
            false => Self::new(weight),
        }
    }

    /// The LM head on this matrix, sharing its storage.
    pub fn head(&self) -> Head {
        match self {
            Self::Plain(e) => Head::plain(e.embeddings().clone()),
            Self::Panels(w) => Head::Linear(Linear { inner: Inner::Panels { w: w.clone(), bias: None } }),
            Self::Bf16 { w, .. } => Head::Linear(Linear { inner: Inner::Bf16 { w: w.clone(), bias: None } }),
        }
    }
}

impl Module for Embedding {
    /// `ids [..]` → `[.., d]`.
    fn forward(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Plain(e) => e.forward(ids),
            Self::Panels(w) => gathered(ids, w.dims().1, |ids| w.rows(ids)),
            Self::Bf16 { w, dtype } => gathered(ids, w.dims().1, |ids| w.rows(ids))?.to_dtype(*dtype),
        }
    }
}

/// `ids [..]` → `[.., d]` f32 from a lookup of rows by id.
fn gathered(ids: &Tensor, d: usize, rows: impl FnOnce(&[u32]) -> candle_core::Result<Vec<f32>>) -> candle_core::Result<Tensor> {
    let mut dims = ids.dims().to_vec();
    dims.push(d);
    let rows = rows(&ids.flatten_all()?.to_dtype(DType::U32)?.to_vec1::<u32>()?)?;
    Tensor::from_vec(rows, dims, ids.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>());
        d.unwrap_or(f32::INFINITY)
    }

    /// A checkpoint Linear in panels (where this CPU and build take them) gives torch's
    /// `x · wᵀ + b` up to f32 rounding, with the plain Linear's shape, dims and dtype.
    #[test]
    fn a_packed_linear_matches_the_plain_one() -> candle_core::Result<()> {
        let (n, k) = (37, 300);
        let w = Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu)?;
        let b = Tensor::randn(0f32, 1.0, n, &Device::Cpu)?;
        let x = Tensor::randn(0f32, 1.0, (2, 9, k), &Device::Cpu)?;
        let plain = Linear::new(w.clone(), Some(b.clone()));
        let packed = Linear::packed(w, Some(b))?;
        assert_eq!(packed.is_panels(), f32_kernel() == "panels");
        assert_eq!((packed.dims(), packed.dtype()), ((n, k), DType::F32));
        let (y, want) = (packed.forward(&x)?, plain.forward(&x)?);
        assert_eq!(y.dims(), &[2, 9, n]);
        // Sums of 300 unit-variance products: f32 rounding is ~1e-5 of their size (~17).
        assert!(max_diff(&y, &want) < 2e-3, "{}", max_diff(&y, &want));
        Ok(())
    }

    /// A tied matrix gives the plain lookup and the plain head's logits (to rounding) whether
    /// it sits in panels or not; ids of any shape keep their shape.
    #[test]
    fn a_tied_embedding_serves_lookup_and_head() -> candle_core::Result<()> {
        let (v, d) = (45, 24);
        let w = Tensor::randn(0f32, 1.0, (v, d), &Device::Cpu)?;
        let tied = Embedding::tied(w.clone())?;
        assert_eq!(matches!(tied, Embedding::Panels(_)), f32_kernel().starts_with("panels"));
        let ids = Tensor::new(&[[3u32, 44, 16], [0, 31, 3]], &Device::Cpu)?;
        let want = candle_nn::Embedding::new(w.clone(), d).forward(&ids)?;
        let got = tied.forward(&ids)?;
        assert_eq!(got.dims(), &[2, 3, d]);
        assert_eq!(max_diff(&got, &want), 0.0);
        let x = Tensor::randn(0f32, 1.0, (5, d), &Device::Cpu)?;
        let logits = tied.head().forward(&x)?;
        assert_eq!(logits.dims(), &[5, v]);
        assert!(max_diff(&logits, &x.matmul(&w.t()?)?) < 1e-4);
        assert!(tied.forward(&Tensor::new(&[45u32], &Device::Cpu)?).is_err());
        Ok(())
    }

    /// A bf16 checkpoint Linear goes into bf16 panels (where panels are on) and takes f32
    /// rows (f32 out) or bf16 rows (bf16 out), matching candle's bf16 product to its rounding.
    #[test]
    fn a_bf16_linear_takes_f32_and_bf16_rows() -> candle_core::Result<()> {
        let w = Tensor::randn(0f32, 1.0, (40, 64), &Device::Cpu)?.to_dtype(DType::BF16)?;
        let b = Tensor::randn(0f32, 1.0, 40, &Device::Cpu)?.to_dtype(DType::BF16)?;
        let l = Linear::packed(w.clone(), Some(b.clone()))?;
        assert_eq!(l.is_panels(), bf16_panels_enabled(false));
        assert_eq!((l.dims(), l.dtype()), ((40, 64), DType::BF16));
        let x = Tensor::randn(0f32, 1.0, (3, 64), &Device::Cpu)?.to_dtype(DType::BF16)?;
        let want = Linear::new(w.to_dtype(DType::F32)?, Some(b.to_dtype(DType::F32)?)).forward(&x.to_dtype(DType::F32)?)?;
        if !l.is_panels() {
            return Ok(());
        }
        let y32 = l.forward(&x.to_dtype(DType::F32)?)?;
        assert_eq!(y32.dtype(), DType::F32);
        assert!(max_diff(&y32.to_dtype(DType::F32)?, &want) < 0.1, "{}", max_diff(&y32.to_dtype(DType::F32)?, &want));
        let yb = l.forward(&x)?;
        assert_eq!(yb.dtype(), DType::BF16);
        assert!(max_diff(&yb.to_dtype(DType::F32)?, &want) < 0.1);
        Ok(())
    }
}
