//! tract-linalg's MatMatMul kernels (`--features tract`): the kernel its dispatcher picks for
//! the shape on this CPU (run-time AVX2 / AVX-512 / AMX selection), the weight packed once as
//! tract's `A` operand, the activation packed as `B` inside every call (as our panels pack
//! theirs), on a rayon pool of the bench's thread count. bf16: the weight is stored as bf16
//! and widened panel by panel by tract's bf16 extractor into an f32 kernel; the activation
//! stays f32 (tract has no bf16-activation kernel below AVX512-BF16).
//!
//! tract computes `C [m, n] = A [m, k] · B [k, n]`; we want `y [M, N] = x [M, K] · wᵀ`, so
//! `A` = `w` (tract's m = N), `B` = `xᵀ` (tract's n = M) and the store writes `C` transposed.

use tract_data::internal::{DatumType, TensorView, TensorViewMut};
use tract_linalg::mmm::{AsInputValue, EagerPackedInput, FusedSpec, MMMInputValue, MatMatMul, PanelExtractInput, Query, ScratchSpace};
use tract_linalg::multithread::{multithread_tract_scope, Executor};

use super::source::{Prepared, Shape, Source};

/// The crate version this build links (Cargo.toml pins it).
pub(crate) const VERSION: &str = "0.23.12";

pub(crate) struct Tract {
    exec: Executor,
}

impl Tract {
    pub(crate) fn new(threads: usize) -> Self {
        let exec = if threads > 1 { Executor::multithread(threads) } else { Executor::SingleThread };
        Self { exec }
    }
}

/// A plain matmul with `w` in `weight` and f32 activations, shaped for the dispatcher.
fn query(weight: DatumType, (m, k, n): Shape) -> Query {
    Query {
        weight: weight.into(),
        activation: DatumType::F32,
        accumulators: std::iter::once(DatumType::F32).collect(),
        store: Some(DatumType::F32),
        allow_extractor: true,
        m: Some(n),
        k: Some(k),
        n: Some(m),
    }
}

/// A row-major `[rows, cols]` view of plain data.
fn view<'a>(dt: DatumType, bytes: &'a [u8], shape: &'a [usize; 2], strides: &'a [isize; 2]) -> anyhow::Result<TensorView<'a>> {
    TensorView::from_pod_bytes(dt, bytes, shape, strides)
}

fn strides(cols: usize) -> [isize; 2] {
    [cols as isize, 1]
}

impl Source for Tract {
    fn prepare(&self, w: &[f32], s: Shape, bf16: bool) -> anyhow::Result<Box<dyn Prepared + '_>> {
        let (_, k, n) = s;
        anyhow::ensure!(w.len() == n * k, "tract: a weight of {} elements for [{n}, {k}]", w.len());
        let dt = if bf16 { DatumType::BF16 } else { DatumType::F32 };
        let (mmm, packing, extractor) =
            tract_linalg::MmmDispatch::native().pick(&query(dt, s)).ok_or_else(|| anyhow::anyhow!("tract: no kernel for {dt:?} weights"))?;
        let wb: Vec<half::bf16> = if bf16 { w.iter().map(|&v| half::bf16::from_f32(v)).collect() } else { Vec::new() };
        let bytes: &[u8] = if bf16 { bytemuck::cast_slice(&wb) } else { bytemuck::cast_slice(w) };
        let (shape, st) = ([n, k], strides(k));
        let wv = view(dt, bytes, &shape, &st)?;
        let w: Box<dyn MMMInputValue> = match extractor {
            None => mmm.packings()[packing].0.prepare_one_view(&wv, 1, 0)?,
            Some(pe) => {
                let packed = pe.from.prepare_one_view(&wv, 1, 0)?;
                let data = packed.downcast_ref::<EagerPackedInput>().ok_or_else(|| anyhow::anyhow!("tract: {} packed no plain panels", pe.name))?.clone();
                Box::new(PanelExtractInput { format: pe, data })
            }
        };
        // SAFETY: a fresh scratch space of this kernel's own accumulator type.
        let scratch = unsafe { mmm.allocate_scratch_space() };
        Ok(Box::new(Packed { exec: self.exec.clone(), mmm, packing, w, scratch, k, n }))
    }
}

/// The weight packed once for one kernel.
struct Packed {
    exec: Executor,
    mmm: Box<dyn MatMatMul>,
    packing: usize,
    w: Box<dyn MMMInputValue>,
    scratch: Box<dyn ScratchSpace>,
    k: usize,
    n: usize,
}

impl Prepared for Packed {
    fn forward(&mut self, x: &[f32], m: usize) -> anyhow::Result<Vec<f32>> {
        let (k, n) = (self.k, self.n);
        anyhow::ensure!(x.len() == m * k, "tract: {} activations for [{m}, {k}]", x.len());
        let mut y = vec![0f32; m * n];
        let (x_shape, x_strides, y_shape, y_strides) = ([m, k], strides(k), [m, n], strides(n));
        multithread_tract_scope(self.exec.clone(), || {
            let xv = view(DatumType::F32, bytemuck::cast_slice(x), &x_shape, &x_strides)?;
            // xᵀ as B: k along x's axis 1, tract's n (our M) along axis 0.
            let pb = self.mmm.packings()[self.packing].1.prepare_one_view(&xv, 1, 0)?;
            let mut yv = TensorViewMut::from_pod_bytes(DatumType::F32, bytemuck::cast_slice_mut(&mut y), &y_shape, &y_strides)?;
            let (a, b) = (AsInputValue::Borrowed(&*self.w), AsInputValue::Borrowed(&*pb));
            // SAFETY: `w` and `pb` were packed by this kernel's packing `self.packing` (or its
            // extractor) for k = `self.k`; the store's view is `y`, `[M, N]` f32, which
            // outlives the call, with tract's m (our N) along its axis 1 and n along axis 0;
            // the scratch space came from this kernel.
            unsafe {
                let store = self.mmm.c_view(Some(1), Some(0)).wrap(&mut yv);
                let ops = [FusedSpec::AddMatMul { a, b, packing: self.packing }, FusedSpec::Store(store)];
                self.mmm.run_with_scratch_space(n, m, &mut *self.scratch, &ops)
            }
        })?;
        Ok(y)
    }

    fn kernel(&self) -> Option<String> {
        let via = self.w.downcast_ref::<PanelExtractInput>().map(|p| format!(" via {}", p.format.name)).unwrap_or_default();
        Some(format!("{}{via}", self.mmm.name()))
    }
}
