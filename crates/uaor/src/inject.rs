//! Reinjection (spec §4): retrieve observation features for every position and blend them
//! into a sub-layer output.

use candle_core::{DType, Tensor, D};

use crate::params::{Extractor, MemoryParts, Params, Phi};
use crate::{Error, Result};

/// Guards the magnitude ratio against an all-zero retrieval.
const RESCALE_EPS: f64 = 1e-6;

/// `a [m, k] · bᵀ` for `b [n, k]` (a Linear's product): the host's fastest GEMM, so that the
/// retrieval runs on the same kernels as the model (a system BLAS where one is loaded).
pub type MatMulT<'a> = &'a dyn Fn(&Tensor, &Tensor) -> candle_core::Result<Tensor>;

/// candle's own `a · bᵀ`.
pub fn candle_matmul_t(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    a.matmul(&b.t()?)
}

/// Features retrieved from memory `O` `[N_o, d]` for queries `x` `[S, d]`: `phi(x O^T) O`,
/// or the mean of `O` at every position.
pub fn retrieve(x: &Tensor, memory: &Tensor, params: &Params, matmul_t: MatMulT) -> Result<Tensor> {
    match params.extractor {
        Extractor::Retrieval => {
            let scores = matmul_t(x, memory)?;
            let scores = match params.phi {
                Phi::Identity => scores,
                Phi::Silu => candle_core::Tensor::silu(&scores)?,
            };
            Ok(matmul_t(&scores, &memory.t()?)?)
        }
        Extractor::MeanPool => {
            let mean = memory.mean_keepdim(0)?;
            Ok(mean.broadcast_as(x.shape())?.contiguous()?)
        }
    }
}

fn mean_abs(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F32)?.abs()?.mean_all()?.to_scalar::<f32>()? as f64)
}

/// `(1 - alpha) f + alpha c g` for one sample `[S, d]`, with `g` retrieved for `x` and `c`
/// matching the mean magnitudes over the sample's real rows: `real` holds their indices
/// (u32), `None` when every row is real. Padding must not change a request's answer.
pub fn reinject(x: &Tensor, f: &Tensor, memory: &Tensor, real: Option<&Tensor>, params: &Params) -> Result<Tensor> {
    reinject_with(x, f, memory, real, params, &candle_matmul_t)
}

/// [`reinject`] with the retrieval's two products through `matmul_t`.
pub fn reinject_with(x: &Tensor, f: &Tensor, memory: &Tensor, real: Option<&Tensor>, params: &Params, matmul_t: MatMulT) -> Result<Tensor> {
    let g = retrieve(x, memory, params, matmul_t)?;
    let scale = if params.rescale {
        let rows = |t: &Tensor| match real {
            Some(idx) => t.index_select(idx, 0),
            None => Ok(t.clone()),
        };
        mean_abs(&rows(f)?)? / (mean_abs(&rows(&g)?)? + RESCALE_EPS)
    } else {
        1.0
    };
    let alpha = params.alpha as f64;
    Ok(((f * (1.0 - alpha))? + (g * (alpha * scale))?)?)
}

/// The observation memory `O` from the parts `params.memory` selects, each `[n_i, d]` in
/// input-embedding space. `None` when no selected part is present.
pub fn build_memory(
    parts: &MemoryParts,
    vision: Option<&Tensor>,
    proprio: Option<&Tensor>,
    instruction: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    let chosen: Vec<&Tensor> = [(parts.vision, vision), (parts.proprio, proprio), (parts.instruction, instruction)]
        .into_iter()
        .filter_map(|(on, t)| if on { t } else { None })
        .collect();
    if chosen.is_empty() {
        return Ok(None);
    }
    let width = chosen[0].dim(D::Minus1)?;
    if chosen.iter().any(|t| t.dims().len() != 2 || t.dims()[1] != width) {
        return Err(Error::InvalidParam {
            field: "memory",
            message: "memory parts must all be [n, d] with the same d".into(),
        });
    }
    Ok(Some(Tensor::cat(&chosen, 0)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32], rows: usize) -> Tensor {
        Tensor::from_slice(v, (rows, v.len() / rows), &Device::Cpu).unwrap()
    }

    #[test]
    fn alpha_zero_is_the_identity() -> Result<()> {
        let x = t(&[1.0, 2.0, -3.0, 0.5], 2);
        let f = t(&[0.1, -0.2, 0.3, 0.4], 2);
        let o = t(&[1.0, 0.0, 0.0, 1.0, 2.0, 2.0], 3);
        let p = Params { alpha: 0.0, ..Params::default() };
        assert_eq!(reinject(&x, &f, &o, None, &p)?.to_vec2::<f32>()?, f.to_vec2::<f32>()?);
        Ok(())
    }

    #[test]
    fn retrieval_matches_hand_computation_and_rescale_is_the_mean_abs_ratio() -> Result<()> {
        // x = [[1, 0]], O = [[1, 2], [3, 4]]: scores = [1, 3], g = 1*[1,2] + 3*[3,4] = [10, 14].
        let x = t(&[1.0, 0.0], 1);
        let o = t(&[1.0, 2.0, 3.0, 4.0], 2);
        let f = t(&[2.0, -4.0], 1);
        let raw = Params { alpha: 1.0, rescale: false, ..Params::default() };
        assert_eq!(reinject(&x, &f, &o, None, &raw)?.to_vec2::<f32>()?, vec![vec![10.0, 14.0]]);
        // c = mean|f| / mean|g| = 3 / 12; alpha 0.5: 0.5 f + 0.5 * 0.25 g.
        let p = Params { alpha: 0.5, ..Params::default() };
        let out = reinject(&x, &f, &o, None, &p)?.to_vec2::<f32>()?;
        let c = 3.0 / (12.0 + 1e-6);
        let want = [0.5 * 2.0 + 0.5 * c * 10.0, 0.5 * -4.0 + 0.5 * c * 14.0];
        assert!((out[0][0] - want[0] as f32).abs() < 1e-6 && (out[0][1] - want[1] as f32).abs() < 1e-6);
        // After rescaling with alpha 1, the output's mean magnitude is f's.
        let full = Params { alpha: 1.0, ..Params::default() };
        let out = reinject(&x, &f, &o, None, &full)?;
        assert!((mean_abs(&out)? - 3.0).abs() < 1e-5);
        Ok(())
    }

    #[test]
    fn rescale_ignores_padding_rows() -> Result<()> {
        let x = t(&[1.0, 0.0, 1e3, 1e3], 2);
        let f = t(&[2.0, -4.0, 1e6, 1e6], 2);
        let o = t(&[1.0, 2.0, 3.0, 4.0], 2);
        let p = Params { alpha: 1.0, ..Params::default() };
        let real = reinject(&x.narrow(0, 0, 1)?, &f.narrow(0, 0, 1)?, &o, None, &p)?;
        let first = Tensor::new(&[0u32], &Device::Cpu)?;
        let padded = reinject(&x, &f, &o, Some(&first), &p)?.narrow(0, 0, 1)?;
        assert_eq!(real.to_vec2::<f32>()?, padded.to_vec2::<f32>()?);
        Ok(())
    }

    #[test]
    fn both_retrieval_products_go_through_the_hook() -> Result<()> {
        let x = t(&[1.0, 0.0, 0.5, -1.0], 2);
        let f = t(&[2.0, -4.0, 1.0, 3.0], 2);
        let o = t(&[1.0, 2.0, 3.0, 4.0, -1.0, 0.5], 3);
        let calls = std::cell::Cell::new(Vec::new());
        let hook = |a: &Tensor, b: &Tensor| {
            let mut seen = calls.take();
            seen.push((a.dims().to_vec(), b.dims().to_vec()));
            calls.set(seen);
            candle_matmul_t(a, b)
        };
        let p = Params { alpha: 0.5, ..Params::default() };
        let hooked = reinject_with(&x, &f, &o, None, &p, &hook)?;
        // x·Oᵀ ([2,2]·[3,2]ᵀ), then scores·O as scores·(Oᵀ)ᵀ ([2,3]·[2,3]ᵀ).
        assert_eq!(calls.take(), vec![(vec![2, 2], vec![3, 2]), (vec![2, 3], vec![2, 3])]);
        assert_eq!(hooked.to_vec2::<f32>()?, reinject(&x, &f, &o, None, &p)?.to_vec2::<f32>()?);
        Ok(())
    }

    #[test]
    fn silu_and_mean_pool() -> Result<()> {
        let x = t(&[1.0, 0.0], 1);
        let o = t(&[1.0, 2.0, 3.0, 4.0], 2);
        let silu = Params { phi: Phi::Silu, ..Params::default() };
        let g = retrieve(&x, &o, &silu, &candle_matmul_t)?.to_vec2::<f32>()?;
        let s = |v: f32| v / (1.0 + (-v).exp());
        assert!((g[0][0] - (s(1.0) * 1.0 + s(3.0) * 3.0)).abs() < 1e-5);
        let pool = Params { extractor: Extractor::MeanPool, ..Params::default() };
        assert_eq!(retrieve(&x, &o, &pool, &candle_matmul_t)?.to_vec2::<f32>()?, vec![vec![2.0, 3.0]]);
        Ok(())
    }

    #[test]
    fn memory_takes_the_selected_parts() -> Result<()> {
        let v = t(&[1.0, 1.0, 2.0, 2.0], 2);
        let p = t(&[3.0, 3.0], 1);
        let parts = MemoryParts::default();
        assert_eq!(build_memory(&parts, Some(&v), Some(&p), None)?.unwrap().dims(), &[3, 2]);
        let only_v = MemoryParts { proprio: false, ..parts };
        assert_eq!(build_memory(&only_v, Some(&v), Some(&p), None)?.unwrap().dims(), &[2, 2]);
        let none = MemoryParts { vision: false, proprio: false, instruction: false };
        assert!(build_memory(&none, Some(&v), Some(&p), None)?.is_none());
        Ok(())
    }
}
