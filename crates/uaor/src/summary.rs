//! One number per forward for the client: how sure the policy was. A summary of the Action
//! Entropies UaOR measured at its deciding layers, served with every chunk (no trace needed).

use serde::{Deserialize, Serialize};

use crate::controller::Trace;

/// The entropies measured at the deciding layers of one answer (every decoding step of an
/// autoregressive model counted).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Uncertainty {
    /// Mean Action Entropy over the measured deciding layers, in `[0, 1]`.
    pub mean_entropy: f32,
    pub max_entropy: f32,
    /// Layer entropies the mean is over (summed over decoding steps).
    pub deciding_layers: usize,
    /// Layers that received an injection (summed over decoding steps).
    pub injected_layers: usize,
}

/// Summarizes `forwards` over the inclusive deciding `window`: a layer decides when it lies in
/// the window and has a next layer. `None` when no deciding layer's entropy was measured:
/// a summary never invents a number.
pub fn summarize<'a>(forwards: impl IntoIterator<Item = &'a Trace>, window: (usize, usize)) -> Option<Uncertainty> {
    let (mut sum, mut max, mut n, mut injected) = (0.0f64, f32::MIN, 0usize, 0usize);
    for t in forwards {
        let num_layers = t.layers.len();
        injected += t.layers.iter().filter(|l| l.injected).count();
        let deciding = t.layers.iter().filter(|l| l.layer >= window.0 && l.layer <= window.1 && l.layer + 1 < num_layers);
        for u in deciding.filter_map(|l| l.entropy) {
            sum += u as f64;
            max = max.max(u);
            n += 1;
        }
    }
    (n > 0).then(|| Uncertainty { mean_entropy: (sum / n as f64) as f32, max_entropy: max, deciding_layers: n, injected_layers: injected })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::LayerTrace;

    fn trace(entropies: &[Option<f32>], injected: &[usize]) -> Trace {
        let layers =
            entropies.iter().enumerate().map(|(i, e)| LayerTrace { layer: i, entropy: *e, triggered: false, injected: injected.contains(&i) }).collect();
        Trace { layers }
    }

    #[test]
    fn averages_the_deciding_layers_only() {
        // Layer 3 is the last (no next layer), layer 0 is outside the window [1, 3].
        let t = trace(&[Some(0.9), Some(0.2), Some(0.6), Some(1.0)], &[2]);
        let u = summarize([&t], (1, 3)).unwrap_or_else(|| panic!("measured"));
        assert_eq!((u.deciding_layers, u.injected_layers), (2, 1));
        assert!((u.mean_entropy - 0.4).abs() < 1e-6 && (u.max_entropy - 0.6).abs() < 1e-6, "{u:?}");
    }

    #[test]
    fn nothing_measured_is_none_and_steps_add_up() {
        assert_eq!(summarize([&trace(&[None, None, None], &[1])], (0, 1)), None);
        let a = trace(&[Some(0.5), Some(0.1)], &[1]);
        let b = trace(&[Some(0.7), None], &[1]);
        let u = summarize([&a, &b], (0, 0)).unwrap_or_else(|| panic!("measured"));
        assert_eq!((u.deciding_layers, u.injected_layers), (2, 2));
        assert!((u.mean_entropy - 0.6).abs() < 1e-6 && u.max_entropy == 0.7);
    }
}
