//! UaOR — Uncertainty-aware Observation Reinjection (Yang et al. 2026), model-agnostic.
//!
//! A decoder consults a per-forward [`Controller`] after each layer: it hands over the
//! layer's Action Entropy ([`entropy`]), and the controller decides which samples get
//! observation features reinjected ([`inject`]) into which layer. Every choice the paper
//! leaves open is a field of [`Params`]; the controller records a [`Trace`] per sample.

pub mod controller;
pub mod entropy;
mod host;
pub mod inject;
pub mod params;
pub mod rng;
pub mod summary;

pub use controller::{Controller, LayerTrace, SampleRequest, Trace};
pub use entropy::{action_entropies, action_entropy, normalized_topk_entropy};
pub use inject::{build_memory, reinject, Memory};
pub use params::{Extractor, Location, MemoryParts, Params, Phi, Site, Trigger};
pub use rng::SplitMix64;
pub use summary::{summarize, Uncertainty};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("invalid UaOR parameter `{field}`: {message}")]
    InvalidParam { field: &'static str, message: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, Error>;
