//! Measurement hooks for benchmarks. Nothing is counted unless a benchmark installs a
//! [`Probe`]; without one each hook is a single check of an unset `OnceLock`, so the
//! serving path pays nothing for the figures `vla-bench` reports.

use std::cell::Cell;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// What a benchmark observes from inside the forward.
pub trait Probe: Send + Sync {
    /// Multiply-add FLOPs (2 per MAC) of one `Linear` or attention product.
    fn matmul(&self, flops: u64);
    /// Wall time of one outermost stretch of UaOR's own work in a decoder forward (the logit
    /// lens with its entropies, or a reinjection).
    fn uaor(&self, elapsed: Duration);
    /// One logit-lens projection: the head's weight bytes it reads and its FLOPs, the two
    /// terms of UaOR's cost bound.
    fn lens(&self, _weight_bytes: u64, _flops: u64) {}
}

static PROBE: OnceLock<&'static dyn Probe> = OnceLock::new();

/// Installs `probe` for the rest of the process; false if one is installed already.
pub fn install(probe: &'static dyn Probe) -> bool {
    PROBE.set(probe).is_ok()
}

pub(crate) fn count_matmul(m: usize, n: usize, k: usize) {
    if let Some(p) = PROBE.get() {
        p.matmul(2 * (m * n * k) as u64);
    }
}

pub(crate) fn count_lens(rows: usize, vocab: usize, hidden: usize, elem_bytes: usize) {
    if let Some(p) = PROBE.get() {
        p.lens((vocab * hidden * elem_bytes) as u64, 2 * (rows * vocab * hidden) as u64);
    }
}

thread_local! {
    static IN_UAOR: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f`, reporting its wall time unless an enclosing call already does (a layer
/// recomputed for a current-layer injection holds its own reinjection).
pub(crate) fn timed_uaor<T>(f: impl FnOnce() -> T) -> T {
    let Some(probe) = PROBE.get() else { return f() };
    struct Outermost(&'static dyn Probe, Instant);
    impl Drop for Outermost {
        fn drop(&mut self) {
            self.0.uaor(self.1.elapsed());
            IN_UAOR.with(|c| c.set(false));
        }
    }
    if IN_UAOR.with(|c| c.replace(true)) {
        return f();
    }
    let _counted = Outermost(*probe, Instant::now());
    f()
}
