//! Real-time chunking (RTC; Black, Galliker & Levine 2025) for π0's flow-matching head, in
//! π0's own time convention: `x_τ = τ·noise + (1−τ)·A`, τ from 1 to 0, `x ← x + dt·v`,
//! `dt = −1/steps`. At each step
//!   `Â = x_τ − τ·v(x_τ)`, `e = W ⊙ (A_prev − Â)`, `c = (∂Â/∂x_τ)ᵀ e`,
//!   `v' = v − w·c`, `w = min(β, τ/(1−τ) · (τ² + (1−τ)²)/τ²)`.
//! The vector–Jacobian product runs through a plain-op copy of the action expert with
//! candle's autograd: the serving expert's kernels (panels, fused attention) keep no graph.

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::VarBuilder;

use crate::chunking::{prefix_weights, Schedule};
use crate::decoder::DecoderConfig;
use crate::heads::flow_matching::{euler, time_embedding, FlowMatchingConfig};
use crate::{Error, Result};

/// Masked attention logits get this added (openpi's value).
const MASKED: f64 = -2.3819763e38;

/// What one request's chunk is guided toward.
#[derive(Clone, Debug, PartialEq)]
pub struct RtcGuide {
    /// `A_prev`, normalized, `[n, action_dim]` row-major (`n` ≤ horizon rows: the committed
    /// actions from the observation's step on).
    pub target: Vec<f32>,
    pub rows: usize,
    /// Columns that carry actions (the robot's dims); the padding columns get no weight.
    pub dims: usize,
    /// d: steps frozen (weight 1).
    pub delay: usize,
    pub schedule: Schedule,
    /// s: where W reaches 0; cut to `rows`.
    pub execution_horizon: usize,
    /// β.
    pub max_guidance: f32,
}

impl RtcGuide {
    /// `W` as `[H, A]` (rows past the committed ones and padding columns 0) and `A_prev`
    /// padded to `[H, A]`.
    fn tensors(&self, h: usize, a: usize, dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
        let end = self.execution_horizon.min(self.rows);
        let w_rows = prefix_weights(self.schedule, self.delay, end, h);
        let mut w = vec![0f64; h * a];
        let mut target = vec![0f32; h * a];
        for i in 0..self.rows.min(h) {
            for j in 0..self.dims.min(a) {
                w[i * a + j] = w_rows[i];
                target[i * a + j] = self.target.get(i * self.dims + j).copied().unwrap_or(0.0);
            }
        }
        let w = Tensor::from_vec(w, (h, a), dev)?.to_dtype(dtype)?;
        Ok((w, Tensor::from_vec(target, (h, a), dev)?.to_dtype(dtype)?))
    }
}

/// The guidance weight at flow time τ: `min(β, τ/(1−τ) · (τ² + (1−τ)²)/τ²)` (β at τ = 1).
pub fn guidance_weight(tau: f64, beta: f64) -> f64 {
    if tau >= 1.0 || tau <= 0.0 {
        return beta;
    }
    let r = (tau * tau + (1.0 - tau) * (1.0 - tau)) / (tau * tau);
    (tau / (1.0 - tau) * r).min(beta)
}

/// One Linear as a plain weight `[out, in]` and bias.
struct Lin {
    w: Tensor,
    b: Option<Tensor>,
}

impl Lin {
    fn load(vb: &VarBuilder, inp: usize, out: usize, bias: bool, dtype: DType) -> Result<Self> {
        let w = vb.get((out, inp), "weight")?.to_dtype(dtype)?;
        let b = if bias { Some(vb.get(out, "bias")?.to_dtype(dtype)?) } else { None };
        Ok(Self { w, b })
    }

    /// `x [S, in] → [S, out]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.matmul(&self.w.t()?)?;
        Ok(match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }
}

/// Gemma's RMSNorm: `x · rsqrt(mean(x²) + eps) · (1 + w)`.
fn rms(x: &Tensor, one_plus_w: &Tensor, eps: f64) -> Result<Tensor> {
    let inv = (x.sqr()?.mean_keepdim(D::Minus1)? + eps)?.sqrt()?.recip()?;
    Ok(x.broadcast_mul(&inv)?.broadcast_mul(one_plus_w)?)
}

struct Layer {
    in_norm: Tensor,
    q: Lin,
    k: Lin,
    v: Lin,
    o: Lin,
    post_norm: Tensor,
    gate: Lin,
    up: Lin,
    down: Lin,
}

/// π0's action expert on plain candle ops, in `dtype` (f32 to serve, f64 for checks), so its
/// forward keeps candle's autograd graph.
pub struct PlainExpert {
    layers: Vec<Layer>,
    norm: Tensor,
    state_proj: Lin,
    action_in: Lin,
    time_in: Lin,
    time_out: Lin,
    action_out: Lin,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    eps: f64,
    inv_freq: Vec<f32>,
    width: usize,
    fm: FlowMatchingConfig,
    dtype: DType,
    device: Device,
}

/// The prefix one sample attends to: per layer its cached keys and values `[kv_heads, P, hd]`
/// (post-RoPE), and which prefix positions are real.
pub struct PlainPrefix {
    pub kv: Vec<(Tensor, Tensor)>,
    pub valid: Vec<bool>,
}

impl PlainExpert {
    /// Reads the expert (`expert_vb` at its `model`) and the action heads again as plain weights.
    pub fn load(cfg: &DecoderConfig, fm: FlowMatchingConfig, expert_vb: &VarBuilder, heads_vb: &VarBuilder, dtype: DType) -> Result<Self> {
        let (d, hd, i) = (cfg.hidden_size, cfg.head_dim(), cfg.intermediate_size);
        let (heads, kv_heads) = (cfg.num_attention_heads, cfg.num_kv_heads());
        let norm = |vb: VarBuilder| -> Result<Tensor> { Ok((vb.get(d, "weight")?.to_dtype(dtype)? + 1.0)?) };
        let layer = |l: usize| -> Result<Layer> {
            let vb = expert_vb.pp(format!("layers.{l}"));
            let (att, mlp) = (vb.pp("self_attn"), vb.pp("mlp"));
            Ok(Layer {
                in_norm: norm(vb.pp("input_layernorm"))?,
                q: Lin::load(&att.pp("q_proj"), d, heads * hd, false, dtype)?,
                k: Lin::load(&att.pp("k_proj"), d, kv_heads * hd, false, dtype)?,
                v: Lin::load(&att.pp("v_proj"), d, kv_heads * hd, false, dtype)?,
                o: Lin::load(&att.pp("o_proj"), heads * hd, d, false, dtype)?,
                post_norm: norm(vb.pp("post_attention_layernorm"))?,
                gate: Lin::load(&mlp.pp("gate_proj"), d, i, false, dtype)?,
                up: Lin::load(&mlp.pp("up_proj"), d, i, false, dtype)?,
                down: Lin::load(&mlp.pp("down_proj"), i, d, false, dtype)?,
            })
        };
        let a = fm.action_dim;
        Ok(Self {
            layers: (0..cfg.num_hidden_layers).map(layer).collect::<Result<_>>()?,
            norm: norm(expert_vb.pp("norm"))?,
            state_proj: Lin::load(&heads_vb.pp("state_proj"), a, d, true, dtype)?,
            action_in: Lin::load(&heads_vb.pp("action_in_proj"), a, d, true, dtype)?,
            time_in: Lin::load(&heads_vb.pp("action_time_mlp_in"), 2 * d, d, true, dtype)?,
            time_out: Lin::load(&heads_vb.pp("action_time_mlp_out"), d, d, true, dtype)?,
            action_out: Lin::load(&heads_vb.pp("action_out_proj"), d, a, true, dtype)?,
            heads,
            kv_heads,
            head_dim: hd,
            eps: cfg.rms_norm_eps,
            inv_freq: (0..hd).step_by(2).map(|k| (1.0 / cfg.rope_theta().powf(k as f64 / hd as f64)) as f32).collect(),
            width: d,
            fm,
            dtype,
            device: expert_vb.device().clone(),
        })
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The suffix `[1 + H, width]` for `state [A]`, `x [H, A]` at time `t`.
    fn embed_suffix(&self, state: &Tensor, x: &Tensor, t: f32) -> Result<Tensor> {
        let h = self.fm.horizon;
        let state_emb = self.state_proj.forward(&state.unsqueeze(0)?)?;
        let time = Tensor::from_vec(time_embedding(t, self.width), (1, self.width), &self.device)?.to_dtype(self.dtype)?;
        let fused = Tensor::cat(&[self.action_in.forward(x)?, time.broadcast_as((h, self.width))?], 1)?;
        let fused = self.time_out.forward(&self.time_in.forward(&fused)?.silu()?)?;
        Ok(Tensor::cat(&[state_emb, fused], 0)?)
    }

    /// `(cos, sin)` `[S, hd/2]` at the suffix positions (the real prefix count upwards).
    fn rope(&self, first: usize, s: usize) -> Result<(Tensor, Tensor)> {
        let angles: Vec<f32> = (0..s).flat_map(|p| self.inv_freq.iter().map(move |f| (first + p) as f32 * f)).collect();
        let shape = (s, self.inv_freq.len());
        let cos = Tensor::from_vec(angles.iter().map(|a| a.cos()).collect::<Vec<_>>(), shape, &self.device)?.to_dtype(self.dtype)?;
        let sin = Tensor::from_vec(angles.iter().map(|a| a.sin()).collect::<Vec<_>>(), shape, &self.device)?.to_dtype(self.dtype)?;
        Ok((cos, sin))
    }

    /// Additive mask `[S, P + S]`: real prefix keys; the state sees itself, actions all.
    fn mask(&self, valid: &[bool]) -> Result<Tensor> {
        let s = 1 + self.fm.horizon;
        let mut m = Vec::with_capacity(s * (valid.len() + s));
        for r in 0..s {
            m.extend(valid.iter().map(|&v| if v { 0.0 } else { MASKED }));
            m.extend((0..s).map(|c| if r == 0 && c > 0 { MASKED } else { 0.0 }));
        }
        Ok(Tensor::from_vec(m, (s, valid.len() + s), &self.device)?.to_dtype(self.dtype)?)
    }

    /// `[S, n·hd] → [1, n, S, hd]`.
    fn split(&self, x: &Tensor, n: usize) -> Result<Tensor> {
        Ok(x.reshape((x.dim(0)?, n, self.head_dim))?.transpose(0, 1)?.unsqueeze(0)?.contiguous()?)
    }

    fn attend(&self, l: &Layer, h: &Tensor, kv: &(Tensor, Tensor), rope: &(Tensor, Tensor), mask: &Tensor) -> Result<Tensor> {
        let s = h.dim(0)?;
        let q = candle_nn::rotary_emb::rope_slow(&self.split(&l.q.forward(h)?, self.heads)?, &rope.0, &rope.1)?;
        let k = candle_nn::rotary_emb::rope_slow(&self.split(&l.k.forward(h)?, self.kv_heads)?, &rope.0, &rope.1)?;
        let v = self.split(&l.v.forward(h)?, self.kv_heads)?;
        let keys = Tensor::cat(&[kv.0.unsqueeze(0)?.to_dtype(self.dtype)?, k], 2)?.squeeze(0)?;
        let values = Tensor::cat(&[kv.1.unsqueeze(0)?.to_dtype(self.dtype)?, v], 2)?.squeeze(0)?;
        // Grouped heads: query head j reads key head j / (heads / kv_heads).
        let g = self.heads / self.kv_heads;
        let q = q.squeeze(0)?.reshape((self.kv_heads, g * s, self.head_dim))?;
        let scores = (q.matmul(&keys.t()?)? * (1.0 / (self.head_dim as f64).sqrt()))?;
        let scores = scores.reshape((self.heads, s, keys.dim(1)?))?.broadcast_add(mask)?;
        let p = candle_nn::ops::softmax(&scores, D::Minus1)?.reshape((self.kv_heads, g * s, keys.dim(1)?))?;
        let out = p.matmul(&values)?.reshape((self.heads, s, self.head_dim))?.transpose(0, 1)?.reshape((s, self.heads * self.head_dim))?;
        l.o.forward(&out)
    }

    /// The velocity `[H, A]` at `(x [H, A], t)` for one sample.
    pub fn velocity(&self, prefix: &PlainPrefix, state: &Tensor, x: &Tensor, t: f32) -> Result<Tensor> {
        if prefix.kv.len() != self.layers.len() {
            return Err(Error::Config(format!("prefix has {} layers, the expert {}", prefix.kv.len(), self.layers.len())));
        }
        let mut y = self.embed_suffix(state, x, t)?;
        let rope = self.rope(prefix.valid.iter().filter(|&&v| v).count(), y.dim(0)?)?;
        let mask = self.mask(&prefix.valid)?;
        for (l, kv) in self.layers.iter().zip(&prefix.kv) {
            y = (&y + self.attend(l, &rms(&y, &l.in_norm, self.eps)?, kv, &rope, &mask)?)?;
            let h = rms(&y, &l.post_norm, self.eps)?;
            y = (&y + l.down.forward(&(l.gate.forward(&h)?.gelu()? * l.up.forward(&h)?)?)?)?;
        }
        let out = rms(&y, &self.norm, self.eps)?.narrow(0, 1, self.fm.horizon)?;
        self.action_out.forward(&out)
    }

    /// `(v, c)` at `(x, τ)`: the velocity and `c = (∂Â/∂x)ᵀ e`, `e = W ⊙ (A_prev − Â)`, by
    /// one forward and one backward.
    pub fn velocity_and_correction(&self, prefix: &PlainPrefix, state: &Tensor, x: &Tensor, tau: f32, w: &Tensor, target: &Tensor) -> Result<(Tensor, Tensor)> {
        let xv = Var::from_tensor(&x.to_dtype(self.dtype)?)?;
        let v = self.velocity(prefix, state, xv.as_tensor(), tau)?;
        let a_hat = (xv.as_tensor() - (&v * tau as f64)?)?;
        let e = (w * (target - a_hat.detach())?)?;
        let grads = (a_hat * e)?.sum_all()?.backward()?;
        let c = grads.get(xv.as_tensor()).cloned().ok_or_else(|| Error::Config("no gradient reached the noisy actions".into()))?;
        Ok((v.detach(), c))
    }

    /// Guided Euler integration of `noise [H, A]` for one sample (π0's step rule).
    pub fn sample_guided(&self, prefix: &PlainPrefix, state: &Tensor, noise: &Tensor, steps: usize, guide: &RtcGuide) -> Result<Tensor> {
        let (w, target) = guide.tensors(self.fm.horizon, self.fm.action_dim, self.dtype, &self.device)?;
        let state = state.to_dtype(self.dtype)?;
        euler(noise.to_dtype(self.dtype)?, steps, |x, t| {
            let (v, c) = self.velocity_and_correction(prefix, &state, x, t, &w, &target)?;
            Ok((v - (c * guidance_weight(t as f64, guide.max_guidance as f64))?)?)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn the_guidance_weight_is_capped_by_beta() {
        assert_eq!(guidance_weight(1.0, 5.0), 5.0);
        // τ = 0.5: 1 · (0.5 / 0.25) = 2.
        assert!((guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-12);
        assert_eq!(guidance_weight(0.1, 5.0), 5.0);
        assert!((guidance_weight(0.9, 100.0) - 9.0 * (0.81 + 0.01) / 0.81).abs() < 1e-9);
    }

    fn tiny() -> Result<(PlainExpert, PlainPrefix, Tensor)> {
        let cfg: DecoderConfig = serde_json::from_value(serde_json::json!({
            "model_type": "gemma", "vocab_size": 1, "hidden_size": 16, "intermediate_size": 24, "num_hidden_layers": 2,
            "num_attention_heads": 2, "num_key_value_heads": 1, "head_dim": 8, "rms_norm_eps": 1e-6, "hidden_activation": "gelu_pytorch_tanh"
        }))
        .map_err(|e| Error::Config(e.to_string()))?;
        let dev = Device::Cpu;
        let fm = FlowMatchingConfig { action_dim: 3, horizon: 4 };
        let mut rng = crate::rng::Rng::new(3);
        let mut t = HashMap::new();
        let mut put = |name: String, shape: &[usize], scale: f64| -> Result<()> {
            let n = shape.iter().product();
            let v: Vec<f64> = rng.normal(n, 0.0, 1.0).into_iter().map(|x| x as f64 * scale).collect();
            t.insert(name, Tensor::from_vec(v, shape, &dev)?);
            Ok(())
        };
        for l in 0..2 {
            let p = format!("expert.layers.{l}");
            for (n, s) in [("self_attn.q_proj", [16, 16]), ("self_attn.k_proj", [8, 16]), ("self_attn.v_proj", [8, 16]), ("self_attn.o_proj", [16, 16])] {
                put(format!("{p}.{n}.weight"), &s, 0.3)?;
            }
            for (n, s) in [("mlp.gate_proj", [24, 16]), ("mlp.up_proj", [24, 16]), ("mlp.down_proj", [16, 24])] {
                put(format!("{p}.{n}.weight"), &s, 0.3)?;
            }
            put(format!("{p}.input_layernorm.weight"), &[16], 0.1)?;
            put(format!("{p}.post_attention_layernorm.weight"), &[16], 0.1)?;
        }
        put("expert.norm.weight".into(), &[16], 0.1)?;
        for (n, i, o) in
            [("state_proj", 3, 16), ("action_in_proj", 3, 16), ("action_time_mlp_in", 32, 16), ("action_time_mlp_out", 16, 16), ("action_out_proj", 16, 3)]
        {
            put(format!("{n}.weight"), &[o, i], 0.3)?;
            put(format!("{n}.bias"), &[o], 0.1)?;
        }
        for l in 0..2 {
            put(format!("k{l}"), &[1, 5, 8], 1.0)?;
            put(format!("v{l}"), &[1, 5, 8], 1.0)?;
        }
        put("x".into(), &[4, 3], 1.0)?;
        let kv = (0..2).map(|l| (t[&format!("k{l}")].clone(), t[&format!("v{l}")].clone())).collect();
        let x = t["x"].clone();
        let vb = VarBuilder::from_tensors(t, DType::F64, &dev);
        let e = PlainExpert::load(&cfg, fm, &vb.pp("expert"), &vb, DType::F64)?;
        Ok((e, PlainPrefix { kv, valid: vec![true, true, false, true, true] }, x))
    }

    /// `c · δ` against the central difference of `e · Â` along a direction δ, in f64.
    #[test]
    fn the_vjp_matches_finite_differences() -> Result<()> {
        let (ex, prefix, x) = tiny()?;
        let dev = Device::Cpu;
        let state = Tensor::new(&[0.2f64, -0.1, 0.4], &dev)?;
        let guide = RtcGuide { target: vec![0.5; 6], rows: 2, dims: 2, delay: 1, schedule: Schedule::Exp, execution_horizon: 2, max_guidance: 5.0 };
        let (w, target) = guide.tensors(4, 3, DType::F64, &dev)?;
        let tau = 0.6f32;
        let (_, c) = ex.velocity_and_correction(&prefix, &state, &x, tau, &w, &target)?;
        let a_hat = |x: &Tensor| -> Result<Tensor> { Ok((x - (ex.velocity(&prefix, &state, x, tau)? * tau as f64)?)?) };
        let e = (&w * (&target - a_hat(&x)?)?)?;
        let mut rng = crate::rng::Rng::new(9);
        for _ in 0..3 {
            let delta = Tensor::from_vec(rng.normal(12, 0.0, 1.0).into_iter().map(f64::from).collect::<Vec<_>>(), (4, 3), &dev)?;
            let eps = 1e-5;
            let plus = (a_hat(&(&x + (&delta * eps)?)?)? * &e)?.sum_all()?.to_scalar::<f64>()?;
            let minus = (a_hat(&(&x - (&delta * eps)?)?)? * &e)?.sum_all()?.to_scalar::<f64>()?;
            let fd = (plus - minus) / (2.0 * eps);
            let vjp = (&c * &delta)?.sum_all()?.to_scalar::<f64>()?;
            // Measured: agreement to ~2e-7 relative in f64.
            assert!((fd - vjp).abs() <= 1e-5 * fd.abs().max(1.0), "fd {fd} vs vjp {vjp}");
        }
        Ok(())
    }

    #[test]
    fn guidance_pulls_the_frozen_steps_toward_the_target() -> Result<()> {
        let (ex, prefix, noise) = tiny()?;
        let state = Tensor::new(&[0.2f64, -0.1, 0.4], &Device::Cpu)?;
        let target = vec![0.7f32, -0.3, 0.1, 0.2];
        let guide = |beta| RtcGuide { target: target.clone(), rows: 2, dims: 2, delay: 2, schedule: Schedule::Exp, execution_horizon: 2, max_guidance: beta };
        let miss = |beta| -> Result<f64> {
            let x = ex.sample_guided(&prefix, &state, &noise, 10, &guide(beta))?.to_vec2::<f64>()?;
            Ok([(0, 0), (0, 1), (1, 0), (1, 1)].iter().zip(&target).map(|((i, j), t)| (x[*i][*j] - *t as f64).abs()).fold(0.0, f64::max))
        };
        let (free, guided) = (miss(0.0)?, miss(5.0)?);
        assert!(guided < 0.5 * free, "guided {guided} vs unguided {free}");
        Ok(())
    }
}
