//! Command-line interface: one subcommand per job.

use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(name = "vla-serve", version, about = "Serve vision-language-action policies with UaOR")]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once per process: variant sizes do not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Write a seeded random checkpoint in a family's official layout.
    Synth(crate::synth::SynthArgs),
    /// Predict one action chunk offline from a checkpoint directory, or from a running
    /// server with `--server URL`.
    Predict {
        #[command(flatten)]
        args: crate::predict::PredictArgs,
        #[command(flatten)]
        remote: crate::client::RemoteArgs,
        #[command(flatten)]
        record: crate::record::RecordArgs,
    },
    /// Serve policies over REST and gRPC (no arguments: the built-in demo policy).
    Serve(crate::serve::ServeArgs),
    /// Write a CogACT `.pt` checkpoint once as mmap-able sharded safetensors.
    Convert(crate::convert::ConvertArgs),
    /// Time the decoder or a policy (optionally beside the PyTorch reference).
    Bench(crate::bench::BenchArgs),
    /// Propose γ for a target trigger rate from recorded observations; writes a config copy.
    Calibrate(crate::calibrate::CalibrateArgs),
    /// Plot the layer-wise Action Entropy curves (SVG) with the γ line and triggering layers.
    Trace(crate::trace_plot::TraceArgs),
}

/// `--trigger` values.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum TriggerArg {
    Entropy,
    All,
    Random,
    None,
}

/// Model dtype on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DtypeArg {
    F32,
    Bf16,
    F16,
}

impl DtypeArg {
    pub fn dtype(self) -> candle_core::DType {
        match self {
            DtypeArg::F32 => candle_core::DType::F32,
            DtypeArg::Bf16 => candle_core::DType::BF16,
            DtypeArg::F16 => candle_core::DType::F16,
        }
    }
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Synth(a) => crate::synth::run(a),
            Command::Predict { args, remote, record } => predict(args, remote, record),
            Command::Serve(a) => crate::serve::run(a),
            Command::Convert(a) => crate::convert::run(a),
            Command::Bench(a) => crate::bench::run(a),
            Command::Calibrate(a) => crate::calibrate::run(a),
            Command::Trace(a) => crate::trace_plot::run(a),
        }
    }
}

/// `predict`, then `--record`: only observations that got an answer are kept.
fn predict(args: crate::predict::PredictArgs, remote: crate::client::RemoteArgs, record: crate::record::RecordArgs) -> anyhow::Result<()> {
    let step = (args.instruction.clone(), args.proprio.clone(), args.images.clone());
    match remote.server.clone() {
        Some(url) => crate::client::run(&args, &remote, &url)?,
        None => crate::predict::run(args)?,
    }
    if let Some(dir) = &record.record {
        let at = crate::record::append(dir, &step.0, step.1.as_deref(), &step.2)?;
        tracing::info!(step = %at.display(), "recorded the observation");
    }
    Ok(())
}
