//! UaOR parameters: every option of the spec, validated, (de)serializable.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// When a layer's Action Entropy marks a layer for injection.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    /// `u_l > gamma` (the paper's method).
    Entropy,
    /// Every layer in the window (ablation).
    All,
    /// A seeded random subset of the window's layers at `rate` (rate-matched ablation).
    Random { rate: f32, seed: u64 },
    /// Never inject; entropy stays measurable for traces (baseline).
    None,
}

/// What is blended into the marked layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Extractor {
    /// `phi(x O^T) O`: observation tokens as keys and values.
    Retrieval,
    /// The mean observation token at every position (ablation).
    MeanPool,
}

/// Activation on the retrieval scores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phi {
    Identity,
    Silu,
}

/// Which sub-layer output is blended, and whether the decision from layer `l` applies to
/// layer `l + 1` (`next_*`) or recomputes layer `l` itself (`current_*`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Location {
    NextFfn,
    CurrentFfn,
    NextAttn,
    CurrentAttn,
}

/// The sub-layer whose output an injection replaces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Site {
    Attention,
    Ffn,
}

impl Location {
    pub fn site(self) -> Site {
        match self {
            Location::NextFfn | Location::CurrentFfn => Site::Ffn,
            Location::NextAttn | Location::CurrentAttn => Site::Attention,
        }
    }

    /// Layer offset from the deciding layer to the injected one.
    pub fn offset(self) -> usize {
        match self {
            Location::NextFfn | Location::NextAttn => 1,
            Location::CurrentFfn | Location::CurrentAttn => 0,
        }
    }
}

/// Which observation parts form the memory `O` (the paper's Table 6 ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryParts {
    pub vision: bool,
    pub proprio: bool,
    pub instruction: bool,
}

impl Default for MemoryParts {
    fn default() -> Self {
        Self { vision: true, proprio: true, instruction: false }
    }
}

/// All UaOR settings of one request. Defaults follow the spec (`gamma` 0.8, `alpha` 0.05).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    pub gamma: f32,
    pub alpha: f32,
    pub top_k: usize,
    pub trigger: Trigger,
    pub extractor: Extractor,
    pub phi: Phi,
    /// Match the retrieved features' mean magnitude to the FFN output's.
    pub rescale: bool,
    /// Deciding layers `[start, end]`, inclusive; `None` = the whole stack `[0, L-2]`.
    pub window: Option<[usize; 2]>,
    /// At most one injection per forward (MemVR's behaviour).
    pub latch: bool,
    pub location: Location,
    pub memory: MemoryParts,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gamma: 0.8,
            alpha: 0.05,
            top_k: 256,
            trigger: Trigger::Entropy,
            extractor: Extractor::Retrieval,
            phi: Phi::Identity,
            rescale: true,
            window: None,
            latch: false,
            location: Location::NextFfn,
            memory: MemoryParts::default(),
        }
    }
}

fn unit_interval(field: &'static str, v: f32) -> Result<()> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(Error::InvalidParam { field, message: format!("must be in [0, 1], got {v}") })
    }
}

impl Params {
    /// Checks the values that do not depend on the model.
    pub fn validate(&self) -> Result<()> {
        unit_interval("gamma", self.gamma)?;
        unit_interval("alpha", self.alpha)?;
        if self.top_k == 0 {
            return Err(Error::InvalidParam { field: "top_k", message: "must be at least 1".into() });
        }
        if let Trigger::Random { rate, .. } = self.trigger {
            unit_interval("trigger.random.rate", rate)?;
        }
        if let Some([start, end]) = self.window {
            if start > end {
                return Err(Error::InvalidParam { field: "window", message: format!("start {start} is after end {end}") });
            }
        }
        Ok(())
    }

    /// Checks everything, including that the window lies inside a stack of `num_layers`.
    pub fn validate_for(&self, num_layers: usize) -> Result<()> {
        self.validate()?;
        if let Some([_, end]) = self.window {
            if end >= num_layers {
                return Err(Error::InvalidParam { field: "window", message: format!("end {end} is outside the {num_layers}-layer stack") });
            }
        }
        Ok(())
    }

    /// These settings with the window a stack of `num_layers` gives them written out, so that
    /// what a server reports is what a request gets.
    pub fn with_window_for(mut self, num_layers: usize) -> Self {
        let (start, end) = self.window_for(num_layers);
        self.window = Some([start, end]);
        self
    }

    /// The inclusive window of deciding layers for a stack of `num_layers`.
    pub fn window_for(&self, num_layers: usize) -> (usize, usize) {
        match self.window {
            Some([s, e]) => (s, e),
            None => (0, num_layers.saturating_sub(2)),
        }
    }
}
