//! One generic decoder for Llama-2, Qwen2 and Gemma (chosen by `config.json`), over input
//! embeddings, with every mask kind, a KV cache, and the UaOR adapter on every layer (its
//! lens, controller consultation and blend live in `uaor.rs`). With UaOR idle the loop is the
//! plain forward: no projection, no copy.

mod config;
mod layers;
mod mask;
mod uaor;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use std::sync::Arc;

use crate::checkpoint::missing_layer;
use crate::nn::{get_matrix, Embedding, Head};
use ::uaor::Site;

pub use self::uaor::{Uaor, UaorSample};
pub use config::{Activation, Arch, DecoderConfig};
pub use layers::{Attention, DecoderLayer, Mlp, RmsNorm, Rotary};
pub use mask::{pad_batch, AttentionMask, KvCache, MaskKind};

use self::uaor::HeadSource;

use crate::{Error, Result};

/// Where the LM head's weights come from.
pub enum LmHead {
    /// Shares `embed_tokens.weight` (Qwen2-0.5B, Gemma).
    Tied,
    /// Its own `weight` under this builder (e.g. `language_model.lm_head`).
    Separate(VarBuilder<'static>),
    /// No head (e.g. π0's action expert); UaOR cannot measure entropy on such a decoder.
    Absent,
}

/// One forward's inputs. Build with [`DecoderInput::new`] and the `with_*` methods.
pub struct DecoderInput<'a> {
    pub embeds: &'a Tensor,
    pub mask: &'a AttentionMask,
    /// Per-sample position ids; default `past .. past + S`.
    pub positions: Option<Vec<Vec<u32>>>,
    pub cache: Option<&'a mut KvCache>,
    /// Keys/values every layer attends to before its own, never written (π0's action expert
    /// reads the VLM prefix this way in every denoising step).
    pub prefix: Option<&'a KvCache>,
    pub uaor: Option<Uaor<'a>>,
    /// Keep every layer's output (the residual stream, before the final norm).
    pub collect_layers: bool,
}

impl<'a> DecoderInput<'a> {
    pub fn new(embeds: &'a Tensor, mask: &'a AttentionMask) -> Self {
        Self { embeds, mask, positions: None, cache: None, prefix: None, uaor: None, collect_layers: false }
    }
    pub fn with_positions(mut self, positions: Vec<Vec<u32>>) -> Self {
        self.positions = Some(positions);
        self
    }
    pub fn with_cache(mut self, cache: &'a mut KvCache) -> Self {
        self.cache = Some(cache);
        self
    }
    /// Attend to `prefix` (read-only) ahead of this forward's own keys; excludes `with_cache`.
    pub fn with_prefix(mut self, prefix: &'a KvCache) -> Self {
        self.prefix = Some(prefix);
        self
    }
    pub fn with_uaor(mut self, uaor: Uaor<'a>) -> Self {
        self.uaor = Some(uaor);
        self
    }
    pub fn collecting_layers(mut self) -> Self {
        self.collect_layers = true;
        self
    }
}

pub struct DecoderOutput {
    /// Last layer's output after the final norm, `[B, S, d]`.
    pub hidden: Tensor,
    /// Each layer's output before the final norm (only when collected).
    pub layers: Vec<Tensor>,
}

/// Everything one layer's forward needs besides its input.
struct LayerCtx {
    rope: (Tensor, Tensor),
    mask: Option<Tensor>,
    /// Per sample: indices of real rows (None = all real), for UaOR's magnitude match.
    real_rows: Vec<Option<Tensor>>,
}

#[derive(Clone, Debug)]
pub struct Decoder {
    cfg: DecoderConfig,
    embed_tokens: Option<Embedding>,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Option<Arc<Head>>,
    /// Where the head was read, to read it again in another dtype for a lens copy (a packed
    /// head keeps no plain weight to convert).
    head_source: Option<HeadSource>,
    /// An opt-in lower-precision copy of the LM head for the logit lens only (the lens is
    /// bound by reading the head once per layer); `None` = the head itself.
    lens_head: Option<Arc<Head>>,
    rotary: Rotary,
    dtype: DType,
    device: Device,
}

impl Decoder {
    /// Loads from `vb` at the model root (`embed_tokens`, `layers.N`, `norm`).
    pub fn new(cfg: &DecoderConfig, vb: VarBuilder<'static>, lm_head: LmHead) -> Result<Self> {
        cfg.validate()?;
        let (d, v) = (cfg.hidden_size, cfg.vocab_size);
        let tied = matches!(lm_head, LmHead::Tied);
        let needs_embed = tied || vb.contains_tensor("embed_tokens.weight");
        // A separate head first: packing it needs the plain copy beside the packed one for a
        // moment, which then stays below the peak of the loaded model.
        let separate = match &lm_head {
            LmHead::Separate(h) => Some(Arc::new(Head::new(get_matrix(h, &[v, d], "weight")?)?)),
            _ => None,
        };
        let head_source = match &lm_head {
            LmHead::Separate(h) => Some(HeadSource(h.clone())),
            LmHead::Tied => Some(HeadSource(vb.pp("embed_tokens"))),
            LmHead::Absent => None,
        };
        let embed_tokens = match needs_embed {
            true => {
                let weight = get_matrix(&vb.pp("embed_tokens"), &[v, d], "weight")?;
                // A matrix in another dtype than the activations' is looked up in panels too.
                let panels = tied || weight.dtype() != vb.dtype();
                Some(if panels { Embedding::tied_as(weight, vb.dtype())? } else { Embedding::new(weight)? })
            }
            false => None,
        };
        let (list, n) = (vb.pp("layers"), cfg.num_hidden_layers);
        let layers = (0..n).map(|i| DecoderLayer::new(cfg, list.pp(i)).map_err(|e| missing_layer(e, &list, i, n))).collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(d, cfg.rms_norm_eps, cfg.arch()?, vb.pp("norm"))?;
        let lm_head = match lm_head {
            LmHead::Tied => embed_tokens.as_ref().map(|e| Arc::new(e.head())),
            LmHead::Separate(_) => separate,
            LmHead::Absent => None,
        };
        Ok(Self {
            cfg: cfg.clone(),
            embed_tokens,
            layers,
            norm,
            lm_head,
            head_source,
            lens_head: None,
            rotary: Rotary::new(cfg.head_dim(), cfg.rope_theta()),
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    /// Loads an HF `*ForCausalLM` layout: `model.*` plus `lm_head.weight` unless tied.
    pub fn load_causal_lm(cfg: &DecoderConfig, vb: VarBuilder<'static>) -> Result<Self> {
        let head = if cfg.tied_embeddings()? { LmHead::Tied } else { LmHead::Separate(vb.pp("lm_head")) };
        Self::new(cfg, vb.pp("model"), head)
    }

    /// Loads an HF causal-LM directory (`config.json` + `model.safetensors` or shards).
    pub fn from_hf_dir(dir: &std::path::Path, dtype: DType, device: &Device) -> Result<Self> {
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        let cfg = DecoderConfig::from_json(&text)?;
        let vb = crate::checkpoint::Weights::open(dir)?.var_builder(dtype, device)?;
        Self::load_causal_lm(&cfg, vb)
    }

    /// What an HF checkpoint of a decoder at `prefix` (its `model`) may hold that loading never
    /// reads (strict weights): transformers before 4.31 saved each layer's rotary `inv_freq`
    /// buffer, which the decoder recomputes from `rope_theta`.
    pub fn never_read(prefix: &str) -> Vec<String> {
        vec![format!("{prefix}.layers.*.self_attn.rotary_emb.inv_freq")]
    }

    pub fn config(&self) -> &DecoderConfig {
        &self.cfg
    }
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Token embeddings as the layers take them (Gemma: times √d, rounded to the dtype).
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let embed = self.embed_tokens.as_ref().ok_or_else(|| Error::Config("this decoder has no embed_tokens".into()))?;
        let x = embed.forward(ids)?;
        match self.cfg.arch()? {
            Arch::Gemma => {
                let scale = Tensor::new((self.cfg.hidden_size as f32).sqrt(), &self.device)?.to_dtype(self.dtype)?;
                Ok(x.broadcast_mul(&scale)?)
            }
            _ => Ok(x),
        }
    }

    pub fn final_norm(&self, x: &Tensor) -> Result<Tensor> {
        self.norm.forward(x)
    }

    /// Logits of already-normed hidden states.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let head = self.lm_head.as_ref().ok_or_else(|| Error::Config("this decoder has no lm_head".into()))?;
        Ok(head.forward(hidden)?)
    }

    pub fn forward(&self, mut input: DecoderInput) -> Result<DecoderOutput> {
        let (b, s, _) = input.embeds.dims3()?;
        if input.cache.is_some() && input.prefix.is_some() {
            return Err(Error::Config("a forward takes either a KV cache or a read-only prefix, not both".into()));
        }
        if let Some(p) = input.prefix {
            if p.num_layers() != self.layers.len() {
                return Err(Error::Config(format!("prefix cache has {} layers, this decoder {}", p.num_layers(), self.layers.len())));
            }
        }
        let past = match (&input.cache, input.prefix) {
            (Some(c), _) => c.seq_len(),
            (None, Some(p)) => p.seq_len(),
            (None, None) => 0,
        };
        let positions = match input.positions.take() {
            Some(p) => p,
            None => vec![(past as u32..(past + s) as u32).collect(); b],
        };
        let active = input.uaor.as_ref().is_some_and(|u| !u.controller.is_idle());
        let real_rows = if active { (0..b).map(|i| input.mask.real_rows(i, past, s, &self.device)).collect::<Result<_>>()? } else { Vec::new() };
        let ctx =
            LayerCtx { rope: self.rotary.tables(&positions, self.dtype, &self.device)?, mask: input.mask.to_tensor(b, past, s, &self.device)?, real_rows };
        let mut uaor = if active { input.uaor.take() } else { None };
        let mut x = input.embeds.clone();
        let mut collected = Vec::new();
        for l in 0..self.layers.len() {
            let past_kv = match input.prefix {
                Some(p) => p.get(l).cloned(),
                None => input.cache.as_ref().and_then(|c| c.get(l)).cloned(),
            };
            let (out, kv) = self.layer_step(l, &x, past_kv.as_ref(), &ctx, uaor.as_mut())?;
            if let Some(cache) = input.cache.as_mut() {
                cache.set(l, kv)?;
            }
            if input.collect_layers {
                collected.push(out.clone());
            }
            x = out;
        }
        Ok(DecoderOutput { hidden: self.norm.forward(&x)?, layers: collected })
    }

    /// Layer `l` with its UaOR consultation: measure, decide, and recompute the layer when
    /// a `current_*` decision marks it.
    fn layer_step(&self, l: usize, x: &Tensor, past: Option<&(Tensor, Tensor)>, ctx: &LayerCtx, uaor: Option<&mut Uaor>) -> Result<(Tensor, (Tensor, Tensor))> {
        let (out, kv) = self.layer_forward(l, x, past, ctx, uaor.as_deref())?;
        let recomputed = match uaor {
            Some(u) => self.consult(l, x, &out, past, ctx, u)?,
            None => None,
        };
        Ok((recomputed.unwrap_or(out), kv))
    }

    fn layer_forward(&self, l: usize, x: &Tensor, past: Option<&(Tensor, Tensor)>, ctx: &LayerCtx, uaor: Option<&Uaor>) -> Result<(Tensor, (Tensor, Tensor))> {
        let layer = &self.layers[l];
        let h = layer.input_layernorm.forward(x)?;
        let (k, v) = layer.self_attn.keys_values(&h, &ctx.rope)?;
        let kv = match past {
            Some((pk, pv)) => (Tensor::cat(&[pk, &k], 2)?, Tensor::cat(&[pv, &v], 2)?),
            None => (k, v),
        };
        let attn = layer.self_attn.attend(&h, &ctx.rope, &kv, ctx.mask.as_ref())?;
        let attn = self.inject(l, Site::Attention, &h, attn, ctx, uaor)?;
        let x = (x + attn)?;
        let h = layer.post_attention_layernorm.forward(&x)?;
        let f = layer.mlp.forward(&h)?;
        let f = self.inject(l, Site::Ffn, &h, f, ctx, uaor)?;
        Ok(((x + f)?, kv))
    }
}
