//! SigLIP on Hugging Face's `SiglipVisionModel` tensor names (`embeddings.patch_embedding`,
//! `encoder.layers.N.self_attn.{q,k,v,out}_proj`, `layer_norm1/2`, `mlp.fc1/fc2`), as LLaVA's
//! tower stores it. Loads only the stored encoder layers and returns the last one's output
//! without `post_layernorm` (LLaVA deletes the last layer and reads `hidden_states[-1]`).

use crate::nn::Linear;
use candle_core::{Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, LayerNorm, VarBuilder};
use serde::Deserialize;

use crate::checkpoint::{get_checked, missing_layer};
use crate::nn::{layer_norm, linear};
use crate::{Error, Result};

/// HF `SiglipVisionConfig` fields (others, e.g. `vision_use_head`, are ignored).
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct SiglipVisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub patch_size: usize,
    pub image_size: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "default_act")]
    pub hidden_act: String,
}

fn default_eps() -> f64 {
    1e-6
}
fn default_act() -> String {
    "gelu_pytorch_tanh".into()
}

impl SiglipVisionConfig {
    /// Sizes of the official tower ids.
    pub fn from_id(id: &str) -> Result<Self> {
        match id {
            "google/siglip-so400m-patch14-384" => Ok(Self {
                hidden_size: 1152,
                intermediate_size: 4304,
                num_hidden_layers: 27,
                num_attention_heads: 16,
                patch_size: 14,
                image_size: 384,
                layer_norm_eps: 1e-6,
                hidden_act: "gelu_pytorch_tanh".into(),
            }),
            other => Err(Error::Config(format!("unknown vision tower `{other}` (add mm_vision_tower_config)"))),
        }
    }

    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self) -> Result<()> {
        let (d, h, p) = (self.hidden_size, self.num_attention_heads, self.patch_size);
        // The patch conv floors (384 / 14 → 27), so the image size need not divide.
        if h == 0 || d % h != 0 || p == 0 || self.image_size < p {
            return Err(Error::Config(format!("siglip: hidden {d} must divide by heads {h}; patch {p} must fit image {}", self.image_size)));
        }
        gelu_tanh(&self.hidden_act).map(|_| ())
    }

    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// `true` for the tanh approximation, `false` for exact erf GELU.
fn gelu_tanh(act: &str) -> Result<bool> {
    match act {
        "gelu_pytorch_tanh" | "gelu_new" | "gelu_fast" => Ok(true),
        "gelu" => Ok(false),
        other => Err(Error::Config(format!("siglip hidden_act `{other}` is not supported"))),
    }
}

#[derive(Clone, Debug)]
struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    fn new(d: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: linear(d, d, vb.pp("q_proj"))?,
            k: linear(d, d, vb.pp("k_proj"))?,
            v: linear(d, d, vb.pp("v_proj"))?,
            out: linear(d, d, vb.pp("out_proj"))?,
            heads,
        })
    }

    fn split(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        Ok(x.reshape((b, n, self.heads, d / self.heads))?.transpose(1, 2)?.contiguous()?)
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let (q, k, v) = (self.split(&self.q.forward(x)?)?, self.split(&self.k.forward(x)?)?, self.split(&self.v.forward(x)?)?);
        let scale = ((d / self.heads) as f64).powf(-0.5);
        // Softmax in f32, as HF's eager attention does; the products in the weights' dtype.
        let o = crate::nn::attention_in(&q, &k, &v, scale, None, true, self.q.dtype())?.transpose(1, 2)?.reshape((b, n, d))?;
        Ok(self.out.forward(&o)?)
    }
}

#[derive(Clone, Debug)]
struct EncoderLayer {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    tanh: bool,
}

impl EncoderLayer {
    fn new(cfg: &SiglipVisionConfig, vb: VarBuilder) -> Result<Self> {
        let (d, i, eps) = (cfg.hidden_size, cfg.intermediate_size, cfg.layer_norm_eps);
        Ok(Self {
            norm1: layer_norm(d, eps, vb.pp("layer_norm1"))?,
            attn: Attention::new(d, cfg.num_attention_heads, vb.pp("self_attn"))?,
            norm2: layer_norm(d, eps, vb.pp("layer_norm2"))?,
            fc1: linear(d, i, vb.pp("mlp.fc1"))?,
            fc2: linear(i, d, vb.pp("mlp.fc2"))?,
            tanh: gelu_tanh(&cfg.hidden_act)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.norm1.forward(x)?)?)?;
        let h = self.fc1.forward(&self.norm2.forward(&x)?)?;
        let h = if self.tanh { h.gelu()? } else { crate::nn::fused::gelu_erf(&h)? };
        Ok((&x + self.fc2.forward(&h)?)?)
    }
}

/// The SigLIP encoder truncated to the layers a checkpoint stores.
#[derive(Clone, Debug)]
pub struct SiglipHf {
    cfg: SiglipVisionConfig,
    patch: Conv2d,
    pos: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: Option<LayerNorm>,
}

impl SiglipHf {
    /// All configured layers and `post_layernorm`: HF's `last_hidden_state`.
    pub fn with_post_layernorm(cfg: &SiglipVisionConfig, vb: VarBuilder) -> Result<Self> {
        let mut tower = Self::new(cfg, cfg.num_hidden_layers, vb.clone())?;
        tower.post_layernorm = Some(layer_norm(cfg.hidden_size, cfg.layer_norm_eps, vb.pp("post_layernorm"))?);
        Ok(tower)
    }

    /// Loads `num_layers` encoder layers under `vb` (at `vision_model`).
    pub fn new(cfg: &SiglipVisionConfig, num_layers: usize, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        if num_layers == 0 || num_layers > cfg.num_hidden_layers {
            return Err(Error::Config(format!("siglip: {num_layers} layers outside 1..={}", cfg.num_hidden_layers)));
        }
        let (d, p) = (cfg.hidden_size, cfg.patch_size);
        let e = vb.pp("embeddings");
        let pe = e.pp("patch_embedding");
        let conv_cfg = Conv2dConfig { stride: p, ..Default::default() };
        let patch = Conv2d::new(get_checked(&pe, &[d, 3, p, p], "weight")?, Some(get_checked(&pe, &[d], "bias")?), conv_cfg);
        let pos = get_checked(&e.pp("position_embedding"), &[cfg.num_patches(), d], "weight")?;
        let list = vb.pp("encoder.layers");
        let layers = (0..num_layers)
            .map(|i| EncoderLayer::new(cfg, list.pp(i)).map_err(|e| missing_layer(e, &list, i, cfg.num_hidden_layers)))
            .collect::<Result<_>>()?;
        Ok(Self { cfg: cfg.clone(), patch, pos, layers, post_layernorm: None })
    }

    pub fn config(&self) -> &SiglipVisionConfig {
        &self.cfg
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// What an HF checkpoint of this tower at `prefix` (its `vision_model`) may hold that the
    /// model never reads (strict weights): the layers after the loaded ones and
    /// `post_layernorm` when not loaded (LLaVA reads the second-to-last layer's output), and
    /// the MAP pooling `head` (`vision_use_head`), whose pooled vector neither LLaVA nor
    /// PaliGemma uses.
    pub fn never_read(&self, prefix: &str) -> Vec<String> {
        let later = (self.layers.len()..self.cfg.num_hidden_layers).map(|i| format!("{prefix}.encoder.layers.{i}.*"));
        let norm = self.post_layernorm.is_none().then(|| format!("{prefix}.post_layernorm.*"));
        later.chain(norm).chain([format!("{prefix}.head.*")]).collect()
    }

    /// `[B, 3, S, S]` → the last loaded layer's output `[B, num_patches, hidden]` (post-normed
    /// when built with `with_post_layernorm`).
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let s = self.cfg.image_size;
        if pixels.dims().len() != 4 || pixels.dims()[1..] != [3, s, s] {
            return Err(Error::InvalidInput { field: "pixels".into(), message: format!("expected [B, 3, {s}, {s}], found {:?}", pixels.dims()) });
        }
        let x = self.patch.forward(&pixels.to_dtype(self.pos.dtype())?)?;
        let mut x = x.flatten_from(2)?.transpose(1, 2)?.broadcast_add(&self.pos)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        match &self.post_layernorm {
            Some(norm) => Ok(norm.forward(&x)?),
            None => Ok(x),
        }
    }
}
