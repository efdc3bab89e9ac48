//! CogACT's action model: a diffusion transformer (DiT) over the action chunk, conditioned on
//! the VLM's cognition feature; the cosine 100-step schedule with upstream's respacing; DDIM
//! (eta 0) and DDPM samplers; classifier-free guidance with the learned unconditional vector.
//!
//! Tensor names are the checkpoint's under `action_model.net`. The DiT always runs in f32, as
//! upstream keeps it (only the VLM is cast to bf16). Sampler arithmetic follows upstream's
//! numerics: float64 tables, each coefficient cast to f32 before it touches the f32 sample.

use std::collections::BTreeSet;

use crate::nn::Linear;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::checkpoint::get_checked;
use crate::nn::linear;
use crate::{Error, Result};

/// The DiT's non-affine LayerNorms (`elementwise_affine=False, eps=1e-6`).
const LN_EPS: f32 = 1e-6;
/// Sinusoid width of the timestep embedding (upstream's `frequency_embedding_size`).
const FREQ_DIM: usize = 256;
const MAX_PERIOD: f64 = 10_000.0;
/// Upstream's "ddim1" always keeps step 50.
const DDIM_SINGLE_STEP: usize = 50;

/// Sizes and diffusion settings (upstream's `DiT` and `ActionModel` arguments; the field names
/// of `action_model_args` in a small checkpoint's `config.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DitConfig {
    pub depth: usize,
    pub hidden_size: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    /// Width of the cognition feature (the LLM's hidden size).
    pub token_size: usize,
    /// Action dimensions.
    pub in_channels: usize,
    pub future_action_window_size: usize,
    pub past_action_window_size: usize,
    /// > 0 means the checkpoint has the learned `uncondition` vector (CFG possible).
    pub class_dropout_prob: f64,
    pub learn_sigma: bool,
    pub diffusion_steps: usize,
    pub noise_schedule: String,
}

impl Default for DitConfig {
    /// DiT-B with CogACT's fixed arguments.
    fn default() -> Self {
        Self {
            depth: 12,
            hidden_size: 768,
            num_heads: 12,
            mlp_ratio: 4.0,
            token_size: 4096,
            in_channels: 7,
            future_action_window_size: 15,
            past_action_window_size: 0,
            class_dropout_prob: 0.1,
            learn_sigma: false,
            diffusion_steps: 100,
            noise_schedule: "squaredcos_cap_v2".into(),
        }
    }
}

impl DitConfig {
    /// The official sizes: `DiT-S` (6 / 384 / 4), `DiT-B` (12 / 768 / 12), `DiT-L` (24 / 1024 / 16).
    pub fn named(name: &str) -> Result<Self> {
        let (depth, hidden_size, num_heads) = match name {
            "DiT-S" => (6, 384, 4),
            "DiT-B" => (12, 768, 12),
            "DiT-L" => (24, 1024, 16),
            other => return Err(Error::Config(format!("action_model_type `{other}` is not one of DiT-S, DiT-B, DiT-L"))),
        };
        Ok(Self { depth, hidden_size, num_heads, ..Self::default() })
    }

    /// The official name whose width is `hidden_size` (the three widths differ).
    pub fn name_for_width(hidden_size: usize) -> Option<&'static str> {
        ["DiT-S", "DiT-B", "DiT-L"].into_iter().find(|n| Self::named(n).is_ok_and(|c| c.hidden_size == hidden_size))
    }

    /// `self` with the fields of `args` (an `action_model_args` object) replaced.
    pub fn with_args(&self, args: &serde_json::Value) -> Result<Self> {
        let mut merged = serde_json::to_value(self).map_err(|e| Error::Config(format!("action_model_args: {e}")))?;
        let (Some(base), Some(over)) = (merged.as_object_mut(), args.as_object()) else {
            return Err(Error::Config(format!("action_model_args is not an object: {args}")));
        };
        base.extend(over.iter().map(|(k, v)| (k.clone(), v.clone())));
        serde_json::from_value(merged).map_err(|e| Error::Config(format!("action_model_args: {e}")))
    }

    /// Actions per chunk (the current one plus the future window).
    pub fn horizon(&self) -> usize {
        self.future_action_window_size + 1
    }

    /// Learned positions: the condition token plus the chunk (plus history, unused).
    pub fn num_positions(&self) -> usize {
        self.future_action_window_size + self.past_action_window_size + 2
    }

    pub fn mlp_hidden(&self) -> usize {
        (self.hidden_size as f64 * self.mlp_ratio) as usize
    }

    /// What this port implements; everything else is refused rather than computed wrongly.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("action model: {m}")));
        if self.past_action_window_size != 0 {
            return bad("past_action_window_size must be 0 (action history is unused upstream)".into());
        }
        if self.learn_sigma {
            return bad("learn_sigma is not supported (CogACT predicts eps only)".into());
        }
        if self.noise_schedule != "squaredcos_cap_v2" {
            return bad(format!("noise_schedule `{}` is not supported (squaredcos_cap_v2)", self.noise_schedule));
        }
        if self.num_heads == 0 || !self.hidden_size.is_multiple_of(self.num_heads) || self.depth == 0 {
            return bad(format!("hidden_size {} / num_heads {} / depth {} do not form a DiT", self.hidden_size, self.num_heads, self.depth));
        }
        if self.diffusion_steps < 2 || self.in_channels == 0 || self.token_size == 0 || self.mlp_hidden() == 0 {
            return bad("diffusion_steps >= 2 and positive widths are required".into());
        }
        Ok(())
    }
}

/// LayerNorm without affine weights.
#[derive(Clone, Debug)]
struct PlainNorm {
    ones: Tensor,
    zeros: Tensor,
}

impl PlainNorm {
    fn new(dim: usize, dev: &Device) -> Result<Self> {
        Ok(Self { ones: Tensor::ones(dim, DType::F32, dev)?, zeros: Tensor::zeros(dim, DType::F32, dev)? })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(candle_nn::ops::layer_norm(&x.contiguous()?, &self.ones, &self.zeros, LN_EPS)?)
    }
}

/// Pre-LN block without adaLN: unmasked self-attention, then a tanh-GELU MLP.
#[derive(Clone, Debug)]
struct Block {
    qkv: Linear,
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl Block {
    fn new(cfg: &DitConfig, vb: VarBuilder) -> Result<Self> {
        let (d, h) = (cfg.hidden_size, cfg.mlp_hidden());
        Ok(Self {
            qkv: linear(d, 3 * d, vb.pp("attn.qkv"))?,
            proj: linear(d, d, vb.pp("attn.proj"))?,
            fc1: linear(d, h, vb.pp("mlp.fc1"))?,
            fc2: linear(h, d, vb.pp("mlp.fc2"))?,
            heads: cfg.num_heads,
        })
    }

    fn attention(&self, x: &Tensor) -> Result<Tensor> {
        let (n, s, d) = x.dims3()?;
        let hd = d / self.heads;
        // timm: qkv.reshape(N, S, 3, heads, head_dim).permute(2, 0, 3, 1, 4)
        let qkv = self.qkv.forward(x)?.reshape((n, s, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let (q, k, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
        let out = crate::nn::attention(&q, &k, &v, (hd as f64).powf(-0.5), None, false)?;
        Ok(self.proj.forward(&out.transpose(1, 2)?.reshape((n, s, d))?)?)
    }

    fn forward(&self, x: &Tensor, norm: &PlainNorm) -> Result<Tensor> {
        let x = (x + self.attention(&norm.forward(x)?)?)?;
        let h = self.fc2.forward(&self.fc1.forward(&norm.forward(&x)?)?.gelu()?)?;
        Ok((x + h)?)
    }
}

/// The DiT noise predictor.
#[derive(Clone, Debug)]
pub struct Dit {
    cfg: DitConfig,
    x_embedder: Linear,
    t_mlp: (Linear, Linear),
    z_embedder: Linear,
    uncondition: Option<Tensor>,
    positions: Tensor,
    blocks: Vec<Block>,
    final_linear: Linear,
    norm: PlainNorm,
    freqs: Tensor,
}

impl Dit {
    /// Loads from `vb` at `action_model.net` (converted to f32 whatever the stored dtype).
    pub fn new(cfg: &DitConfig, vb: VarBuilder) -> Result<Self> {
        crate::nn::with_matrices_in(None, || Self::new_f32(cfg, vb))
    }

    fn new_f32(cfg: &DitConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let vb = vb.set_dtype(DType::F32);
        let (d, c) = (cfg.hidden_size, cfg.in_channels);
        // The width first: a wrong DiT-S/B/L name shows up as this tensor's shape.
        let x_embedder = linear(c, d, vb.pp("x_embedder.linear"))?;
        let depth = (0..).take_while(|i| vb.contains_tensor(&format!("blocks.{i}.attn.qkv.weight"))).count();
        if depth != cfg.depth {
            return Err(Error::Config(format!(
                "action model: config says depth {}, the checkpoint has {depth} blocks under {}.blocks",
                cfg.depth,
                vb.prefix()
            )));
        }
        let uncondition = (cfg.class_dropout_prob > 0.0).then(|| get_checked(&vb.pp("z_embedder"), (1, cfg.token_size), "uncondition")).transpose()?;
        let half = FREQ_DIM / 2;
        // As torch: the f32 constant times f32 indices, divided, exponentiated in f32.
        let scale = -(MAX_PERIOD.ln() as f32);
        let freqs: Vec<f32> = (0..half).map(|i| (scale * i as f32 / half as f32).exp()).collect();
        Ok(Self {
            x_embedder,
            t_mlp: (linear(FREQ_DIM, d, vb.pp("t_embedder.mlp.0"))?, linear(d, d, vb.pp("t_embedder.mlp.2"))?),
            z_embedder: linear(cfg.token_size, d, vb.pp("z_embedder.linear"))?,
            uncondition,
            positions: get_checked(&vb, (cfg.num_positions(), d), "positional_embedding")?,
            blocks: (0..cfg.depth).map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}")))).collect::<Result<_>>()?,
            final_linear: linear(d, c, vb.pp("final_layer.linear"))?,
            norm: PlainNorm::new(d, vb.device())?,
            freqs: Tensor::from_vec(freqs, (1, half), vb.device())?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &DitConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        self.positions.device()
    }

    /// Whether the checkpoint carries the unconditional vector classifier-free guidance needs.
    pub fn has_uncondition(&self) -> bool {
        self.uncondition.is_some()
    }

    /// `[N]` step indices → `[N, D]`: `[cos a, sin a]` of `a = t · exp(−ln(1e4) i / 128)`, then
    /// Linear → SiLU → Linear.
    fn timestep_embedding(&self, t: &Tensor) -> Result<Tensor> {
        let a = t.unsqueeze(1)?.broadcast_mul(&self.freqs)?;
        let e = Tensor::cat(&[a.cos()?, a.sin()?], 1)?;
        Ok(self.t_mlp.1.forward(&self.t_mlp.0.forward(&e)?.silu()?)?)
    }

    /// eps for `x` `[N, T, C]` at original step index `t` `[N]` (f32) given conditions `z`
    /// `[N, 1, token]`.
    pub fn forward(&self, x: &Tensor, t: &Tensor, z: &Tensor) -> Result<Tensor> {
        let horizon = x.dim(1)?;
        let c = self.z_embedder.forward(z)?.broadcast_add(&self.timestep_embedding(t)?.unsqueeze(1)?)?;
        let mut h = Tensor::cat(&[c, self.x_embedder.forward(x)?], 1)?.broadcast_add(&self.positions)?;
        for block in &self.blocks {
            h = block.forward(&h, &self.norm)?;
        }
        Ok(self.final_linear.forward(&self.norm.forward(&h)?)?.narrow(1, 1, horizon)?)
    }

    /// eps at original step `t` for a batch; with `scales` `[B, 1, 1]` classifier-free guidance
    /// `eps_u + s (eps_c − eps_u)`, both halves seeing the same `x`.
    pub fn guided_eps(&self, x: &Tensor, t: usize, cond: &Tensor, scales: Option<&Tensor>) -> Result<Tensor> {
        let b = x.dim(0)?;
        let Some(scales) = scales else {
            return self.forward(x, &Tensor::full(t as f32, b, self.device())?, cond);
        };
        let unc = self.uncondition.as_ref().ok_or_else(|| Error::InvalidInput {
            field: "guidance".into(),
            message: "this action model has no unconditional vector: guidance must be <= 1".into(),
        })?;
        let unc = unc.unsqueeze(0)?.broadcast_as((b, 1, self.cfg.token_size))?.contiguous()?;
        let out = self.forward(&Tensor::cat(&[x, x], 0)?, &Tensor::full(t as f32, 2 * b, self.device())?, &Tensor::cat(&[cond, &unc], 0)?)?;
        let (e_c, e_u) = (out.narrow(0, 0, b)?, out.narrow(0, b, b)?);
        Ok((&e_u + (e_c - &e_u)?.broadcast_mul(scales)?)?)
    }

    /// Runs `plan` from `noise` `[B, T, C]`. `step_noise` is drawn once per step (DDPM adds it;
    /// DDIM ignores it, so the caller's stream stays aligned either way).
    pub fn sample(
        &self,
        plan: &SamplingPlan,
        cond: &Tensor,
        noise: Tensor,
        scales: Option<&Tensor>,
        step_noise: &mut dyn FnMut() -> Result<Tensor>,
    ) -> Result<Tensor> {
        let mut x = noise;
        for k in (0..plan.len()).rev() {
            let eps = self.guided_eps(&x, plan.timestep_map[k], cond, scales)?;
            let z = step_noise()?;
            x = match plan.kind {
                SamplerKind::Ddim => plan.ddim_step(k, &x, &eps)?,
                SamplerKind::Ddpm => plan.ddpm_step(k, &x, &eps, &z)?,
            };
        }
        Ok(x)
    }
}

/// Which reverse process to run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Deterministic DDIM (eta 0), upstream's `ddimN` respacing; SimplerEnv's choice.
    #[default]
    Ddim,
    /// Ancestral DDPM with the fixed-small variance; `steps` respaces it (upstream: all 100).
    Ddpm,
}

/// Sampler, step count and guidance scale; per request, defaults DDIM / 10 / 1.5.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplingConfig {
    pub sampler: SamplerKind,
    pub steps: usize,
    /// Classifier-free guidance scale; on only when > 1 (upstream's rule).
    pub guidance: f32,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self { sampler: SamplerKind::Ddim, steps: 10, guidance: 1.5 }
    }
}

impl SamplingConfig {
    pub fn uses_guidance(&self) -> bool {
        self.guidance > 1.0
    }

    pub fn validate(&self) -> Result<()> {
        if !self.guidance.is_finite() || self.guidance < 0.0 {
            return Err(Error::InvalidInput { field: "guidance".into(), message: format!("must be finite and >= 0, got {}", self.guidance) });
        }
        if self.steps == 0 {
            return Err(Error::InvalidInput { field: "steps".into(), message: "must be at least 1".into() });
        }
        Ok(())
    }
}

/// `squaredcos_cap_v2`: ᾱ(s) = cos²(((s + 0.008)/1.008)·π/2), β_i = min(1 − ᾱ((i+1)/n)/ᾱ(i/n), 0.999).
pub fn cosine_betas(n: usize) -> Vec<f64> {
    let f = |s: f64| ((s + 0.008) / 1.008 * std::f64::consts::PI / 2.0).cos().powi(2);
    (0..n).map(|i| (1.0 - f((i + 1) as f64 / n as f64) / f(i as f64 / n as f64)).min(0.999)).collect()
}

fn steps_error(n: usize, steps: usize, why: &str) -> Error {
    Error::InvalidInput { field: "steps".into(), message: format!("{steps} steps over a {n}-step schedule: {why}") }
}

/// Upstream's `ddimN`: the first integer stride whose `range(0, n, stride)` has `steps` entries.
pub fn ddim_timesteps(n: usize, steps: usize) -> Result<Vec<usize>> {
    if steps == 1 {
        return if DDIM_SINGLE_STEP < n { Ok(vec![DDIM_SINGLE_STEP]) } else { Err(steps_error(n, steps, "upstream's single DDIM step is 50")) };
    }
    (1..n)
        .find(|stride| n.div_ceil(*stride) == steps)
        .map(|stride| (0..n).step_by(stride).collect())
        .ok_or_else(|| steps_error(n, steps, "no integer stride gives exactly that many"))
}

/// Upstream's section-count respacing with one section: `round(k (n−1)/(steps−1))`, the
/// fraction accumulated step by step and rounded half to even as Python does.
pub fn section_timesteps(n: usize, steps: usize) -> Result<Vec<usize>> {
    if steps == 0 || steps > n {
        return Err(steps_error(n, steps, "needs 1 ..= the schedule length"));
    }
    let frac = if steps <= 1 { 1.0 } else { (n - 1) as f64 / (steps - 1) as f64 };
    let mut cur = 0.0f64;
    let mut kept = BTreeSet::new();
    for _ in 0..steps {
        kept.insert(cur.round_ties_even() as usize);
        cur += frac;
    }
    Ok(kept.into_iter().collect())
}

/// A respaced chain's float64 tables (upstream's `SpacedDiffusion` over `GaussianDiffusion`).
#[derive(Clone, Debug)]
pub struct SamplingPlan {
    pub kind: SamplerKind,
    /// Original step index of each kept step (what the DiT sees).
    pub timestep_map: Vec<usize>,
    sqrt_recip: Vec<f64>,
    sqrt_recipm1: Vec<f64>,
    alphas_cumprod_prev: Vec<f64>,
    coef1: Vec<f64>,
    coef2: Vec<f64>,
    log_variance: Vec<f64>,
}

impl SamplingPlan {
    /// The plan for `sampling` over a `diffusion_steps`-long cosine schedule.
    pub fn new(diffusion_steps: usize, sampling: &SamplingConfig) -> Result<Self> {
        sampling.validate()?;
        let keep = match sampling.sampler {
            SamplerKind::Ddim => ddim_timesteps(diffusion_steps, sampling.steps)?,
            SamplerKind::Ddpm => section_timesteps(diffusion_steps, sampling.steps)?,
        };
        Ok(Self::respaced(&cosine_betas(diffusion_steps), &keep, sampling.sampler))
    }

    /// Betas recomputed from the kept cumulative alphas, then the usual tables.
    fn respaced(base_betas: &[f64], keep: &[usize], kind: SamplerKind) -> Self {
        let mut ac_base = 1.0f64;
        let (mut last, mut betas, mut map) = (1.0f64, Vec::new(), Vec::new());
        for (i, b) in base_betas.iter().enumerate() {
            ac_base *= 1.0 - b;
            if keep.contains(&i) {
                betas.push(1.0 - ac_base / last);
                last = ac_base;
                map.push(i);
            }
        }
        let ac: Vec<f64> = betas
            .iter()
            .scan(1.0f64, |p, b| {
                *p *= 1.0 - b;
                Some(*p)
            })
            .collect();
        let prev: Vec<f64> = std::iter::once(1.0).chain(ac.iter().copied()).take(ac.len()).collect();
        let var: Vec<f64> = (0..ac.len()).map(|k| betas[k] * (1.0 - prev[k]) / (1.0 - ac[k])).collect();
        // The first posterior variance is 0; upstream clips its log to the second one's.
        let log_variance = (0..ac.len()).map(|k| var.get(if k == 0 { 1 } else { k }).copied().unwrap_or(var[0]).ln()).collect();
        Self {
            kind,
            timestep_map: map,
            sqrt_recip: ac.iter().map(|a| (1.0 / a).sqrt()).collect(),
            sqrt_recipm1: ac.iter().map(|a| (1.0 / a - 1.0).sqrt()).collect(),
            coef1: (0..ac.len()).map(|k| betas[k] * prev[k].sqrt() / (1.0 - ac[k])).collect(),
            coef2: (0..ac.len()).map(|k| (1.0 - prev[k]) * (1.0 - betas[k]).sqrt() / (1.0 - ac[k])).collect(),
            alphas_cumprod_prev: prev,
            log_variance,
        }
    }

    /// Kept steps.
    pub fn len(&self) -> usize {
        self.timestep_map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.timestep_map.is_empty()
    }

    /// x0 = √(1/ᾱ)·x − √(1/ᾱ − 1)·eps.
    fn x0(&self, k: usize, x: &Tensor, eps: &Tensor) -> Result<Tensor> {
        Ok(((x * f32c(self.sqrt_recip[k]))? - (eps * f32c(self.sqrt_recipm1[k]))?)?)
    }

    /// DDIM with eta 0: eps re-derived from x0, then √ᾱ_prev·x0 + √(1 − ᾱ_prev)·eps'.
    fn ddim_step(&self, k: usize, x: &Tensor, eps: &Tensor) -> Result<Tensor> {
        let x0 = self.x0(k, x, eps)?;
        let divisor = Tensor::new(self.sqrt_recipm1[k] as f32, x.device())?;
        let eps2 = ((x * f32c(self.sqrt_recip[k]))? - &x0)?.broadcast_div(&divisor)?;
        let abp = self.alphas_cumprod_prev[k] as f32;
        Ok(((x0 * abp.sqrt() as f64)? + (eps2 * (1.0f32 - abp).sqrt() as f64)?)?)
    }

    /// DDPM: posterior mean plus exp(½ log σ²)·z, no noise on the last step.
    fn ddpm_step(&self, k: usize, x: &Tensor, eps: &Tensor, z: &Tensor) -> Result<Tensor> {
        let x0 = self.x0(k, x, eps)?;
        let mean = ((x0 * f32c(self.coef1[k]))? + (x * f32c(self.coef2[k]))?)?;
        if k == 0 {
            return Ok(mean);
        }
        let std = (0.5f32 * self.log_variance[k] as f32).exp();
        Ok((mean + (z * std as f64)?)?)
    }
}

/// A float64 table entry rounded to the f32 upstream multiplies with (handed to candle as f64,
/// which converts it back exactly).
fn f32c(v: f64) -> f64 {
    v as f32 as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn respacing_matches_upstreams_rules() {
        assert_eq!(ddim_timesteps(100, 10).unwrap(), (0..100).step_by(10).collect::<Vec<_>>());
        assert_eq!(ddim_timesteps(100, 5).unwrap(), (0..100).step_by(20).collect::<Vec<_>>());
        // 7 steps: stride 15 is the first with ceil(100 / s) == 7.
        assert_eq!(ddim_timesteps(100, 7).unwrap(), vec![0, 15, 30, 45, 60, 75, 90]);
        assert_eq!(ddim_timesteps(100, 1).unwrap(), vec![50]);
        assert!(ddim_timesteps(100, 60).is_err());
        assert_eq!(section_timesteps(100, 100).unwrap(), (0..100).collect::<Vec<_>>());
        assert!(section_timesteps(100, 101).is_err());
    }

    #[test]
    fn full_chain_tables_are_the_plain_schedule() {
        let betas = cosine_betas(100);
        assert!(betas.iter().all(|b| *b > 0.0 && *b <= 0.999));
        let plan = SamplingPlan::new(100, &SamplingConfig { sampler: SamplerKind::Ddpm, steps: 100, guidance: 1.0 }).unwrap();
        let ac: Vec<f64> = betas
            .iter()
            .scan(1.0, |p, b| {
                *p *= 1.0 - b;
                Some(*p)
            })
            .collect();
        for k in [0, 37, 99] {
            assert!((plan.sqrt_recip[k] - (1.0 / ac[k]).sqrt()).abs() < 1e-12);
        }
        assert_eq!(plan.alphas_cumprod_prev[0], 1.0);
    }
}
