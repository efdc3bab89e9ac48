//! Policies: one file per model family, each composing the shared modules with its own
//! sequence assembly, all behind one [`Policy`] trait; [`load`] picks the family of a
//! checkpoint.

pub mod cogact;
mod family;
pub mod llava_vla;
pub mod openvla_oft;
pub mod pi0;

pub use family::{load, LoadChoices};

use serde::{Deserialize, Serialize};
use uaor::{Params, Trace};

use crate::image::RgbImage;
use crate::Result;

/// What a client needs before its first call.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyInfo {
    pub family: String,
    /// Camera images per observation, in order (e.g. primary, wrist).
    pub cameras: Vec<String>,
    /// Fewest images a request may send (the first ones in `cameras` order; the rest are
    /// masked); `None` = every camera is required.
    #[serde(default)]
    pub min_images: Option<usize>,
    /// Square side images are resized to.
    pub image_size: usize,
    /// Proprio width, `None` when the model takes none.
    pub proprio_dim: Option<usize>,
    pub action_dim: usize,
    /// Actions per chunk.
    pub horizon: usize,
    pub num_layers: usize,
    /// The model's default UaOR settings (`None` = off by default).
    pub default_uaor: Option<Params>,
    /// Declared per-dimension action bounds (from the checkpoint's statistics).
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    /// What a request may set of a sampling head (diffusion, flow matching); `None` for a
    /// deterministic head.
    #[serde(default)]
    pub sampling: Option<SamplingInfo>,
}

/// The per-request knobs of a sampling action head, so front ends can check a request
/// before it joins a batch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplingInfo {
    /// Shape of `PredictOptions::noise`: `[horizon, noise_dim]` (π0 pads to 32 dims).
    pub noise_shape: [usize; 2],
    pub default_steps: usize,
    /// Largest `steps` accepted (DDIM: the training schedule's length).
    pub max_steps: usize,
    /// Classifier-free guidance scale; `None` = the head has no guidance.
    pub default_guidance: Option<f32>,
}

/// One robot observation, decoded and typed.
#[derive(Clone, Debug)]
pub struct Observation {
    pub images: Vec<RgbImage>,
    pub proprio: Option<Vec<f32>>,
    pub instruction: String,
}

/// Per-request options.
#[derive(Clone, Debug, Default)]
pub struct PredictOptions {
    /// `None` = UaOR off for this request.
    pub uaor: Option<Params>,
    pub trace: bool,
    /// Override the checkpoint's centre-crop default.
    pub center_crop: Option<bool>,
    pub seed: Option<u64>,
    /// Diffusion heads (CogACT): the initial noise, row-major `[horizon, action_dim]`; it
    /// takes precedence over `seed` for the first draw.
    pub noise: Option<Vec<f32>>,
    /// Diffusion heads: sampling steps (`None` = the model's default).
    pub steps: Option<usize>,
    /// Diffusion heads: classifier-free guidance scale (`None` = the model's default).
    pub guidance: Option<f32>,
    /// Flow-matching heads (π0): real-time-chunking guidance toward committed actions.
    pub rtc: Option<crate::chunking::GuideRequest>,
}

/// Per-layer trace of one forward, or one per decoding step (autoregressive models).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PolicyTrace {
    Steps { steps: Vec<Trace> },
    Single(Trace),
}

impl PolicyTrace {
    /// Each forward of the answer: one, or one per decoding step.
    pub fn forwards(&self) -> Vec<&Trace> {
        match self {
            PolicyTrace::Single(t) => vec![t],
            PolicyTrace::Steps { steps } => steps.iter().collect(),
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Un-normalized actions `[horizon][action_dim]`.
    pub actions: Vec<Vec<f64>>,
    pub trace: Option<PolicyTrace>,
}

/// A loaded policy. `predict` runs a batch; each sample's answer does not depend on the
/// others (UaOR decides per sample).
pub trait Policy: Send {
    fn info(&self) -> &PolicyInfo;
    fn predict(&self, batch: &[(Observation, PredictOptions)]) -> Result<Vec<Prediction>>;
    /// The language backbone UaOR runs in (for opt-in settings such as
    /// [`crate::decoder::Decoder::set_lens_dtype`]).
    fn decoder_mut(&mut self) -> &mut crate::decoder::Decoder;
    /// The instruction's tokenizer, so a server can bound an instruction's length before the
    /// request queues.
    fn tokenizer(&self) -> Option<&crate::checkpoint::Tokenizer> {
        None
    }
}
