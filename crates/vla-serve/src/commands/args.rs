//! Flags several commands share, and their one conversion into the request types.

use clap::{Args, ValueEnum};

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
