//! The last few traces of each model, kept by the metrics for the dashboard's live chart.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Mutex, PoisonError};

use serde_json::Value;
use vla_models::policies::PolicyTrace;

/// Traces kept per model for the live chart.
const RECENT: usize = 24;

/// The last few traces of each model, as `[(layer, entropy, injected)]` per forward.
#[derive(Default)]
pub struct Recent {
    traces: Mutex<BTreeMap<String, VecDeque<Value>>>,
}

impl Recent {
    /// Keeps `trace` (each decoding step of an autoregressive model as its own forward).
    pub fn push(&self, model: &str, trace: &PolicyTrace) {
        let forwards = trace.forwards();
        let mut all = self.traces.lock().unwrap_or_else(PoisonError::into_inner);
        let q = all.entry(model.to_string()).or_default();
        for t in forwards {
            q.push_back(serde_json::to_value(&t.layers).unwrap_or(Value::Null));
            if q.len() > RECENT {
                q.pop_front();
            }
        }
    }

    pub fn of(&self, model: &str) -> Vec<Value> {
        let all = self.traces.lock().unwrap_or_else(PoisonError::into_inner);
        all.get(model).map(|q| q.iter().cloned().collect()).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn keeps_the_most_recent_forwards() {
        let r = Recent::default();
        for i in 0..RECENT + 5 {
            let t = uaor::Trace { layers: vec![uaor::LayerTrace { layer: 0, entropy: Some(i as f32), triggered: false, injected: false }] };
            r.push("m", &PolicyTrace::Single(t));
        }
        let kept = r.of("m");
        assert_eq!(kept.len(), RECENT);
        assert_eq!(kept[0][0]["entropy"], json!(5.0));
        assert!(r.of("other").is_empty());
    }
}
