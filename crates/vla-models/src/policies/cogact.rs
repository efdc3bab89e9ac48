//! CogACT: the Prismatic VLM (fused DINOv2 + SigLIP, projector, Llama-2 with a causal mask)
//! produces one cognition feature, the final-norm hidden state at the appended `</s>`; a DiT
//! turns it into a 16-step action chunk by classifier-free-guided DDIM (or DDPM) sampling;
//! the chunk is clipped, its gripper binarized and un-normalized with the dataset statistics.
//! UaOR measures Action Entropy on the cognition token alone (N_a = 1) and reinjects the 256
//! projected patches; the DiT sees the injection only through the cognition feature.
//!
//! Checkpoints: the official layout (`config.json`, `dataset_statistics.json`, exactly one
//! `checkpoints/*.pt` with the nested `model.{vision_backbone, projector, llm_backbone,
//! action_model}` dicts, read lazily) or its converted form
//! ([`crate::checkpoint::convert_checkpoint`] with [`TORCH_LAYOUT`]: the same names in
//! safetensors shards), which takes precedence when present.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;
use uaor::{Controller, Params, SampleRequest, Trace};

use super::{Observation, Policy, PolicyInfo, PolicyTrace, PredictOptions, Prediction, SamplingInfo};
use crate::checkpoint::{
    find_single_file, get_checked, load_tokenizer, token_id, DatasetStatistics, NormStats, Tokenizer, TorchArchive, TorchLayout, WeightUse, Weights,
    INDEX_FILE, SINGLE_FILE,
};
use crate::decoder::{pad_batch, AttentionMask, Decoder, DecoderConfig, DecoderInput, LmHead, Uaor, UaorSample};
use crate::heads::{Dit, DitConfig, SamplerKind, SamplingConfig, SamplingPlan};
use crate::image::{resize_bicubic_pil, RgbImage};
use crate::normalize::{action_bounds, unnormalize_q01_q99_with_eps};
use crate::projector::GeluMlp;
use crate::rng::{random_seed, Rng};
use crate::vision::{pixels_from_rgb8, FusedBackbone, PixelNorm, PrismaticVisionConfig, VisionTransformer};
use crate::{Error, Result};

const CAMERAS: [&str; 1] = ["primary"];
/// The gripper dimension, binarized at 0.5 (1 = open).
const GRIPPER_DIM: usize = 6;
/// timm's data config of the DINOv2 id (exact ImageNet values, unlike OFT's bf16-rounded ones);
/// SigLIP's is mean = std = 0.5.
const DINO_NORM: PixelNorm = PixelNorm { mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225] };
const NORMS: [PixelNorm; 2] = [DINO_NORM, PixelNorm::SIGLIP];
/// Where the official `.pt` keeps what inference reads: `checkpoints/*.pt`, the per-component
/// state dicts under `model` (`ema_diffusion` is not one of the components).
pub const TORCH_LAYOUT: TorchLayout =
    TorchLayout { dir: "checkpoints", root: "model", components: &["vision_backbone", "projector", "llm_backbone", "action_model"] };

/// The Prismatic registry entry of a base VLM.
struct BaseVlm {
    vision_ids: [&'static str; 2],
    image_size: usize,
    arch_specifier: &'static str,
}

/// CogACT ships with one base VLM.
fn base_vlm(id: &str) -> Result<BaseVlm> {
    match id {
        "prism-dinosiglip-224px+7b" => Ok(BaseVlm {
            vision_ids: ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
            image_size: 224,
            arch_specifier: "no-align+fused-gelu-mlp",
        }),
        other => Err(Error::Config(format!("vla.base_vlm `{other}` is not supported (prism-dinosiglip-224px+7b)"))),
    }
}

/// `llama2-7b-pure`: meta-llama/Llama-2-7b-hf with the `<PAD>` row, vocabulary padded to 32064.
fn llama2_7b() -> Result<DecoderConfig> {
    DecoderConfig::from_json(
        r#"{"model_type": "llama", "vocab_size": 32064, "hidden_size": 4096, "intermediate_size": 11008,
            "num_hidden_layers": 32, "num_attention_heads": 32, "num_key_value_heads": 32,
            "rms_norm_eps": 1e-5, "rope_theta": 10000.0, "hidden_act": "silu", "tie_word_embeddings": false}"#,
    )
}

/// The `config.json` fields inference uses (CogACT's dumped TrainConfig plus the project's size
/// fields of `checkpoint-extensions.md`).
#[derive(Clone, Debug, Deserialize)]
pub struct CogactConfig {
    pub vla: VlaSection,
    #[serde(default)]
    pub action_model_type: Option<String>,
    #[serde(default)]
    pub future_action_window_size: Option<usize>,
    #[serde(default)]
    pub past_action_window_size: Option<usize>,
    #[serde(default)]
    pub timm_model_args: Option<Vec<serde_json::Value>>,
    #[serde(default)]
    pub text_config: Option<DecoderConfig>,
    #[serde(default)]
    pub action_model_args: Option<serde_json::Value>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct VlaSection {
    pub base_vlm: String,
    #[serde(default)]
    pub vla_id: Option<String>,
}

/// Serving-side choices a checkpoint does not record.
#[derive(Clone, Debug)]
pub struct CogactOptions {
    /// The VLM's dtype; the DiT always runs in f32.
    pub dtype: DType,
    pub device: Device,
    pub unnorm_key: Option<String>,
    /// `DiT-S` / `DiT-B` / `DiT-L`; overrides `config.json`, else inferred from the tensors.
    pub action_model_type: Option<String>,
    /// `tokenizer.json` when the checkpoint directory has none (the official repos do not ship
    /// one: use meta-llama/Llama-2-7b-hf's).
    pub tokenizer: Option<PathBuf>,
    /// Default sampler, steps and guidance (requests may override steps and guidance).
    pub sampling: SamplingConfig,
    pub default_uaor: Option<Params>,
    /// Load even when the checkpoint holds tensors the config does not use, with a warning.
    pub allow_unused_weights: bool,
}

impl Default for CogactOptions {
    fn default() -> Self {
        Self {
            dtype: DType::BF16,
            device: Device::Cpu,
            unnorm_key: None,
            action_model_type: None,
            tokenizer: None,
            sampling: SamplingConfig::default(),
            default_uaor: None,
            allow_unused_weights: false,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Specials {
    bos: u32,
    eos: u32,
    space: u32,
}

pub struct CogAct {
    vision: FusedBackbone,
    projector: GeluMlp,
    decoder: Decoder,
    dit: Dit,
    tokenizer: Tokenizer,
    specials: Specials,
    action_stats: NormStats,
    opts: CogactOptions,
    info: PolicyInfo,
}

/// What one batch produced before post-processing.
pub struct CogactForward {
    /// `[B, d]` f32 cognition features.
    pub cognition: Tensor,
    /// `[B, horizon, action_dim]` f32 samples before clipping.
    pub samples: Tensor,
    pub traces: Vec<Option<Trace>>,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.into(), source })?;
    serde_json::from_str(&text).map_err(|source| Error::Json { path: path.into(), source })
}

/// The converted safetensors when present, else the one `checkpoints/*.pt` (read lazily),
/// with the log of what the model reads.
fn open_weights(dir: &Path, dtype: DType, dev: &Device) -> Result<(VarBuilder<'static>, WeightUse)> {
    if dir.join(SINGLE_FILE).is_file() || dir.join(INDEX_FILE).is_file() {
        return Ok(Weights::open(dir)?.logged_var_builder(dtype, dev));
    }
    let ckpts = dir.join(TORCH_LAYOUT.dir);
    if !ckpts.is_dir() {
        return Err(Error::Checkpoint { path: dir.into(), message: format!("neither a converted {SINGLE_FILE} / {INDEX_FILE} nor a checkpoints/*.pt") });
    }
    let pt = find_single_file(ckpts, "pt")?;
    let archive = TorchArchive::open(&pt)?;
    let TorchLayout { root, components, .. } = TORCH_LAYOUT;
    for c in components {
        if !archive.has_prefix(&format!("{root}.{c}.")) {
            return Err(Error::Checkpoint { path: pt.clone(), message: format!("no `{root}.{c}` state dict (CogACT needs {components:?})") });
        }
    }
    archive.into_var_builder(Some(root), dtype, dev)
}

fn vision_config(cfg: &CogactConfig, base: &BaseVlm) -> PrismaticVisionConfig {
    PrismaticVisionConfig {
        timm_model_ids: base.vision_ids.iter().map(|s| s.to_string()).collect(),
        image_sizes: vec![base.image_size; 2],
        use_fused_vision_backbone: true,
        timm_model_args: cfg.timm_model_args.clone(),
    }
}

/// The official layout's tensors that inference never reads (strict weights): the ViTs' parts
/// behind Prismatic's read-out, the LLM's rotary buffers, the DiT's `history_embedder`
/// (upstream builds it but feeds no action history: `past_action_window_size` must be 0), and
/// `ema_diffusion`, the EMA copy of the action model that training with `use_ema` saves beside
/// `action_model` (which inference uses, as upstream's `load_vla` does).
fn never_read(vision: &FusedBackbone) -> Vec<String> {
    let mut names = vision.never_read(["vision_backbone.dino_featurizer", "vision_backbone.siglip_featurizer"]);
    names.extend(Decoder::never_read("llm_backbone.llm.model"));
    names.extend(["action_model.net.history_embedder.*", "ema_diffusion.*"].map(String::from));
    names
}

/// DINOv2 + SigLIP under CogACT's `dino_featurizer` / `siglip_featurizer` names.
fn load_vision(cfg: &CogactConfig, base: &BaseVlm, vb: &VarBuilder) -> Result<FusedBackbone> {
    let cfgs = vision_config(cfg, base).vit_configs()?;
    let dino = VisionTransformer::new(&cfgs[0], vb.pp("vision_backbone.dino_featurizer"))?;
    let siglip = VisionTransformer::new(&cfgs[1], vb.pp("vision_backbone.siglip_featurizer"))?;
    FusedBackbone::from_parts(dino, Some(siglip))
}

/// Prismatic's `projector.projector.{0,2,4}` (an `nn.Sequential`), read as the shared
/// projector's `fc1..fc3`; shapes are checked on the official names first.
fn load_projector(base: &BaseVlm, vision_dim: usize, llm_dim: usize, vb: &VarBuilder) -> Result<GeluMlp> {
    let p = vb.pp("projector.projector");
    let hidden = 4 * vision_dim;
    for (i, (out, inp)) in [(hidden, vision_dim), (llm_dim, hidden), (llm_dim, llm_dim)].into_iter().enumerate() {
        get_checked(&p.pp(2 * i), (out, inp), "weight")?;
        get_checked(&p.pp(2 * i), out, "bias")?;
    }
    let renamed = vb.clone().rename_f(sequential_name).pp("projector.projector");
    GeluMlp::vision(base.arch_specifier, vision_dim, renamed)
}

/// `projector.projector.fc{i}.*` → `projector.projector.{2(i-1)}.*`.
fn sequential_name(name: &str) -> String {
    const P: &str = "projector.projector.fc";
    let Some(rest) = name.strip_prefix(P) else { return name.to_string() };
    match rest.split_once('.') {
        Some((i, tail)) => match i.parse::<usize>() {
            Ok(i) if i >= 1 => format!("projector.projector.{}.{tail}", 2 * (i - 1)),
            _ => name.to_string(),
        },
        None => name.to_string(),
    }
}

/// The DiT's sizes: option > `config.json` name, then `action_model_args`; with no name at all
/// the official size whose width matches the checkpoint. `token_size` is the LLM width.
fn dit_config(cfg: &CogactConfig, override_type: Option<&str>, token_size: usize, vb: &VarBuilder) -> Result<DitConfig> {
    let net = vb.pp("action_model.net.x_embedder.linear");
    let width = if net.contains_tensor("weight") { Some(net.get_unchecked("weight")?.dim(0)?) } else { None };
    let name = override_type.map(str::to_string).or_else(|| cfg.action_model_type.clone());
    let mut dit = match name.as_deref() {
        Some(n) if cfg.action_model_args.is_some() && DitConfig::named(n).is_err() => DitConfig::default(),
        Some(n) => DitConfig::named(n)?,
        None => match width.and_then(DitConfig::name_for_width) {
            Some(n) => DitConfig::named(n)?,
            None if cfg.action_model_args.is_some() => DitConfig::default(),
            None => return Err(Error::Config(format!("action model width {width:?} is none of DiT-S/B/L; set action_model_type"))),
        },
    };
    // Upstream sizes the condition input from the LLM (`lm_head.in_features`).
    dit.token_size = token_size;
    if let Some(f) = cfg.future_action_window_size {
        dit.future_action_window_size = f;
    }
    if let Some(p) = cfg.past_action_window_size {
        dit.past_action_window_size = p;
    }
    if let Some(args) = &cfg.action_model_args {
        dit = dit.with_args(args)?;
    }
    Ok(dit)
}

impl CogAct {
    /// Loads `dir`; bf16 on the CPU serves bf16 matrices beside f32 activations
    /// ([`crate::nn::served_as`]).
    pub fn load(dir: &Path, opts: CogactOptions) -> Result<Self> {
        let device = opts.device.clone();
        crate::nn::served_as(opts.dtype, &device, |dtype| Self::load_in(dir, CogactOptions { dtype, ..opts }))
    }

    fn load_in(dir: &Path, opts: CogactOptions) -> Result<Self> {
        let cfg: CogactConfig = read_json(&dir.join("config.json"))?;
        let base = base_vlm(&cfg.vla.base_vlm)?;
        let (vb, used) = open_weights(dir, opts.dtype, &opts.device)?;
        let vision = load_vision(&cfg, &base, &vb)?;
        let text = match &cfg.text_config {
            Some(t) => t.clone(),
            None => llama2_7b()?,
        };
        let projector = load_projector(&base, vision.embed_dim(), text.hidden_size, &vb)?;
        let decoder = Decoder::new(&text, vb.pp("llm_backbone.llm.model"), LmHead::Separate(vb.pp("llm_backbone.llm.lm_head")))?;
        let dit_cfg = dit_config(&cfg, opts.action_model_type.as_deref(), text.hidden_size, &vb)?;
        if dit_cfg.token_size != text.hidden_size {
            return Err(Error::Config(format!("action model token_size {} != LLM hidden size {}", dit_cfg.token_size, text.hidden_size)));
        }
        let dit = Dit::new(&dit_cfg, vb.pp("action_model.net"))?;
        used.check(&never_read(&vision), opts.allow_unused_weights)?;
        let stats = DatasetStatistics::load(dir)?;
        let action_stats = stats.select(opts.unnorm_key.as_deref())?.action.clone();
        let tokenizer = load_tokenizer(opts.tokenizer.as_deref().unwrap_or(dir))?;
        let specials = Specials { bos: token_id(&tokenizer, "<s>")?, eos: token_id(&tokenizer, "</s>")?, space: token_id(&tokenizer, "\u{2581}")? };
        opts.sampling.validate()?;
        SamplingPlan::new(dit_cfg.diffusion_steps, &opts.sampling)?;
        let info = Self::make_info(&opts, &vision, &decoder, &dit, &action_stats)?;
        Ok(Self { vision, projector, decoder, dit, tokenizer, specials, action_stats, opts, info })
    }

    fn make_info(opts: &CogactOptions, vision: &FusedBackbone, decoder: &Decoder, dit: &Dit, action: &NormStats) -> Result<PolicyInfo> {
        let action_dim = dit.config().in_channels;
        if action.dim() != action_dim || action_dim <= GRIPPER_DIM {
            return Err(Error::Config(format!("action statistics have {} dims, the action model predicts {action_dim} (need > {GRIPPER_DIM})", action.dim())));
        }
        let (action_low, action_high) = action_bounds(action)?;
        Ok(PolicyInfo {
            family: "cogact".into(),
            cameras: CAMERAS.iter().map(|s| s.to_string()).collect(),
            min_images: None,
            image_size: vision.image_size(),
            proprio_dim: None,
            action_dim,
            horizon: dit.config().horizon(),
            num_layers: decoder.num_layers(),
            default_uaor: opts.default_uaor.clone(),
            action_low,
            action_high,
            sampling: Some(SamplingInfo {
                noise_shape: [dit.config().horizon(), action_dim],
                default_steps: opts.sampling.steps,
                max_steps: dit.config().diffusion_steps,
                default_guidance: dit.has_uncondition().then_some(opts.sampling.guidance),
            }),
        })
    }

    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    pub fn dit(&self) -> &Dit {
        &self.dit
    }

    /// BOS + `In: What action should the robot take to {instruction}?\nOut:` + `▁` + `</s>`
    /// (the cognition token), as upstream's prompt builder and `predict_action` make it.
    pub fn prompt_ids(&self, instruction: &str) -> Result<Vec<u32>> {
        let message = format!("What action should the robot take to {}?", instruction.to_lowercase()).replace("<image>", "");
        let prompt = format!("In: {}\nOut: ", message.trim());
        let enc = self
            .tokenizer
            .encode(prompt.trim_end(), true)
            .map_err(|e| Error::InvalidInput { field: "instruction".into(), message: format!("cannot tokenize: {e}") })?;
        let mut ids = enc.get_ids().to_vec();
        if ids.first() != Some(&self.specials.bos) {
            ids.insert(0, self.specials.bos);
        }
        ids.extend([self.specials.space, self.specials.eos]);
        Ok(ids)
    }

    fn validate(&self, i: usize, obs: &Observation, o: &PredictOptions) -> Result<()> {
        let invalid = |field: &str, message: String| Err(Error::InvalidInput { field: field.into(), message: format!("sample {i}: {message}") });
        if obs.images.len() != 1 {
            return invalid("images", format!("expected 1 image (primary), got {}", obs.images.len()));
        }
        if obs.proprio.is_some() {
            return invalid("proprio", "this model takes no proprio".into());
        }
        let n = self.info.horizon * self.info.action_dim;
        match &o.noise {
            Some(v) if v.len() != n => invalid("noise", format!("expected {n} values ([{}, {}]), got {}", self.info.horizon, self.info.action_dim, v.len())),
            Some(v) if v.iter().any(|x| !x.is_finite()) => invalid("noise", "values must be finite".into()),
            _ => Ok(()),
        }
    }

    /// `[B, 6, S, S]`: each image resized (Pillow bicubic, aspect ignored) and normalized twice.
    fn pixels(&self, batch: &[(Observation, PredictOptions)]) -> Result<Tensor> {
        let s = self.info.image_size;
        let per_sample = batch
            .iter()
            .map(|(obs, _)| {
                let im = &obs.images[0];
                let sized: RgbImage = if (im.width, im.height) == (s, s) { im.clone() } else { resize_bicubic_pil(im, s, s) };
                pixels_from_rgb8(&[sized.data.as_slice()], (s, s), &NORMS, &self.opts.device, self.opts.dtype)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::cat(&per_sample, 0)?)
    }
}

/// One sample's LLM input and its parts.
struct Assembled {
    embeds: Tensor,
    len: usize,
    patches: Tensor,
    /// Prompt embeddings after BOS, up to and including `▁` (UaOR's optional `instruction` part).
    text: Tensor,
}

impl CogAct {
    /// `BOS ‖ patches ‖ prompt[1..] ‖ ▁ ‖ </s>`.
    fn assemble(&self, instruction: &str, patches: Tensor) -> Result<Assembled> {
        let ids = self.prompt_ids(instruction)?;
        let n = ids.len();
        let emb = self.decoder.embed(&Tensor::new(ids.as_slice(), &self.opts.device)?)?;
        let embeds = Tensor::cat(&[&emb.narrow(0, 0, 1)?, &patches, &emb.narrow(0, 1, n - 1)?], 0)?;
        let len = embeds.dim(0)?;
        Ok(Assembled { embeds, len, patches, text: emb.narrow(0, 1, n - 2)? })
    }

    /// Right-pads the sequences to one length under a causal mask (padding keys masked).
    fn pad(&self, seqs: &[Assembled]) -> Result<(Tensor, AttentionMask)> {
        let embeds: Vec<&Tensor> = seqs.iter().map(|s| &s.embeds).collect();
        pad_batch(&embeds, AttentionMask::causal())
    }

    /// Memory = the projected patches (plus the prompt if a request selects it); entropy on the
    /// cognition position only.
    fn uaor_samples(&self, seqs: &[Assembled], batch: &[(Observation, PredictOptions)]) -> Result<Vec<UaorSample>> {
        seqs.iter()
            .zip(batch)
            .map(|(s, (_, o))| {
                let parts = o.uaor.as_ref().map(|p| p.memory).unwrap_or_default();
                Ok(UaorSample { memory: uaor::build_memory(&parts, Some(&s.patches), None, Some(&s.text))?, action_positions: vec![s.len - 1] })
            })
            .collect()
    }

    /// The VLM pass: `[B, d]` f32 cognition features and per-sample traces.
    pub fn cognition(&self, batch: &[(Observation, PredictOptions)]) -> Result<(Tensor, Vec<Option<Trace>>)> {
        for (i, (obs, o)) in batch.iter().enumerate() {
            self.validate(i, obs, o)?;
        }
        let patches = self.projector.forward(&self.vision.forward(&self.pixels(batch)?)?)?;
        let seqs = batch.iter().enumerate().map(|(b, (obs, _))| self.assemble(&obs.instruction, patches.get(b)?)).collect::<Result<Vec<_>>>()?;
        let (embeds, mask) = self.pad(&seqs)?;
        let samples = self.uaor_samples(&seqs, batch)?;
        let requests = batch.iter().map(|(_, o)| SampleRequest { params: o.uaor.clone(), trace: o.trace }).collect();
        let mut controller = Controller::new(self.decoder.num_layers(), requests)?;
        let out = self.decoder.forward(DecoderInput::new(&embeds, &mask).with_uaor(Uaor { controller: &mut controller, samples: &samples }))?;
        let rows = seqs.iter().enumerate().map(|(b, s)| Ok(out.hidden.get(b)?.get(s.len - 1)?)).collect::<Result<Vec<_>>>()?;
        Ok((Tensor::stack(&rows, 0)?.to_dtype(DType::F32)?, controller.traces()))
    }

    /// A request's sampler settings: the model's sampler, the request's steps and guidance.
    fn sampling_for(&self, o: &PredictOptions) -> Result<SamplingConfig> {
        let d = self.opts.sampling;
        let s = SamplingConfig { sampler: d.sampler, steps: o.steps.unwrap_or(d.steps), guidance: o.guidance.unwrap_or(d.guidance) };
        s.validate()?;
        if s.uses_guidance() && !self.dit.has_uncondition() {
            return Err(Error::InvalidInput {
                field: "guidance".into(),
                message: "this action model has no unconditional vector: guidance must be <= 1".into(),
            });
        }
        Ok(s)
    }

    /// The DiT pass for `cognition` `[B, d]`: `[B, horizon, action_dim]` raw samples. Samples
    /// sharing sampler, steps and guidance on/off run as one batch.
    pub fn sample_actions(&self, cognition: &Tensor, batch: &[(Observation, PredictOptions)]) -> Result<Tensor> {
        let configs = batch.iter().map(|(_, o)| self.sampling_for(o)).collect::<Result<Vec<_>>>()?;
        let mut groups: BTreeMap<(SamplerKind, usize, bool), Vec<usize>> = BTreeMap::new();
        for (i, c) in configs.iter().enumerate() {
            groups.entry((c.sampler, c.steps, c.uses_guidance())).or_default().push(i);
        }
        let mut rows: Vec<Option<Tensor>> = vec![None; batch.len()];
        for idx in groups.values() {
            let out = self.sample_group(cognition, batch, &configs, idx)?;
            for (j, &i) in idx.iter().enumerate() {
                rows[i] = Some(out.get(j)?);
            }
        }
        let rows = rows.into_iter().map(|r| r.ok_or_else(|| Error::Config("a sample was not sampled".into()))).collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&rows, 0)?)
    }

    fn sample_group(&self, cognition: &Tensor, batch: &[(Observation, PredictOptions)], configs: &[SamplingConfig], idx: &[usize]) -> Result<Tensor> {
        let (t, c, dev) = (self.info.horizon, self.info.action_dim, self.dit.device().clone());
        let plan = SamplingPlan::new(self.dit.config().diffusion_steps, &configs[idx[0]])?;
        let ids = Tensor::new(idx.iter().map(|&i| i as u32).collect::<Vec<_>>().as_slice(), cognition.device())?;
        let cond = cognition.index_select(&ids, 0)?.unsqueeze(1)?.to_device(&dev)?;
        let mut streams: Vec<NoiseStream> = idx.iter().map(|&i| NoiseStream::new(&batch[i].1, t * c)).collect();
        let first: Vec<f32> = streams.iter_mut().flat_map(|s| s.first.take().unwrap_or_default()).collect();
        let noise = Tensor::from_vec(first, (idx.len(), t, c), &dev)?;
        let scales = configs[idx[0]]
            .uses_guidance()
            .then(|| Tensor::from_vec(idx.iter().map(|&i| configs[i].guidance).collect::<Vec<_>>(), (idx.len(), 1, 1), &dev))
            .transpose()?;
        let mut step_noise = || -> Result<Tensor> {
            let v: Vec<f32> = streams.iter_mut().flat_map(|s| s.rng.normal(t * c, 0.0, 1.0)).collect();
            Ok(Tensor::from_vec(v, (idx.len(), t, c), &dev)?)
        };
        self.dit.sample(&plan, &cond, noise, scales.as_ref(), &mut step_noise)
    }

    /// Clip to [−1, 1], binarize the gripper at 0.5, un-normalize where the mask is set.
    fn postprocess(&self, raw: &Tensor) -> Result<Vec<Vec<f64>>> {
        let rows = raw.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        if rows.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::Config("the action model produced a non-finite action; nothing is sent".into()));
        }
        rows.iter()
            .map(|r| {
                let mut a: Vec<f32> = r.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
                a[GRIPPER_DIM] = if a[GRIPPER_DIM] < 0.5 { 0.0 } else { 1.0 };
                unnormalize_q01_q99_with_eps(&a, &self.action_stats, 0.0)
            })
            .collect()
    }

    /// Both passes: cognition features, raw samples and traces.
    pub fn forward(&self, batch: &[(Observation, PredictOptions)]) -> Result<CogactForward> {
        let (cognition, traces) = self.cognition(batch)?;
        let samples = self.sample_actions(&cognition, batch)?;
        Ok(CogactForward { cognition, samples, traces })
    }
}

/// One request's Gaussian draws: the initial noise (explicit, or the seed's first draws), then
/// DDPM's per-step noise from the same seeded stream ([`Rng`], which the PyTorch reference
/// ports, so a seed reproduces across both).
struct NoiseStream {
    first: Option<Vec<f32>>,
    rng: Rng,
}

impl NoiseStream {
    fn new(o: &PredictOptions, n: usize) -> Self {
        let mut rng = Rng::new(o.seed.unwrap_or_else(random_seed));
        let drawn = rng.normal(n, 0.0, 1.0);
        Self { first: Some(o.noise.clone().unwrap_or(drawn)), rng }
    }
}

impl Policy for CogAct {
    fn decoder_mut(&mut self) -> &mut Decoder {
        &mut self.decoder
    }

    fn tokenizer(&self) -> Option<&Tokenizer> {
        Some(&self.tokenizer)
    }

    fn info(&self) -> &PolicyInfo {
        &self.info
    }

    fn predict(&self, batch: &[(Observation, PredictOptions)]) -> Result<Vec<Prediction>> {
        let out = self.forward(batch)?;
        out.traces
            .into_iter()
            .enumerate()
            .map(|(b, trace)| Ok(Prediction { actions: self.postprocess(&out.samples.get(b)?)?, trace: trace.map(PolicyTrace::Single) }))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequential_names_map_fc_to_sequential_indices() {
        assert_eq!(sequential_name("projector.projector.fc1.weight"), "projector.projector.0.weight");
        assert_eq!(sequential_name("projector.projector.fc3.bias"), "projector.projector.4.bias");
        assert_eq!(sequential_name("llm_backbone.llm.lm_head.weight"), "llm_backbone.llm.lm_head.weight");
    }
}
