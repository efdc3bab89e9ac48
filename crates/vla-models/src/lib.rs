//! Candle modules and policies for vision-language-action (VLA) models.
//!
//! Every decoder layer carries the UaOR adapter (see the `uaor` crate); the policies in
//! [`policies`] compose the shared modules: [`decoder`], [`vision`], heads and [`checkpoint`].

pub mod checkpoint;
pub mod chunking;
pub mod decoder;
pub mod ensemble;
pub mod error;
pub mod heads;
pub mod image;
pub mod nn;
pub mod normalize;
pub mod policies;
pub mod probe;
pub mod projector;
pub mod rng;
pub mod synth;
pub mod vision;

pub use error::{Error, Result};
