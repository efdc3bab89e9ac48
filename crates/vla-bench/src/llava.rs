//! `vla-bench llava-vla`: LLaVA-VLA at the bench size, the prefill (vision, prompt and
//! first token) apart from the per-token decode of the other 34 action tokens with the KV
//! cache, UaOR off / entropy / all. UaOR measures one row per step, so its lens costs one
//! `d × V` product per layer and token.

use std::time::Instant;

use serde_json::json;
use vla_models::policies::llava_vla::{LlavaOptions, LlavaVla};
use vla_models::policies::{Observation, PredictOptions};
use vla_models::synth::{self, Size};

use crate::{apply_lens_dtype, default_checkpoint, median, noise_images, report, BenchArgs};

const TOKENS: usize = 35;

pub fn run(a: &BenchArgs) -> anyhow::Result<()> {
    let dir = a.checkpoint.clone().unwrap_or_else(|| default_checkpoint("llava-vla-bench"));
    if !dir.join("config.json").exists() {
        tracing::info!(dir = %dir.display(), "synthesizing the bench LLaVA-VLA checkpoint");
        synth::llava_vla::synth(&dir, Size::Bench, 0, candle_core::DType::BF16)?;
    }
    let mut policy = LlavaVla::load(&dir, LlavaOptions { dtype: a.dtype.dtype(), device: a.device()?, ..LlavaOptions::default() })?;
    apply_lens_dtype(a, &mut policy)?;
    let robot_obs = vec![0.1, -0.2, 0.5, 3.0, -0.1, 1.5, 0.07, -1.2, 0.8, 0.3, -2.0, 0.1, 1.7, 0.4, 1.0];
    let obs = Observation { images: noise_images(7, &[200, 84])?, proprio: Some(robot_obs), instruction: "open the drawer".into() };
    let cfg = policy.decoder().config();
    let shape = json!({"layers": cfg.num_hidden_layers, "hidden": cfg.hidden_size, "vocab": cfg.vocab_size, "tokens": TOKENS});
    let mut base = None;
    for (name, params) in a.configs() {
        let trace = params.is_some();
        let opts = PredictOptions { uaor: params, trace, ..PredictOptions::default() };
        let (mut prefill, mut full, mut inj) = (Vec::new(), Vec::new(), 0);
        for i in 0..a.warmup + a.iters {
            let t = Instant::now();
            policy.generate_tokens(&obs, &opts, 1)?;
            let t_prefill = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let g = policy.generate_tokens(&obs, &opts, TOKENS)?;
            if i >= a.warmup {
                prefill.push(t_prefill);
                full.push(t.elapsed().as_secs_f64());
            }
            inj = g.steps.iter().flatten().map(|s| s.layers.iter().filter(|l| l.injected).count()).sum();
        }
        let (p, f) = (median(prefill), median(full));
        let base_s = *base.get_or_insert(f);
        let round = |v: f64| (v * 1e5).round() / 1e5;
        let mut extra = shape.clone();
        extra["prefill_s"] = json!(round(p));
        extra["per_token_s"] = json!(round((f - p) / (TOKENS - 1) as f64));
        report(a, name, f, base_s, inj, &[], extra);
    }
    Ok(())
}
