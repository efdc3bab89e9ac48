//! `vla-serve predict`: one observation in, one action chunk out, as the contract JSON.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use serde_json::json;
use vla_models::policies::Prediction;

use crate::commands::args::UaorArgs;
use crate::config::DtypeName;
use crate::loader::policy::{load_policy, LoadChoices};
use crate::request::overrides::UaorOverrides;
use crate::request::{ImageInput, RequestInput};

#[derive(Args)]
pub struct PredictArgs {
    /// Checkpoint directory or `hf://org/repo` (not with `--server`).
    #[arg(long, required_unless_present = "server", conflicts_with = "server")]
    pub(crate) checkpoint: Option<String>,
    #[arg(long)]
    pub(crate) instruction: String,
    /// PNG/JPEG images in camera order (primary first); repeat the flag.
    #[arg(long = "image")]
    pub(crate) images: Vec<PathBuf>,
    /// Comma-separated proprio values.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub(crate) proprio: Option<Vec<f32>>,
    #[command(flatten)]
    pub(crate) uaor: UaorArgs,
    #[arg(long)]
    pub(crate) seed: Option<u64>,
    #[arg(long)]
    pub(crate) no_center_crop: bool,
    /// Apply LIBERO's gripper convention (binarize, -1 open / +1 close) to the last dim.
    #[arg(long)]
    pub(crate) libero_gripper: bool,
    /// LLaVA-VLA: CALVIN `statistics.yaml` (default: the checkpoint's own).
    #[arg(long)]
    pub(crate) statistics: Option<PathBuf>,
    /// CogACT: `tokenizer.json` to use when the checkpoint ships none.
    #[arg(long)]
    pub(crate) tokenizer: Option<PathBuf>,
    /// CogACT: the action model size `DiT-S` / `DiT-B` / `DiT-L` (default: `config.json`'s,
    /// else inferred from the tensors).
    #[arg(long)]
    pub(crate) action_model_type: Option<String>,
    /// Opt-in approximation: run UaOR's logit lens through an LM-head copy in this dtype
    /// (bf16 halves the bytes the lens reads; the chosen tokens and actions keep the full head).
    #[arg(long, value_enum)]
    pub(crate) lens_dtype: Option<DtypeName>,
    /// Diffusion / flow heads: the initial noise, a float32 `.npy` of the model's noise shape
    /// (CogACT `[16, 7]`, π0 `[50, 32]`).
    #[arg(long)]
    pub(crate) noise: Option<PathBuf>,
    /// Diffusion heads: sampling steps.
    #[arg(long)]
    pub(crate) steps: Option<usize>,
    /// Diffusion heads: classifier-free guidance scale.
    #[arg(long)]
    pub(crate) guidance: Option<f32>,
    #[arg(long)]
    pub(crate) unnorm_key: Option<String>,
    #[arg(long, value_enum, default_value = "f32")]
    pub(crate) dtype: DtypeName,
    #[arg(long)]
    pub(crate) trace: bool,
    #[arg(long)]
    pub(crate) json: bool,
    /// Pass the chunk through the server's safety gate (finite, inside the checkpoint's
    /// declared bounds): `clip` or `refuse`. Without it the model's raw output is printed.
    #[arg(long, value_enum)]
    pub(crate) action_safety: Option<crate::engine::safety::ActionSafety>,
}

impl PredictArgs {
    /// The call as the server's request decoder takes it: the image files' bytes as sent,
    /// the flags as the request's fields.
    pub(crate) fn request(&self) -> anyhow::Result<RequestInput> {
        let images = self
            .images
            .iter()
            .map(|path| Ok(ImageInput::Encoded { format: None, data: std::fs::read(path).with_context(|| format!("--image {}", path.display()))? }))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(RequestInput {
            instruction: self.instruction.clone(),
            images,
            proprio: self.proprio.clone().unwrap_or_default(),
            uaor: UaorOverrides::from(&self.uaor),
            trace: self.trace,
            seed: self.seed,
            center_crop: self.no_center_crop.then_some(false),
            noise: Vec::new(),
            steps: self.steps.map(u32::try_from).transpose().context("--steps")?,
            guidance: self.guidance,
            timeline: Default::default(),
        })
    }
}

pub fn run(a: PredictArgs) -> anyhow::Result<()> {
    let choices = LoadChoices {
        unnorm_key: a.unnorm_key.clone(),
        num_images: Some(a.images.len()).filter(|n| *n > 0),
        // A config without a `uaor` table gives the same.
        default_uaor: UaorOverrides::default().model_defaults()?,
        libero_gripper: a.libero_gripper,
        statistics: a.statistics.clone(),
        tokenizer: a.tokenizer.clone(),
        action_model_type: a.action_model_type.clone(),
        lens_dtype: a.lens_dtype.map(|d| d.dtype()),
        ..LoadChoices::cpu(a.dtype.dtype())
    };
    let checkpoint = a.checkpoint.as_deref().context("--checkpoint is required")?;
    let policy = load_policy(checkpoint, &choices)?;
    let mut input = a.request()?;
    if let Some(path) = &a.noise {
        input.noise = read_noise(path, policy.info())?;
    }
    let sample = crate::request::decode(input, policy.info()).map_err(|e| anyhow::anyhow!("{}", flag_error(&e)))?;
    let mut out = policy.predict(&[sample])?;
    let mut pred = out.pop().context("the policy returned no prediction")?;
    if let Some(s) = a.action_safety {
        crate::engine::safety::enforce(s, policy.info(), &mut pred.actions)?;
    }
    print(&pred, a.json)
}

/// A decoder error in the command line's words: the flag for the request field.
fn flag_error(e: &crate::error::ServeError) -> String {
    let field = e.field.as_deref().unwrap_or("");
    let flag = match field.split(['.', '[']).next().unwrap_or("") {
        "uaor" => format!("--{}", field.trim_start_matches("uaor.").replace('_', "-")).replace("--enabled", "--uaor"),
        "images" => "--image".to_string(),
        "" => return e.message.clone(),
        f => format!("--{}", f.replace('_', "-")),
    };
    format!("{flag} ({field}): {}", e.message)
}

/// Prints a chunk as `--json` or a table; shared with `--server` so both print alike.
pub(crate) fn print(pred: &Prediction, json: bool) -> anyhow::Result<()> {
    let mut body = json!({"actions": pred.actions});
    if let Some(trace) = &pred.trace {
        body["trace"] = serde_json::to_value(trace)?;
    }
    if json {
        println!("{}", serde_json::to_string(&body)?);
    } else {
        for (t, row) in pred.actions.iter().enumerate() {
            let cells: Vec<String> = row.iter().map(|v| format!("{v:+.5}")).collect();
            println!("t={t:<2} {}", cells.join(" "));
        }
        if let Some(trace) = body.get("trace") {
            println!("trace: {trace}");
        }
    }
    Ok(())
}

/// `--noise`: a float32 `.npy`, returned as its shape and row-major values.
pub(crate) fn read_npy_f32(path: &std::path::Path) -> anyhow::Result<(Vec<usize>, Vec<f32>)> {
    let t = candle_core::Tensor::read_npy(path).with_context(|| format!("--noise {}", path.display()))?;
    anyhow::ensure!(t.dtype() == candle_core::DType::F32, "--noise {}: dtype {:?}, expected float32", path.display(), t.dtype());
    Ok((t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?))
}

/// `--noise` checked against the model's noise shape (`[horizon, noise_dim]`).
fn read_noise(path: &std::path::Path, info: &vla_models::policies::PolicyInfo) -> anyhow::Result<Vec<f32>> {
    let s = info.sampling.as_ref().with_context(|| format!("--noise: a {} model has no sampling head", info.family))?;
    let (dims, values) = read_npy_f32(path)?;
    anyhow::ensure!(dims == s.noise_shape, "--noise {}: shape {:?}, expected {:?}", path.display(), dims, s.noise_shape);
    Ok(values)
}
