//! The uncertainty every answer carries: UaOR's Action Entropies at the deciding layers,
//! summarized, and whether the answer passes the model's alert threshold. With UaOR off no
//! entropy is computed and the answer says so rather than inventing a number.

use serde_json::{json, Value};
use vla_models::policies::PolicyTrace;

/// How sure the policy was about one answer.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Certainty {
    /// `None` = no entropy was computed for this answer.
    pub summary: Option<uaor::Uncertainty>,
    /// UaOR ran for this request.
    pub uaor_on: bool,
    /// The model's `uncertainty.alert`.
    pub alert: Option<f32>,
    /// The mean entropy passed `alert` (strictly, like γ).
    pub needs_attention: bool,
}

impl Certainty {
    /// The summary of `trace` over the request's deciding `window`.
    pub fn assess(trace: Option<&PolicyTrace>, window: (usize, usize), uaor_on: bool, alert: Option<f32>) -> Self {
        let summary = trace.and_then(|t| uaor::summarize(t.forwards(), window));
        let needs_attention = matches!((summary, alert), (Some(s), Some(a)) if s.mean_entropy > a);
        Self { summary, uaor_on, alert, needs_attention }
    }

    /// Why no entropy came with the answer (empty when one did).
    pub fn reason(&self) -> &'static str {
        match (self.summary, self.uaor_on) {
            (Some(_), _) => "",
            (None, false) => "UaOR is off for this request: no Action Entropy is computed",
            (None, true) => "no deciding layer's entropy was measured",
        }
    }

    /// The `uncertainty` object of the JSON answers (REST, openpi): the same keys whether
    /// computed or not, with nulls where nothing was measured.
    pub fn json(&self) -> Value {
        let s = self.summary;
        let mut v = json!({
            "computed": s.is_some(),
            "mean_entropy": s.map(|s| short(s.mean_entropy)),
            "max_entropy": s.map(|s| short(s.max_entropy)),
            "deciding_layers": s.map_or(0, |s| s.deciding_layers),
            "injected_layers": s.map_or(0, |s| s.injected_layers),
            "alert": self.alert.map(short),
        });
        if s.is_none() {
            v["reason"] = json!(self.reason());
        }
        v
    }
}

/// An f32 as its shortest decimal (0.8, not 0.800000011920929).
pub fn short(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(v as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(entropy: f32) -> PolicyTrace {
        let layer = |i| uaor::LayerTrace { layer: i, entropy: Some(entropy), triggered: false, injected: i == 1 };
        PolicyTrace::Single(uaor::Trace { layers: (0..3).map(layer).collect() })
    }

    #[test]
    fn alerts_above_the_threshold_only() {
        let c = Certainty::assess(Some(&trace(0.9)), (0, 1), true, Some(0.8));
        assert!(c.needs_attention && c.json()["computed"] == json!(true));
        assert_eq!(c.json()["mean_entropy"], json!(0.9));
        assert!(!Certainty::assess(Some(&trace(0.7)), (0, 1), true, Some(0.8)).needs_attention);
        assert!(!Certainty::assess(Some(&trace(0.9)), (0, 1), true, None).needs_attention);
    }

    #[test]
    fn off_says_so_without_numbers() {
        let c = Certainty::assess(None, (0, 1), false, Some(0.1));
        let v = c.json();
        assert!(!c.needs_attention);
        assert_eq!((v["computed"].clone(), v["mean_entropy"].clone(), v["deciding_layers"].clone()), (json!(false), Value::Null, json!(0)));
        assert!(v["reason"].as_str().is_some_and(|r| r.contains("off")), "{v}");
    }
}
