//! Flags several commands share, and their one conversion into the request types.

use clap::{Args, ValueEnum};
use vla_models::nn::kernels::{CpuKernels, Panels};

use crate::request::overrides::{TriggerName, UaorOverrides};

/// `--uaor on|off`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Switch {
    On,
    Off,
}

/// The UaOR flags of `predict` (offline and `--server`): the request's `uaor` overrides, so
/// unset flags keep the model's defaults, as a server keeps them for a request.
#[derive(Args, Clone, Debug, Default)]
pub struct UaorArgs {
    /// `off` disables UaOR for this call; `on` runs it at the model's defaults.
    #[arg(long, value_enum)]
    pub uaor: Option<Switch>,
    #[arg(long)]
    pub gamma: Option<f32>,
    #[arg(long)]
    pub alpha: Option<f32>,
    #[arg(long, value_enum)]
    pub trigger: Option<TriggerName>,
    /// Rate of the `random` trigger (default 0.3); its seed is `--seed`.
    #[arg(long)]
    pub random_rate: Option<f32>,
}

impl From<&UaorArgs> for UaorOverrides {
    fn from(a: &UaorArgs) -> Self {
        UaorOverrides {
            enabled: a.uaor.map(|s| s == Switch::On),
            gamma: a.gamma,
            alpha: a.alpha,
            trigger: a.trigger,
            random_rate: a.random_rate,
            ..Default::default()
        }
    }
}

/// The CPU kernels, chosen once for the process at this edge (every command takes them).
#[derive(Args, Clone, Debug)]
pub struct KernelArgs {
    /// Which CPU f32 weights go into our panels kernel: `all`, `head` (the LM head only) or
    /// `off` (candle's GEMM). Answers differ only by f32 rounding.
    #[arg(long, global = true, env = "VLA_SERVE_PANELS", default_value = "all", value_parser = parse_panels)]
    pub panels: Panels,
    /// A `cblas_sgemm` library (Intel MKL's `libmkl_rt.so.3`, OpenBLAS) for every CPU `Linear`
    /// and the attention core, instead of ours and candle's.
    /// An empty value (`VLA_SERVE_BLAS=`) means none, as in a container that unsets it.
    #[arg(long, global = true, env = "VLA_SERVE_BLAS", value_parser = any_path)]
    pub blas: Option<std::path::PathBuf>,
}

/// clap's own path parser refuses an empty value; here empty means "no BLAS".
fn any_path(s: &str) -> Result<std::path::PathBuf, String> {
    Ok(s.into())
}

fn parse_panels(s: &str) -> Result<Panels, String> {
    s.parse()
}

impl KernelArgs {
    /// Fixes the choice for the process; before any model loads or worker thread starts.
    pub fn select(&self) -> anyhow::Result<()> {
        let blas = self.blas.clone().filter(|p| !p.as_os_str().is_empty());
        vla_models::nn::select_kernels(CpuKernels { panels: self.panels, blas }).map_err(anyhow::Error::msg)
    }
}
