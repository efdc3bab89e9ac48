//! `vla-bench gemm`: GEMM throughput (`x [M, K] · wᵀ`, a Linear) of candle's kernel, the
//! opt-in system BLAS (plain, and with the weight packed once as the LM head is), our LM-head
//! panels (`nn::panels`), the candidate sources of `candidates` (oneDNN from
//! `VLA_BENCH_ONEDNN`, tract-linalg with `--features tract`) and (with `--torch`) PyTorch, at a
//! large probe shape that measures the cores' usable peak and at the shapes the policies run.

mod candidates;
mod onednn;
mod source;
#[cfg(feature = "tract")]
mod tract;

use std::time::Instant;

use candle_core::{Device, Module, Tensor};
use serde_json::json;

use vla_models::nn::bf16::Bf16Weight;
use vla_models::nn::panels::PanelWeight;
use vla_models::nn::tier::Tier;

use crate::{median, torch_baseline, BenchArgs};

/// (M, K, N): the peak probe (a 7B layer's projection over 600 tokens), the 7B lens (56 action
/// rows through a 32k head), the bench MLP and the bench lens.
pub(crate) const SHAPES: [(usize, usize, usize); 4] = [(600, 4096, 4096), (56, 4096, 32000), (702, 1024, 2752), (56, 1024, 32064)];

/// Median seconds of `f` over the bench's warm-up and iterations.
fn time(a: &BenchArgs, device: &Device, f: impl Fn() -> candle_core::Result<Tensor>) -> anyhow::Result<f64> {
    time_n(device, a.warmup, a.iters, f)
}

/// Median seconds of `f`, each call waited for on `device` (a GPU runs asynchronously).
fn time_n(device: &Device, warmup: usize, iters: usize, f: impl Fn() -> candle_core::Result<Tensor>) -> anyhow::Result<f64> {
    let mut times = Vec::new();
    for i in 0..warmup + iters {
        let t = Instant::now();
        f()?;
        device.synchronize()?;
        if i >= warmup {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(median(times))
}

/// The faster of our GEMMs at the probe shape on the bench's device: the f32 Linear (the BLAS
/// when active), on a CPU that runs them the LM head's panels, and for a bf16 bench our bf16
/// panels on the chosen tier. That is the usable peak the policy benches divide their achieved
/// rate by, and the rate UaOR's lens bound assumes.
pub(crate) struct Probe {
    x: Tensor,
    lin: vla_models::nn::Linear,
    panels: Option<PanelWeight>,
    bf16: Option<Bf16Weight>,
}

impl Probe {
    pub(crate) fn new(device: &Device, dtype: candle_core::DType) -> anyhow::Result<Self> {
        let (m, k, n) = SHAPES[0];
        let (x, w) = (Tensor::randn(0f32, 1.0, (m, k), device)?, Tensor::randn(0f32, 1.0, (n, k), device)?);
        let panels = match device.is_cpu() && PanelWeight::supported() {
            true => Some(PanelWeight::pack(&w)?),
            false => None,
        };
        let bf16 = match device.is_cpu() && dtype == candle_core::DType::BF16 {
            true => Some(Bf16Weight::pack(&w)?),
            false => None,
        };
        Ok(Self { x, lin: vla_models::nn::Linear::new(w, None), panels, bf16 })
    }

    /// GFLOP/s of one call.
    pub(crate) fn once(&self) -> anyhow::Result<f64> {
        self.median(0, 1)
    }

    fn median(&self, warmup: usize, iters: usize) -> anyhow::Result<f64> {
        let (m, k, n) = SHAPES[0];
        let linear = gflops(m, k, n, time_n(self.x.device(), warmup, iters, || self.lin.forward(&self.x))?);
        let panels = match &self.panels {
            Some(p) => gflops(m, k, n, time_n(self.x.device(), warmup, iters, || p.forward(&self.x))?),
            None => 0.0,
        };
        let bf16 = match &self.bf16 {
            Some(p) => gflops(m, k, n, time_n(self.x.device(), warmup, iters, || p.forward(&self.x))?),
            None => 0.0,
        };
        Ok(linear.max(panels).max(bf16))
    }
}

/// The probe's median GFLOP/s over 5 calls (after 1) in the bench's dtype, and the device's
/// read bandwidth: the two rates UaOR's bound divides by.
pub(crate) fn rates(device: &Device, dtype: candle_core::DType) -> anyhow::Result<(f64, f64)> {
    Ok((Probe::new(device, dtype)?.median(1, 5)?, bandwidth_gbs(device)?))
}

/// The probe's median GFLOP/s over 10 calls (after 2).
pub(crate) fn probe_gflops(device: &Device) -> anyhow::Result<f64> {
    Probe::new(device, candle_core::DType::F32)?.median(2, 10)
}

/// Read bandwidth (GB/s) of the device: on a GPU a device-to-device copy of 512 MiB (bytes
/// read and written), on the CPU both cores summing a 512 MiB buffer; best of 5. It bounds a
/// few-row GEMM through a large weight.
pub(crate) fn bandwidth_gbs(device: &Device) -> anyhow::Result<f64> {
    if !device.is_cpu() {
        let buf = Tensor::zeros(128 << 20, candle_core::DType::F32, device)?;
        let s = time_n(device, 1, 5, || buf.copy())?;
        return Ok(2.0 * (512 << 20) as f64 / s / 1e9);
    }
    let data = vec![1f32; 128 << 20];
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let chunk = data.len().div_ceil(threads);
    let mut best = 0f64;
    for _ in 0..5 {
        let t = Instant::now();
        let sum: f32 = std::thread::scope(|s| {
            // 16 independent sums, so the loop vectorizes and memory, not the adds, binds.
            let sum16 = |c: &[f32]| {
                let acc = c.chunks_exact(16).fold([0f32; 16], |mut acc, x| {
                    acc.iter_mut().zip(x).for_each(|(a, v)| *a += v);
                    acc
                });
                acc.iter().sum::<f32>()
            };
            let parts: Vec<_> = data.chunks(chunk).map(|c| s.spawn(move || sum16(c))).collect();
            parts.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
        });
        std::hint::black_box(sum);
        best = best.max(std::mem::size_of_val(data.as_slice()) as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    Ok(best)
}

fn gflops(m: usize, k: usize, n: usize, s: f64) -> f64 {
    (2.0 * (m * k * n) as f64 / s / 1e9 * 10.0).round() / 10.0
}

/// The CPU's model name (`/proc/cpuinfo`), for every bench report.
pub(crate) fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let line = info.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1));
    line.map_or_else(|| std::env::consts::ARCH.to_string(), |m| m.trim().to_string())
}

/// One line with each available tier's probe (GFLOP/s, all cores): the peaks the rows'
/// fractions divide by.
fn peak_row(cands: &candidates::Candidates) -> Vec<(Tier, f64)> {
    let peaks: Vec<(Tier, f64)> = Tier::ALL.into_iter().filter_map(|t| crate::peak::probe(t).map(|g| (t, g))).collect();
    for t in Tier::ALL.into_iter().filter(|t| !t.available()) {
        println!("notice: this CPU has no {} tier: not probed, not timed", t.name());
    }
    let tiers: serde_json::Map<String, serde_json::Value> = peaks.iter().map(|(t, g)| (t.name().to_string(), json!(g))).collect();
    let (chosen, sources) = (Tier::chosen().name(), cands.versions());
    println!("{}", json!({"config": "peak", "cpu": cpu_model(), "chosen_tier": chosen, "probe_gflops": tiers, "candidates": sources}));
    peaks
}

/// Our bf16 kernel on every available tier (weights packed once, f32 rows in): GFLOP/s and
/// the fraction of that tier's probe.
fn bf16_tiers(a: &BenchArgs, x: &Tensor, w: &Tensor, peaks: &[(Tier, f64)]) -> anyhow::Result<serde_json::Value> {
    let (m, k) = x.dims2()?;
    let n = w.dims2()?.0;
    let packed = Bf16Weight::pack(w)?;
    let x = x.to_dtype(candle_core::DType::F32)?;
    let mut out = serde_json::Map::new();
    // `VLA_SERVE_TIER` set: that tier alone (the one the models run on).
    let only = std::env::var("VLA_SERVE_TIER").ok().map(|_| Tier::chosen());
    let timed = peaks.iter().copied().chain([(Tier::Scalar, 0.0)]).filter(|(t, _)| only.is_none_or(|o| o == *t));
    for (tier, peak) in timed.filter(|(t, _)| *t != Tier::Scalar || m * n * k < 1 << 28) {
        let g = gflops(m, k, n, time(a, &Device::Cpu, || packed.forward_on(tier, &x, None))?);
        let fraction = if peak > 0.0 { Some((g / peak * 1000.0).round() / 1000.0) } else { None };
        out.insert(tier.name().to_string(), json!({"gflops": g, "of_peak": fraction}));
    }
    Ok(out.into())
}

pub fn run(a: &BenchArgs) -> anyhow::Result<()> {
    let torch = if a.torch { torch_baseline("bench_gemm_torch.py", std::path::Path::new("-"), a, &[])? } else { Vec::new() };
    let (dtype, device) = (a.dtype.dtype(), a.device()?);
    let cands = match device.is_cpu() {
        true => candidates::Candidates::load(a.threads),
        false => candidates::Candidates { onednn: Err("a CPU source; not timed on a GPU".into()), tract: Err("a CPU source; not timed on a GPU".into()) },
    };
    cands.notices(dtype == candle_core::DType::BF16);
    let peaks = if device.is_cpu() { peak_row(&cands) } else { Vec::new() };
    let cand_peak = candidate_peak(dtype, &peaks);
    let blas =
        vla_models::nn::blas::get().filter(|b| device.is_cpu() && (dtype == candle_core::DType::F32 || (dtype == candle_core::DType::BF16 && b.has_bf16())));
    for (m, k, n) in SHAPES {
        let x = Tensor::randn(0f32, 1.0, (m, k), &device)?.to_dtype(dtype)?;
        let w = Tensor::randn(0f32, 1.0, (n, k), &device)?.to_dtype(dtype)?;
        // candle_nn::Linear's own 2-D path: a matmul against the transposed view.
        let candle_s = time(a, &device, || x.matmul(&w.t()?))?;
        let blas_s = match blas {
            Some(b) => Some(time(a, &device, || b.linear(&x, &w))?),
            None => None,
        };
        // The LM head's form (`nn::Head`): packed once where the BLAS can.
        let packed_s = match blas.filter(|b| b.can_pack(dtype)) {
            Some(b) => {
                let p = b.pack(&w)?;
                Some(time(a, &device, || p.forward(&x))?)
            }
            None => None,
        };
        // The LM head's form without a BLAS: our panels (CPU f32, AVX2 + FMA).
        // The pack is paid once per weight at load: timed once, on a fresh buffer as at load.
        let (panels_s, pack_s) = match device.is_cpu() && dtype == candle_core::DType::F32 && PanelWeight::supported() {
            true => {
                let t0 = Instant::now();
                let p = PanelWeight::pack(&w)?;
                let pack_s = t0.elapsed().as_secs_f64();
                (Some(time(a, &device, || p.forward(&x))?), Some(pack_s))
            }
            false => (None, None),
        };
        let ours_bf16 = match device.is_cpu() && dtype == candle_core::DType::BF16 {
            true => Some(bf16_tiers(a, &x, &w, &peaks)?),
            false => None,
        };
        let name = format!("{m}x{k}x{n}");
        let t = torch.iter().find(|r| r["config"] == name.as_str());
        let extra = candidate_fields(a, &cands, &x, &w, (m, k, n), cand_peak)?;
        let mut row = json!({
                "config": name, "dtype": format!("{:?}", a.dtype).to_lowercase(), "device": a.device, "threads": a.threads, "iters": a.iters,
                "gflop": gflops(m, k, n, 1.0), "candle_s": candle_s, "candle_gflops": gflops(m, k, n, candle_s),
                "blas_s": blas_s, "blas_gflops": blas_s.map(|s| gflops(m, k, n, s)),
                "blas_packed_s": packed_s, "blas_packed_gflops": packed_s.map(|s| gflops(m, k, n, s)),
                "panels_s": panels_s, "panels_gflops": panels_s.map(|s| gflops(m, k, n, s)),
                "panels_pack_s": pack_s, "panels_pack_gbs": pack_s.map(|s| ((n * k * 4) as f64 / s / 1e8).round() / 10.0),
                "bf16_tiers": ours_bf16,
                "torch_s": t.and_then(|r| r["median_s"].as_f64()), "torch_gflops": t.and_then(|r| r["gflops"].as_f64()),
        });
        if let Some(o) = row.as_object_mut() {
            o.extend(extra);
        }
        println!("{row}");
    }
    attention_row(a, &device)
}

/// The probe the candidates' rates divide by: for f32 the widest f32 FMA tier this CPU has,
/// for bf16 the tier our bf16 kernels run on (its name, GFLOP/s).
fn candidate_peak(dtype: candle_core::DType, peaks: &[(Tier, f64)]) -> Option<(Tier, f64)> {
    let tiers = match dtype {
        candle_core::DType::BF16 => vec![Tier::chosen()],
        _ => vec![Tier::Avx512, Tier::Avx2],
    };
    tiers.into_iter().find_map(|t| peaks.iter().find(|(p, _)| *p == t).copied())
}

/// The candidates' fields of one row (`onednn_*`, `tract_*`), each checked against candle's
/// f32 product of the same values first; all null where none is available.
fn candidate_fields(
    a: &BenchArgs,
    cands: &candidates::Candidates,
    x: &Tensor,
    w: &Tensor,
    s: candidates::Shape,
    peak: Option<(Tier, f64)>,
) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
    let mut out: serde_json::Map<String, serde_json::Value> =
        [("onednn_gflops".to_string(), json!(null)), ("tract_gflops".to_string(), json!(null))].into_iter().collect();
    let bf16 = match a.dtype.dtype() {
        candle_core::DType::F32 => false,
        candle_core::DType::BF16 => true,
        // f16: neither candidate is timed in it.
        _ => return Ok(out),
    };
    if !cands.any(bf16) {
        return Ok(out);
    }
    let (x, w) = (x.to_dtype(candle_core::DType::F32)?, w.to_dtype(candle_core::DType::F32)?);
    let want = x.matmul(&w.t()?)?.flatten_all()?.to_vec1::<f32>()?;
    let (xv, wv) = (x.flatten_all()?.to_vec1::<f32>()?, w.flatten_all()?.to_vec1::<f32>()?);
    out.insert("candidates_peak_tier".into(), json!(peak.map(|p| p.0.name())));
    let ops = candidates::Operands { x: &xv, w: &wv, want: &want, s, bf16 };
    out.extend(cands.row(a, &ops, peak.map(|p| p.1))?);
    Ok(out)
}

/// `nn::attention`'s signature: `(q, k, v, scale, mask, f32_softmax)`.
type AttentionFn = fn(&Tensor, &Tensor, &Tensor, f64, Option<&Tensor>, bool) -> vla_models::Result<Tensor>;

/// The decoder's attention at the bench size (`[1, 8, 702, 128]`, bidirectional): our
/// `nn::attention` (the fused core on the CPU) against candle's op-by-op form.
fn attention_row(a: &BenchArgs, device: &Device) -> anyhow::Result<()> {
    let (h, s, hd) = (8, 702, 128);
    let qkv: Vec<Tensor> = (0..3).map(|_| Tensor::randn(0f32, 1.0, (1, h, s, hd), device)?.to_dtype(a.dtype.dtype())).collect::<candle_core::Result<_>>()?;
    let scale = 1.0 / (hd as f64).sqrt();
    let run = |f: AttentionFn| time(a, device, || f(&qkv[0], &qkv[1], &qkv[2], scale, None, true).map_err(|e| candle_core::Error::Msg(e.to_string())));
    let (ours, ops) = (run(vla_models::nn::attention)?, run(vla_models::nn::attention_ops)?);
    let flops = 2.0 * 2.0 * (h * s * s * hd) as f64;
    let r = |v: f64| (v * 1e5).round() / 1e5;
    println!(
        "{}",
        json!({"config": format!("attention_1x{h}x{s}x{hd}"), "dtype": format!("{:?}", a.dtype).to_lowercase(), "device": a.device,
        "ours_s": r(ours), "candle_ops_s": r(ops), "ours_gflops": (flops / ours / 1e8).round() / 10.0, "ratio": (ours / ops * 1000.0).round() / 1000.0})
    );
    Ok(())
}
