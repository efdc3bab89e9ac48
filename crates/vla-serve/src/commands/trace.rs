//! `vla-serve trace`: run one observation (or a recorded folder of them) with a trace and
//! draw the layer-wise entropy curves with the γ line ([`crate::commands::plot`]).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use uaor::{Params, Trigger};
use vla_models::policies::{Observation, Policy};

use crate::loader::policy::{load_policy, LoadChoices};
use crate::request::overrides::{TriggerName, UaorOverrides};

#[derive(Args)]
pub struct TraceArgs {
    /// Checkpoint directory or `hf://org/repo` (or give `--config` and `--model`).
    #[arg(long, conflicts_with = "config", required_unless_present = "config")]
    checkpoint: Option<String>,
    /// Serving config holding the model (its UaOR settings are the defaults here).
    #[arg(long, requires = "model")]
    config: Option<PathBuf>,
    #[arg(long)]
    model: Option<String>,
    /// PNG/JPEG images in camera order; repeat the flag (or give `--observations`).
    #[arg(long = "image")]
    images: Vec<PathBuf>,
    #[arg(long, required_unless_present = "observations")]
    instruction: Option<String>,
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    proprio: Option<Vec<f32>>,
    /// Recorded observations (see `vla-serve predict --record`): one curve per step.
    #[arg(long, conflicts_with_all = ["images", "instruction", "proprio"])]
    observations: Option<PathBuf>,
    /// Where the SVG goes.
    #[arg(long)]
    plot: PathBuf,
    /// The threshold drawn and tested (default: the config's, else 0.8).
    #[arg(long)]
    gamma: Option<f32>,
    /// Injection weight when `--trigger entropy` runs live.
    #[arg(long)]
    alpha: Option<f32>,
    /// `none` (default) measures without injecting; `entropy` runs UaOR live at `--gamma`.
    #[arg(long, value_enum, default_value = "none")]
    trigger: TriggerName,
}

pub fn run(a: TraceArgs) -> anyhow::Result<()> {
    let observations = observations(&a)?;
    let (policy, base, name) = policy(&a, observations.first().map_or(0, |o| o.images.len()))?;
    anyhow::ensure!(matches!(a.trigger, TriggerName::None | TriggerName::Entropy), "--trigger {:?}: the plot shows `none` or `entropy`", a.trigger);
    let flags = UaorOverrides { gamma: a.gamma, alpha: a.alpha, trigger: Some(a.trigger), ..Default::default() };
    let params = flags.apply(Some(&base), None, None)?.context("UaOR is off")?;
    let trigger = params.trigger;
    let series = crate::commands::calibrate::measure(policy.as_ref(), &observations, &params)?;
    let num_layers = policy.info().num_layers;
    let mode = if trigger == Trigger::None { "measured, nothing injected".to_string() } else { format!("UaOR live, α = {}", params.alpha) };
    let title = format!("{name}: layer-wise Action Entropy ({mode})");
    let plot = crate::commands::plot::Plot { title: &title, num_layers, gamma: params.gamma, window: params.window_for(num_layers), series: &series };
    std::fs::write(&a.plot, plot.svg()).with_context(|| format!("writing {}", a.plot.display()))?;
    let (points, above) = plot.counts();
    println!("wrote {}: {} forward(s), {points} points, {above} triggering at γ = {}", a.plot.display(), series.len(), params.gamma);
    Ok(())
}

fn observations(a: &TraceArgs) -> anyhow::Result<Vec<Observation>> {
    if let Some(dir) = &a.observations {
        return crate::commands::record::read_all(dir);
    }
    let images = a
        .images
        .iter()
        .map(|p| {
            let bytes = std::fs::read(p).with_context(|| format!("--image {}", p.display()))?;
            Ok(crate::request::decode_image_bytes(&bytes, &format!("--image {}", p.display()))?)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let instruction = a.instruction.clone().context("--instruction is required without --observations")?;
    Ok(vec![Observation { images, proprio: a.proprio.clone(), instruction }])
}

/// The policy, its UaOR defaults, and a name for the title.
fn policy(a: &TraceArgs, num_images: usize) -> anyhow::Result<(Box<dyn Policy>, Params, String)> {
    if let (Some(path), Some(name)) = (&a.config, &a.model) {
        let model = crate::commands::calibrate::configured_model(path, name)?;
        let policy = crate::loader::load(&model, &|_| {}).with_context(|| format!("model `{name}`"))?;
        return Ok((policy, crate::commands::calibrate::base_params(&model)?, name.clone()));
    }
    let spec = a.checkpoint.as_deref().context("give --checkpoint, or --config and --model")?;
    let choices = LoadChoices { num_images: Some(num_images).filter(|n| *n > 0), ..LoadChoices::cpu(candle_core::DType::F32) };
    let policy = load_policy(spec, &choices)?;
    let (base, family) = (policy.info().default_uaor.clone().unwrap_or_default(), policy.info().family.clone());
    Ok((policy, base, family))
}
