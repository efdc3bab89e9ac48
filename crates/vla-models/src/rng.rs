//! The crate's one seeded generator: synthesized checkpoints draw their weights from it and the
//! sampling heads their noise (CogACT's DDIM/DDPM draws, π0's flow-matching start), on the
//! SplitMix64 core UaOR's `random` trigger uses. The PyTorch reference scripts port it, so a
//! seed gives the same numbers on every machine and in both.

use std::hash::{BuildHasher, Hasher};

use uaor::SplitMix64;

/// Seeded normal samples: Box-Muller over uaor's [`SplitMix64`] (the generator UaOR's
/// `random` trigger uses too).
pub struct Rng(SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed ^ 0x5EED_0FC0_FFEE))
    }

    /// Uniform in (0, 1): the half-step offset keeps `ln(u)` finite.
    fn uniform(&mut self) -> f64 {
        ((self.0.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    pub fn normal(&mut self, n: usize, mean: f32, std: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let (u1, u2) = (self.uniform(), self.uniform());
                let z = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
                mean + std * z as f32
            })
            .collect()
    }
}

/// A seed for a request that brings none: the process's randomly keyed hasher, so unseeded
/// requests differ without a dependency on an OS random source.
pub fn random_seed() -> u64 {
    std::collections::hash_map::RandomState::new().build_hasher().finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_gives_one_stream_and_draws_continue_it() {
        let (mut a, mut b) = (Rng::new(7), Rng::new(7));
        let first = a.normal(5, 0.0, 1.0);
        assert_eq!(first, b.normal(5, 0.0, 1.0));
        let mut whole = Rng::new(7).normal(8, 0.0, 1.0);
        assert_eq!(whole.drain(..5).collect::<Vec<_>>(), first);
        assert_eq!(a.normal(3, 0.0, 1.0), whole);
        assert_ne!(Rng::new(8).normal(5, 0.0, 1.0), first);
    }

    /// The stream the fixtures and the PyTorch port were made with (seed 0's first draws).
    #[test]
    fn the_stream_is_the_ported_one() {
        let bits: Vec<u32> = Rng::new(0).normal(3, 0.0, 1.0).iter().map(|v| v.to_bits()).collect();
        assert_eq!(bits, [0x3f55_c4ae, 0x4002_3416, 0x3f33_c860]);
    }
}
