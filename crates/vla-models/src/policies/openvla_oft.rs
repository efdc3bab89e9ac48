//! OpenVLA-OFT: fused DINOv2+SigLIP patches and a proprio token spliced after BOS into a
//! Llama-2 run with fully bidirectional attention; 56 zeroed action slots read out one
//! position early by the L1 MLPResNet head; un-normalized with the checkpoint's statistics.
//! UaOR measures Action Entropy on the action slots and reinjects the 513 observation tokens.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;
use uaor::{Controller, SampleRequest};

use super::{Observation, Policy, PolicyInfo, PolicyTrace, PredictOptions, Prediction};
use crate::checkpoint::{find_oft_head, load_state_dict, load_tokenizer, token_id, DatasetStatistics, NormStats, Tokenizer, WeightUse, Weights};
use crate::decoder::{pad_batch, AttentionMask, Decoder, DecoderConfig, DecoderInput, LmHead, Uaor, UaorSample};
use crate::heads::MlpResNetHead;
use crate::image::{prepare, RgbImage};
use crate::normalize::{action_bounds, normalize_bounds_q01_q99, unnormalize_bounds_q01_q99};
use crate::projector::GeluMlp;
use crate::vision::{pixels_from_rgb8, FusedBackbone, PixelNorm, PrismaticVisionConfig};
use crate::{Error, Result};

/// The eval-time centre crop keeps 90 % of the area (trained with random 90 % crops).
const CROP_SCALE: f64 = 0.9;
const CAMERA_NAMES: [&str; 3] = ["primary", "wrist", "wrist_2"];

/// Which logit rows give the Action Entropy (spec: they differ by one position).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EntropyPositions {
    /// The author's `logits[:, -57:-1]`: the 56 placeholders before `</s>`.
    #[default]
    Placeholders,
    /// The head's read-out rows `[L-58, L-2)`.
    Readout,
}

/// Serving-side choices a checkpoint does not record.
#[derive(Clone, Debug)]
pub struct OftOptions {
    pub dtype: DType,
    pub device: Device,
    pub unnorm_key: Option<String>,
    /// Images per observation (LIBERO: 2, primary then wrist).
    pub num_images: usize,
    pub center_crop: bool,
    pub entropy_positions: EntropyPositions,
    /// Actions per chunk; `None` = the platform table (LIBERO 8, ALOHA 25, Bridge 5).
    pub chunk: Option<usize>,
    pub default_uaor: Option<uaor::Params>,
    /// LIBERO's client-side gripper convention: `g ← -sign(2g - 1)` (off: as upstream's server).
    pub libero_gripper: bool,
    /// Load even when the checkpoint holds tensors the config does not use (a deliberately
    /// truncated model), with a warning; off: an error naming them.
    pub allow_unused_weights: bool,
}

impl Default for OftOptions {
    fn default() -> Self {
        Self {
            dtype: DType::BF16,
            device: Device::Cpu,
            unnorm_key: None,
            num_images: 2,
            center_crop: true,
            entropy_positions: EntropyPositions::Placeholders,
            chunk: None,
            default_uaor: None,
            libero_gripper: false,
            allow_unused_weights: false,
        }
    }
}

/// The `config.json` fields OpenVLA-OFT inference uses.
#[derive(Clone, Debug, Deserialize)]
pub struct OftConfig {
    pub model_type: String,
    #[serde(default = "default_arch")]
    pub arch_specifier: String,
    pub text_config: DecoderConfig,
    #[serde(flatten)]
    pub vision: PrismaticVisionConfig,
}

fn default_arch() -> String {
    "no-align+fused-gelu-mlp".into()
}

/// Special token ids, read from the checkpoint's tokenizer.
#[derive(Clone, Copy, Debug)]
struct Specials {
    bos: u32,
    eos: u32,
    space: u32,
}

pub struct OpenVlaOft {
    vision: FusedBackbone,
    projector: GeluMlp,
    proprio_projector: Option<GeluMlp>,
    decoder: Decoder,
    head: MlpResNetHead,
    tokenizer: Tokenizer,
    specials: Specials,
    action_stats: NormStats,
    proprio_stats: Option<NormStats>,
    opts: OftOptions,
    info: PolicyInfo,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.into(), source })?;
    serde_json::from_str(&text).map_err(|source| Error::Json { path: path.into(), source })
}

/// LIBERO's gripper post-processing (spec §11): binarize to ±1, then flip the sign
/// (-1 open, +1 close). `sign(0) = 0` as numpy's.
pub fn libero_gripper(g: f64) -> f64 {
    let x = 2.0 * g - 1.0;
    -(if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    })
}

/// Actions per chunk for the platforms OFT was trained on.
fn platform_chunk(action_dim: usize, proprio_dim: Option<usize>) -> usize {
    match (action_dim, proprio_dim) {
        (14, _) => 25,
        (7, Some(7)) => 5,
        _ => 8,
    }
}

impl OpenVlaOft {
    /// Loads `dir`; bf16 on the CPU serves bf16 matrices beside f32 activations
    /// ([`crate::nn::served_as`]).
    pub fn load(dir: &Path, opts: OftOptions) -> Result<Self> {
        let device = opts.device.clone();
        crate::nn::served_as(opts.dtype, &device, |dtype| Self::load_in(dir, OftOptions { dtype, ..opts }))
    }

    fn load_in(dir: &Path, opts: OftOptions) -> Result<Self> {
        let cfg: OftConfig = read_json(&dir.join("config.json"))?;
        if cfg.model_type != "openvla" {
            return Err(Error::Config(format!("{}: model_type `{}` is not `openvla`", dir.display(), cfg.model_type)));
        }
        let (dtype, dev) = (opts.dtype, opts.device.clone());
        let (vb, used) = Weights::open(dir)?.logged_var_builder(dtype, &dev);
        let vision = FusedBackbone::new(&cfg.vision, vb.pp("vision_backbone"))?;
        let projector = GeluMlp::vision(&cfg.arch_specifier, vision.embed_dim(), vb.pp("projector"))?;
        let decoder = Decoder::new(&cfg.text_config, vb.pp("language_model.model"), LmHead::Separate(vb.pp("language_model.lm_head")))?;
        used.check(&Self::never_read(&vision), opts.allow_unused_weights)?;
        let d = cfg.text_config.hidden_size;
        let (hvb, head_used) = Self::head_vb(dir, "action_head", dtype, &dev)?;
        let head = MlpResNetHead::new(d, hvb.pp("model"))?;
        head_used.check(&[], opts.allow_unused_weights)?;
        let proprio_projector = match find_oft_head(dir, "proprio_projector") {
            Ok(_) => {
                let (pvb, proprio_used) = Self::head_vb(dir, "proprio_projector", dtype, &dev)?;
                let in_dim = pvb.pp("fc1").get_unchecked("weight")?.dim(1)?;
                let projector = GeluMlp::new(in_dim, 2, pvb)?;
                proprio_used.check(&[], opts.allow_unused_weights)?;
                Some(projector)
            }
            Err(_) => None,
        };
        let stats = DatasetStatistics::load(dir)?;
        let entry = stats.select(opts.unnorm_key.as_deref())?;
        let tokenizer = load_tokenizer(dir)?;
        let specials = Specials { bos: token_id(&tokenizer, "<s>")?, eos: token_id(&tokenizer, "</s>")?, space: token_id(&tokenizer, "\u{2581}")? };
        let proprio_dim = proprio_projector.as_ref().map(|_| entry.proprio().map(NormStats::dim)).transpose()?;
        let info = Self::make_info(&opts, &vision, &decoder, &head, proprio_dim, &entry.action)?;
        Ok(Self {
            vision,
            projector,
            proprio_projector,
            decoder,
            head,
            tokenizer,
            specials,
            action_stats: entry.action.clone(),
            proprio_stats: entry.proprio.clone(),
            opts,
            info,
        })
    }

    /// A head file (`.pt` or `.safetensors`, `module.` stripped) as a var builder, with the
    /// log of what the head reads (every tensor of the file: heads have no unused parts).
    fn head_vb(dir: &Path, stem: &str, dtype: DType, dev: &Device) -> Result<(VarBuilder<'static>, WeightUse)> {
        let file = find_oft_head(dir, stem)?;
        let tensors = load_state_dict(&file.path)?.into_iter().map(|(k, t)| Ok((k, crate::checkpoint::convert(t, dtype)?))).collect::<Result<_>>()?;
        Ok(WeightUse::logged_tensors(tensors, &file.path, dtype, dev))
    }

    /// The official layout's tensors that inference never reads (strict weights): the ViTs'
    /// parts behind Prismatic's read-out and the LLM's rotary buffers.
    fn never_read(vision: &FusedBackbone) -> Vec<String> {
        let mut names = vision.never_read(["vision_backbone.featurizer", "vision_backbone.fused_featurizer"]);
        names.extend(Decoder::never_read("language_model.model"));
        names
    }

    fn make_info(
        opts: &OftOptions,
        vision: &FusedBackbone,
        decoder: &Decoder,
        head: &MlpResNetHead,
        proprio_dim: Option<usize>,
        action: &NormStats,
    ) -> Result<PolicyInfo> {
        let action_dim = head.action_dim();
        if action.dim() != action_dim {
            return Err(Error::Config(format!("action statistics have {} dims, the head predicts {action_dim}", action.dim())));
        }
        if !(1..=CAMERA_NAMES.len()).contains(&opts.num_images) {
            return Err(Error::Config(format!("num_images must be 1..=3, got {}", opts.num_images)));
        }
        let (action_low, action_high) = action_bounds(action)?;
        Ok(PolicyInfo {
            family: "openvla-oft".into(),
            cameras: CAMERA_NAMES[..opts.num_images].iter().map(|s| s.to_string()).collect(),
            min_images: None,
            image_size: vision.image_size(),
            proprio_dim,
            action_dim,
            horizon: opts.chunk.unwrap_or_else(|| platform_chunk(action_dim, proprio_dim)),
            num_layers: decoder.num_layers(),
            default_uaor: opts.default_uaor.clone(),
            action_low,
            action_high,
            sampling: None,
        })
    }

    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    /// Number of action slots: chunk × action dim (LIBERO 56).
    fn slots(&self) -> usize {
        self.info.horizon * self.info.action_dim
    }

    /// Prompt ids incl. BOS and the trailing "▁" (`P` in the spec).
    pub fn prompt_ids(&self, instruction: &str) -> Result<Vec<u32>> {
        let prompt = format!("In: What action should the robot take to {}?\nOut:", instruction.to_lowercase());
        let enc =
            self.tokenizer.encode(prompt, true).map_err(|e| Error::InvalidInput { field: "instruction".into(), message: format!("cannot tokenize: {e}") })?;
        let mut ids = enc.get_ids().to_vec();
        if ids.first() != Some(&self.specials.bos) {
            ids.insert(0, self.specials.bos);
        }
        if ids.last() != Some(&self.specials.space) {
            ids.push(self.specials.space);
        }
        Ok(ids)
    }

    /// The action-entropy rows of a sequence of length `len`.
    pub fn entropy_positions(&self, len: usize) -> Vec<usize> {
        let n = self.slots();
        match self.opts.entropy_positions {
            EntropyPositions::Placeholders => (len - n - 1..len - 1).collect(),
            EntropyPositions::Readout => (len - n - 2..len - 2).collect(),
        }
    }

    fn validate(&self, i: usize, obs: &Observation) -> Result<()> {
        let want = self.info.cameras.len();
        if obs.images.len() != want {
            return Err(Error::InvalidInput {
                field: "images".into(),
                message: format!("sample {i}: expected {want} images ({}), got {}", self.info.cameras.join(", "), obs.images.len()),
            });
        }
        match (&obs.proprio, self.info.proprio_dim) {
            (Some(p), Some(d)) if p.len() != d => {
                Err(Error::InvalidInput { field: "proprio".into(), message: format!("sample {i}: expected {d} values, got {}", p.len()) })
            }
            (Some(p), Some(_)) if p.iter().any(|v| !v.is_finite()) => {
                Err(Error::InvalidInput { field: "proprio".into(), message: format!("sample {i}: values must be finite") })
            }
            (None, Some(d)) => Err(Error::InvalidInput { field: "proprio".into(), message: format!("sample {i}: this model needs {d} proprio values") }),
            (Some(_), None) => Err(Error::InvalidInput { field: "proprio".into(), message: "this model takes no proprio".into() }),
            _ => Ok(()),
        }
    }

    /// `[B, 6n, 224, 224]` pixels, each image resized and cropped as requested.
    fn pixels(&self, batch: &[(Observation, PredictOptions)]) -> Result<Tensor> {
        let size = self.info.image_size;
        let per_sample = batch
            .iter()
            .map(|(obs, o)| {
                let crop = o.center_crop.unwrap_or(self.opts.center_crop).then_some(CROP_SCALE);
                let images: Vec<RgbImage> = obs.images.iter().map(|im| prepare(im, size, crop)).collect();
                let raw: Vec<&[u8]> = images.iter().map(|im| im.data.as_slice()).collect();
                pixels_from_rgb8(&raw, (size, size), &PixelNorm::PRISMATIC_FUSED, &self.opts.device, self.opts.dtype)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::cat(&per_sample, 0)?)
    }

    /// The proprio token `[B, 1, d]` (normalized, clipped, projected), if the model has one.
    fn proprio_tokens(&self, batch: &[(Observation, PredictOptions)]) -> Result<Option<Tensor>> {
        let (Some(proj), Some(stats)) = (&self.proprio_projector, &self.proprio_stats) else { return Ok(None) };
        let rows =
            batch.iter().map(|(obs, _)| normalize_bounds_q01_q99("proprio", obs.proprio.as_deref().unwrap_or(&[]), stats)).collect::<Result<Vec<_>>>()?;
        let flat: Vec<f32> = rows.concat();
        let t = Tensor::from_vec(flat, (batch.len(), stats.dim()), &self.opts.device)?.to_dtype(self.opts.dtype)?;
        Ok(Some(per_sample(&t, |row| proj.forward(row))?.unsqueeze(1)?))
    }
}

/// Runs `f` on each sample `[1, ..]` of `x` and concatenates. For layers with few rows per
/// sample (proprio projector, action head): gemm picks its kernel by the row count (gemv,
/// small-matrix dot kernels, blocked gemm), so batching those rows would round a sample's
/// answer differently from a solo run.
fn per_sample(x: &Tensor, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let rows = (0..x.dim(0)?).map(|b| f(&x.narrow(0, b, 1)?)).collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&rows, 0)?)
}

/// One sample's assembled LLM input and where its parts sit.
struct Assembled {
    embeds: Tensor,
    len: usize,
    memory_parts: (Tensor, Option<Tensor>, Tensor),
}

impl OpenVlaOft {
    /// `BOS ‖ patches ‖ proprio ‖ prompt[1..] ‖ zeros(slots) ‖ </s>` for one sample.
    fn assemble(&self, instruction: &str, vision: Tensor, proprio: Option<Tensor>) -> Result<Assembled> {
        let ids = self.prompt_ids(instruction)?;
        let dev = &self.opts.device;
        let mut all = ids.clone();
        all.push(self.specials.eos);
        let emb = self.decoder.embed(&Tensor::new(all.as_slice(), dev)?)?;
        let (p, d) = (ids.len(), self.decoder.config().hidden_size);
        let text = emb.narrow(0, 1, p - 1)?;
        let zeros = Tensor::zeros((self.slots(), d), self.opts.dtype, dev)?;
        let mut parts = vec![emb.narrow(0, 0, 1)?, vision.clone()];
        parts.extend(proprio.clone());
        parts.extend([text.clone(), zeros, emb.narrow(0, p, 1)?]);
        let embeds = Tensor::cat(&parts, 0)?;
        let len = embeds.dim(0)?;
        Ok(Assembled { embeds, len, memory_parts: (vision, proprio, text) })
    }

    /// Right-pads the sequences to one length under a bidirectional mask (padding keys masked).
    fn pad(&self, seqs: &[Assembled]) -> Result<(Tensor, AttentionMask)> {
        let embeds: Vec<&Tensor> = seqs.iter().map(|s| &s.embeds).collect();
        pad_batch(&embeds, AttentionMask::bidirectional())
    }

    fn uaor_samples(&self, seqs: &[Assembled], batch: &[(Observation, PredictOptions)]) -> Result<Vec<UaorSample>> {
        seqs.iter()
            .zip(batch)
            .map(|(s, (_, o))| {
                let parts = o.uaor.as_ref().map(|p| p.memory).unwrap_or_default();
                let (v, p, t) = &s.memory_parts;
                Ok(UaorSample { memory: uaor::build_memory(&parts, Some(v), p.as_ref(), Some(t))?, action_positions: self.entropy_positions(s.len) })
            })
            .collect()
    }

    fn unnormalize(&self, normalized: &Tensor) -> Result<Vec<Vec<f64>>> {
        let rows = normalized.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let mut actions = rows.iter().map(|r| unnormalize_bounds_q01_q99(r, &self.action_stats)).collect::<Result<Vec<_>>>()?;
        if self.opts.libero_gripper {
            actions.iter_mut().filter_map(|a| a.last_mut()).for_each(|g| *g = libero_gripper(*g));
        }
        if actions.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::Config("the model produced a non-finite action; nothing is sent".into()));
        }
        Ok(actions)
    }

    /// Normalized actions `[B, chunk, A]` and per-sample traces.
    pub fn forward(&self, batch: &[(Observation, PredictOptions)]) -> Result<(Tensor, Vec<Option<uaor::Trace>>)> {
        for (i, (obs, _)) in batch.iter().enumerate() {
            self.validate(i, obs)?;
        }
        let patches = self.projector.forward(&self.vision.forward(&self.pixels(batch)?)?)?;
        let proprio = self.proprio_tokens(batch)?;
        let seqs = batch
            .iter()
            .enumerate()
            .map(|(b, (obs, _))| {
                let p = proprio.as_ref().map(|t| t.get(b)).transpose()?;
                self.assemble(&obs.instruction, patches.get(b)?, p)
            })
            .collect::<Result<Vec<_>>>()?;
        let (embeds, mask) = self.pad(&seqs)?;
        let samples = self.uaor_samples(&seqs, batch)?;
        let requests = batch.iter().map(|(_, o)| SampleRequest { params: o.uaor.clone(), trace: o.trace }).collect();
        let mut controller = Controller::new(self.decoder.num_layers(), requests)?;
        let out = self.decoder.forward(DecoderInput::new(&embeds, &mask).with_uaor(Uaor { controller: &mut controller, samples: &samples }))?;
        let n = self.slots();
        let states = seqs.iter().enumerate().map(|(b, s)| Ok(out.hidden.get(b)?.narrow(0, s.len - n - 2, n)?)).collect::<Result<Vec<_>>>()?;
        let normalized = per_sample(&Tensor::stack(&states, 0)?, |s| self.head.forward(s))?;
        Ok((normalized, controller.traces()))
    }
}

impl Policy for OpenVlaOft {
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
        let (normalized, traces) = self.forward(batch)?;
        traces
            .into_iter()
            .enumerate()
            .map(|(b, trace)| Ok(Prediction { actions: self.unnormalize(&normalized.get(b)?)?, trace: trace.map(PolicyTrace::Single) }))
            .collect()
    }
}
