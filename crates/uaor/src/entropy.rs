//! Action Entropy (spec §2): normalized entropy of the top-K logits, per position, averaged
//! over the action positions of one sample.

use candle_core::Tensor;
use rayon::prelude::*;

use crate::host::with_host_f32;
use crate::Result;

mod device;

/// Normalized top-`k` entropy of one logit row, in `[0, 1]`.
///
/// `K = min(k, len)`; the entropy of `softmax(top-K)` is divided by `ln K`. NaN logits count
/// as `-inf` (they carry no probability), `0 · ln 0` contributes 0, several `+inf` logits
/// share the mass equally. A row with no finite-or-`+inf` logit, or `K = 1`, has nothing to
/// be uncertain about and gives 0, so the result is never NaN.
pub fn normalized_topk_entropy(logits: &[f32], k: usize) -> f32 {
    let k = k.min(logits.len());
    if k <= 1 {
        return 0.0;
    }
    entropy_of(&top_k(logits, k)) / (k as f64).ln() as f32
}

/// Values per block of [`top_k`]'s prefilter.
const BLOCK: usize = 16;

/// The `k` largest logits (NaN as `-inf`), in no order. Exact: with `t` the `k`-th largest
/// of the row's 16-value block maxima, `k` blocks hold a value `≥ t`, so the `k` largest are
/// all `≥ t` and lie in the blocks whose maximum is `≥ t` (about `k` of a 32k row's 2004);
/// only those are scanned again. Rows of under `k` blocks, or with no finite-or-`+inf` `t`,
/// take a plain selection over the row.
fn top_k(logits: &[f32], k: usize) -> Vec<f32> {
    let maxima: Vec<f32> = logits.chunks(BLOCK).map(block_max).collect();
    if maxima.len() >= k && k > 0 {
        let mut order: Vec<i32> = maxima.iter().map(|&v| order_key(v)).collect();
        order.select_nth_unstable_by(k - 1, |a, b| b.cmp(a));
        let t = from_order_key(order[k - 1]);
        if t > f32::NEG_INFINITY {
            // The blocks to scan, compacted without a branch per block (1 in 8 passes, at
            // random: a branch mispredicted most of them).
            let mut blocks = vec![0u32; maxima.len()];
            let mut n = 0;
            for (b, &m) in maxima.iter().enumerate() {
                blocks[n] = b as u32;
                n += (m >= t) as usize;
            }
            let mut cand = Vec::with_capacity(2 * k);
            for &b in &blocks[..n] {
                push_at_least(&logits[b as usize * BLOCK..((b as usize + 1) * BLOCK).min(logits.len())], t, &mut cand);
            }
            if cand.len() > k {
                cand.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
                cand.truncate(k);
            }
            return cand;
        }
    }
    let mut top: Vec<f32> = logits.iter().map(|&v| if v.is_nan() { f32::NEG_INFINITY } else { v }).collect();
    if k < top.len() {
        top.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
        top.truncate(k);
    }
    top
}

/// `v`'s bits as an `i32` in `f32::total_cmp` order, so a selection compares integers.
fn order_key(v: f32) -> i32 {
    let b = v.to_bits() as i32;
    b ^ (((b >> 31) as u32) >> 1) as i32
}

fn from_order_key(key: i32) -> f32 {
    f32::from_bits((key ^ (((key >> 31) as u32) >> 1) as i32) as u32)
}

/// Appends the values of `block` that are `>= t` (never NaN), in order.
#[inline]
fn push_at_least(block: &[f32], t: f32, out: &mut Vec<f32>) {
    #[cfg(target_arch = "x86_64")]
    if block.len() == BLOCK {
        use std::arch::x86_64::*;
        // SAFETY: SSE2 is part of x86-64; `block` holds 16 values, and every set bit of
        // `mask` is an index below 16. An ordered `>=` is false for NaN.
        unsafe {
            let (p, tv) = (block.as_ptr(), _mm_set1_ps(t));
            let mut mask = 0u32;
            for i in 0..4 {
                mask |= (_mm_movemask_ps(_mm_cmpge_ps(_mm_loadu_ps(p.add(4 * i)), tv)) as u32) << (4 * i);
            }
            while mask != 0 {
                out.push(*block.get_unchecked(mask.trailing_zeros() as usize));
                mask &= mask - 1;
            }
            return;
        }
    }
    out.extend(block.iter().copied().filter(|&v| v >= t));
}

/// The largest value of `block`, NaN ignored (`-inf` when nothing else is there).
#[inline]
fn block_max(block: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if block.len() == BLOCK {
        use std::arch::x86_64::*;
        // SAFETY: SSE2 is part of x86-64; `block` holds 16 values. `max(v, m)` returns `m`
        // where `v` is NaN, and `m` starts at -inf, so no NaN ever enters `m`.
        unsafe {
            let p = block.as_ptr();
            let mut m = _mm_set1_ps(f32::NEG_INFINITY);
            for i in 0..4 {
                m = _mm_max_ps(_mm_loadu_ps(p.add(4 * i)), m);
            }
            m = _mm_max_ps(_mm_movehl_ps(m, m), m);
            m = _mm_max_ps(_mm_shuffle_ps::<0b01>(m, m), m);
            return _mm_cvtss_f32(m);
        }
    }
    block.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m })
}

/// Unnormalized entropy (nats) of `softmax(values)`, computed in f64.
fn entropy_of(values: &[f32]) -> f32 {
    let max = values.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        return 0.0;
    }
    if max == f32::INFINITY {
        let n = values.iter().filter(|v| **v == f32::INFINITY).count();
        return (n as f64).ln() as f32;
    }
    // With e = exp(v - max) and S = Σe: -Σ (e/S)·ln(e/S) = ln S - Σ e·(v - max) / S, one exp
    // and no log per value; a zero e (0 · ln 0) adds nothing, as it must for -inf logits.
    let m = max as f64;
    let (mut sum, mut weighted) = (0f64, 0f64);
    for &v in values {
        let d = v as f64 - m;
        let e = d.exp();
        if e > 0.0 {
            sum += e;
            weighted += e * d;
        }
    }
    (sum.ln() - weighted / sum).clamp(0.0, f64::MAX) as f32
}

/// Mean Action Entropy of one sample from its action-position logits `[N_a, V]`.
pub fn action_entropy(logits: &Tensor, top_k: usize) -> Result<f32> {
    let (n, _) = logits.dims2()?;
    Ok(action_entropies(logits, &[(0, n, top_k)])?[0])
}

/// Mean Action Entropy of each sample whose action rows are `logits[start..start + n]`, with
/// its `top_k`, for `(start, n, top_k)` in `spans`. CPU logits are read in place; logits on a
/// GPU stay there, and one float per sample comes back, in a single copy.
pub fn action_entropies(logits: &Tensor, spans: &[(usize, usize, usize)]) -> Result<Vec<f32>> {
    if logits.device().is_cpu() || spans.iter().any(|s| s.2 > device::MAX_K) {
        return spans.iter().map(|&(start, n, k)| on_host(&logits.narrow(0, start, n)?, k)).collect();
    }
    on_device(logits, spans)
}

/// [`action_entropies`] in tensor ops on the logits' device (any device: tested on the CPU).
fn on_device(logits: &Tensor, spans: &[(usize, usize, usize)]) -> Result<Vec<f32>> {
    let means = spans
        .iter()
        .map(|&(start, n, k)| match n {
            0 => Ok(Tensor::zeros(1, candle_core::DType::F32, logits.device())?),
            _ => Ok((device::row_entropies(&logits.narrow(0, start, n)?, k)?.sum_keepdim(0)? / n as f64)?.clamp(0f32, 1f32)?),
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&means, 0)?.to_vec1::<f32>()?)
}

fn on_host(logits: &Tensor, top_k: usize) -> Result<f32> {
    let (n, v) = logits.dims2()?;
    if n == 0 || v == 0 {
        return Ok(0.0);
    }
    // Rows in parallel, summed in row order: the same bits as a sequential loop.
    let rows: Vec<f32> = with_host_f32(logits, |flat| flat.par_chunks(v).map(|r| normalized_topk_entropy(r, top_k)).collect())?;
    let sum: f32 = rows.iter().sum();
    Ok((sum / n as f32).clamp(0.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn uniform_logits_give_one() {
        let h = normalized_topk_entropy(&vec![0.3; 1000], 256);
        assert!((h - 1.0).abs() < 1e-6, "{h}");
    }

    #[test]
    fn one_hot_gives_zero() {
        let mut v = vec![-1e4f32; 500];
        v[7] = 10.0;
        assert!(normalized_topk_entropy(&v, 256).abs() < 1e-6);
    }

    #[test]
    fn two_equal_peaks_give_ln2_over_lnk() {
        // Hand-computed: p = (1/2, 1/2, ~0, ...) over K = 4 → ln 2 / ln 4 = 0.5.
        let v = [50.0f32, 50.0, -50.0, -50.0, -60.0];
        let h = normalized_topk_entropy(&v, 4);
        assert!((h - 0.5).abs() < 1e-6, "{h}");
    }

    #[test]
    fn neg_inf_and_nan_logits_are_ignored_not_nan() {
        let v = [1.0f32, 1.0, f32::NEG_INFINITY, f32::NAN];
        // K = 4: two live logits share the mass: ln 2 / ln 4.
        let h = normalized_topk_entropy(&v, 256);
        assert!((h - 0.5).abs() < 1e-6, "{h}");
        assert_eq!(normalized_topk_entropy(&[f32::NEG_INFINITY; 8], 256), 0.0);
        let inf = normalized_topk_entropy(&[f32::INFINITY, f32::INFINITY, 0.0, 0.0], 4);
        assert!((inf - 0.5).abs() < 1e-6, "{inf}");
    }

    #[test]
    fn top_k_uses_min_k_vocab_and_only_the_largest() {
        // Vocab 3 < K: normalized by ln 3, uniform → 1.
        assert!((normalized_topk_entropy(&[2.0, 2.0, 2.0], 256) - 1.0).abs() < 1e-6);
        // K = 2 keeps the two largest (equal) → 1, whatever the tail holds.
        assert!((normalized_topk_entropy(&[5.0, 0.0, 5.0, 1.0], 2) - 1.0).abs() < 1e-6);
        assert_eq!(normalized_topk_entropy(&[1.0, 2.0], 1), 0.0);
    }

    /// The prefiltered selection against a plain full sort, on rows that hit both paths:
    /// spread values, heavy ties at the threshold, a few huge values, NaN and ±inf, NaN in
    /// every block.
    #[test]
    fn top_k_equals_a_full_sort() {
        let mut state = 12345u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        for case in 0..48 {
            let n = [300, 1000, 4099, 32064][case % 4];
            let mut row: Vec<f32> = (0..n).map(|_| next() * 20.0 - 10.0).collect();
            match case % 6 {
                5 => row.iter_mut().step_by(3).for_each(|v| *v = f32::NAN), // NaN in every block
                1 => row.iter_mut().for_each(|v| *v = (*v).round()),        // ties everywhere
                2 => row.iter_mut().take(300).for_each(|v| *v += 1e3),      // top block at the start
                3 => {
                    row[0] = f32::NAN;
                    row[n / 2] = f32::INFINITY;
                    row[n - 1] = f32::NEG_INFINITY;
                }
                4 => row.iter_mut().skip(n / 3).for_each(|v| *v = f32::NEG_INFINITY),
                _ => {}
            }
            for k in [2, 16, 256, n] {
                let k = k.min(n);
                let mut got = top_k(&row, k);
                let mut want: Vec<f32> = row.iter().map(|&v| if v.is_nan() { f32::NEG_INFINITY } else { v }).collect();
                want.sort_by(|a, b| b.total_cmp(a));
                want.truncate(k);
                got.sort_by(|a, b| b.total_cmp(a));
                assert_eq!(got, want, "case {case}, n {n}, k {k}");
            }
        }
    }

    #[test]
    fn action_entropy_averages_rows() -> Result<()> {
        let mut rows = vec![0.0f32; 2 * 8];
        rows[8] = 1e4; // second row one-hot, first uniform
        let t = Tensor::from_vec(rows, (2, 8), &Device::Cpu)?;
        let h = action_entropy(&t, 256)?;
        assert!((h - 0.5).abs() < 1e-6, "{h}");
        Ok(())
    }

    /// The device path (tensor ops, run here on the CPU) against the host path, row by row
    /// and per sample, on the rows of `top_k_equals_a_full_sort`'s kinds: spread, ties, a top
    /// block, NaN / ±inf, a -inf tail, NaN in every block, all -inf, and vocab sizes that are
    /// not a multiple of the device path's sort chunk.
    #[test]
    fn the_device_path_matches_the_host_path() -> Result<()> {
        let mut state = 777u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        for (case, v) in [300usize, 1000, 1024, 4099, 32064, 5].into_iter().enumerate() {
            let rows: Vec<Vec<f32>> = (0..8)
                .map(|r| {
                    let mut row: Vec<f32> = (0..v).map(|_| next() * 8.0 - 4.0).collect();
                    match r {
                        1 => row.iter_mut().for_each(|x| *x = x.round()),
                        2 => row.iter_mut().take(200.min(v)).for_each(|x| *x += 30.0),
                        3 => {
                            row[0] = f32::NAN;
                            row[v / 2] = f32::INFINITY;
                            row[v - 1] = f32::NEG_INFINITY;
                        }
                        4 => row.iter_mut().skip(v / 3).for_each(|x| *x = f32::NEG_INFINITY),
                        5 => row.iter_mut().step_by(3).for_each(|x| *x = f32::NAN),
                        6 => row.iter_mut().for_each(|x| *x = f32::NEG_INFINITY),
                        _ => {}
                    }
                    row
                })
                .collect();
            let t = Tensor::from_vec(rows.concat(), (8, v), &Device::Cpu)?;
            for k in [1, 2, 16, 256, 512] {
                let got = device::row_entropies(&t, k)?.to_vec1::<f32>()?;
                for (r, row) in rows.iter().enumerate() {
                    let want = normalized_topk_entropy(row, k);
                    assert!((got[r] - want).abs() <= 2e-6, "case {case}, v {v}, k {k}, row {r}: {} vs {want}", got[r]);
                }
                let spans = [(0, 3, k), (3, 0, k), (3, 5, 256), (7, 1, k)];
                let (dev, host) = (on_device(&t, &spans)?, action_entropies(&t, &spans)?);
                assert!(dev.iter().zip(&host).all(|(a, b)| (a - b).abs() <= 2e-6), "case {case}, k {k}: {dev:?} vs {host:?}");
            }
        }
        Ok(())
    }

    #[test]
    fn action_entropies_by_hand() -> Result<()> {
        // Sample 0: a uniform row and a one-hot row → 0.5; sample 1: two equal peaks over K = 4 → ln 2 / ln 4 = 0.5.
        let rows = [[0.0f32; 4], [1e4, 0.0, 0.0, 0.0], [50.0, 50.0, -50.0, -50.0]];
        let t = Tensor::from_vec(rows.concat(), (3, 4), &Device::Cpu)?;
        for got in [action_entropies(&t, &[(0, 2, 256), (2, 1, 4)])?, on_device(&t, &[(0, 2, 256), (2, 1, 4)])?] {
            assert!((got[0] - 0.5).abs() < 1e-6 && (got[1] - 0.5).abs() < 1e-6, "{got:?}");
        }
        Ok(())
    }
}
