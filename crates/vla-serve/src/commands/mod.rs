//! The command line: one subcommand per job, each in its own module.

pub mod args;
pub mod calibrate;
pub mod client;
pub mod convert;
pub mod plot;
pub mod predict;
pub mod record;
pub mod serve;
pub mod synth;
pub mod trace;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "vla-serve", version, about = "Serve vision-language-action policies with UaOR")]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
    #[command(flatten)]
    kernels: args::KernelArgs,
}

// Parsed once per process: variant sizes do not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Write a seeded random checkpoint in a family's official layout.
    Synth(synth::SynthArgs),
    /// Predict one action chunk offline from a checkpoint directory, or from a running
    /// server with `--server URL`.
    Predict {
        #[command(flatten)]
        args: predict::PredictArgs,
        #[command(flatten)]
        remote: client::RemoteArgs,
        #[command(flatten)]
        record: record::RecordArgs,
    },
    /// Serve policies over REST and gRPC (no arguments: the built-in demo policy).
    Serve(serve::ServeArgs),
    /// Write a CogACT `.pt` checkpoint once as mmap-able sharded safetensors.
    Convert(convert::ConvertArgs),
    /// Propose γ for a target trigger rate from recorded observations; writes a config copy.
    Calibrate(calibrate::CalibrateArgs),
    /// Plot the layer-wise Action Entropy curves (SVG) with the γ line and triggering layers.
    Trace(trace::TraceArgs),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        self.kernels.select()?;
        match self.command {
            Command::Synth(a) => synth::run(a),
            Command::Predict { args, remote, record } => predict(args, remote, record),
            Command::Serve(a) => serve::run(a),
            Command::Convert(a) => convert::run(a),
            Command::Calibrate(a) => calibrate::run(a),
            Command::Trace(a) => trace::run(a),
        }
    }
}

/// `predict`, then `--record`: only observations that got an answer are kept.
fn predict(args: predict::PredictArgs, remote: client::RemoteArgs, record: record::RecordArgs) -> anyhow::Result<()> {
    let step = (args.instruction.clone(), args.proprio.clone(), args.images.clone());
    match remote.server.clone() {
        Some(url) => client::run(&args, &remote, &url)?,
        None => predict::run(args)?,
    }
    if let Some(dir) = &record.record {
        let at = record::append(dir, &step.0, step.1.as_deref(), &step.2)?;
        tracing::info!(step = %at.display(), "recorded the observation");
    }
    Ok(())
}

/// Process set-up every binary of the project shares (`vla-serve`, `vla-bench`): the
/// allocator's tuning and `tracing` to stderr (`RUST_LOG`, default `info`). The CPU kernels
/// are chosen after the flags are parsed ([`args::KernelArgs::select`]).
pub fn init_process() {
    tune_allocator();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
}

/// glibc returns freed memory above 128 KiB to the kernel at once; a forward frees and
/// re-allocates the same activation sizes (up to tens of MB) every request, so each one paid
/// page faults and zeroing again. Keep it in the heap instead (bounded by the working set).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn tune_allocator() {
    // SAFETY: mallopt only changes allocator parameters; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn tune_allocator() {}
