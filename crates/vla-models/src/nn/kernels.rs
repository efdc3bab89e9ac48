//! Which kernels the CPU matmuls run on: one choice per process, made at the edge (the CLI's
//! `--panels` / `--blas`, whose defaults are `VLA_SERVE_PANELS` / `VLA_SERVE_BLAS`) and passed
//! in at load (`LoadChoices::kernels`), before any weight is packed. A library user that makes
//! no choice gets the same environment defaults, read here and nowhere else.

use std::path::PathBuf;
use std::str::FromStr;
use std::sync::OnceLock;

/// Which CPU f32 weights go into panels (when no BLAS is loaded). On or off, answers differ
/// only by f32 rounding; the switch is there to measure the panels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Panels {
    /// None: candle's GEMM.
    Off,
    /// The LM head only.
    Head,
    /// Every f32 Linear loaded from a checkpoint, and the LM head.
    #[default]
    All,
}

impl FromStr for Panels {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "off" | "0" => Ok(Panels::Off),
            "head" => Ok(Panels::Head),
            "all" | "on" | "1" | "" => Ok(Panels::All),
            other => Err(format!("`{other}` is not one of off, head, all")),
        }
    }
}

/// The process's CPU kernel choice.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CpuKernels {
    pub panels: Panels,
    /// A `cblas_sgemm` library (Intel MKL's `libmkl_rt.so.3`, OpenBLAS) for every `Linear`
    /// and the attention core; `None` = ours and candle's.
    pub blas: Option<PathBuf>,
}

impl CpuKernels {
    /// `VLA_SERVE_PANELS` and `VLA_SERVE_BLAS` (empty = unset); an unknown panels value is
    /// the default, as it always was.
    pub fn from_env() -> Self {
        let var = |n: &str| std::env::var(n).ok().filter(|v| !v.is_empty());
        let panels = var("VLA_SERVE_PANELS").and_then(|v| v.parse().ok()).unwrap_or_default();
        Self { panels, blas: var("VLA_SERVE_BLAS").map(PathBuf::from) }
    }
}

static CHOSEN: OnceLock<CpuKernels> = OnceLock::new();

/// Fixes the choice for the process (`nn::select_kernels` also loads the BLAS it names).
/// Choosing again is fine when the choice is the same; a different one is refused, since
/// weights already loaded were laid out for the first.
pub fn select(k: CpuKernels) -> Result<(), String> {
    let chosen = CHOSEN.get_or_init(|| k.clone());
    if *chosen != k {
        return Err(format!("the CPU kernels are already chosen for this process ({chosen:?}); cannot switch to {k:?}"));
    }
    Ok(())
}

/// The choice in force: the selected one, else the environment's defaults.
pub fn chosen() -> &'static CpuKernels {
    CHOSEN.get_or_init(CpuKernels::from_env)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panels_values_parse_as_the_variable_always_did() {
        assert_eq!("off".parse(), Ok(Panels::Off));
        assert_eq!("0".parse(), Ok(Panels::Off));
        assert_eq!("head".parse(), Ok(Panels::Head));
        assert_eq!("all".parse(), Ok(Panels::All));
        assert!("fast".parse::<Panels>().is_err());
    }

    #[test]
    fn a_second_choice_must_match_the_first() {
        // Whatever this test binary chose (or the environment gave), choosing it again holds
        // and choosing another is refused.
        let now = chosen().clone();
        assert_eq!(select(now.clone()), Ok(()));
        let other = CpuKernels { panels: if now.panels == Panels::Off { Panels::All } else { Panels::Off }, ..now };
        assert!(select(other).is_err());
    }
}
