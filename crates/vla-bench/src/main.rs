//! `vla-bench`: the benchmarks, a binary apart from the server so the shipped `vla-serve`
//! holds no bench code and spawns no Python. `vla-bench decoder` times the decoder forward
//! (UaOR off / entropy / all) at the bench size, optionally beside the PyTorch eager reference
//! on the same weights and thread count (`tools/reference/bench_decoder_torch.py`, run as a
//! child process); the other targets live in one module each.

mod cogact;
mod counters;
mod gemm;
mod llava;
mod load;
mod oft;
mod peak;
mod pi0;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use candle_core::{Device, Tensor};
use clap::{Args, Parser, ValueEnum};
use serde_json::{json, Value};
use uaor::{Controller, Params, SampleRequest, Trigger};
use vla_models::decoder::{AttentionMask, Decoder, DecoderInput, Uaor, UaorSample};
use vla_models::synth::{self, Size};

use vla_serve::config::DtypeName;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Target {
    /// The generic decoder alone (HF Llama checkpoint).
    Decoder,
    /// The full OpenVLA-OFT policy forward.
    Oft,
    /// f32/bf16 GEMM throughput: candle, the system BLAS, PyTorch; the cores' usable peak.
    Gemm,
    /// CogACT: VLM pass and DiT sampling.
    Cogact,
    /// LLaVA-VLA: prefill and per-token decode.
    LlavaVla,
    /// π0: prefix pass, per-step expert cost and total.
    Pi0,
    /// The served demo under concurrent gRPC load (`--clients`, `--requests`).
    Load,
}

#[derive(Args)]
pub struct BenchArgs {
    target: Target,
    /// Checkpoint directory; synthesized at the bench size when absent.
    #[arg(long)]
    pub(crate) checkpoint: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "f32")]
    pub(crate) dtype: DtypeName,
    #[arg(long, default_value_t = 10)]
    pub(crate) iters: usize,
    #[arg(long, default_value_t = 2)]
    pub(crate) warmup: usize,
    #[arg(long, default_value_t = 600)]
    n: usize,
    #[arg(long, default_value_t = 56)]
    n_actions: usize,
    #[arg(long, default_value_t = 513)]
    n_memory: usize,
    #[arg(long, default_value_t = 0.8)]
    pub(crate) gamma: f32,
    /// Also run the PyTorch eager reference (needs python3 with torch + transformers).
    #[arg(long)]
    pub(crate) torch: bool,
    /// `oft --torch`: run PyTorch's side to the end, then ours, instead of in lockstep rounds,
    /// for checkpoints that do not fit in memory twice (the full 7B). Chosen on its own when
    /// the weights in the served dtype exceed 40 % of MemAvailable.
    #[arg(long)]
    pub(crate) sequential: bool,
    #[arg(long, default_value_t = 2)]
    pub(crate) threads: usize,
    /// `cpu` or `cuda[:N]` (a `--features cuda` build); the PyTorch baseline runs on the same
    /// device, and timings wait for the device to finish.
    #[arg(long, default_value = "cpu")]
    pub(crate) device: String,
    /// Opt-in approximation: UaOR's lens through an LM-head copy in this dtype (policy benches).
    #[arg(long, value_enum)]
    pub(crate) lens_dtype: Option<DtypeName>,
    #[command(flatten)]
    pub(crate) load: crate::load::LoadArgs,
}

pub(crate) fn default_checkpoint(name: &str) -> PathBuf {
    std::env::temp_dir().join("vla-serve-bench").join(name)
}

/// Square pictures of the given sides from one seeded LCG stream (the torch scripts draw the
/// same bytes); timings do not depend on their content.
pub(crate) fn noise_images(seed: u64, sides: &[usize]) -> anyhow::Result<Vec<vla_models::image::RgbImage>> {
    let mut state = seed;
    sides
        .iter()
        .map(|&s| {
            let data = (0..s * s * 3)
                .map(|_| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (state >> 56) as u8
                })
                .collect();
            Ok(vla_models::image::RgbImage::new(s, s, data)?)
        })
        .collect()
}

/// Applies `--lens-dtype` to a loaded policy.
pub(crate) fn apply_lens_dtype(a: &BenchArgs, policy: &mut dyn vla_models::policies::Policy) -> anyhow::Result<()> {
    if let Some(d) = a.lens_dtype {
        policy.decoder_mut().set_lens_dtype(d.dtype())?;
    }
    Ok(())
}

pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

struct Workload {
    decoder: Decoder,
    embeds: Tensor,
    samples: Vec<UaorSample>,
}

fn workload(dir: &Path, a: &BenchArgs) -> anyhow::Result<Workload> {
    let device = a.device()?;
    let decoder = Decoder::from_hf_dir(dir, a.dtype.dtype(), &device)?;
    let vocab = decoder.config().vocab_size as u64;
    let mut state = 1u64;
    let ids: Vec<u32> = (0..a.n)
        .map(|_| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) % vocab) as u32
        })
        .collect();
    let embeds = decoder.embed(&Tensor::new(ids.as_slice(), &device)?)?.unsqueeze(0)?;
    let memory = embeds.get(0)?.narrow(0, 1, a.n_memory)?;
    let positions = (a.n - a.n_actions - 1..a.n - 1).collect();
    Ok(Workload { decoder, embeds, samples: vec![UaorSample { memory: Some(memory), action_positions: positions }] })
}

/// Median seconds of one configuration, and how many layers it injected.
fn time_config(w: &Workload, params: Option<Params>, a: &BenchArgs) -> anyhow::Result<(f64, usize)> {
    let mask = AttentionMask::bidirectional();
    let mut times = Vec::new();
    let mut injected = 0;
    for i in 0..a.warmup + a.iters {
        let req = SampleRequest { params: params.clone(), trace: false };
        let mut c = Controller::new(w.decoder.num_layers(), vec![req])?;
        let t0 = Instant::now();
        let out = w.decoder.forward(DecoderInput::new(&w.embeds, &mask).with_uaor(Uaor { controller: &mut c, samples: &w.samples }))?;
        w.decoder.device().synchronize()?;
        drop(out);
        let dt = t0.elapsed().as_secs_f64();
        if i >= a.warmup {
            times.push(dt);
        }
        injected = (0..w.decoder.num_layers()).filter(|&l| c.any_injection(l, uaor::Site::Ffn)).count();
    }
    Ok((median(times), injected))
}

/// Runs a `tools/reference` timing script with the shared flags; its JSON lines.
pub(crate) fn torch_baseline(script: &str, dir: &Path, a: &BenchArgs, extra: &[String]) -> anyhow::Result<Vec<Value>> {
    let out = torch_command(script, dir, a)?.args(extra).output().context("running python3 (torch baseline)")?;
    anyhow::ensure!(out.status.success(), "torch baseline failed: {}", String::from_utf8_lossy(&out.stderr));
    Ok(String::from_utf8_lossy(&out.stdout).lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
}

/// The PyTorch reference as a child timing one round of its configurations per [`Self::round`]
/// (`--lockstep`), each run right after ours, so that this VM's drift (up to 2× within a
/// command) moves both sides alike and ratios can be taken round by round.
pub(crate) struct TorchLockstep {
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
    lines: std::io::Lines<std::io::BufReader<std::process::ChildStdout>>,
}

impl TorchLockstep {
    /// Starts the script, which loads and warms up; returns it with the lines it printed
    /// before it was ready (its cold start).
    pub(crate) fn start(script: &str, dir: &Path, a: &BenchArgs) -> anyhow::Result<(Self, Vec<Value>)> {
        use std::io::BufRead;
        use std::process::Stdio;
        let mut child = torch_command(script, dir, a)?
            .arg("--lockstep")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .context("running python3 (torch baseline)")?;
        let (stdin, stdout) = (child.stdin.take(), child.stdout.take().context("torch baseline: no stdout")?);
        let mut me = Self { child, stdin, lines: std::io::BufReader::new(stdout).lines() };
        let mut before = Vec::new();
        loop {
            let v = me.next_json()?;
            if v["ready"] == true {
                return Ok((me, before));
            }
            before.push(v);
        }
    }

    fn next_json(&mut self) -> anyhow::Result<Value> {
        loop {
            let line = self.lines.next().context("torch baseline ended early")??;
            if let Ok(v) = serde_json::from_str::<Value>(&line) {
                return Ok(v);
            }
        }
    }

    /// One timed round: seconds per config.
    pub(crate) fn round(&mut self) -> anyhow::Result<serde_json::Map<String, Value>> {
        use std::io::Write;
        let stdin = self.stdin.as_mut().context("torch baseline: stdin closed")?;
        writeln!(stdin, "go")?;
        stdin.flush()?;
        match self.next_json()?.get("times") {
            Some(Value::Object(t)) => Ok(t.clone()),
            _ => anyhow::bail!("torch baseline: a round without times"),
        }
    }

    /// Ends the rounds; the per-config records over them.
    pub(crate) fn finish(mut self) -> anyhow::Result<Vec<Value>> {
        drop(self.stdin.take());
        let rest: Vec<Value> = self.lines.by_ref().map_while(|l| l.ok()).filter_map(|l| serde_json::from_str(&l).ok()).collect();
        anyhow::ensure!(self.child.wait()?.success(), "torch baseline failed (its stderr is above)");
        Ok(rest)
    }
}

fn torch_command(script: &str, dir: &Path, a: &BenchArgs) -> anyhow::Result<Command> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/reference").join(script);
    let mut c = Command::new("python3");
    c.arg(&script)
        .args(["--checkpoint", &dir.display().to_string(), "--dtype", &a.dtype_name(), "--threads", &a.threads.to_string()])
        .args(["--iters", &a.iters.to_string(), "--warmup", &a.warmup.to_string(), "--gamma", &a.gamma.to_string()])
        .args(["--device", &a.torch_device()?]);
    Ok(c)
}

impl BenchArgs {
    pub(crate) fn device(&self) -> anyhow::Result<Device> {
        vla_serve::loader::device_of(&self.device)
    }

    /// `--device` in PyTorch's spelling.
    fn torch_device(&self) -> anyhow::Result<String> {
        Ok(match vla_serve::config::parse_device(&self.device).map_err(anyhow::Error::msg)? {
            vla_serve::config::DeviceName::Cpu => "cpu".into(),
            vla_serve::config::DeviceName::Cuda(i) => format!("cuda:{i}"),
        })
    }

    fn dtype_name(&self) -> String {
        format!("{:?}", self.dtype).to_lowercase()
    }

    pub(crate) fn configs(&self) -> [(&'static str, Option<Params>); 3] {
        [
            ("off", None),
            ("entropy", Some(Params { gamma: self.gamma, ..Params::default() })),
            ("all", Some(Params { trigger: Trigger::All, ..Params::default() })),
        ]
    }
}

#[derive(Parser)]
#[command(name = "vla-bench", version, about = "Time vla-serve's models and server beside PyTorch")]
struct Cli {
    #[command(flatten)]
    bench: BenchArgs,
    #[command(flatten)]
    kernels: vla_serve::commands::args::KernelArgs,
}

fn main() -> std::process::ExitCode {
    vla_serve::commands::init_process();
    counters::install();
    let cli = Cli::parse();
    match cli.kernels.select().and_then(|()| run(cli.bench)) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(a: BenchArgs) -> anyhow::Result<()> {
    match a.target {
        Target::Decoder => bench_decoder(a),
        Target::Oft => crate::oft::run(&a),
        Target::Gemm => crate::gemm::run(&a),
        Target::Pi0 => crate::pi0::run(&a),
        Target::Cogact => crate::cogact::run(&a),
        Target::LlavaVla => crate::llava::run(&a),
        Target::Load => crate::load::run(&a.load),
    }
}

/// `more`'s fields added to the object `into`.
pub(crate) fn merge(into: &mut Value, more: Value) {
    if let (Some(obj), Value::Object(more)) = (into.as_object_mut(), more) {
        obj.extend(more);
    }
}

/// One result line: our median beside the torch one for the same configuration.
pub(crate) fn report(a: &BenchArgs, name: &str, med: f64, base: f64, injected: usize, torch: &[Value], extra: Value) {
    let round = |v: f64, p: f64| (v * p).round() / p;
    let row = torch.iter().find(|r| r["config"] == name);
    let pt = row.and_then(|r| r["median_s"].as_f64());
    let mut rec = json!({
        "config": name, "dtype": a.dtype_name(), "threads": a.threads, "iters": a.iters, "cpu": crate::gemm::cpu_model(),
        "cpu_f32_kernel": vla_models::nn::f32_kernel(), "cpu_bf16_kernel": vla_models::nn::bf16_kernel(),
        "injected_layers": injected, "median_s": round(med, 1e4), "overhead_vs_off": round(med / base - 1.0, 1e4),
        "torch_median_s": pt, "ratio_to_torch": pt.map(|p| round(med / p, 1e3)),
    });
    merge(&mut rec, extra);
    println!("{rec}");
}

/// A `/proc/self/status` memory line (`VmRSS`, `VmHWM`: the peak) in MB; 0 where unreadable.
pub(crate) fn rss_mb(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb = status.lines().find_map(|l| l.strip_prefix(field)?.strip_prefix(':')?.trim().strip_suffix("kB")?.trim().parse::<f64>().ok());
    kb.unwrap_or(0.0) / 1024.0
}

/// Peak RSS beside the weights' bytes in the served dtype (the ≤ 1.2× target of issue 9): the
/// model safetensors (the loaders' own header parse) plus `side_files`, torch state dicts such
/// as OpenVLA-OFT's action head (600 MB of f32 at the 7B width), read after the peak is taken.
pub(crate) fn memory_fields(dir: &Path, side_files: &[PathBuf], dtype: candle_core::DType, rss_before_mb: f64) -> anyhow::Result<Value> {
    let (peak, rss) = (rss_mb("VmHWM"), rss_mb("VmRSS"));
    let weights = vla_models::checkpoint::Weights::open(dir)?;
    let mut elements: usize = weights.keys().filter_map(|k| weights.shape(k)).map(|s| s.iter().product::<usize>()).sum();
    for f in side_files {
        elements += vla_models::checkpoint::load_state_dict(f)?.values().map(|t| t.elem_count()).sum::<usize>();
    }
    let weights_mb = elements as f64 * dtype.size_in_bytes() as f64 / (1 << 20) as f64;
    let r = |v: f64| (v * 10.0).round() / 10.0;
    Ok(json!({
        "weights_mb": r(weights_mb), "rss_before_load_mb": r(rss_before_mb), "peak_rss_mb": r(peak),
        "rss_after_mb": r(rss), "peak_over_weights": (peak / weights_mb * 1000.0).round() / 1000.0,
        "peak_minus_baseline_over_weights": ((peak - rss_before_mb) / weights_mb * 1000.0).round() / 1000.0,
    }))
}

/// Adds the achieved matmul rate to a report's extra fields: GFLOP per forward (counted by
/// `vla_models::nn`), GFLOP/s, and its fraction of the GEMM probe's rate.
pub(crate) fn with_flops(mut extra: Value, flops: u64, secs: f64, probe: f64) -> Value {
    let g = flops as f64 / 1e9;
    if let Value::Object(o) = &mut extra {
        o.insert("gflop".into(), json!((g * 10.0).round() / 10.0));
        o.insert("gflops_per_s".into(), json!((g / secs).round()));
        o.insert("probe_gflops".into(), json!(probe));
        o.insert("fraction_of_probe".into(), json!((g / secs / probe * 1000.0).round() / 1000.0));
    }
    extra
}

fn bench_decoder(a: BenchArgs) -> anyhow::Result<()> {
    let dir = a.checkpoint.clone().unwrap_or_else(|| default_checkpoint("llama-bench"));
    if !dir.join("config.json").exists() {
        tracing::info!(dir = %dir.display(), "synthesizing the bench decoder");
        synth::llama::synth(&dir, Size::Bench, 0, candle_core::DType::BF16)?;
    }
    let w = workload(&dir, &a)?;
    let extra = [format!("--n={}", a.n), format!("--n-actions={}", a.n_actions), format!("--n-memory={}", a.n_memory)];
    let torch = if a.torch { torch_baseline("bench_decoder_torch.py", &dir, &a, &extra)? } else { Vec::new() };
    let cfg = w.decoder.config();
    let shape = json!({"n": a.n, "layers": w.decoder.num_layers(), "hidden": cfg.hidden_size, "vocab": cfg.vocab_size});
    let probe = crate::gemm::probe_gflops(w.decoder.device())?;
    let mut base = None;
    for (name, params) in a.configs() {
        let f0 = crate::counters::matmul_flops();
        let (med, injected) = time_config(&w, params, &a)?;
        let flops = (crate::counters::matmul_flops() - f0) / (a.warmup + a.iters) as u64;
        let base_s = *base.get_or_insert(med);
        report(&a, name, med, base_s, injected, &torch, with_flops(shape.clone(), flops, med, probe));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    /// A stand-in for the torch script (python3 without torch; the path is absolute, so it
    /// replaces `tools/reference`): the lines before `ready`, one `times` per `go`, the
    /// records after EOF, and a child that ends before it is ready is an error, not a hang.
    #[test]
    fn torch_lockstep_speaks_the_scripts_protocol() -> anyhow::Result<()> {
        if Command::new("python3").arg("--version").output().is_err() {
            vla_testkit::skip("torch lockstep protocol", "no python3", vla_testkit::Missing::Environment);
            return Ok(());
        }
        let dir = tempfile::tempdir()?;
        let fake = dir.path().join("fake_torch.py");
        std::fs::write(
            &fake,
            r#"import json, sys
print("not json")
print(json.dumps({"config": "cold_start", "median_s": 1.5}), flush=True)
print(json.dumps({"ready": True}), flush=True)
n = 0
for i, line in enumerate(sys.stdin):
    if line.strip() != "go":
        break
    n += 1
    print(json.dumps({"round": i, "times": {"off": 0.5 + i}}), flush=True)
print(json.dumps({"config": "off", "median_s": 0.5, "iters": n}), flush=True)
"#,
        )?;
        let a = Cli::try_parse_from(["vla-bench", "oft"])?.bench;
        let (mut t, before) = TorchLockstep::start(&fake.display().to_string(), dir.path(), &a)?;
        assert_eq!(before, vec![json!({"config": "cold_start", "median_s": 1.5})]);
        assert_eq!(t.round()?.get("off"), Some(&json!(0.5)));
        assert_eq!(t.round()?.get("off"), Some(&json!(1.5)));
        assert_eq!(t.finish()?, vec![json!({"config": "off", "median_s": 0.5, "iters": 2})]);

        let dead = dir.path().join("dead_torch.py");
        std::fs::write(&dead, "import sys\nsys.exit(3)\n")?;
        let err = TorchLockstep::start(&dead.display().to_string(), dir.path(), &a).err().map(|e| e.to_string());
        assert_eq!(err.as_deref(), Some("torch baseline ended early"));
        Ok(())
    }
}
