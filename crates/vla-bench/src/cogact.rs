//! `vla-bench cogact`: CogACT at the bench size split into its two systems, the VLM
//! pass (vision, projector, LLM up to the cognition token) and the DiT sampling (10 DDIM
//! steps with classifier-free guidance), UaOR off / entropy / all. UaOR measures one row
//! (the cognition token), so the cost model puts its lens near zero.

use std::time::Instant;

use serde_json::json;
use vla_models::policies::cogact::{CogAct, CogactOptions};
use vla_models::policies::{Observation, PolicyTrace, PredictOptions};
use vla_models::synth::{self, Size};

use crate::counters::{bound_fields, Snapshot};
use crate::{default_checkpoint, median, merge, noise_images, report, BenchArgs};

fn injected(trace: &Option<uaor::Trace>) -> usize {
    trace.as_ref().map_or(0, |t| t.layers.iter().filter(|l| l.injected).count())
}

pub fn run(a: &BenchArgs) -> anyhow::Result<()> {
    let dir = a.checkpoint.clone().unwrap_or_else(|| default_checkpoint("cogact-bench"));
    if !dir.join("config.json").exists() {
        tracing::info!(dir = %dir.display(), "synthesizing the bench CogACT checkpoint");
        synth::cogact::synth(&dir, Size::Bench, 0, candle_core::DType::BF16)?;
    }
    let policy = CogAct::load(&dir, CogactOptions { dtype: a.dtype.dtype(), device: a.device()?, ..CogactOptions::default() })?;
    let obs = Observation { images: noise_images(7, &[224])?, proprio: None, instruction: "pick coke can".into() };
    let cfg = policy.decoder().config();
    let shape = json!({"layers": cfg.num_hidden_layers, "hidden": cfg.hidden_size, "vocab": cfg.vocab_size, "dit_depth": policy.dit().config().depth});
    let (mut base, mut off_flops) = (None, 0);
    let rates = crate::gemm::rates(&a.device()?, a.dtype.dtype())?;
    for (name, params) in a.configs() {
        let (trace, off) = (params.is_some(), params.is_none());
        let batch = [(obs.clone(), PredictOptions { uaor: params, trace, seed: Some(0), ..PredictOptions::default() })];
        let (mut vlm, mut dit, mut total, mut inj) = (Vec::new(), Vec::new(), Vec::new(), 0);
        let (mut counted, mut in_forward) = (Snapshot::default(), Vec::new());
        for i in 0..a.warmup + a.iters {
            let (t, s0) = (Instant::now(), Snapshot::now());
            let (cognition, traces) = policy.cognition(&batch)?;
            let t_vlm = t.elapsed().as_secs_f64();
            counted = Snapshot::since(s0);
            if i >= a.warmup {
                in_forward.push(counted.uaor_s);
            }
            policy.sample_actions(&cognition, &batch)?;
            if i >= a.warmup {
                vlm.push(t_vlm);
                total.push(t.elapsed().as_secs_f64());
                dit.push(t.elapsed().as_secs_f64() - t_vlm);
            }
            inj = traces.first().map(injected).unwrap_or(0);
        }
        let med = median(total);
        let base_s = *base.get_or_insert(med);
        if off {
            off_flops = counted.matmul_flops;
        }
        let round = |v: f64| (v * 1e4).round() / 1e4;
        let mut extra = shape.clone();
        if !off {
            merge(&mut extra, bound_fields(&counted, median(in_forward), off_flops, rates, 1));
        }
        extra["vlm_s"] = json!(round(median(vlm)));
        extra["dit_s"] = json!(round(median(dit)));
        report(a, name, med, base_s, inj, &[], extra);
    }
    // The whole Policy path once more, so the split above is known to sum to it.
    let t = Instant::now();
    let pred = vla_models::policies::Policy::predict(&policy, &[(obs, PredictOptions { seed: Some(0), ..PredictOptions::default() })])?;
    anyhow::ensure!(pred.len() == 1 && !matches!(pred[0].trace, Some(PolicyTrace::Steps { .. })), "unexpected prediction");
    tracing::info!(secs = t.elapsed().as_secs_f64(), "policy predict (UaOR off)");
    Ok(())
}
