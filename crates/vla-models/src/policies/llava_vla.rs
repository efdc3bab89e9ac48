//! LLaVA-VLA (0.5B, CALVIN): static + gripper cameras on one 334×334 canvas → SigLIP (last
//! layer deleted, no post-norm) → `mlp2x_gelu` projector (+ `image_newline`) spliced into a
//! Qwen2 chat prompt with 15 proprio bin tokens; greedy decoding of 5 × 7 action-bin tokens
//! with a KV cache. UaOR runs at every decoding step: Action Entropy on the forward's last
//! position, memory = the visual tokens + the proprio tokens' input embeddings.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;
use serde_json::Value;
use uaor::{Controller, SampleRequest, Trace};

use super::{Observation, Policy, PolicyInfo, PolicyTrace, PredictOptions, Prediction};
use crate::checkpoint::{get_checked, load_tokenizer, RobotObsStats, Tokenizer, Weights};
use crate::decoder::{AttentionMask, Decoder, DecoderConfig, DecoderInput, KvCache, LmHead, Uaor, UaorSample};
use crate::image::{pil_resize, PilFilter, RgbImage};
use crate::projector::GeluMlp;
use crate::vision::siglip_hf::{SiglipHf, SiglipVisionConfig};
use crate::vision::{pixels_from_rgb8, PixelNorm};
use crate::{Error, Result};

pub const SYSTEM_PROMPT: &str = "A chat between a curious human and an artificial intelligence robot. \
The robot provides actions to follow out the user's instructions.";
pub const HORIZON: usize = 5;
pub const ACTION_DIM: usize = 7;
pub const PROPRIO_DIM: usize = 15;
/// 5 steps × 7 dims, step-major.
pub const NUM_ACTION_TOKENS: usize = HORIZON * ACTION_DIM;
const NUM_BINS: usize = 256;
/// Each camera's slot on the canvas (W × H); static on top, gripper below.
const CAMERA_W: usize = 334;
const CAMERA_H: usize = 167;
const CAMERAS: [&str; 2] = ["static", "gripper"];
const STATS_FILE: &str = "statistics.yaml";

/// Serving-side choices the checkpoint does not record.
#[derive(Clone, Debug)]
pub struct LlavaOptions {
    pub dtype: DType,
    pub device: Device,
    /// CALVIN `statistics.yaml`, or a directory holding one (default: the checkpoint's).
    pub statistics: Option<PathBuf>,
    /// Whether `image_newline` is part of the UaOR memory (spec open question; default yes).
    pub newline_in_memory: bool,
    pub default_uaor: Option<uaor::Params>,
    /// Load even when the checkpoint holds tensors the config does not use, with a warning.
    pub allow_unused_weights: bool,
}

impl Default for LlavaOptions {
    fn default() -> Self {
        Self { dtype: DType::BF16, device: Device::Cpu, statistics: None, newline_in_memory: true, default_uaor: None, allow_unused_weights: false }
    }
}

/// The LLaVA fields of `config.json` that change inference.
#[derive(Clone, Debug, Deserialize)]
pub struct LlavaConfig {
    pub model_type: String,
    #[serde(default = "default_aspect")]
    pub image_aspect_ratio: String,
    #[serde(default = "default_merge")]
    pub mm_patch_merge_type: String,
    #[serde(default = "default_projector")]
    pub mm_projector_type: String,
    pub mm_vision_tower: String,
    /// Size extension for small checkpoints (checkpoint-extensions.md).
    #[serde(default)]
    pub mm_vision_tower_config: Option<SiglipVisionConfig>,
}

fn default_aspect() -> String {
    "square".into()
}
fn default_merge() -> String {
    "flat".into()
}
fn default_projector() -> String {
    "linear".into()
}

impl LlavaConfig {
    /// Refuses the settings this port does not implement, naming them.
    fn check(&self) -> Result<()> {
        if self.model_type != "llava_qwen" {
            return Err(Error::Config(format!("model_type `{}` is not `llava_qwen`", self.model_type)));
        }
        // "pad" squares the image with the mean colour: a no-op on the square canvas.
        if !matches!(self.image_aspect_ratio.as_str(), "square" | "pad") {
            return Err(Error::Config(format!("image_aspect_ratio `{}` is not supported (square, pad)", self.image_aspect_ratio)));
        }
        if self.mm_projector_type != "mlp2x_gelu" {
            return Err(Error::Config(format!("mm_projector_type `{}` is not supported (mlp2x_gelu)", self.mm_projector_type)));
        }
        self.appends_newline().map(|_| ())
    }

    /// LLaVA-NeXT appends `image_newline` to a single image's tokens only under `*unpad`.
    fn appends_newline(&self) -> Result<bool> {
        match self.mm_patch_merge_type.as_str() {
            "flat" | "spatial" => Ok(false),
            "spatial_unpad" => Ok(true),
            other => Err(Error::Config(format!("mm_patch_merge_type `{other}` is not supported (flat, spatial, spatial_unpad)"))),
        }
    }

    fn tower(&self) -> Result<SiglipVisionConfig> {
        match &self.mm_vision_tower_config {
            Some(c) => Ok(c.clone()),
            None => SiglipVisionConfig::from_id(&self.mm_vision_tower),
        }
    }
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.into(), source })?;
    serde_json::from_str(&text).map_err(|source| Error::Json { path: path.into(), source })
}

/// The Qwen2 fields live at the top level of a `llava_qwen` config.
fn decoder_config(raw: &Value) -> Result<DecoderConfig> {
    let mut v = raw.clone();
    v["model_type"] = Value::from("qwen2");
    serde_json::from_value(v).map_err(|e| Error::Config(format!("llava_qwen language fields: {e}")))
}

/// OpenVLA-style action tokenizer on the last 256 ids of the base vocabulary `vocab`.
#[derive(Clone, Debug)]
pub struct BinTokenizer {
    vocab: i64,
    edges: Vec<f64>,
    centers: Vec<f64>,
}

impl BinTokenizer {
    pub fn new(vocab: usize) -> Result<Self> {
        if vocab < NUM_BINS {
            return Err(Error::Config(format!("tokenizer vocabulary {vocab} is smaller than the {NUM_BINS} bins")));
        }
        // numpy's linspace(-1, 1, 256): i * step + start, the last edge exactly 1.
        let step = 2.0 / (NUM_BINS - 1) as f64;
        let mut edges: Vec<f64> = (0..NUM_BINS).map(|i| i as f64 * step - 1.0).collect();
        edges[NUM_BINS - 1] = 1.0;
        let centers = edges.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        Ok(Self { vocab: vocab as i64, edges, centers })
    }

    /// `V - k`, `k` = the number of edges ≤ clip(v) (numpy `digitize`, 1..=256).
    pub fn encode(&self, v: f64) -> u32 {
        let v = v.clamp(-1.0, 1.0);
        let k = self.edges.partition_point(|&e| e <= v) as i64;
        (self.vocab - k) as u32
    }

    /// The bin centre of `id`; ids outside the bins clip to the first or last centre.
    pub fn decode(&self, id: u32) -> f64 {
        let idx = (self.vocab - id as i64 - 1).clamp(0, self.centers.len() as i64 - 1);
        self.centers[idx as usize]
    }
}

/// Static (rows 0..167) over gripper (rows 167..334), each Lanczos-resized to 334×167.
pub fn composite(static_img: &RgbImage, gripper: &RgbImage) -> RgbImage {
    let top = pil_resize(static_img, CAMERA_W, CAMERA_H, PilFilter::Lanczos);
    let bottom = pil_resize(gripper, CAMERA_W, CAMERA_H, PilFilter::Lanczos);
    let mut data = top.data;
    data.extend_from_slice(&bottom.data);
    RgbImage { width: CAMERA_W, height: 2 * CAMERA_H, data }
}

/// The LLaVA-VLA policy.
pub struct LlavaVla {
    tower: SiglipHf,
    projector: GeluMlp,
    newline: Option<Tensor>,
    decoder: Decoder,
    tokenizer: Tokenizer,
    bins: BinTokenizer,
    stats: RobotObsStats,
    opts: LlavaOptions,
    info: PolicyInfo,
}

impl LlavaVla {
    /// Loads `dir`; bf16 on the CPU serves bf16 matrices beside f32 activations
    /// ([`crate::nn::served_as`]).
    pub fn load(dir: &Path, opts: LlavaOptions) -> Result<Self> {
        let device = opts.device.clone();
        crate::nn::served_as(opts.dtype, &device, |dtype| Self::load_in(dir, LlavaOptions { dtype, ..opts }))
    }

    fn load_in(dir: &Path, opts: LlavaOptions) -> Result<Self> {
        let raw = read_json(&dir.join("config.json"))?;
        let cfg: LlavaConfig = serde_json::from_value(raw.clone()).map_err(|e| Error::Config(format!("{}: {e}", dir.display())))?;
        cfg.check()?;
        let text = decoder_config(&raw)?;
        let (vb, used) = Weights::open(dir)?.logged_var_builder(opts.dtype, &opts.device);
        let tower = Self::load_tower(&cfg, &vb)?;
        let projector = Self::load_projector(tower.config().hidden_size, &vb)?;
        let d = text.hidden_size;
        let newline = cfg.appends_newline()?.then(|| get_checked(&vb.pp("model"), d, "image_newline")).transpose()?;
        let tied = text.tied_embeddings()?;
        let head = if tied { LmHead::Tied } else { LmHead::Separate(vb.pp("lm_head")) };
        let decoder = Decoder::new(&text, vb.pp("model"), head)?;
        used.check(&Self::never_read(&tower, tied), opts.allow_unused_weights)?;
        let tokenizer = load_tokenizer(dir)?;
        let bins = BinTokenizer::new(tokenizer.get_vocab_size(false))?;
        let stats_path = match &opts.statistics {
            Some(p) if p.is_dir() => p.join(STATS_FILE),
            Some(p) => p.clone(),
            None => dir.join(STATS_FILE),
        };
        let stats = RobotObsStats::load(&stats_path, PROPRIO_DIM)?;
        let info = PolicyInfo {
            family: "llava-vla".into(),
            cameras: CAMERAS.iter().map(|s| s.to_string()).collect(),
            min_images: None,
            image_size: tower.config().image_size,
            proprio_dim: Some(PROPRIO_DIM),
            action_dim: ACTION_DIM,
            horizon: HORIZON,
            num_layers: decoder.num_layers(),
            default_uaor: opts.default_uaor.clone(),
            action_low: vec![-1.0; ACTION_DIM],
            action_high: vec![1.0; ACTION_DIM],
            sampling: None,
        };
        Ok(Self { tower, projector, newline, decoder, tokenizer, bins, stats, opts, info })
    }

    /// The stored layers are the configured depth minus the deleted last one.
    fn load_tower(cfg: &LlavaConfig, vb: &VarBuilder) -> Result<SiglipHf> {
        let tc = cfg.tower()?;
        let stored = tc.num_hidden_layers.checked_sub(1).filter(|&n| n > 0).ok_or_else(|| Error::Config("vision tower needs ≥ 2 configured layers".into()))?;
        SiglipHf::new(&tc, stored, vb.pp("model.vision_tower.vision_tower.vision_model"))
    }

    /// The official layout's tensors that inference never reads (strict weights): the tower's
    /// parts after LLaVA's read-out, the LLM's rotary buffers and, with tied embeddings, a
    /// saved `lm_head.weight` (the head is `embed_tokens`, as transformers ties it).
    fn never_read(tower: &SiglipHf, tied: bool) -> Vec<String> {
        let mut names = tower.never_read("model.vision_tower.vision_tower.vision_model");
        names.extend(Decoder::never_read("model"));
        names.extend(tied.then(|| "lm_head.weight".to_string()));
        names
    }

    /// `mlp2x_gelu` is `nn.Sequential(Linear, GELU, Linear)`: keys `.0` and `.2`.
    fn load_projector(in_dim: usize, vb: &VarBuilder) -> Result<GeluMlp> {
        let renamed = vb.clone().rename_f(|n: &str| n.replace("mm_projector.fc1.", "mm_projector.0.").replace("mm_projector.fc2.", "mm_projector.2."));
        GeluMlp::new(in_dim, 2, renamed.pp("model.mm_projector"))
    }

    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    pub fn bins(&self) -> &BinTokenizer {
        &self.bins
    }

    /// The 15 proprio bin ids: `((obs - mean) / (std + 1e-5)) / 3`, then the bin tokenizer.
    pub fn proprio_ids(&self, robot_obs: &[f32]) -> Result<Vec<u32>> {
        if robot_obs.len() != PROPRIO_DIM || robot_obs.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidInput {
                field: "proprio".into(),
                message: format!("expected {PROPRIO_DIM} finite robot_obs values, got {}", robot_obs.len()),
            });
        }
        let s = &self.stats;
        Ok(robot_obs.iter().enumerate().map(|(i, &v)| self.bins.encode(((v as f64 - s.mean[i]) / (s.std[i] + 1e-5)) / 3.0)).collect())
    }

    fn tokenize(&self, text: &str) -> Result<Vec<u32>> {
        let enc =
            self.tokenizer.encode(text, false).map_err(|e| Error::InvalidInput { field: "instruction".into(), message: format!("cannot tokenize: {e}") })?;
        Ok(enc.get_ids().to_vec())
    }

    /// Text ids before the image, and after it (instruction, proprio ids, assistant header).
    pub fn prompt_ids(&self, instruction: &str, proprio: &[u32]) -> Result<(Vec<u32>, Vec<u32>)> {
        let head = self.tokenize(&format!("<|im_start|>system\n{SYSTEM_PROMPT}<|im_end|>\n<|im_start|>user\n"))?;
        let mut tail = self.tokenize(&format!("\n{instruction}\n"))?;
        tail.extend_from_slice(proprio);
        tail.extend(self.tokenize("<|im_end|>\n<|im_start|>assistant\n")?);
        Ok((head, tail))
    }

    /// The canvas pixels `[1, 3, S, S]` (PIL bicubic to the tower size, SigLIP normalization).
    pub fn pixels(&self, obs: &Observation) -> Result<Tensor> {
        let s = self.info.image_size;
        let canvas = pil_resize(&composite(&obs.images[0], &obs.images[1]), s, s, PilFilter::Bicubic);
        pixels_from_rgb8(&[canvas.data.as_slice()], (s, s), &[PixelNorm::SIGLIP], &self.opts.device, self.opts.dtype)
    }

    /// The visual tokens as they enter the LM `[729 or 730, d]`.
    pub fn visual_tokens(&self, obs: &Observation) -> Result<Tensor> {
        let tokens = self.projector.forward(&self.tower.forward(&self.pixels(obs)?)?)?.get(0)?;
        match &self.newline {
            Some(nl) => Ok(Tensor::cat(&[&tokens, &nl.unsqueeze(0)?], 0)?),
            None => Ok(tokens),
        }
    }

    fn validate(&self, obs: &Observation) -> Result<()> {
        if obs.images.len() != CAMERAS.len() {
            return Err(Error::InvalidInput { field: "images".into(), message: format!("expected 2 images (static, gripper), got {}", obs.images.len()) });
        }
        match &obs.proprio {
            Some(p) => self.proprio_ids(p).map(|_| ()),
            None => Err(Error::InvalidInput { field: "proprio".into(), message: format!("this model needs {PROPRIO_DIM} robot_obs values") }),
        }
    }
}

/// A prompt ready for the LM and the observation memory UaOR reinjects.
struct Prepared {
    embeds: Tensor,
    memory: Tensor,
}

/// Result of one request: generated ids and, per generating forward, its trace.
#[derive(Clone, Debug)]
pub struct Generation {
    pub tokens: Vec<u32>,
    pub steps: Option<Vec<Trace>>,
}

impl LlavaVla {
    fn prepare(&self, obs: &Observation, opts: &PredictOptions) -> Result<Prepared> {
        let proprio = self.proprio_ids(obs.proprio.as_deref().unwrap_or(&[]))?;
        let (head, tail) = self.prompt_ids(&obs.instruction, &proprio)?;
        let visual = self.visual_tokens(obs)?;
        let dev = &self.opts.device;
        let embeds = Tensor::cat(
            &[self.decoder.embed(&Tensor::new(head.as_slice(), dev)?)?, visual.clone(), self.decoder.embed(&Tensor::new(tail.as_slice(), dev)?)?],
            0,
        )?;
        let vision = match (&self.newline, self.opts.newline_in_memory) {
            (Some(_), false) => visual.narrow(0, 0, visual.dim(0)? - 1)?,
            _ => visual,
        };
        let proprio_emb = self.decoder.embed(&Tensor::new(proprio.as_slice(), dev)?)?;
        let parts = opts.uaor.as_ref().map(|p| p.memory).unwrap_or_default();
        let memory = uaor::build_memory(&parts, Some(&vision), Some(&proprio_emb), None)?;
        let memory = memory.unwrap_or(proprio_emb);
        Ok(Prepared { embeds: embeds.unsqueeze(0)?, memory })
    }

    /// One forward over `x` `[1, S, d]` with the cache; UaOR measures the last position.
    fn step(&self, x: &Tensor, cache: &mut KvCache, memory: &Tensor, opts: &PredictOptions) -> Result<(u32, Option<Trace>)> {
        let s = x.dim(1)?;
        let samples = [UaorSample { memory: Some(memory.clone()), action_positions: vec![s - 1] }];
        let mut controller = Controller::new(self.decoder.num_layers(), vec![SampleRequest { params: opts.uaor.clone(), trace: opts.trace }])?;
        let mask = AttentionMask::causal();
        let input = DecoderInput::new(x, &mask).with_cache(cache).with_uaor(Uaor { controller: &mut controller, samples: &samples });
        let out = self.decoder.forward(input)?;
        let logits = self.decoder.logits(&out.hidden.get(0)?.narrow(0, s - 1, 1)?)?;
        let trace = controller.traces().into_iter().next().flatten();
        Ok((argmax(&logits.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?)?, trace))
    }

    /// Greedy decoding of the 35 action tokens for one observation.
    pub fn generate(&self, obs: &Observation, opts: &PredictOptions) -> Result<Generation> {
        self.generate_tokens(obs, opts, NUM_ACTION_TOKENS)
    }

    /// Greedy decoding of the first `n` action tokens (`n = 1` is the prefill alone, which
    /// the benchmark separates from per-token decoding).
    pub fn generate_tokens(&self, obs: &Observation, opts: &PredictOptions, n: usize) -> Result<Generation> {
        self.validate(obs)?;
        let p = self.prepare(obs, opts)?;
        let mut cache = KvCache::new(self.decoder.num_layers());
        let (mut tokens, mut steps) = (Vec::with_capacity(n), Vec::new());
        let mut x = p.embeds;
        while tokens.len() < n {
            let (tok, trace) = self.step(&x, &mut cache, &p.memory, opts)?;
            tokens.push(tok);
            steps.extend(trace);
            x = self.decoder.embed(&Tensor::new(&[tok], &self.opts.device)?)?.unsqueeze(0)?;
        }
        let traced = opts.trace || opts.uaor.is_some();
        Ok(Generation { tokens, steps: (traced && steps.len() == n).then_some(steps) })
    }

    /// 35 ids → 5 × 7 actions (bin centres, step-major), gripper to ±1.
    pub fn actions(&self, tokens: &[u32]) -> Vec<Vec<f64>> {
        tokens
            .chunks(ACTION_DIM)
            .map(|c| {
                let mut a: Vec<f64> = c.iter().map(|&t| self.bins.decode(t)).collect();
                if let Some(g) = a.last_mut() {
                    *g = if *g > 0.0 { 1.0 } else { -1.0 };
                }
                a
            })
            .collect()
    }
}

/// Index of the first maximum (torch's argmax tie rule).
fn argmax(v: &[f32]) -> Result<u32> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &x) in v.iter().enumerate() {
        if x.is_nan() {
            return Err(Error::Config("the model produced NaN logits".into()));
        }
        if best.is_none_or(|(_, b)| x > b) {
            best = Some((i, x));
        }
    }
    best.map(|(i, _)| i as u32).ok_or_else(|| Error::Config("empty logits".into()))
}

impl Policy for LlavaVla {
    fn decoder_mut(&mut self) -> &mut Decoder {
        &mut self.decoder
    }

    fn tokenizer(&self) -> Option<&Tokenizer> {
        Some(&self.tokenizer)
    }

    fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// Each sample decodes on its own (own cache, own UaOR decisions).
    fn predict(&self, batch: &[(Observation, PredictOptions)]) -> Result<Vec<Prediction>> {
        batch
            .iter()
            .map(|(obs, opts)| {
                let g = self.generate(obs, opts)?;
                Ok(Prediction { actions: self.actions(&g.tokens), trace: g.steps.map(|steps| PolicyTrace::Steps { steps }) })
            })
            .collect()
    }
}
