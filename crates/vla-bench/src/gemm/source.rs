//! What a candidate GEMM source implements ([`super::candidates`] times them): the layer below
//! both the sources and the code that compares them.

/// `(M, K, N)` of `y [M, N] = x [M, K] · w [N, K]ᵀ`.
pub(crate) type Shape = (usize, usize, usize);

/// A GEMM library.
pub(crate) trait Source {
    /// Prepares `w [N, K]` (row-major f32 values) once for products of shape `s`; `bf16`:
    /// stored as bf16, the rows rounded to bf16 (or kept f32: see each source) per call.
    fn prepare(&self, w: &[f32], s: Shape, bf16: bool) -> anyhow::Result<Box<dyn Prepared + '_>>;
    /// Why this source cannot run the f32 (`bf16` false) or bf16 product here, if it cannot.
    fn unsupported(&self, _bf16: bool) -> Option<String> {
        None
    }
}

/// A weight prepared by a [`Source`].
pub(crate) trait Prepared {
    /// `y [m, N] = x [m, K] · wᵀ`, a fresh buffer.
    fn forward(&mut self, x: &[f32], m: usize) -> anyhow::Result<Vec<f32>>;
    /// The kernel the library picked, where it says.
    fn kernel(&self) -> Option<String>;
}
