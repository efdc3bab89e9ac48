//! The decoder's configuration, read from a Hugging Face `config.json` (Llama, Qwen2, Gemma).

use serde::Deserialize;

use crate::{Error, Result};

/// The three backbone families one generic decoder serves.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arch {
    Llama,
    Qwen2,
    Gemma,
}

/// MLP gate activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Silu,
    GeluTanh,
    GeluErf,
}

/// HF `LlamaConfig` / `Qwen2Config` / `GemmaConfig` fields the decoder uses; others are ignored.
#[derive(Clone, Debug, Deserialize)]
pub struct DecoderConfig {
    #[serde(default = "default_model_type")]
    pub model_type: String,
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    #[serde(default)]
    pub head_dim: Option<usize>,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    /// Older configs carry `rope_theta`; transformers 5 writes `rope_parameters.rope_theta`.
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub rope_parameters: Option<RopeParameters>,
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
    #[serde(default)]
    pub attention_bias: Option<bool>,
    #[serde(default)]
    pub hidden_act: Option<String>,
    #[serde(default)]
    pub hidden_activation: Option<String>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct RopeParameters {
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub rope_type: Option<String>,
}

fn default_model_type() -> String {
    "llama".into()
}
fn default_eps() -> f64 {
    1e-6
}

impl DecoderConfig {
    pub fn from_json(text: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| Error::Config(format!("decoder config: {e}")))
    }

    pub fn arch(&self) -> Result<Arch> {
        match self.model_type.as_str() {
            "llama" => Ok(Arch::Llama),
            "qwen2" => Ok(Arch::Qwen2),
            "gemma" => Ok(Arch::Gemma),
            other => Err(Error::Config(format!("model_type `{other}` is not a supported decoder (llama, qwen2, gemma)"))),
        }
    }

    /// RoPE base; 10000 (the Llama default) when the config names none.
    pub fn rope_theta(&self) -> f64 {
        self.rope_theta.or_else(|| self.rope_parameters.as_ref().and_then(|r| r.rope_theta)).unwrap_or(10_000.0)
    }

    pub fn head_dim(&self) -> usize {
        self.head_dim.unwrap_or(self.hidden_size / self.num_attention_heads)
    }

    pub fn num_kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    /// Qwen2 always has q/k/v biases (and no o_proj bias).
    pub fn qkv_bias(&self) -> Result<bool> {
        Ok(self.arch()? == Arch::Qwen2 || self.attention_bias.unwrap_or(false))
    }

    pub fn o_bias(&self) -> Result<bool> {
        Ok(self.arch()? != Arch::Qwen2 && self.attention_bias.unwrap_or(false))
    }

    pub fn tied_embeddings(&self) -> Result<bool> {
        Ok(self.tie_word_embeddings.unwrap_or(self.arch()? == Arch::Gemma))
    }

    pub fn activation(&self) -> Result<Activation> {
        let name = match self.arch()? {
            // HF Gemma uses `hidden_activation`, defaulting to the tanh approximation.
            Arch::Gemma => self.hidden_activation.as_deref().unwrap_or("gelu_pytorch_tanh"),
            _ => self.hidden_act.as_deref().unwrap_or("silu"),
        };
        match name {
            "silu" | "swish" => Ok(Activation::Silu),
            "gelu_pytorch_tanh" | "gelu_new" | "gelu_fast" => Ok(Activation::GeluTanh),
            "gelu" => Ok(Activation::GeluErf),
            other => Err(Error::Config(format!("hidden activation `{other}` is not supported"))),
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.arch()?;
        self.activation()?;
        let (h, kv) = (self.num_attention_heads, self.num_kv_heads());
        if h == 0 || kv == 0 || h % kv != 0 {
            return Err(Error::Config(format!("num_attention_heads {h} must be a positive multiple of num_key_value_heads {kv}")));
        }
        if let Some(t) = self.rope_parameters.as_ref().and_then(|r| r.rope_type.as_deref()) {
            if t != "default" {
                return Err(Error::Config(format!("rope_type `{t}` is not supported (only default)")));
            }
        }
        if !self.head_dim().is_multiple_of(2) {
            return Err(Error::Config(format!("head_dim {} must be even for RoPE", self.head_dim())));
        }
        Ok(())
    }
}
