//! A tensor's values on the host, borrowed where they can be: the lens' logits (7 MB per
//! layer) and the blend's activations are read in place, not copied.

use candle_core::{CpuStorage, DType, Storage, Tensor};

use crate::{Error, Result};

/// `f` on the values of a contiguous CPU f32 tensor; `None` for any other.
pub(crate) fn borrow_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    let (storage, layout) = t.storage_and_layout();
    match (&*storage, layout.contiguous_offsets()) {
        (Storage::Cpu(CpuStorage::F32(data)), Some((start, end))) => Some(f(&data[start..end])),
        _ => None,
    }
}

/// `f` on the f32 values of `t` in row-major order: borrowed where [`borrow_f32`] can, else
/// converted and copied.
pub(crate) fn with_host_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    if !(t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous()) {
        return Ok(f(&t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?));
    }
    borrow_f32(t, f).ok_or_else(|| Error::Candle(candle_core::Error::Msg("a contiguous CPU f32 tensor could not be borrowed".into())))
}
