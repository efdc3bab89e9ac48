//! π0: PaliGemma (SigLIP So400m/14 with post-norm, a linear projector, Gemma 2B) encodes up to
//! three cameras and the prompt as one bidirectional prefix; its KV cache is computed once and
//! read by the flow-matching action expert ([`crate::heads::FlowMatchingExpert`]) in every
//! Euler step; the 32-wide normalized actions are z-score un-normalized and sliced to the
//! robot's width. UaOR runs in the prefix pass only: Action Entropy on the last real prefix
//! token (the "\n" marker, N_a = 1), memory = the projected tokens of the active cameras; the
//! expert sees the injection through the cache.
//!
//! Checkpoints: openpi's PyTorch converter layout (`model.safetensors` with
//! `paligemma_with_expert.*` and the head names at the root, the tied LM matrix stored as
//! `paligemma.lm_head.weight` or `language_model.embed_tokens.weight`) or LeRobot's (the same
//! names under `model.`); `config.json` (`action_dim`, `action_horizon`, the variant names, the
//! size fields of checkpoint-extensions.md §π0); `assets/<asset_id>/norm_stats.json`;
//! `tokenizer.json`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::nn::Linear;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;
use uaor::{Controller, Params, SampleRequest, Trace};

use super::{Observation, Policy, PolicyInfo, PolicyTrace, PredictOptions, Prediction, SamplingInfo};
use crate::checkpoint::{load_openpi_norm_stats, load_tokenizer, openpi_norm_stats_path, token_id, NormStats, Tokenizer, WeightUse, Weights};
use crate::chunking::GuideRequest;
use crate::decoder::{AttentionMask, Decoder, DecoderConfig, DecoderInput, KvCache, LmHead, Uaor, UaorSample};
use crate::heads::flow_matching::{FlowMatchingConfig, FlowMatchingExpert, Prefix};
use crate::heads::rtc::{PlainExpert, PlainPrefix, RtcGuide};
use crate::image::resize_with_pad;
use crate::nn::linear;
use crate::rng::{random_seed, Rng};
use crate::vision::siglip_hf::{SiglipHf, SiglipVisionConfig};
use crate::vision::{pixels_from_rgb8, PixelNorm};
use crate::{Error, Result};

pub const CAMERAS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];
/// The root of the model's names (LeRobot adds `model.` in front).
const ROOT: &str = "paligemma_with_expert";
const LEROBOT_PREFIX: &str = "model.";
/// openpi's `num_steps`.
const DEFAULT_STEPS: usize = 10;
/// Most denoising steps a request may ask for (a guard against runaway requests).
const MAX_STEPS: usize = 1000;
/// Un-normalization epsilon on the std (openpi `Unnormalize`).
const STD_EPS: f64 = 1e-6;
/// Declared action bounds: mean ± this many (std + eps). Flow-matching output is unbounded
/// and openpi clips nothing, so the bounds only catch runaway values.
const BOUND_STDS: f64 = 10.0;

/// One Gemma size (openpi `gemma.Config`).
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct GemmaVariant {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
}

/// The official variants π0 uses.
pub fn official_variant(name: &str) -> Result<GemmaVariant> {
    let v = |width, depth, mlp_dim| GemmaVariant { width, depth, mlp_dim, num_heads: 8, num_kv_heads: 1, head_dim: 256 };
    match name {
        "gemma_2b" => Ok(v(2048, 18, 16_384)),
        "gemma_300m" => Ok(v(1024, 18, 4096)),
        other => Err(Error::Config(format!("gemma variant `{other}` is unknown (gemma_2b, gemma_300m; or add it to `variants`)"))),
    }
}

/// SigLIP So400m/14 at 224 px, as PaliGemma configures it.
pub fn so400m_224() -> SiglipVisionConfig {
    SiglipVisionConfig {
        hidden_size: 1152,
        intermediate_size: 4304,
        num_hidden_layers: 27,
        num_attention_heads: 16,
        patch_size: 14,
        image_size: 224,
        layer_norm_eps: 1e-6,
        hidden_act: "gelu_pytorch_tanh".into(),
    }
}

fn d_action_dim() -> usize {
    32
}
fn d_horizon() -> usize {
    50
}
fn d_paligemma() -> String {
    "gemma_2b".into()
}
fn d_expert() -> String {
    "gemma_300m".into()
}

/// `config.json`: openpi's converter fields, LeRobot's names as aliases, and the size fields.
#[derive(Clone, Debug, Deserialize)]
pub struct Pi0Config {
    #[serde(default = "d_action_dim", alias = "max_action_dim")]
    pub action_dim: usize,
    #[serde(default = "d_horizon", alias = "chunk_size")]
    pub action_horizon: usize,
    #[serde(default = "d_paligemma")]
    pub paligemma_variant: String,
    #[serde(default = "d_expert")]
    pub action_expert_variant: String,
    #[serde(default)]
    pub variants: BTreeMap<String, GemmaVariant>,
    #[serde(default)]
    pub vision_config: Option<SiglipVisionConfig>,
    #[serde(default)]
    pub vocab_size: Option<usize>,
    #[serde(default)]
    pub rms_norm_eps: Option<f64>,
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default, alias = "tokenizer_max_length")]
    pub max_token_len: Option<usize>,
    #[serde(default)]
    pub asset_id: Option<String>,
    #[serde(default)]
    pub output_action_dim: Option<usize>,
    #[serde(default, alias = "num_inference_steps")]
    pub num_steps: Option<usize>,
    /// π0.5 (state in the prompt, adaRMS expert) is another model.
    #[serde(default)]
    pub pi05: Option<bool>,
    /// LeRobot's policy type.
    #[serde(default, rename = "type")]
    pub policy_type: Option<String>,
}

impl Pi0Config {
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        let cfg: Self = serde_json::from_str(&text).map_err(|source| Error::Json { path, source })?;
        if cfg.pi05 == Some(true) || cfg.policy_type.as_deref().is_some_and(|t| t != "pi0") {
            return Err(Error::Config("this is not a π0 config (pi05 / another LeRobot policy type)".into()));
        }
        if cfg.action_dim == 0 || cfg.action_horizon == 0 {
            return Err(Error::Config(format!("action_dim {} and action_horizon {} must be positive", cfg.action_dim, cfg.action_horizon)));
        }
        Ok(cfg)
    }

    fn variant(&self, name: &str) -> Result<GemmaVariant> {
        match self.variants.get(name) {
            Some(v) => Ok(v.clone()),
            None => official_variant(name),
        }
    }

    /// The generic decoder's config for a variant (Gemma: (1 + w) RMSNorm, tanh GELU).
    fn decoder_config(&self, name: &str) -> Result<DecoderConfig> {
        let v = self.variant(name)?;
        let cfg = serde_json::json!({
            "model_type": "gemma", "vocab_size": self.vocab_size.unwrap_or(257_152),
            "hidden_size": v.width, "intermediate_size": v.mlp_dim, "num_hidden_layers": v.depth,
            "num_attention_heads": v.num_heads, "num_key_value_heads": v.num_kv_heads, "head_dim": v.head_dim,
            "rms_norm_eps": self.rms_norm_eps.unwrap_or(1e-6), "rope_theta": self.rope_theta.unwrap_or(10_000.0),
            "hidden_activation": "gelu_pytorch_tanh", "tie_word_embeddings": true,
        });
        serde_json::from_value(cfg).map_err(|e| Error::Config(format!("variant `{name}`: {e}")))
    }
}

/// Serving-side choices a checkpoint does not record.
#[derive(Clone, Debug)]
pub struct Pi0Options {
    pub dtype: DType,
    pub device: Device,
    /// `assets/<asset_id>` to read statistics from (default: `config.json`'s, else the only one).
    pub asset_id: Option<String>,
    /// `tokenizer.json` when the checkpoint directory has none.
    pub tokenizer: Option<PathBuf>,
    pub default_uaor: Option<Params>,
    /// Load even when the checkpoint holds tensors the config does not use, with a warning.
    pub allow_unused_weights: bool,
}

impl Default for Pi0Options {
    fn default() -> Self {
        Self { dtype: DType::BF16, device: Device::Cpu, asset_id: None, tokenizer: None, default_uaor: None, allow_unused_weights: false }
    }
}

/// The prefix pass of a batch.
pub struct PrefixOut {
    /// Final-normed LM output `[B, P, d]` (π0 does not use it; parity checks do).
    pub hidden: Tensor,
    pub cache: KvCache,
    /// Per sample, per prefix position: a real token (active camera or prompt token).
    pub valid: Vec<Vec<bool>>,
    pub traces: Vec<Option<Trace>>,
}

/// Both passes of a batch, before un-normalization.
pub struct Pi0Forward {
    pub prefix: PrefixOut,
    /// `[B, horizon, action_dim]` f32 normalized actions.
    pub normalized: Tensor,
}

pub struct Pi0 {
    vision: SiglipHf,
    projector: Linear,
    lm: Decoder,
    expert: FlowMatchingExpert,
    tokenizer: Tokenizer,
    bos: u32,
    newline: Vec<u32>,
    max_token_len: usize,
    num_steps: usize,
    output_action_dim: usize,
    state_stats: NormStats,
    action_stats: NormStats,
    opts: Pi0Options,
    info: PolicyInfo,
    rtc: RtcExpert,
}

/// RTC's plain-op copy of the action expert, read from the checkpoint at the first guided
/// request: it doubles the expert's memory, so a model that never guides never pays for it.
struct RtcExpert {
    cfg: DecoderConfig,
    fm: FlowMatchingConfig,
    expert_vb: VarBuilder<'static>,
    heads_vb: VarBuilder<'static>,
    plain: std::sync::OnceLock<std::result::Result<PlainExpert, String>>,
}

impl RtcExpert {
    fn get(&self) -> Result<&PlainExpert> {
        let loaded = self.plain.get_or_init(|| PlainExpert::load(&self.cfg, self.fm, &self.expert_vb, &self.heads_vb, DType::F32).map_err(|e| e.to_string()));
        loaded.as_ref().map_err(|e| Error::Config(format!("the RTC expert could not be read: {e}")))
    }
}

/// The names' root: openpi's converter (none) or LeRobot's `model.`, whichever the file has.
fn layout_prefix(weights: &Weights) -> Result<&'static str> {
    if weights.has_prefix(&format!("{ROOT}.")) {
        Ok("")
    } else if weights.has_prefix(&format!("{LEROBOT_PREFIX}{ROOT}.")) {
        Ok(LEROBOT_PREFIX)
    } else {
        Err(Error::Checkpoint {
            path: weights.dir().into(),
            message: format!("no `{ROOT}.*` or `{LEROBOT_PREFIX}{ROOT}.*` tensors: not a π0 checkpoint (openpi converter or LeRobot layout)"),
        })
    }
}

/// The checkpoint's tensors, with the tied LM matrix readable as `embed_tokens.weight` even
/// when only `lm_head.weight` was stored (the converter keeps one of the two), and the log of
/// what the model reads.
fn open_weights(dir: &Path, dtype: DType, dev: &Device) -> Result<(VarBuilder<'static>, WeightUse, &'static str)> {
    let weights = Weights::open(dir)?;
    let p = layout_prefix(&weights)?;
    let embed = format!("{p}{ROOT}.paligemma.model.language_model.embed_tokens.weight");
    let head = format!("{p}{ROOT}.paligemma.lm_head.weight");
    let (vb, used) = weights.logged_var_builder(dtype, dev);
    if weights.contains(&embed) {
        return Ok((vb, used, p));
    }
    if !weights.contains(&head) {
        let shape = weights.shape(&head).map(<[usize]>::to_vec).unwrap_or_default();
        return Err(Error::MissingTensor { name: format!("{embed}` or `{head}"), expected: shape });
    }
    Ok((vb.rename_f(move |name: &str| if name == embed { head.clone() } else { name.to_string() }), used, p))
}

/// The official layouts' tensors that inference never reads (strict weights), under layout
/// prefix `p`: the tower's unused pooling head, both towers' rotary buffers, the expert's
/// `lm_head` (its outputs go to `action_out_proj`, never to the vocabulary), the second copy of
/// the tied LM matrix when both `lm_head` and `embed_tokens` were saved, and LeRobot's
/// normalization buffers at the root (statistics come from `norm_stats.json`).
fn never_read(vision: &SiglipHf, p: &str) -> Vec<String> {
    let mut names = vision.never_read(&format!("{p}{ROOT}.paligemma.model.vision_tower.vision_model"));
    names.extend(Decoder::never_read(&format!("{p}{ROOT}.paligemma.model.language_model")));
    names.extend(Decoder::never_read(&format!("{p}{ROOT}.gemma_expert.model")));
    names.extend([format!("{p}{ROOT}.gemma_expert.lm_head.weight"), format!("{p}{ROOT}.paligemma.lm_head.weight")]);
    if p == LEROBOT_PREFIX {
        names.extend(["normalize_inputs.*", "normalize_targets.*", "unnormalize_outputs.*"].map(String::from));
    }
    names
}

fn invalid(i: usize, field: &str, message: String) -> Error {
    Error::InvalidInput { field: field.into(), message: format!("sample {i}: {message}") }
}

impl Pi0 {
    /// Loads `dir`; bf16 on the CPU serves bf16 matrices beside f32 activations
    /// ([`crate::nn::served_as`]).
    pub fn load(dir: &Path, opts: Pi0Options) -> Result<Self> {
        let device = opts.device.clone();
        crate::nn::served_as(opts.dtype, &device, |dtype| Self::load_in(dir, Pi0Options { dtype, ..opts }))
    }

    fn load_in(dir: &Path, opts: Pi0Options) -> Result<Self> {
        let cfg = Pi0Config::load(dir)?;
        let (vb, used, p) = open_weights(dir, opts.dtype, &opts.device)?;
        let pg = vb.pp(format!("{p}{ROOT}.paligemma.model"));
        let vcfg = cfg.vision_config.clone().unwrap_or_else(so400m_224);
        let vision = SiglipHf::with_post_layernorm(&vcfg, pg.pp("vision_tower.vision_model"))?;
        let lm_cfg = cfg.decoder_config(&cfg.paligemma_variant)?;
        let projector = linear(vcfg.hidden_size, lm_cfg.hidden_size, pg.pp("multi_modal_projector.linear"))?;
        let lm = Decoder::new(&lm_cfg, pg.pp("language_model"), LmHead::Tied)?;
        let ex_cfg = cfg.decoder_config(&cfg.action_expert_variant)?;
        Self::check_towers(&lm_cfg, &ex_cfg)?;
        let fm = FlowMatchingConfig { action_dim: cfg.action_dim, horizon: cfg.action_horizon };
        let heads = if p.is_empty() { vb.clone() } else { vb.pp(p.trim_end_matches('.')) };
        let expert_vb = vb.pp(format!("{p}{ROOT}.gemma_expert.model"));
        let rtc = RtcExpert { cfg: ex_cfg.clone(), fm, expert_vb: expert_vb.clone(), heads_vb: heads.clone(), plain: std::sync::OnceLock::new() };
        let expert = FlowMatchingExpert::new(&ex_cfg, fm, expert_vb, heads)?;
        used.check(&never_read(&vision, p), opts.allow_unused_weights)?;
        let asset = opts.asset_id.clone().or_else(|| cfg.asset_id.clone());
        let stats = load_openpi_norm_stats(openpi_norm_stats_path(dir, asset.as_deref())?)?;
        let state_stats = stats.proprio()?.clone();
        let action_stats = stats.action.clone();
        let tokenizer = load_tokenizer(opts.tokenizer.as_deref().unwrap_or(dir))?;
        let bos = token_id(&tokenizer, "<bos>")?;
        let newline = tokenizer
            .encode("\n", false)
            .map_err(|e| Error::Checkpoint { path: dir.into(), message: format!("tokenizer cannot encode \"\\n\": {e}") })?
            .get_ids()
            .to_vec();
        let output_action_dim = cfg.output_action_dim.unwrap_or(action_stats.dim());
        Self::check_dims(&cfg, &state_stats, &action_stats, output_action_dim)?;
        let info = Self::make_info(&cfg, &opts, &vcfg, &lm, &state_stats, &action_stats, output_action_dim)?;
        Ok(Self {
            vision,
            projector,
            lm,
            expert,
            tokenizer,
            bos,
            newline,
            max_token_len: cfg.max_token_len.unwrap_or(48),
            num_steps: cfg.num_steps.unwrap_or(DEFAULT_STEPS),
            output_action_dim,
            state_stats,
            action_stats,
            opts,
            info,
            rtc,
        })
    }

    /// The expert reads the VLM's cache layer by layer: same depth, KV heads and head size.
    fn check_towers(lm: &DecoderConfig, ex: &DecoderConfig) -> Result<()> {
        let shape = |c: &DecoderConfig| (c.num_hidden_layers, c.num_kv_heads(), c.head_dim());
        if shape(lm) != shape(ex) {
            return Err(Error::Config(format!("the action expert (depth, kv heads, head_dim) {:?} must match the VLM's {:?}", shape(ex), shape(lm))));
        }
        Ok(())
    }

    fn check_dims(cfg: &Pi0Config, state: &NormStats, action: &NormStats, out: usize) -> Result<()> {
        let a = cfg.action_dim;
        let fail = |m: String| Err(Error::Config(m));
        if state.dim() == 0 || state.dim() > a {
            return fail(format!("state statistics have {} dims; need 1..={a}", state.dim()));
        }
        if action.dim() > a || out == 0 || out > a {
            return fail(format!("action statistics ({} dims) and output_action_dim {out} must be within action_dim {a}", action.dim()));
        }
        state.mean()?;
        state.std()?;
        action.mean()?;
        action.std()?;
        Ok(())
    }

    fn make_info(
        cfg: &Pi0Config,
        opts: &Pi0Options,
        vcfg: &SiglipVisionConfig,
        lm: &Decoder,
        state: &NormStats,
        action: &NormStats,
        out: usize,
    ) -> Result<PolicyInfo> {
        let (mean, std) = (action.mean()?, action.std()?);
        let bound = |d: usize, sign: f64| {
            let (m, s) = (mean.get(d).copied().unwrap_or(0.0), std.get(d).copied().unwrap_or(1.0));
            m + sign * BOUND_STDS * (s.abs() + STD_EPS)
        };
        Ok(PolicyInfo {
            family: "pi0".into(),
            cameras: CAMERAS.iter().map(|s| s.to_string()).collect(),
            // openpi masks missing cameras (LIBERO sends base + left wrist).
            min_images: Some(1),
            image_size: vcfg.image_size,
            proprio_dim: Some(state.dim()),
            action_dim: out,
            horizon: cfg.action_horizon,
            num_layers: lm.num_layers(),
            default_uaor: opts.default_uaor.clone(),
            action_low: (0..out).map(|d| bound(d, -1.0)).collect(),
            action_high: (0..out).map(|d| bound(d, 1.0)).collect(),
            sampling: Some(SamplingInfo {
                noise_shape: [cfg.action_horizon, cfg.action_dim],
                default_steps: cfg.num_steps.unwrap_or(DEFAULT_STEPS),
                max_steps: MAX_STEPS,
                default_guidance: None,
            }),
        })
    }

    pub fn decoder(&self) -> &Decoder {
        &self.lm
    }

    pub fn expert(&self) -> &FlowMatchingExpert {
        &self.expert
    }

    /// Tokens per camera image.
    fn tokens_per_image(&self) -> usize {
        self.vision.config().num_patches()
    }

    /// openpi's prompt: strip, `_` and newlines to spaces, BOS + ids + ids("\n"), truncated to
    /// `max_token_len`, right-padded with id 0. Returns the padded ids and the real count.
    pub fn prompt_ids(&self, instruction: &str) -> Result<(Vec<u32>, usize)> {
        let cleaned = instruction.trim().replace(['_', '\n'], " ");
        let enc = self
            .tokenizer
            .encode(cleaned.as_str(), true)
            .map_err(|e| Error::InvalidInput { field: "instruction".into(), message: format!("cannot tokenize: {e}") })?;
        let mut ids = enc.get_ids().to_vec();
        if ids.first() != Some(&self.bos) {
            ids.insert(0, self.bos);
        }
        ids.extend_from_slice(&self.newline);
        ids.truncate(self.max_token_len);
        let n = ids.len();
        ids.resize(self.max_token_len, 0);
        Ok((ids, n))
    }

    fn validate(&self, i: usize, obs: &Observation, o: &PredictOptions) -> Result<()> {
        let n = obs.images.len();
        if n == 0 || n > CAMERAS.len() {
            return Err(invalid(i, "images", format!("expected 1 to {} images ({:?}; missing ones are masked), got {n}", CAMERAS.len(), CAMERAS)));
        }
        let want = self.state_stats.dim();
        match &obs.proprio {
            Some(p) if p.len() == want && p.iter().all(|v| v.is_finite()) => {}
            Some(p) => return Err(invalid(i, "proprio", format!("expected {want} finite state values, got {}", p.len()))),
            None => return Err(invalid(i, "proprio", format!("this model needs the {want}-dim robot state"))),
        }
        let (h, a) = (self.info.horizon, self.expert.config().action_dim);
        if let Some(noise) = &o.noise {
            if noise.len() != h * a || noise.iter().any(|v| !v.is_finite()) {
                return Err(invalid(i, "noise", format!("expected {h}x{a} = {} finite values (row-major [horizon, {a}]), got {}", h * a, noise.len())));
            }
        }
        let steps = o.steps.unwrap_or(self.num_steps);
        if steps == 0 || steps > MAX_STEPS {
            return Err(invalid(i, "steps", format!("must be 1..={MAX_STEPS}, got {steps}")));
        }
        if o.guidance.is_some() {
            return Err(invalid(i, "guidance", "π0 has no classifier-free guidance".into()));
        }
        Ok(())
    }

    /// `(x − mean) / (std + 1e-6)` in f64, zero-padded to the model's action width.
    pub fn normalize_state(&self, state: &[f32]) -> Result<Vec<f32>> {
        let (mean, std) = (self.state_stats.mean()?, self.state_stats.std()?);
        let mut out: Vec<f32> = state.iter().zip(mean.iter().zip(std)).map(|(&x, (&m, &s))| ((x as f64 - m) / (s + STD_EPS)) as f32).collect();
        out.resize(self.expert.config().action_dim, 0.0);
        Ok(out)
    }

    /// `[N, 3, S, S]` pixels in [−1, 1] of the given images (resized with padding first).
    fn pixels(&self, images: &[&crate::image::RgbImage]) -> Result<Tensor> {
        let s = self.info.image_size;
        let sized: Vec<_> = images.iter().map(|img| resize_with_pad(img, s)).collect();
        let bytes: Vec<&[u8]> = sized.iter().map(|i| i.data.as_slice()).collect();
        let px = pixels_from_rgb8(&bytes, (s, s), &[PixelNorm::SIGLIP], &self.opts.device, self.opts.dtype)?;
        Ok(px.reshape((images.len(), 3, s, s))?)
    }

    /// The VLM prefix pass with the KV cache kept; UaOR decides per sample.
    pub fn prefix(&self, batch: &[(Observation, PredictOptions)]) -> Result<PrefixOut> {
        for (i, (obs, o)) in batch.iter().enumerate() {
            self.validate(i, obs, o)?;
        }
        let images: Vec<_> = batch.iter().flat_map(|(obs, _)| obs.images.iter()).collect();
        let tokens = self.projector.forward(&self.vision.forward(&self.pixels(&images)?)?)?;
        let (n_img, d) = (self.tokens_per_image(), self.lm.config().hidden_size);
        let dtype = self.lm.dtype();
        let blank = Tensor::zeros((n_img, d), dtype, &self.opts.device)?;
        let (mut rows, mut valid, mut positions, mut samples) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut next = 0;
        for (obs, o) in batch {
            let active = obs.images.len();
            let cams: Vec<Tensor> = (0..active).map(|k| tokens.get(next + k)).collect::<candle_core::Result<_>>()?;
            next += active;
            let (ids, n_text) = self.prompt_ids(&obs.instruction)?;
            let text = self.lm.embed(&Tensor::new(ids.as_slice(), &self.opts.device)?)?;
            let mut parts: Vec<&Tensor> = cams.iter().collect();
            parts.extend(std::iter::repeat_n(&blank, CAMERAS.len() - active));
            parts.push(&text);
            rows.push(Tensor::cat(&parts, 0)?);
            let v: Vec<bool> = (0..CAMERAS.len()).flat_map(|c| std::iter::repeat_n(c < active, n_img)).chain((0..ids.len()).map(|j| j < n_text)).collect();
            // cumsum(valid) − 1; padding keeps its predecessor's position (clamped at 0, as it is never seen).
            let mut seen = 0u32;
            positions.push(
                v.iter()
                    .map(|&r| {
                        seen += r as u32;
                        seen.saturating_sub(1)
                    })
                    .collect::<Vec<_>>(),
            );
            let memory_parts = o.uaor.as_ref().map(|p| p.memory).unwrap_or_default();
            let vision_mem = Tensor::cat(&cams, 0)?;
            samples.push(UaorSample {
                memory: uaor::build_memory(&memory_parts, Some(&vision_mem), None, Some(&text.narrow(0, 0, n_text)?))?,
                action_positions: vec![CAMERAS.len() * n_img + n_text - 1],
            });
            valid.push(v);
        }
        let embeds = Tensor::stack(&rows, 0)?;
        let mask = AttentionMask::bidirectional().with_key_valid(valid.clone());
        let requests = batch.iter().map(|(_, o)| SampleRequest { params: o.uaor.clone(), trace: o.trace }).collect();
        let mut controller = Controller::new(self.lm.num_layers(), requests)?;
        let mut cache = KvCache::new(self.lm.num_layers());
        let input = DecoderInput::new(&embeds, &mask)
            .with_positions(positions)
            .with_cache(&mut cache)
            .with_uaor(Uaor { controller: &mut controller, samples: &samples });
        let hidden = self.lm.forward(input)?.hidden;
        Ok(PrefixOut { hidden, cache, valid, traces: controller.traces() })
    }

    /// A request's initial noise: explicit, else [`Rng`] normal draws of its seed (the
    /// PyTorch reference ports the generator, so a seed reproduces across both).
    fn initial_noise(&self, o: &PredictOptions) -> Vec<f32> {
        let n = self.info.horizon * self.expert.config().action_dim;
        match &o.noise {
            Some(v) => v.clone(),
            None => Rng::new(o.seed.unwrap_or_else(random_seed)).normal(n, 0.0, 1.0),
        }
    }

    /// The Euler integration for every sample, batched by step count.
    pub fn sample_actions(&self, prefix: &PrefixOut, batch: &[(Observation, PredictOptions)]) -> Result<Tensor> {
        let (h, a) = (self.info.horizon, self.expert.config().action_dim);
        let dev = &self.opts.device;
        let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        let mut out: Vec<Option<Tensor>> = vec![None; batch.len()];
        for (i, (obs, o)) in batch.iter().enumerate() {
            match &o.rtc {
                Some(g) => out[i] = Some(self.sample_guided(prefix, i, obs, o, g)?),
                None => groups.entry(o.steps.unwrap_or(self.num_steps)).or_default().push(i),
            }
        }
        for (&steps, idx) in &groups {
            let sel = Tensor::new(idx.iter().map(|&i| i as u32).collect::<Vec<_>>().as_slice(), dev)?;
            let cache = if idx.len() == batch.len() { prefix.cache.clone() } else { prefix.cache.select(&sel)? };
            let valid: Vec<Vec<bool>> = idx.iter().map(|&i| prefix.valid[i].clone()).collect();
            let mut states = Vec::with_capacity(idx.len() * a);
            let mut noise = Vec::with_capacity(idx.len() * h * a);
            for &i in idx {
                let (obs, o) = &batch[i];
                states.extend(self.normalize_state(obs.proprio.as_deref().unwrap_or(&[]))?);
                noise.extend(self.initial_noise(o));
            }
            let state = Tensor::from_vec(states, (idx.len(), a), dev)?;
            let noise = Tensor::from_vec(noise, (idx.len(), h, a), dev)?;
            let x = self.expert.sample(&Prefix { cache: &cache, valid: &valid }, &state, noise, steps)?;
            for (j, &i) in idx.iter().enumerate() {
                out[i] = Some(x.get(j)?);
            }
        }
        let rows = out.into_iter().map(|r| r.ok_or_else(|| Error::Config("a sample was not sampled".into()))).collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&rows, 0)?)
    }

    /// One sample's RTC-guided integration (plain-op expert, autograd VJP each step).
    fn sample_guided(&self, prefix: &PrefixOut, i: usize, obs: &Observation, o: &PredictOptions, g: &GuideRequest) -> Result<Tensor> {
        let (h, a) = (self.info.horizon, self.expert.config().action_dim);
        let dev = &self.opts.device;
        let kv = (0..prefix.cache.num_layers())
            .map(|l| {
                let (k, v) = prefix.cache.get(l).ok_or_else(|| Error::Config(format!("no cached prefix for layer {l}")))?;
                Ok((k.get(i)?, v.get(i)?))
            })
            .collect::<Result<Vec<_>>>()?;
        let plain_prefix = PlainPrefix { kv, valid: prefix.valid[i].clone() };
        let state = Tensor::from_vec(self.normalize_state(obs.proprio.as_deref().unwrap_or(&[]))?, a, dev)?;
        let noise = Tensor::from_vec(self.initial_noise(o), (h, a), dev)?;
        let guide = self.guide(g)?;
        let x = self.rtc.get()?.sample_guided(&plain_prefix, &state, &noise, o.steps.unwrap_or(self.num_steps), &guide)?;
        Ok(x.to_dtype(DType::F32)?)
    }

    /// The committed actions normalized as the expert sees them: `(a − mean) / (std + 1e-6)`.
    fn guide(&self, g: &GuideRequest) -> Result<RtcGuide> {
        let (mean, std) = (self.action_stats.mean()?, self.action_stats.std()?);
        let dims = self.output_action_dim;
        let target = g
            .prev
            .iter()
            .flat_map(|row| {
                (0..dims).map(|d| {
                    ((row.get(d).copied().unwrap_or(0.0) - mean.get(d).copied().unwrap_or(0.0)) / (std.get(d).copied().unwrap_or(1.0) + STD_EPS)) as f32
                })
            })
            .collect();
        let rows = g.prev.len().min(self.info.horizon);
        let execution_horizon = g.execution_horizon.unwrap_or(rows);
        Ok(RtcGuide { target, rows, dims, delay: g.delay, schedule: g.schedule, execution_horizon, max_guidance: g.max_guidance })
    }

    pub fn forward(&self, batch: &[(Observation, PredictOptions)]) -> Result<Pi0Forward> {
        let prefix = self.prefix(batch)?;
        let normalized = self.sample_actions(&prefix, batch)?;
        Ok(Pi0Forward { prefix, normalized })
    }

    /// `x · (std + 1e-6) + mean` (std padded with 1, mean with 0) in f64, then the robot's dims.
    pub fn unnormalize(&self, x: &Tensor) -> Result<Vec<Vec<f64>>> {
        let rows = x.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        if rows.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::Config("the action expert produced a non-finite action; nothing is sent".into()));
        }
        let (mean, std) = (self.action_stats.mean()?, self.action_stats.std()?);
        Ok(rows
            .iter()
            .map(|r| {
                (0..self.output_action_dim)
                    .map(|d| r[d] as f64 * (std.get(d).copied().unwrap_or(1.0) + STD_EPS) + mean.get(d).copied().unwrap_or(0.0))
                    .collect()
            })
            .collect())
    }
}

impl Policy for Pi0 {
    fn decoder_mut(&mut self) -> &mut Decoder {
        &mut self.lm
    }

    fn tokenizer(&self) -> Option<&Tokenizer> {
        Some(&self.tokenizer)
    }

    fn info(&self) -> &PolicyInfo {
        &self.info
    }

    fn predict(&self, batch: &[(Observation, PredictOptions)]) -> Result<Vec<Prediction>> {
        let out = self.forward(batch)?;
        out.prefix
            .traces
            .into_iter()
            .enumerate()
            .map(|(b, trace)| Ok(Prediction { actions: self.unnormalize(&out.normalized.get(b)?)?, trace: trace.map(PolicyTrace::Single) }))
            .collect()
    }
}
