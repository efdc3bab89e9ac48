//! `vla-bench pi0`: the π0 forward at the bench size, split into the prefix pass (vision,
//! projector, VLM with the KV cache) and the flow-matching expert (per Euler step), UaOR off /
//! entropy / all, beside the PyTorch reference (`tools/reference/bench_pi0_torch.py`) on the
//! same weights, observation and thread count.

use std::time::Instant;

use serde_json::json;
use vla_models::policies::pi0::{Pi0, Pi0Options};
use vla_models::policies::{Observation, Policy, PredictOptions};
use vla_models::synth::{self, Size};

use crate::counters::{bound_fields, Snapshot};
use crate::{default_checkpoint, median, merge, noise_images, report, torch_baseline, BenchArgs};

const STEPS: usize = 10;

/// LIBERO's shape: base + left wrist (right wrist masked), 8-dim state; the torch script draws
/// the same pixels from the same generator.
fn observation() -> anyhow::Result<Observation> {
    Ok(Observation {
        images: noise_images(7, &[224, 224])?,
        proprio: Some(vec![0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.02, -0.02]),
        instruction: "put both the alphabet soup and the tomato sauce in the basket".into(),
    })
}

pub fn run(a: &BenchArgs) -> anyhow::Result<()> {
    let dir = a.checkpoint.clone().unwrap_or_else(|| default_checkpoint("pi0-bench"));
    if !dir.join("config.json").exists() {
        tracing::info!(dir = %dir.display(), "synthesizing the bench π0 checkpoint");
        synth::pi0::synth(&dir, Size::Bench, 0, candle_core::DType::BF16)?;
    }
    let torch = if a.torch { torch_baseline("bench_pi0_torch.py", &dir, a, &[])? } else { Vec::new() };
    let obs = observation()?;
    let t0 = Instant::now();
    let policy = Pi0::load(&dir, Pi0Options { dtype: a.dtype.dtype(), device: a.device()?, ..Pi0Options::default() })?;
    let load_s = t0.elapsed().as_secs_f64();
    let noise = Some(vla_models::rng::Rng::new(0).normal(policy.info().horizon * 32, 0.0, 1.0));
    let (mut base, mut off_flops) = (None, 0);
    let rates = crate::gemm::rates(&a.device()?, a.dtype.dtype())?;
    for (name, params) in a.configs() {
        let off = params.is_none();
        let opts = PredictOptions { uaor: params, trace: true, noise: noise.clone(), steps: Some(STEPS), ..PredictOptions::default() };
        let batch = [(obs.clone(), opts)];
        let (mut prefix, mut expert, mut total) = (Vec::new(), Vec::new(), Vec::new());
        let (mut injected, mut counted, mut in_forward) = (0, Snapshot::default(), Vec::new());
        for i in 0..a.warmup + a.iters {
            let (t, s0) = (Instant::now(), Snapshot::now());
            let pre = policy.prefix(&batch)?;
            let t_prefix = t.elapsed().as_secs_f64();
            counted = Snapshot::since(s0);
            if i >= a.warmup {
                in_forward.push(counted.uaor_s);
            }
            let x = policy.sample_actions(&pre, &batch)?;
            policy.unnormalize(&x.get(0)?)?;
            let t_total = t.elapsed().as_secs_f64();
            if i >= a.warmup {
                prefix.push(t_prefix);
                expert.push((t_total - t_prefix) / STEPS as f64);
                total.push(t_total);
            }
            injected = pre.traces.first().cloned().flatten().map_or(0, |t| t.layers.iter().filter(|l| l.injected).count());
        }
        let (p, s, med) = (median(prefix), median(expert), median(total));
        let base_s = *base.get_or_insert(med);
        let pt = torch.iter().find(|r| r["config"] == name);
        if off {
            off_flops = counted.matmul_flops;
        }
        let ratio = |ours: f64, key: &str| pt.and_then(|r| r[key].as_f64()).map(|v| (ours / v * 1e3).round() / 1e3);
        let mut extra = json!({
                "prefix_s": (p * 1e4).round() / 1e4, "step_s": (s * 1e5).round() / 1e5, "steps": STEPS, "load_s": (load_s * 100.0).round() / 100.0,
                "torch_prefix_s": pt.map(|r| r["prefix_s"].clone()), "torch_step_s": pt.map(|r| r["step_s"].clone()),
                "prefix_ratio_to_torch": ratio(p, "prefix_s"), "step_ratio_to_torch": ratio(s, "step_s"),
                "layers": policy.info().num_layers,
        });
        if !off {
            merge(&mut extra, bound_fields(&counted, median(in_forward), off_flops, rates, 1));
        }
        report(a, name, med, base_s, injected, &torch, extra);
    }
    Ok(())
}
