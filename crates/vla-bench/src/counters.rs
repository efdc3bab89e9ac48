//! The bench's probe into the forward (`vla_models::probe`): matmul FLOPs and the time UaOR's
//! own work takes inside the decoder, read as running totals around each timed call.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

struct Counters {
    matmul_flops: AtomicU64,
    uaor_nanos: AtomicU64,
    lens_bytes: AtomicU64,
    lens_flops: AtomicU64,
}

impl vla_models::probe::Probe for Counters {
    fn matmul(&self, flops: u64) {
        self.matmul_flops.fetch_add(flops, Ordering::Relaxed);
    }

    fn uaor(&self, elapsed: Duration) {
        self.uaor_nanos.fetch_add(elapsed.as_nanos() as u64, Ordering::Relaxed);
    }

    fn lens(&self, weight_bytes: u64, flops: u64) {
        self.lens_bytes.fetch_add(weight_bytes, Ordering::Relaxed);
        self.lens_flops.fetch_add(flops, Ordering::Relaxed);
    }
}

static COUNTERS: Counters =
    Counters { matmul_flops: AtomicU64::new(0), uaor_nanos: AtomicU64::new(0), lens_bytes: AtomicU64::new(0), lens_flops: AtomicU64::new(0) };

/// Starts counting; called once, before any model runs.
pub fn install() {
    vla_models::probe::install(&COUNTERS);
}

/// Multiply-add FLOPs run so far by every `Linear` and attention product.
pub fn matmul_flops() -> u64 {
    COUNTERS.matmul_flops.load(Ordering::Relaxed)
}

/// Seconds spent so far in UaOR's work inside decoder forwards.
pub fn uaor_seconds() -> f64 {
    COUNTERS.uaor_nanos.load(Ordering::Relaxed) as f64 / 1e9
}

/// The counters' running totals at one moment; two of them bracket a timed call.
#[derive(Clone, Copy, Debug, Default)]
pub struct Snapshot {
    pub matmul_flops: u64,
    pub uaor_s: f64,
    pub lens_bytes: u64,
    pub lens_flops: u64,
}

impl Snapshot {
    pub fn now() -> Self {
        let load = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Self {
            matmul_flops: load(&COUNTERS.matmul_flops),
            uaor_s: uaor_seconds(),
            lens_bytes: load(&COUNTERS.lens_bytes),
            lens_flops: load(&COUNTERS.lens_flops),
        }
    }

    /// What was counted since `start`.
    pub fn since(start: Self) -> Self {
        let n = Self::now();
        Self {
            matmul_flops: n.matmul_flops - start.matmul_flops,
            uaor_s: n.uaor_s - start.uaor_s,
            lens_bytes: n.lens_bytes - start.lens_bytes,
            lens_flops: n.lens_flops - start.lens_flops,
        }
    }

    /// UaOR's least time for what was counted (issue 21 item 7): the lens' FLOPs at `probe`
    /// GFLOP/s or its head bytes at `bandwidth` GB/s, whichever is slower, plus the other UaOR
    /// FLOPs (the reinjection's products: `extra_flops` over the UaOR-off forward, less the
    /// lens) at the probe.
    pub fn uaor_bound_s(&self, extra_flops: u64, probe: f64, bandwidth: f64) -> f64 {
        let lens = (self.lens_flops as f64 / (probe * 1e9)).max(self.lens_bytes as f64 / (bandwidth * 1e9));
        lens + extra_flops.saturating_sub(self.lens_flops) as f64 / (probe * 1e9)
    }
}

/// UaOR's time inside the forward beside its bound, as report fields: `counted` one timed
/// call's totals (its UaOR seconds replaced by their median over the rounds, `uaor_s`),
/// `off_flops` the same call's matmul FLOPs with UaOR off, `per` the divisor of the per-unit
/// fields (generated tokens for a decoding policy, else 1).
pub fn bound_fields(counted: &Snapshot, uaor_s: f64, off_flops: u64, (probe, bandwidth): (f64, f64), per: usize) -> serde_json::Value {
    let bound = counted.uaor_bound_s(counted.matmul_flops.saturating_sub(off_flops), probe, bandwidth);
    let r = |v: f64| (v * 1e5).round() / 1e5;
    let per = per.max(1) as f64;
    serde_json::json!({
        "uaor_in_forward_s": r(uaor_s), "lens_bytes_gb": r(counted.lens_bytes as f64 / 1e9), "lens_gflop": r(counted.lens_flops as f64 / 1e9),
        "probe_gflops": probe, "bandwidth_gbs": r(bandwidth), "lens_bound_s": r(bound),
        "uaor_in_forward_over_bound": (bound > 0.0).then(|| r(uaor_s / bound)),
        "uaor_in_forward_per_unit_s": r(uaor_s / per), "lens_bound_per_unit_s": r(bound / per),
    })
}
