//! The one UaOR override type: every way of setting UaOR (a config's model defaults, a
//! request's `uaor` in REST JSON or gRPC, the CLI's flags) becomes a [`UaorOverrides`], merged
//! over a base `uaor::Params` by one `apply` and validated there. The wire and flag
//! conversions live at their edges (`api::grpc`, `commands::args`).

use serde::Deserialize;
use uaor::{Extractor, Location, Params, Phi, Trigger};

use crate::error::{ServeError, ServeResult};

/// The rate of the `random` trigger when none is given (the CLI's default).
const DEFAULT_RANDOM_RATE: f32 = 0.3;

/// `uaor::Trigger` by name, as requests, configs and flags give it; `random` takes
/// `random_rate` and `random_seed`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum TriggerName {
    Entropy,
    All,
    Random,
    None,
}

impl From<Trigger> for TriggerName {
    fn from(t: Trigger) -> Self {
        match t {
            Trigger::Entropy => TriggerName::Entropy,
            Trigger::All => TriggerName::All,
            Trigger::Random { .. } => TriggerName::Random,
            Trigger::None => TriggerName::None,
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryOverride {
    pub vision: Option<bool>,
    pub proprio: Option<bool>,
    pub instruction: Option<bool>,
}

/// Every `uaor::Params` field, optional, plus `enabled`.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UaorOverrides {
    pub enabled: Option<bool>,
    pub gamma: Option<f32>,
    pub alpha: Option<f32>,
    pub top_k: Option<usize>,
    pub trigger: Option<TriggerName>,
    pub random_rate: Option<f32>,
    pub random_seed: Option<u64>,
    pub extractor: Option<Extractor>,
    pub phi: Option<Phi>,
    pub rescale: Option<bool>,
    pub window: Option<[usize; 2]>,
    pub latch: Option<bool>,
    pub location: Option<Location>,
    pub memory: Option<MemoryOverride>,
}

impl UaorOverrides {
    /// True when any parameter (not `enabled`) is given.
    fn sets_params(&self) -> bool {
        let Self { enabled: _, gamma, alpha, top_k, trigger, random_rate, random_seed, extractor, phi, rescale, window, latch, location, memory } = self;
        gamma.is_some()
            || alpha.is_some()
            || top_k.is_some()
            || trigger.is_some()
            || random_rate.is_some()
            || random_seed.is_some()
            || extractor.is_some()
            || phi.is_some()
            || rescale.is_some()
            || window.is_some()
            || latch.is_some()
            || location.is_some()
            || memory.is_some()
    }

    /// A model's defaults: these overrides over the spec's defaults (`None` = off). Every
    /// model, served or offline, starts from this.
    pub fn model_defaults(&self) -> ServeResult<Option<Params>> {
        self.apply(Some(&Params::default()), None, None)
    }

    /// Merges over `base` (`None` = off). Any parameter turns UaOR on from the spec defaults;
    /// `seed` is the request's seed, the random trigger's fallback. Validated against the
    /// stack when `num_layers` is known.
    pub fn apply(&self, base: Option<&Params>, seed: Option<u64>, num_layers: Option<usize>) -> ServeResult<Option<Params>> {
        if self.enabled == Some(false) {
            if self.sets_params() {
                return Err(ServeError::invalid("uaor.enabled", "false conflicts with the other uaor fields given"));
            }
            return Ok(None);
        }
        if !self.sets_params() && self.enabled.is_none() {
            return Ok(base.cloned());
        }
        let mut p = base.cloned().unwrap_or_default();
        self.merge_into(&mut p, seed)?;
        match num_layers {
            Some(n) => p.validate_for(n)?,
            None => p.validate()?,
        }
        Ok(Some(p))
    }

    fn merge_into(&self, p: &mut Params, seed: Option<u64>) -> ServeResult<()> {
        set(&mut p.gamma, self.gamma);
        set(&mut p.alpha, self.alpha);
        set(&mut p.top_k, self.top_k);
        set(&mut p.extractor, self.extractor);
        set(&mut p.phi, self.phi);
        set(&mut p.rescale, self.rescale);
        set(&mut p.latch, self.latch);
        set(&mut p.location, self.location);
        if let Some(w) = self.window {
            p.window = Some(w);
        }
        if let Some(m) = self.memory {
            set(&mut p.memory.vision, m.vision);
            set(&mut p.memory.proprio, m.proprio);
            set(&mut p.memory.instruction, m.instruction);
        }
        p.trigger = self.trigger_over(p.trigger, seed)?;
        Ok(())
    }

    fn trigger_over(&self, base: Trigger, seed: Option<u64>) -> ServeResult<Trigger> {
        let base_random = match base {
            Trigger::Random { rate, seed } => Some((rate, seed)),
            _ => None,
        };
        let name = self.trigger.unwrap_or(base.into());
        if name != TriggerName::Random && (self.random_rate.is_some() || self.random_seed.is_some()) {
            let field = if self.random_rate.is_some() { "uaor.random_rate" } else { "uaor.random_seed" };
            return Err(ServeError::invalid(field, "applies only to trigger `random`"));
        }
        Ok(match name {
            TriggerName::Entropy => Trigger::Entropy,
            TriggerName::All => Trigger::All,
            TriggerName::None => Trigger::None,
            TriggerName::Random => Trigger::Random {
                rate: self.random_rate.or(base_random.map(|b| b.0)).unwrap_or(DEFAULT_RANDOM_RATE),
                seed: self.random_seed.or(seed).or(base_random.map(|b| b.1)).unwrap_or(0),
            },
        })
    }
}

fn set<T>(slot: &mut T, value: Option<T>) {
    if let Some(v) = value {
        *slot = v;
    }
}

/// A config-time validation error for `params` named by `key` (`models[0].uaor`).
pub fn describe_param_error(key: &str, e: ServeError) -> String {
    let field = e.field.as_deref().map(|f| f.trim_start_matches("uaor.")).unwrap_or("");
    format!("{key}.{field}: {}", e.message)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_given_keeps_the_base() -> ServeResult<()> {
        let base = Params { gamma: 0.75, ..Params::default() };
        assert_eq!(UaorOverrides::default().apply(Some(&base), None, None)?, Some(base));
        assert_eq!(UaorOverrides::default().apply(None, None, None)?, None);
        Ok(())
    }

    #[test]
    fn fields_merge_over_the_base() -> ServeResult<()> {
        let base = Params { gamma: 0.75, alpha: 0.1, ..Params::default() };
        let o = UaorOverrides { gamma: Some(0.2), ..Default::default() };
        let p = o.apply(Some(&base), None, Some(4))?;
        assert_eq!(p.map(|p| (p.gamma, p.alpha)), Some((0.2, 0.1)));
        Ok(())
    }

    #[test]
    fn disabled_with_params_is_rejected() {
        let o = UaorOverrides { enabled: Some(false), gamma: Some(0.2), ..Default::default() };
        let e = o.apply(None, None, None).err();
        assert_eq!(e.and_then(|e| e.field), Some("uaor.enabled".into()));
    }

    #[test]
    fn bad_values_name_the_request_field() {
        let o = UaorOverrides { gamma: Some(1.5), ..Default::default() };
        assert_eq!(o.apply(None, None, None).err().and_then(|e| e.field), Some("uaor.gamma".into()));
        let o = UaorOverrides { window: Some([0, 9]), ..Default::default() };
        assert_eq!(o.apply(None, None, Some(4)).err().and_then(|e| e.field), Some("uaor.window".into()));
    }

    #[test]
    fn random_trigger_takes_the_request_seed() -> ServeResult<()> {
        let o = UaorOverrides { trigger: Some(TriggerName::Random), ..Default::default() };
        let p = o.apply(None, Some(7), None)?;
        assert_eq!(p.map(|p| p.trigger), Some(Trigger::Random { rate: DEFAULT_RANDOM_RATE, seed: 7 }));
        let o = UaorOverrides { random_rate: Some(0.5), ..Default::default() };
        assert!(o.apply(None, None, None).is_err());
        Ok(())
    }
}
