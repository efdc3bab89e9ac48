//! Normalization to and from the model's [-1, 1] space with dataset statistics.

use crate::checkpoint::NormStats;
use crate::{Error, Result};

/// The upstream epsilon in the q01/q99 range.
const RANGE_EPS: f64 = 1e-8;

fn check_len(field: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(Error::InvalidInput { field: field.into(), message: format!("expected {want} values, got {got}") })
    }
}

/// `clip(2 (p - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)` on every dimension (OFT proprio).
pub fn normalize_bounds_q01_q99(field: &str, p: &[f32], stats: &NormStats) -> Result<Vec<f32>> {
    let (q01, q99) = (stats.q01()?, stats.q99()?);
    check_len(field, p.len(), q01.len())?;
    Ok(p.iter().zip(q01.iter().zip(q99)).map(|(&v, (&lo, &hi))| (2.0 * (v as f64 - lo) / (hi - lo + RANGE_EPS) - 1.0).clamp(-1.0, 1.0) as f32).collect())
}

/// `0.5 (x + 1)(q99 - q01 + 1e-8) + q01` where the mask is set, `x` elsewhere, in f64.
pub fn unnormalize_bounds_q01_q99(x: &[f32], stats: &NormStats) -> Result<Vec<f64>> {
    unnormalize_q01_q99_with_eps(x, stats, RANGE_EPS)
}

/// As [`unnormalize_bounds_q01_q99`] with `range_eps` added to `q99 - q01` (CogACT adds none).
pub fn unnormalize_q01_q99_with_eps(x: &[f32], stats: &NormStats, range_eps: f64) -> Result<Vec<f64>> {
    let (q01, q99) = (stats.q01()?, stats.q99()?);
    check_len("actions", x.len(), q01.len())?;
    let mask = stats.mask_or_all();
    Ok(x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let v = v as f64;
            if mask.get(i).copied().unwrap_or(true) {
                0.5 * (v + 1.0) * (q99[i] - q01[i] + range_eps) + q01[i]
            } else {
                v
            }
        })
        .collect())
}

/// Declared per-dimension bounds of un-normalized actions: `[q01, q99]` where normalized,
/// `[min, max]` (or [-1, 1] without them) where passed through.
pub fn action_bounds(stats: &NormStats) -> Result<(Vec<f64>, Vec<f64>)> {
    let (q01, q99) = (stats.q01()?, stats.q99()?);
    let mask = stats.mask_or_all();
    let (min, max) = (stats.min.as_deref(), stats.max.as_deref());
    let pick = |i: usize, q: f64, raw: Option<&[f64]>, fallback: f64| {
        if mask.get(i).copied().unwrap_or(true) {
            q
        } else {
            raw.and_then(|r| r.get(i).copied()).unwrap_or(fallback)
        }
    };
    let low = (0..q01.len()).map(|i| pick(i, q01[i], min, -1.0)).collect();
    let high = (0..q99.len()).map(|i| pick(i, q99[i], max, 1.0)).collect();
    Ok((low, high))
}
