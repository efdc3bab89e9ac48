//! Chunk post-processing that serves any chunking policy: SimplerEnv's adaptive ensemble of
//! overlapping action chunks, kept per session by the caller.

use std::collections::VecDeque;

use crate::{Error, Result};

/// SimplerEnv's adaptive action ensemble, per session: for the current step it averages entry
/// `n−1` of the chunk predicted `n−1` steps ago, …, entry 0 of the newest, weighted by
/// `exp(α · cos(p_j, newest entry 0))`, normalized.
#[derive(Clone, Debug)]
pub struct AdaptiveEnsembler {
    horizon: usize,
    alpha: f64,
    history: VecDeque<Vec<Vec<f64>>>,
}

impl AdaptiveEnsembler {
    /// `horizon` chunks kept (SimplerEnv: 7 WidowX/Bridge, 2 Google robot), `alpha` 0.1 there.
    pub fn new(horizon: usize, alpha: f64) -> Result<Self> {
        if horizon == 0 || !alpha.is_finite() {
            return Err(Error::Config(format!("ensemble horizon {horizon} must be >= 1 and alpha {alpha} finite")));
        }
        Ok(Self { horizon, alpha, history: VecDeque::with_capacity(horizon) })
    }

    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// Adds the newest chunk `[T][A]` and returns the action to execute now.
    pub fn push(&mut self, chunk: Vec<Vec<f64>>) -> Result<Vec<f64>> {
        if self.history.len() == self.horizon {
            self.history.pop_front();
        }
        self.history.push_back(chunk);
        let n = self.history.len();
        let preds = self
            .history
            .iter()
            .enumerate()
            .map(|(j, c)| {
                c.get(n - 1 - j).cloned().ok_or_else(|| Error::InvalidInput {
                    field: "chunk".into(),
                    message: format!("a chunk of {} actions cannot cover {n} ensemble steps", c.len()),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let reference = &preds[n - 1];
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let weights: Vec<f64> = preds
            .iter()
            .map(|p| {
                let dot: f64 = p.iter().zip(reference).map(|(a, b)| a * b).sum();
                (self.alpha * dot / (norm(p) * norm(reference) + 1e-7)).exp()
            })
            .collect();
        let total: f64 = weights.iter().sum();
        let dim = reference.len();
        Ok((0..dim).map(|k| preds.iter().zip(&weights).map(|(p, w)| w / total * p.get(k).copied().unwrap_or(0.0)).sum()).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ensemble_of_one_chunk_is_its_first_action_and_weights_favour_agreement() {
        let mut e = AdaptiveEnsembler::new(2, 0.1).unwrap();
        assert_eq!(e.push(vec![vec![1.0, 0.0], vec![5.0, 5.0]]).unwrap(), vec![1.0, 0.0]);
        // Second step: entry 1 of the old chunk [5, 5] and entry 0 of the new [0, 1].
        let got = e.push(vec![vec![0.0, 1.0], vec![0.0, 0.0]]).unwrap();
        let (w_old, w_new) = ((0.1f64 * (5.0 / (50f64.sqrt() + 1e-7))).exp(), (0.1f64 * (1.0 / (1.0 + 1e-7))).exp());
        let want = [5.0 * w_old / (w_old + w_new), (5.0 * w_old + w_new) / (w_old + w_new)];
        assert!((got[0] - want[0]).abs() < 1e-12 && (got[1] - want[1]).abs() < 1e-12, "{got:?}");
    }
}
