//! Reinjection (spec §4): retrieve observation features for every position and blend them
//! into a sub-layer output.

use candle_core::{DType, Tensor, D};

use crate::params::{Extractor, MemoryParts, Params, Phi};
use crate::{Error, Result};

/// Guards the magnitude ratio against an all-zero retrieval.
const RESCALE_EPS: f64 = 1e-6;

/// Observation memory `O` `[N_o, d]` and the retrieval's two products with it. The defaults
/// are candle's; a model crate runs them on its own kernels (a system BLAS where one is
/// loaded).
pub trait Memory {
    fn tensor(&self) -> &Tensor;
    /// `x [S, d] · Oᵀ` → `[S, N_o]`.
    fn scores(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.matmul(&self.tensor().t()?)
    }
    /// `s [S, N_o] · O` → `[S, d]`.
    fn read(&self, s: &Tensor) -> candle_core::Result<Tensor> {
        s.matmul(self.tensor())
    }
}

impl Memory for Tensor {
    fn tensor(&self) -> &Tensor {
        self
    }
}

/// Features retrieved from memory `O` for queries `x` `[S, d]`: `phi(x O^T) O`, or the mean
/// of `O` at every position.
pub fn retrieve(x: &Tensor, memory: &dyn Memory, params: &Params) -> Result<Tensor> {
    match params.extractor {
        Extractor::Retrieval => {
            let scores = memory.scores(x)?;
            let scores = match params.phi {
                Phi::Identity => scores,
                Phi::Silu => candle_core::Tensor::silu(&scores)?,
            };
            Ok(memory.read(&scores)?)
        }
        Extractor::MeanPool => {
            let mean = memory.tensor().mean_keepdim(0)?;
            Ok(mean.broadcast_as(x.shape())?.contiguous()?)
        }
    }
}

/// `(1 - alpha) f + alpha c g` for one sample `[S, d]`, with `g` retrieved for `x` and `c`
/// matching the mean magnitudes over the sample's real rows: `real` holds their indices
/// (u32), `None` when every row is real. Padding must not change a request's answer.
pub fn reinject(x: &Tensor, f: &Tensor, memory: &dyn Memory, real: Option<&Tensor>, params: &Params) -> Result<Tensor> {
    let g = retrieve(x, memory, params)?;
    let real: Option<Vec<u32>> = real.map(|r| r.to_vec1()).transpose()?;
    let scale = match params.rescale {
        true => mean_abs(f, real.as_deref())? / (mean_abs(&g, real.as_deref())? + RESCALE_EPS),
        false => 1.0,
    };
    let alpha = params.alpha as f64;
    let (a, b) = (1.0 - alpha, alpha * scale);
    if let Some(out) = blend::on_host(f, &g, a as f32, b as f32)? {
        return Ok(out);
    }
    Ok(((f * a)? + (g * b)?)?)
}

/// The mean magnitude of `t` `[S, d]` over rows `real` (every row when `None`).
fn mean_abs(t: &Tensor, real: Option<&[u32]>) -> Result<f64> {
    let (rows, d) = t.dims2()?;
    if let Some(m) = blend::mean_abs_on_host(t, real)? {
        return Ok(m);
    }
    let t = match real {
        Some(idx) => t.contiguous()?.index_select(&Tensor::new(idx, t.device())?, 0)?,
        None => t.clone(),
    };
    let n = real.map_or(rows, |r| r.len()) * d;
    Ok(t.to_dtype(DType::F32)?.abs()?.sum_all()?.to_scalar::<f32>()? as f64 / n.max(1) as f64)
}

/// The blend's passes over contiguous CPU f32 rows, split over the thread pool: 3.7–4.5 ms
/// in candle's separate ops at 702 × 1024, one pass each here.
mod blend {
    use super::*;
    use crate::host::borrow_f32 as host;
    use rayon::prelude::*;

    /// The sum of `|v|` in 8 independent f32 lanes (one dependent chain is 4× slower), the
    /// lanes added in f64: 1024 values per row stay far inside f32's precision.
    fn abs_sum(row: &[f32]) -> f64 {
        let mut acc = [0f32; 8];
        let chunks = row.chunks_exact(8);
        let tail: f32 = chunks.remainder().iter().map(|v| v.abs()).sum();
        for c in chunks {
            for (a, v) in acc.iter_mut().zip(c) {
                *a += v.abs();
            }
        }
        acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64
    }

    /// Rows summed in parallel, then in row order: the same bits on every run.
    pub(super) fn mean_abs_on_host(t: &Tensor, real: Option<&[u32]>) -> Result<Option<f64>> {
        let (rows, d) = t.dims2()?;
        if let Some(&bad) = real.and_then(|r| r.iter().find(|&&i| i as usize >= rows)) {
            return Err(Error::InvalidParam { field: "real_rows", message: format!("row {bad} of {rows}") });
        }
        Ok(host(t, |v| {
            let sums: Vec<f64> = match real {
                Some(idx) => idx.par_iter().map(|&i| abs_sum(&v[i as usize * d..(i as usize + 1) * d])).collect(),
                None => v.par_chunks(d.max(1)).map(abs_sum).collect(),
            };
            let n = real.map_or(rows, |r| r.len()) * d;
            sums.iter().sum::<f64>() / n.max(1) as f64
        }))
    }

    /// `a f + b g` in f32 (candle's `f * a + g * b`, bit for bit).
    pub(super) fn on_host(f: &Tensor, g: &Tensor, a: f32, b: f32) -> Result<Option<Tensor>> {
        if f.dims() != g.dims() {
            return Err(Error::Candle(candle_core::Error::ShapeMismatchBinaryOp { lhs: f.shape().clone(), rhs: g.shape().clone(), op: "blend" }));
        }
        let out = host(f, |fv| host(g, |gv| fv.par_iter().zip(gv).map(|(x, y)| x * a + y * b).collect::<Vec<f32>>())).flatten();
        Ok(match out {
            Some(v) => Some(Tensor::from_vec(v, f.shape(), f.device())?),
            None => None,
        })
    }
}

/// The observation memory `O` from the parts `params.memory` selects, each `[n_i, d]` in
/// input-embedding space. `None` when no selected part is present.
pub fn build_memory(parts: &MemoryParts, vision: Option<&Tensor>, proprio: Option<&Tensor>, instruction: Option<&Tensor>) -> Result<Option<Tensor>> {
    let chosen: Vec<&Tensor> = [(parts.vision, vision), (parts.proprio, proprio), (parts.instruction, instruction)]
        .into_iter()
        .filter_map(|(on, t)| if on { t } else { None })
        .collect();
    if chosen.is_empty() {
        return Ok(None);
    }
    let width = chosen[0].dim(D::Minus1)?;
    if chosen.iter().any(|t| t.dims().len() != 2 || t.dims()[1] != width) {
        return Err(Error::InvalidParam { field: "memory", message: "memory parts must all be [n, d] with the same d".into() });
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
        assert!((mean_abs(&out, None)? - 3.0).abs() < 1e-5);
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

    /// A memory that records the products asked of it.
    struct Recording {
        o: Tensor,
        calls: std::cell::RefCell<Vec<(&'static str, Vec<usize>)>>,
    }

    impl Memory for Recording {
        fn tensor(&self) -> &Tensor {
            &self.o
        }
        fn scores(&self, x: &Tensor) -> candle_core::Result<Tensor> {
            self.calls.borrow_mut().push(("scores", x.dims().to_vec()));
            x.matmul(&self.o.t()?)
        }
        fn read(&self, s: &Tensor) -> candle_core::Result<Tensor> {
            self.calls.borrow_mut().push(("read", s.dims().to_vec()));
            s.matmul(&self.o)
        }
    }

    #[test]
    fn both_retrieval_products_go_through_the_memory() -> Result<()> {
        let x = t(&[1.0, 0.0, 0.5, -1.0], 2);
        let f = t(&[2.0, -4.0, 1.0, 3.0], 2);
        let o = t(&[1.0, 2.0, 3.0, 4.0, -1.0, 0.5], 3);
        let rec = Recording { o: o.clone(), calls: Default::default() };
        let p = Params { alpha: 0.5, ..Params::default() };
        let hooked = reinject(&x, &f, &rec, None, &p)?;
        assert_eq!(rec.calls.take(), vec![("scores", vec![2, 2]), ("read", vec![2, 3])]);
        assert_eq!(hooked.to_vec2::<f32>()?, reinject(&x, &f, &o, None, &p)?.to_vec2::<f32>()?);
        Ok(())
    }

    /// Deterministic values in [-1, 1).
    fn wave(n: usize, seed: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 * 0.37 + seed).sin() * 7.3).fract()).collect()
    }

    #[test]
    fn the_host_blend_matches_f64_by_hand_and_candles_ops() -> Result<()> {
        // 37 rows of 100 (a ragged tail of 4 per row), rows 3 and 20 padding.
        let (s, d, n_o) = (37, 100, 11);
        let (xv, fv, ov) = (wave(s * d, 0.1), wave(s * d, 0.7), wave(n_o * d, 1.3));
        let (x, f, o) = (t(&xv, s), t(&fv, s), t(&ov, n_o));
        let real: Vec<u32> = (0..s as u32).filter(|r| *r != 3 && *r != 20).collect();
        let real_t = Tensor::new(real.as_slice(), &Device::Cpu)?;
        let p = Params { alpha: 0.3, ..Params::default() };
        let out = reinject(&x, &f, &o, Some(&real_t), &p)?.to_vec2::<f32>()?;
        // g and the magnitudes by hand, in f64.
        let g: Vec<Vec<f64>> = (0..s)
            .map(|i| {
                let sc: Vec<f64> = (0..n_o).map(|j| (0..d).map(|k| xv[i * d + k] as f64 * ov[j * d + k] as f64).sum()).collect();
                (0..d).map(|k| (0..n_o).map(|j| sc[j] * ov[j * d + k] as f64).sum()).collect()
            })
            .collect();
        let mean =
            |v: &dyn Fn(usize, usize) -> f64| real.iter().map(|&i| (0..d).map(|k| v(i as usize, k).abs()).sum::<f64>()).sum::<f64>() / (real.len() * d) as f64;
        let c = mean(&|i, k| fv[i * d + k] as f64) / (mean(&|i, k| g[i][k]) + RESCALE_EPS);
        for i in 0..s {
            for k in 0..d {
                let want = 0.7 * fv[i * d + k] as f64 + 0.3 * c * g[i][k];
                assert!((out[i][k] as f64 - want).abs() < 1e-4 * (1.0 + want.abs()), "[{i}, {k}]: {} vs {want}", out[i][k]);
            }
        }
        // A transposed (non-contiguous) f takes candle's ops: the same answer to rounding.
        let ft = f.t()?.contiguous()?.t()?;
        assert!(!ft.is_contiguous());
        let ftv = ft.to_vec2::<f32>()?;
        let via_candle = reinject(&x, &ft, &o, Some(&real_t), &p)?.to_vec2::<f32>()?;
        let via_host = reinject(&x, &ft.contiguous()?, &o, Some(&real_t), &p)?.to_vec2::<f32>()?;
        for i in 0..s {
            for k in 0..d {
                assert!((via_candle[i][k] - via_host[i][k]).abs() <= 1e-5 * (1.0 + ftv[i][k].abs()));
            }
        }
        // A padding index past the rows is an error, not a panic.
        let bad = Tensor::new(&[0u32, s as u32], &Device::Cpu)?;
        assert!(reinject(&x, &f, &o, Some(&bad), &p).is_err());
        Ok(())
    }

    #[test]
    fn silu_and_mean_pool() -> Result<()> {
        let x = t(&[1.0, 0.0], 1);
        let o = t(&[1.0, 2.0, 3.0, 4.0], 2);
        let silu = Params { phi: Phi::Silu, ..Params::default() };
        let g = retrieve(&x, &o, &silu)?.to_vec2::<f32>()?;
        let s = |v: f32| v / (1.0 + (-v).exp());
        assert!((g[0][0] - (s(1.0) * 1.0 + s(3.0) * 3.0)).abs() < 1e-5);
        let pool = Params { extractor: Extractor::MeanPool, ..Params::default() };
        assert_eq!(retrieve(&x, &o, &pool)?.to_vec2::<f32>()?, vec![vec![2.0, 3.0]]);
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
