//! `vla-bench oft`: the full OpenVLA-OFT forward (pixels to un-normalized actions) at
//! the bench size, UaOR off / entropy / all, plus cold start, beside the PyTorch reference:
//! in lockstep rounds, or (`--sequential`, or on its own for a checkpoint such as the full
//! 7B that does not fit in memory twice) PyTorch's side to the end and then ours.

use std::time::Instant;

use serde_json::json;
use vla_models::policies::openvla_oft::{OftOptions, OpenVlaOft};
use vla_models::policies::{Observation, Policy, PolicyTrace, PredictOptions};
use vla_models::synth::{self, Size};

use crate::counters::Snapshot;
use crate::{apply_lens_dtype, default_checkpoint, median, noise_images, report, with_flops, BenchArgs, TorchLockstep};

fn observation() -> anyhow::Result<Observation> {
    Ok(Observation {
        images: noise_images(7, &[224, 224])?,
        proprio: Some(vec![0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.02, -0.02]),
        instruction: "pick up the black bowl between the plate and the ramekin and place it on the plate".into(),
    })
}

fn injected(pred: &vla_models::policies::Prediction) -> usize {
    match &pred.trace {
        Some(PolicyTrace::Single(t)) => t.layers.iter().filter(|l| l.injected).count(),
        _ => 0,
    }
}

/// The `entropy` line's overhead (the median of per-round differences to `off`) against its
/// cost bound (issue 9, [`crate::counters::Snapshot::uaor_bound_s`]), and against PyTorch's
/// every-position lens (the author's patch), when the reference ran.
fn with_lens_bound(
    mut extra: serde_json::Value,
    overhead_s: f64,
    (bytes, bound, bandwidth): (f64, f64, f64),
    torch: &[serde_json::Value],
) -> serde_json::Value {
    let t = |c: &str| torch.iter().find(|r| r["config"] == c).and_then(|r| r["median_s"].as_f64());
    let full = t("entropy_full_lens").zip(t("off")).map(|(f, o)| f - o);
    let r = |v: f64| (v * 1e4).round() / 1e4;
    if let Some(o) = extra.as_object_mut() {
        o.insert("overhead_s".into(), json!(r(overhead_s)));
        o.insert("lens_bytes_gb".into(), json!(r(bytes / 1e9)));
        o.insert("bandwidth_gbs".into(), json!(r(bandwidth)));
        o.insert("lens_bound_s".into(), json!(r(bound)));
        o.insert("overhead_over_bound".into(), json!(r(overhead_s / bound)));
        o.insert("torch_full_lens_overhead_s".into(), json!(full.map(r)));
        o.insert("overhead_over_torch_full_lens".into(), json!(full.map(|f| r(overhead_s / f))));
    }
    extra
}

/// Whether the checkpoint's weights in the served `dtype` exceed 40 % of MemAvailable: then
/// both sides at once (each about 1.1× the weights, and the page cache their loads read
/// through) would not fit.
fn too_large_for_both(dir: &std::path::Path, dtype: candle_core::DType) -> anyhow::Result<bool> {
    let weights = vla_models::checkpoint::Weights::open(dir)?;
    let elements: usize = weights.keys().filter_map(|k| weights.shape(k)).map(|s| s.iter().product::<usize>()).sum();
    let bytes = elements as f64 * dtype.size_in_bytes() as f64;
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let available_kb = meminfo.lines().find_map(|l| l.strip_prefix("MemAvailable:")?.trim().strip_suffix("kB")?.trim().parse::<f64>().ok());
    Ok(available_kb.is_some_and(|kb| bytes > 0.4 * kb * 1024.0))
}

pub fn run(a: &BenchArgs) -> anyhow::Result<()> {
    let dir = a.checkpoint.clone().unwrap_or_else(|| default_checkpoint("oft-bench"));
    if !dir.join("config.json").exists() {
        tracing::info!(dir = %dir.display(), "synthesizing the bench OpenVLA-OFT checkpoint");
        synth::openvla_oft::synth(&dir, Size::Bench, 0, candle_core::DType::BF16)?;
    }
    // A checkpoint that does not fit twice (the full 7B) runs the sides one after the other.
    let sequential = a.torch && (a.sequential || too_large_for_both(&dir, a.dtype.dtype())?);
    // PyTorch loads and warms up first (its cold start then finds the page cache as ours does),
    // then times each round right after ours. Sequential: PyTorch runs to the end and exits
    // before we load (its memory is then the OS's again; ours, once dropped, is not all given
    // back by the allocator), without the every-position lens, which at 7B adds two thirds of a
    // forward per round.
    let (mut torch_rounds, before) = match (a.torch, sequential) {
        (true, false) => {
            let (t, cold) = TorchLockstep::start("bench_oft_torch.py", &dir, a)?;
            (Some(t), cold)
        }
        (true, true) => {
            tracing::info!("sequential: PyTorch's side to the end first, then ours (no paired rounds)");
            (None, crate::torch_baseline("bench_oft_torch.py", &dir, a, &["--configs=off,entropy,all".into()])?)
        }
        (false, _) => (None, Vec::new()),
    };
    let obs = observation()?;
    let rss_before = crate::rss_mb("VmRSS");
    let t0 = Instant::now();
    let mut policy = OpenVlaOft::load(&dir, OftOptions { dtype: a.dtype.dtype(), device: a.device()?, ..OftOptions::default() })?;
    apply_lens_dtype(a, &mut policy)?;
    let load_s = t0.elapsed().as_secs_f64();
    let (rss_loaded, peak_loading) = (crate::rss_mb("VmRSS"), crate::rss_mb("VmHWM"));
    policy.predict(&[(obs.clone(), PredictOptions::default())])?;
    let cold = t0.elapsed().as_secs_f64();
    let heads: Vec<_> =
        ["action_head", "proprio_projector"].iter().filter_map(|s| vla_models::checkpoint::find_oft_head(&dir, s).ok()).map(|h| h.path).collect();
    let mut memory = crate::memory_fields(&dir, &heads, a.dtype.dtype(), rss_before)?;
    if let Some(m) = memory.as_object_mut() {
        m.insert("rss_after_load_mb".into(), json!(rss_loaded.round()));
        m.insert("peak_during_load_mb".into(), json!(peak_loading.round()));
    }
    // After the cold start, so its buffers do not raise the peak RSS above.
    let probe = crate::gemm::Probe::new(&a.device()?, a.dtype.dtype())?;
    let bandwidth = crate::gemm::bandwidth_gbs(&a.device()?)?;
    let layers = policy.info().num_layers;
    // Interleaved rounds (probe, off, entropy, all, probe, ...), so that a drift of this VM's
    // speed moves every config's median and the probe alike, and overheads stay comparable.
    let configs: Vec<_> =
        a.configs().into_iter().map(|(name, params)| (name, PredictOptions { trace: params.is_some(), uaor: params, ..PredictOptions::default() })).collect();
    let mut times = vec![Vec::new(); configs.len()];
    let mut in_forward = vec![Vec::new(); configs.len()];
    let (mut inj, mut counted, mut rates) = (vec![0; configs.len()], vec![Snapshot::default(); configs.len()], Vec::new());
    let mut torch_times = Vec::new();
    for round in 0..a.warmup + a.iters {
        let rate = probe.once()?;
        for (c, (_, opts)) in configs.iter().enumerate() {
            let (t, s0) = (Instant::now(), Snapshot::now());
            let pred = policy.predict(&[(obs.clone(), opts.clone())])?;
            counted[c] = Snapshot::since(s0);
            if round >= a.warmup {
                times[c].push(t.elapsed().as_secs_f64());
                in_forward[c].push(counted[c].uaor_s);
            }
            inj[c] = pred.first().map(injected).unwrap_or(0);
        }
        if round >= a.warmup {
            rates.push(rate);
            if let Some(t) = torch_rounds.as_mut() {
                torch_times.push(t.round()?);
            }
        }
    }
    let probe = median(rates.clone());
    // UaOR's overhead per round (entropy minus off, run back to back), then the median: this
    // VM's speed drifts by ±15 % over seconds, which a difference of two medians inherits whole.
    let index = |name: &str| configs.iter().position(|(n, _)| *n == name);
    let of = |name: &str| index(name).map(|c| &times[c]);
    let paired = match (of("off"), of("entropy")) {
        (Some(off), Some(ent)) if !off.is_empty() => Some(median(ent.iter().zip(off).map(|(e, o)| e - o).collect())),
        _ => None,
    };
    // Ours over PyTorch's per round, then the median: the drift cancels within a round.
    let paired_ratio = |c: usize, name: &str| {
        let r: Vec<f64> = times[c].iter().zip(&torch_times).filter_map(|(o, t)| Some(o / t.get(name)?.as_f64()?)).collect();
        (!r.is_empty()).then(|| (median(r) * 1e3).round() / 1e3)
    };
    let paired_ratios: Vec<_> = configs.iter().enumerate().map(|(c, (name, _))| paired_ratio(c, name)).collect();
    // UaOR's time in the forward over its bound at the same round's probe, then the median.
    let in_forward_paired = index("entropy").map(|c| {
        let extra = counted[c].matmul_flops.saturating_sub(counted[0].matmul_flops);
        let r: Vec<f64> = in_forward[c].iter().zip(&rates).map(|(u, &rate)| u / counted[c].uaor_bound_s(extra, rate, bandwidth)).collect();
        (median(r) * 1e4).round() / 1e4
    });
    let rows: Vec<_> =
        configs.iter().zip(times).enumerate().map(|(c, ((name, _), t))| (*name, median(t), inj[c], counted[c], median(in_forward[c].clone()))).collect();
    drop(policy);
    let torch = match torch_rounds {
        Some(t) => before.into_iter().chain(t.finish()?).collect(),
        None => before,
    };
    let mut cold_extra = json!({"load_s": load_s, "memory": memory});
    if let (Some(o), Some(t)) = (cold_extra.as_object_mut(), torch.iter().find(|r| r["config"] == "cold_start")) {
        for (k, v) in [("torch_load_s", "load_s"), ("torch_first_forward_s", "first_forward_s"), ("torch_peak_rss_mb", "peak_rss_mb")] {
            o.insert(k.into(), t[v].clone());
        }
        o.insert("torch_peak_rss_after_load_mb".into(), t["peak_rss_after_load_mb"].clone());
    }
    if let (Some(o), true) = (cold_extra.as_object_mut(), a.torch) {
        o.insert("sides".into(), json!(if sequential { "sequential" } else { "lockstep" }));
    }
    report(a, "cold_start", cold, cold, 0, &torch, cold_extra);
    let (base_s, base_flops) = rows.first().map_or((0.0, 0), |r| (r.1, r.3.matmul_flops));
    for ((name, med, inj, counted, uaor_s), paired_ratio) in rows.into_iter().zip(paired_ratios) {
        let mut extra = with_flops(json!({"layers": layers, "ratio_to_torch_paired": paired_ratio}), counted.matmul_flops, med, probe);
        if name == "entropy" {
            let bound = counted.uaor_bound_s(counted.matmul_flops.saturating_sub(base_flops), probe, bandwidth);
            extra = with_lens_bound(extra, paired.unwrap_or(med - base_s), (counted.lens_bytes as f64, bound, bandwidth), &torch);
            if let Some(o) = extra.as_object_mut() {
                let r = |v: f64| (v * 1e4).round() / 1e4;
                o.insert("overhead_of_medians_s".into(), json!(r(med - base_s)));
                let bound = o.get("lens_bound_s").and_then(|b| b.as_f64()).filter(|b| *b > 0.0);
                o.insert("uaor_in_forward_over_bound".into(), json!(bound.map(|b| r(uaor_s / b))));
                o.insert("uaor_in_forward_over_bound_paired".into(), json!(in_forward_paired));
            }
        }
        // UaOR's own work timed inside the forward (lens, entropies, reinjections).
        if let (Some(o), true) = (extra.as_object_mut(), uaor_s > 0.0) {
            o.insert("uaor_in_forward_s".into(), json!((uaor_s * 1e4).round() / 1e4));
        }
        report(a, name, med, base_s, inj, &torch, extra);
    }
    Ok(())
}
