//! Prometheus metrics: requests and errors by model and code, latency histograms, batch
//! sizes, UaOR injections per layer. Rendered as the text exposition format.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use vla_models::policies::PolicyTrace;

const LATENCY_BUCKETS: [f64; 13] = [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];
const BATCH_BUCKETS: [f64; 6] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0];
/// Normalized entropies lie in [0, 1].
const ENTROPY_BUCKETS: [f64; 10] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];
/// Alerts kept per model for the dashboard.
const RECENT_ALERTS: usize = 20;

#[derive(Clone, Debug)]
struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Self { bounds, counts: vec![0; bounds.len()], sum: 0.0, count: 0 }
    }

    fn observe(&mut self, v: f64) {
        for (c, b) in self.counts.iter_mut().zip(self.bounds) {
            if v <= *b {
                *c += 1;
            }
        }
        self.sum += v;
        self.count += 1;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        for (c, b) in self.counts.iter().zip(self.bounds) {
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{b}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {}", self.count);
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

#[derive(Default)]
struct Inner {
    /// (model, api, code) → count.
    requests: BTreeMap<(String, String, String), u64>,
    /// (model, stage) → seconds; stage is `total`, `queue` or `model`.
    latency: BTreeMap<(String, &'static str), Histogram>,
    batch: BTreeMap<String, Histogram>,
    /// (model, layer) → injections.
    injections: BTreeMap<(String, usize), u64>,
    /// model → forwards with UaOR traced.
    uaor_samples: BTreeMap<String, u64>,
    dropped: BTreeMap<(String, &'static str), u64>,
    /// (model, outcome) → action values clipped, or chunks refused, by the safety gate.
    unsafe_actions: BTreeMap<(String, &'static str), u64>,
    /// model → mean Action Entropy per answer that had one.
    entropy: BTreeMap<String, Histogram>,
    /// model → answers whose mean entropy passed `uncertainty.alert`.
    alerts: BTreeMap<String, u64>,
    /// model → the last alerts, newest last.
    recent_alerts: BTreeMap<String, std::collections::VecDeque<Alert>>,
}

/// One answer that asked for attention, for the dashboard.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Alert {
    /// Milliseconds since the Unix epoch.
    pub at_ms: u64,
    pub mean_entropy: f32,
    pub max_entropy: f32,
    pub threshold: f32,
}

#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
    /// The dashboard's live chart: each model's last few traces.
    pub recent: crate::engine::recent::Recent,
}

/// One model's UaOR and latency counters, for the dashboard.
pub struct Usage {
    pub samples: u64,
    /// Injections per layer, `0 .. max layer seen`.
    pub injections: Vec<u64>,
    pub latency_bounds: &'static [f64],
    /// Requests per latency bucket (not cumulative), the last one past the largest bound.
    pub latency_counts: Vec<u64>,
    pub latency_count: u64,
    pub latency_sum: f64,
    /// Answers over the alert threshold, and the last few.
    pub alerts: u64,
    pub recent_alerts: Vec<Alert>,
}

fn escape(v: &str) -> String {
    v.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

impl Metrics {
    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic elsewhere leaves plain counters consistent enough to keep reporting.
        self.inner.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// One finished request; `code` is `ok` or an error code.
    pub fn request(&self, model: &str, api: &str, code: &str, total: Duration) {
        let mut m = self.lock();
        *m.requests.entry((model.into(), api.into(), code.into())).or_default() += 1;
        if code == "ok" {
            m.latency.entry((model.into(), "total")).or_insert_with(|| Histogram::new(&LATENCY_BUCKETS)).observe(total.as_secs_f64());
        }
    }

    /// One computed batch, with each member's queue wait.
    pub fn batch(&self, model: &str, size: usize, queue: &[Duration], compute: Duration) {
        let mut m = self.lock();
        m.batch.entry(model.into()).or_insert_with(|| Histogram::new(&BATCH_BUCKETS)).observe(size as f64);
        m.latency.entry((model.into(), "model")).or_insert_with(|| Histogram::new(&LATENCY_BUCKETS)).observe(compute.as_secs_f64());
        let h = m.latency.entry((model.into(), "queue")).or_insert_with(|| Histogram::new(&LATENCY_BUCKETS));
        for q in queue {
            h.observe(q.as_secs_f64());
        }
    }

    /// A job skipped before compute: `cancelled` or `deadline`.
    pub fn dropped(&self, model: &str, reason: &'static str) {
        *self.lock().dropped.entry((model.into(), reason)).or_default() += 1;
    }

    /// The safety gate's work: `clipped` values or `refused` chunks.
    pub fn unsafe_actions(&self, model: &str, outcome: &'static str, n: usize) {
        *self.lock().unsafe_actions.entry((model.into(), outcome)).or_default() += n as u64;
    }

    pub fn trace(&self, model: &str, trace: &PolicyTrace) {
        let layers: Vec<_> = trace.forwards().into_iter().flat_map(|t| &t.layers).collect();
        self.recent.push(model, trace);
        let mut m = self.lock();
        *m.uaor_samples.entry(model.into()).or_default() += 1;
        for l in layers.into_iter().filter(|l| l.injected) {
            *m.injections.entry((model.into(), l.layer)).or_default() += 1;
        }
    }

    /// One answer's uncertainty: its mean entropy, and the alert if it asked for attention.
    pub fn uncertainty(&self, model: &str, c: &crate::engine::uncertainty::Certainty) {
        let Some(s) = c.summary else { return };
        let mut m = self.lock();
        m.entropy.entry(model.into()).or_insert_with(|| Histogram::new(&ENTROPY_BUCKETS)).observe(s.mean_entropy as f64);
        let (true, Some(threshold)) = (c.needs_attention, c.alert) else { return };
        *m.alerts.entry(model.into()).or_default() += 1;
        let at_ms = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
        let q = m.recent_alerts.entry(model.into()).or_default();
        q.push_back(Alert { at_ms, mean_entropy: s.mean_entropy, max_entropy: s.max_entropy, threshold });
        if q.len() > RECENT_ALERTS {
            q.pop_front();
        }
        tracing::info!(model, mean_entropy = s.mean_entropy, threshold, "uncertainty alert: the answer needs attention");
    }

    /// `model`'s counters; total request latency.
    pub fn usage(&self, model: &str) -> Usage {
        let m = self.lock();
        let mut injections = Vec::new();
        for ((_, layer), n) in m.injections.iter().filter(|((name, _), _)| name == model) {
            injections.resize(injections.len().max(layer + 1), 0);
            injections[*layer] = *n;
        }
        let h = m.latency.get(&(model.to_string(), "total")).cloned().unwrap_or_else(|| Histogram::new(&LATENCY_BUCKETS));
        let cumulative = h.counts.iter().copied().chain([h.count]);
        let latency_counts = cumulative.scan(0, |prev, c| Some(c - std::mem::replace(prev, c))).collect();
        Usage {
            samples: m.uaor_samples.get(model).copied().unwrap_or(0),
            injections,
            latency_bounds: h.bounds,
            latency_counts,
            latency_count: h.count,
            latency_sum: h.sum,
            alerts: m.alerts.get(model).copied().unwrap_or(0),
            recent_alerts: m.recent_alerts.get(model).map(|q| q.iter().cloned().collect()).unwrap_or_default(),
        }
    }

    /// The exposition text; `ready` lists each model's readiness.
    pub fn render(&self, ready: &[(String, bool)]) -> String {
        let m = self.lock();
        let mut out = String::new();
        out.push_str("# HELP vla_requests_total Predict requests by model, API and result code.\n# TYPE vla_requests_total counter\n");
        for ((model, api, code), n) in &m.requests {
            let _ = writeln!(out, "vla_requests_total{{model=\"{}\",api=\"{api}\",code=\"{code}\"}} {n}", escape(model));
        }
        out.push_str("# HELP vla_request_errors_total Failed predict requests by model, API and error code.\n# TYPE vla_request_errors_total counter\n");
        for ((model, api, code), n) in m.requests.iter().filter(|(k, _)| k.2 != "ok") {
            let _ = writeln!(out, "vla_request_errors_total{{model=\"{}\",api=\"{api}\",code=\"{code}\"}} {n}", escape(model));
        }
        out.push_str("# HELP vla_latency_seconds Latency by stage (total request, queue wait, model compute).\n# TYPE vla_latency_seconds histogram\n");
        for ((model, stage), h) in &m.latency {
            h.render(&mut out, "vla_latency_seconds", &format!("model=\"{}\",stage=\"{stage}\"", escape(model)));
        }
        out.push_str("# HELP vla_batch_size Requests per model forward.\n# TYPE vla_batch_size histogram\n");
        for (model, h) in &m.batch {
            h.render(&mut out, "vla_batch_size", &format!("model=\"{}\"", escape(model)));
        }
        out.push_str("# HELP vla_dropped_total Requests skipped before compute (caller gone, deadline passed).\n# TYPE vla_dropped_total counter\n");
        for ((model, reason), n) in &m.dropped {
            let _ = writeln!(out, "vla_dropped_total{{model=\"{}\",reason=\"{reason}\"}} {n}", escape(model));
        }
        out.push_str(
            "# HELP vla_unsafe_actions_total Action values clipped into the declared bounds, and chunks refused.\n# TYPE vla_unsafe_actions_total counter\n",
        );
        for ((model, outcome), n) in &m.unsafe_actions {
            let _ = writeln!(out, "vla_unsafe_actions_total{{model=\"{}\",outcome=\"{outcome}\"}} {n}", escape(model));
        }
        out.push_str("# HELP vla_uaor_samples_total Samples run with UaOR on.\n# TYPE vla_uaor_samples_total counter\n");
        for (model, n) in &m.uaor_samples {
            let _ = writeln!(out, "vla_uaor_samples_total{{model=\"{}\"}} {n}", escape(model));
        }
        out.push_str("# HELP vla_uaor_injections_total UaOR reinjections by layer.\n# TYPE vla_uaor_injections_total counter\n");
        for ((model, layer), n) in &m.injections {
            let _ = writeln!(out, "vla_uaor_injections_total{{model=\"{}\",layer=\"{layer}\"}} {n}", escape(model));
        }
        out.push_str("# HELP vla_uncertainty_mean_entropy Mean Action Entropy of each answer that had one.\n# TYPE vla_uncertainty_mean_entropy histogram\n");
        for (model, h) in &m.entropy {
            h.render(&mut out, "vla_uncertainty_mean_entropy", &format!("model=\"{}\"", escape(model)));
        }
        out.push_str("# HELP vla_uncertainty_alerts_total Answers whose mean entropy passed the model's uncertainty.alert.\n# TYPE vla_uncertainty_alerts_total counter\n");
        for (model, n) in &m.alerts {
            let _ = writeln!(out, "vla_uncertainty_alerts_total{{model=\"{}\"}} {n}", escape(model));
        }
        out.push_str("# HELP vla_model_ready Whether the model has loaded.\n# TYPE vla_model_ready gauge\n");
        for (model, r) in ready {
            let _ = writeln!(out, "vla_model_ready{{model=\"{}\"}} {}", escape(model), u8::from(*r));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counters_and_histograms() {
        let m = Metrics::default();
        m.request("demo", "rest", "ok", Duration::from_millis(3));
        m.request("demo", "grpc", "invalid_argument", Duration::from_millis(1));
        m.batch("demo", 2, &[Duration::from_millis(1), Duration::from_millis(2)], Duration::from_millis(20));
        let text = m.render(&[("demo".into(), true)]);
        assert!(text.contains("vla_requests_total{model=\"demo\",api=\"rest\",code=\"ok\"} 1"), "{text}");
        assert!(text.contains("vla_request_errors_total{model=\"demo\",api=\"grpc\",code=\"invalid_argument\"} 1"));
        assert!(text.contains("vla_batch_size_bucket{model=\"demo\",le=\"2\"} 1"));
        assert!(text.contains("vla_latency_seconds_count{model=\"demo\",stage=\"queue\"} 2"));
        assert!(text.contains("vla_model_ready{model=\"demo\"} 1"));
    }

    #[test]
    fn counts_entropies_and_alerts() {
        use crate::engine::uncertainty::Certainty;
        let m = Metrics::default();
        let summary = |u: f32| Some(uaor::Uncertainty { mean_entropy: u, max_entropy: u, deciding_layers: 3, injected_layers: 0 });
        for u in [0.3, 0.95] {
            m.uncertainty("demo", &Certainty { summary: summary(u), uaor_on: true, alert: Some(0.9), needs_attention: u > 0.9 });
        }
        m.uncertainty("demo", &Certainty::default());
        let text = m.render(&[]);
        assert!(text.contains("vla_uncertainty_mean_entropy_count{model=\"demo\"} 2"), "{text}");
        assert!(text.contains("vla_uncertainty_mean_entropy_bucket{model=\"demo\",le=\"0.4\"} 1"), "{text}");
        assert!(text.contains("vla_uncertainty_alerts_total{model=\"demo\"} 1"), "{text}");
        let u = m.usage("demo");
        assert_eq!((u.alerts, u.recent_alerts.len()), (1, 1));
    }
}
