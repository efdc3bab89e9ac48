//! `vla-serve`: serve, query and benchmark VLA policies with UaOR.

mod bench;
mod bench_load;
mod bench_cogact;
mod bench_gemm;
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

fn main() -> std::process::ExitCode {
    tune_allocator();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = cli::Cli::parse();
    // Before any worker thread: loading a BLAS may set its threading environment.
    vla_models::nn::blas::get();
    match cli.run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
