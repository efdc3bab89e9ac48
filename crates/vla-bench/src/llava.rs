//! `vla-bench llava-vla`: LLaVA-VLA at the bench size, the prefill (vision, prompt and
//! first token) apart from the per-token decode of the other 34 action tokens with the KV
//! cache, UaOR off / entropy / all. UaOR measures one row per step, so its lens costs one
//! `d × V` product per layer and token.

use std::time::Instant;

use serde_json::json;
use vla_models::policies::llava_vla::{LlavaOptions, LlavaVla};
use vla_models::policies::{Observation, PredictOptions};
use vla_models::synth::{self, Size};

use crate::counters::{bound_fields, Snapshot};
use crate::{apply_lens_dtype, default_checkpoint, median, merge, noise_images, report, BenchArgs};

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
    let (mut base, mut off_flops) = (None, 0);
    let rates = crate::gemm::rates(&a.device()?, a.dtype.dtype())?;
    for (name, params) in a.configs() {
        let (trace, off) = (params.is_some(), params.is_none());
        let opts = PredictOptions { uaor: params, trace, ..PredictOptions::default() };
        let (mut prefill, mut full, mut inj) = (Vec::new(), Vec::new(), 0);
        let (mut counted, mut in_forward) = (Snapshot::default(), Vec::new());
        for i in 0..a.warmup + a.iters {
            let t = Instant::now();
            policy.generate_tokens(&obs, &opts, 1)?;
            let t_prefill = t.elapsed().as_secs_f64();
            let (t, s0) = (Instant::now(), Snapshot::now());
            let g = policy.generate_tokens(&obs, &opts, TOKENS)?;
            counted = Snapshot::since(s0);
            if i >= a.warmup {
                in_forward.push(counted.uaor_s);
            }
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
        if off {
            off_flops = counted.matmul_flops;
        } else {
            // Per generated token: each one runs its own lens per layer over one row.
            merge(&mut extra, bound_fields(&counted, median(in_forward), off_flops, rates, TOKENS));
        }
        report(a, name, f, base_s, inj, &[], extra);
    }
    Ok(())
}
