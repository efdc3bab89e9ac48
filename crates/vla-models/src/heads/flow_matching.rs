//! π0's flow-matching action expert: a Gemma (the generic decoder, no embeddings, no head)
//! whose layers attend to the VLM prefix's cached keys/values without appending to them, fed a
//! suffix of one state token and `horizon` noisy-action tokens (each fused with a sin/cos
//! embedding of the flow time), integrated by Euler steps from t = 1 (noise) towards t = 0.

use crate::nn::Linear;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;

use crate::decoder::{AttentionMask, Decoder, DecoderConfig, DecoderInput, KvCache, LmHead};
use crate::nn::linear;
use crate::{Error, Result};

/// Periods of the time embedding (openpi `create_sinusoidal_pos_embedding`).
const MIN_PERIOD: f64 = 4e-3;
const MAX_PERIOD: f64 = 4.0;

/// `[sin(2π t / p_i), cos(2π t / p_i)]` over `width / 2` log-spaced periods, in f64 as
/// upstream computes it, then rounded to f32.
pub fn time_embedding(t: f32, width: usize) -> Vec<f32> {
    let half = width / 2;
    // torch.linspace(0, 1, half) in float64: the first half counts up from 0, the second down from 1.
    let step = if half > 1 { 1.0 / (half - 1) as f64 } else { 0.0 };
    let fraction = |i: usize| if i < half / 2 { i as f64 * step } else { 1.0 - (half - 1 - i) as f64 * step };
    let angles: Vec<f64> = (0..half)
        .map(|i| {
            let period = MIN_PERIOD * (MAX_PERIOD / MIN_PERIOD).powf(fraction(i));
            1.0 / period * 2.0 * std::f64::consts::PI * t as f64
        })
        .collect();
    angles.iter().map(|a| a.sin() as f32).chain(angles.iter().map(|a| a.cos() as f32)).collect()
}

/// The sizes the expert's heads need.
#[derive(Clone, Copy, Debug)]
pub struct FlowMatchingConfig {
    /// Padded action (and state) width of the tensors (32).
    pub action_dim: usize,
    pub horizon: usize,
}

/// What the suffix attends to: the prefix cache and, per sample, which prefix keys are real.
pub struct Prefix<'a> {
    pub cache: &'a KvCache,
    pub valid: &'a [Vec<bool>],
}

pub struct FlowMatchingExpert {
    expert: Decoder,
    state_proj: Linear,
    action_in_proj: Linear,
    action_time_mlp_in: Linear,
    action_time_mlp_out: Linear,
    action_out_proj: Linear,
    cfg: FlowMatchingConfig,
    width: usize,
    device: Device,
}

impl FlowMatchingExpert {
    /// `expert_vb` at the expert's `model` (layers, norm); `heads_vb` where `state_proj`,
    /// `action_in_proj`, `action_time_mlp_{in,out}` and `action_out_proj` live.
    pub fn new(expert_cfg: &DecoderConfig, cfg: FlowMatchingConfig, expert_vb: VarBuilder<'static>, heads_vb: VarBuilder) -> Result<Self> {
        let width = expert_cfg.hidden_size;
        if !width.is_multiple_of(2) {
            return Err(Error::Config(format!("action expert width {width} must be even (sin/cos time embedding)")));
        }
        let a = cfg.action_dim;
        Ok(Self {
            expert: Decoder::new(expert_cfg, expert_vb, LmHead::Absent)?,
            state_proj: linear(a, width, heads_vb.pp("state_proj"))?,
            action_in_proj: linear(a, width, heads_vb.pp("action_in_proj"))?,
            action_time_mlp_in: linear(2 * width, width, heads_vb.pp("action_time_mlp_in"))?,
            action_time_mlp_out: linear(width, width, heads_vb.pp("action_time_mlp_out"))?,
            action_out_proj: linear(width, a, heads_vb.pp("action_out_proj"))?,
            cfg,
            width,
            device: heads_vb.device().clone(),
        })
    }

    pub fn config(&self) -> FlowMatchingConfig {
        self.cfg
    }

    pub fn decoder(&self) -> &Decoder {
        &self.expert
    }

    /// The suffix `[B, 1 + horizon, width]`: `state_proj(state)`, then
    /// `mlp_out(silu(mlp_in([action_in_proj(x_t) ‖ time_emb(t)])))`.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, t: f32) -> Result<Tensor> {
        let dtype = self.expert.dtype();
        let (b, h, _) = x_t.dims3()?;
        let state_emb = self.state_proj.forward(&state.to_dtype(dtype)?)?.unsqueeze(1)?;
        let action_emb = self.action_in_proj.forward(&x_t.to_dtype(dtype)?)?;
        let time = Tensor::from_vec(time_embedding(t, self.width), (1, 1, self.width), &self.device)?.to_dtype(dtype)?;
        let fused = Tensor::cat(&[action_emb, time.broadcast_as((b, h, self.width))?.contiguous()?], 2)?;
        let fused = self.action_time_mlp_out.forward(&candle_nn::ops::silu(&self.action_time_mlp_in.forward(&fused)?)?)?;
        Ok(Tensor::cat(&[state_emb, fused], 1)?)
    }

    /// The suffix mask: every prefix key (if real) is block 0, the state block 1, the actions
    /// block 2, so the state sees prefix + itself and the actions see everything.
    fn suffix_mask(&self, valid: &[Vec<bool>]) -> AttentionMask {
        let h = self.cfg.horizon;
        let blocks = valid.iter().map(|v| [vec![0; v.len()], vec![1], vec![2; h]].concat()).collect();
        let key_valid = valid.iter().map(|v| [v.clone(), vec![true; 1 + h]].concat()).collect();
        AttentionMask::blocks(blocks).with_key_valid(key_valid)
    }

    /// Suffix position ids: the real prefix count, then upwards.
    fn suffix_positions(&self, valid: &[Vec<bool>]) -> Vec<Vec<u32>> {
        valid
            .iter()
            .map(|v| {
                let n = v.iter().filter(|&&x| x).count() as u32;
                (0..1 + self.cfg.horizon as u32).map(|i| n + i).collect()
            })
            .collect()
    }

    /// The velocity `v` `[B, horizon, action_dim]` (f32) at `(x_t, t)`.
    pub fn velocity(&self, prefix: &Prefix, mask: &AttentionMask, positions: &[Vec<u32>], state: &Tensor, x_t: &Tensor, t: f32) -> Result<Tensor> {
        let suffix = self.embed_suffix(state, x_t, t)?;
        let input = DecoderInput::new(&suffix, mask).with_positions(positions.to_vec()).with_prefix(prefix.cache);
        let out = self.expert.forward(input)?.hidden;
        let actions = out.narrow(1, 1, self.cfg.horizon)?.to_dtype(DType::F32)?;
        let v = self.action_out_proj.forward(&actions.to_dtype(self.action_out_proj.dtype())?)?;
        Ok(v.to_dtype(DType::F32)?)
    }

    /// Euler integration of `noise` `[B, horizon, action_dim]` (f32) over `steps` steps:
    /// `x ← x + dt·v(x, t)`, `t ← t + dt`, `dt = −1/steps`, while `t ≥ −dt/2`, with `t` and
    /// `dt` in f32 as upstream (so the step count matches it for any `steps`).
    pub fn sample(&self, prefix: &Prefix, state: &Tensor, noise: Tensor, steps: usize) -> Result<Tensor> {
        let (b, h, a) = noise.dims3()?;
        if h != self.cfg.horizon || a != self.cfg.action_dim || prefix.valid.len() != b || state.dims() != [b, a] {
            return Err(Error::InvalidInput {
                field: "noise".into(),
                message: format!(
                    "expected noise [{b}, {}, {}] and state [{b}, {}] for {} prefixes, got {:?} and {:?}",
                    self.cfg.horizon,
                    self.cfg.action_dim,
                    self.cfg.action_dim,
                    prefix.valid.len(),
                    noise.dims(),
                    state.dims()
                ),
            });
        }
        let mask = self.suffix_mask(prefix.valid);
        let positions = self.suffix_positions(prefix.valid);
        euler(noise, steps, |x, t| self.velocity(prefix, &mask, &positions, state, x, t))
    }
}

/// π0's Euler integration from t = 1 (noise): `x ← x + dt·v(x, t)`, `t ← t + dt`,
/// `dt = −1/steps`, while `t ≥ −dt/2`, with `t` and `dt` in f32 as upstream (so the step count
/// matches it for any `steps`). The guided sampler (RTC) runs the same loop.
pub fn euler(noise: Tensor, steps: usize, mut velocity: impl FnMut(&Tensor, f32) -> Result<Tensor>) -> Result<Tensor> {
    if steps == 0 {
        return Err(Error::InvalidInput { field: "steps".into(), message: "need at least one denoising step".into() });
    }
    let dt = -1.0f32 / steps as f32;
    let mut t = 1.0f32;
    let mut x = noise;
    while t >= -dt / 2.0 {
        let v = velocity(&x, t)?;
        x = (x + (v * dt as f64)?)?;
        t += dt;
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_embedding_is_sin_then_cos_of_log_spaced_periods() {
        let e = time_embedding(0.5, 8);
        // Periods 4e-3 · 1000^(i/3): 0.004, 0.04, 0.4, 4.
        for (i, p) in [0.004f64, 0.04, 0.4, 4.0].into_iter().enumerate() {
            let a = 2.0 * std::f64::consts::PI * 0.5 / p;
            assert!((e[i] as f64 - a.sin()).abs() < 1e-6, "sin {i}");
            assert!((e[4 + i] as f64 - a.cos()).abs() < 1e-6, "cos {i}");
        }
        // t = 0: all sines 0, all cosines 1.
        let z = time_embedding(0.0, 6);
        assert_eq!(z, vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    }
}
