//! The bench's probe into the forward (`vla_models::probe`): matmul FLOPs and the time UaOR's
//! own work takes inside the decoder, read as running totals around each timed call.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

struct Counters {
    matmul_flops: AtomicU64,
    uaor_nanos: AtomicU64,
}

impl vla_models::probe::Probe for Counters {
    fn matmul(&self, flops: u64) {
        self.matmul_flops.fetch_add(flops, Ordering::Relaxed);
    }

    fn uaor(&self, elapsed: Duration) {
        self.uaor_nanos.fetch_add(elapsed.as_nanos() as u64, Ordering::Relaxed);
    }
}

static COUNTERS: Counters = Counters { matmul_flops: AtomicU64::new(0), uaor_nanos: AtomicU64::new(0) };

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
