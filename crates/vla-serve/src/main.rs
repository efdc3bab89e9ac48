//! `vla-serve`: serve, query and benchmark VLA policies with UaOR.

mod bench;
mod bench_load;
mod bench_cogact;
mod bench_llava;
mod bench_oft;
mod bench_pi0;
mod calibrate;
mod cli;
mod client;
mod compat;
mod config;
mod dashboard;
mod convert;
mod decode;
mod demo;
mod engine;
mod error;
#[cfg(feature = "fault-injection")]
mod fault;
mod grpc;
mod limits;
mod load;
mod loader;
mod metrics;
mod openpi;
mod overrides;
mod plot;
mod predict;
mod record;
mod request;
mod rest;
mod safety;
mod serve;
mod service;
mod synth;
mod trace_plot;
mod tls;

use clap::Parser;

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = cli::Cli::parse();
    match cli.run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
