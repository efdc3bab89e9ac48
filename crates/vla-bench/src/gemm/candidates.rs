//! Candidate GEMM sources beside ours (issue 21: choose the kernel source by measurement):
//! oneDNN, loaded at run time from `VLA_BENCH_ONEDNN`, and tract-linalg (`--features tract`).
//! Each prepares the weight once (outside the timed loop, as our panels pack theirs), takes the
//! f32 rows on every call and returns a fresh f32 `[M, N]`. Before timing, each product is
//! checked against candle's f32 matmul of the same values.

use std::time::Instant;

use serde_json::{json, Map, Value};

pub(crate) use super::source::{Shape, Source};

/// Largest relative error (max |Δ| / max |y|) a candidate may show against candle's f32 product:
/// both accumulate in f32 over the same (bf16-exact, for bf16 rows) values.
const MAX_REL_ERR: f64 = 1e-4;

/// One shape's operands, as f32 values (bf16-exact for a bf16 bench), and candle's product.
pub(crate) struct Operands<'a> {
    pub(crate) x: &'a [f32],
    pub(crate) w: &'a [f32],
    pub(crate) want: &'a [f32],
    pub(crate) s: Shape,
    pub(crate) bf16: bool,
}

/// Each candidate, or why it is not available.
pub(crate) struct Candidates {
    pub(crate) onednn: Result<super::onednn::OneDnn, String>,
    pub(crate) tract: Result<Box<dyn Source>, String>,
}

impl Candidates {
    /// Loads what this build and environment offer, with `threads` threads each.
    pub(crate) fn load(threads: usize) -> Self {
        Self { onednn: super::onednn::OneDnn::from_env(Some(threads)), tract: tract(threads) }
    }

    /// The sources by column name, each with why it does not run `bf16` (or f32) here.
    fn sources(&self, bf16: bool) -> [(&'static str, Result<&dyn Source, String>); 2] {
        let check = |s: &dyn Source| -> Result<(), String> { s.unsupported(bf16).map_or(Ok(()), Err) };
        let onednn = self.onednn.as_ref().map_err(Clone::clone).and_then(|o| check(o).map(|_| o as &dyn Source));
        let tract = self.tract.as_ref().map_err(Clone::clone).and_then(|t| check(t.as_ref()).map(|_| t.as_ref()));
        [("onednn", onednn), ("tract", tract)]
    }

    /// One `notice:` line per candidate that does not run.
    pub(crate) fn notices(&self, bf16: bool) {
        for (name, r) in self.sources(bf16) {
            if let Err(why) = r {
                println!("notice: no {name} column: {why}");
            }
        }
    }

    /// The versions the peak row reports (null: not available).
    pub(crate) fn versions(&self) -> Value {
        let tract = self.tract.as_ref().ok().map(|_| tract_version());
        json!({"onednn": self.onednn.as_ref().ok().map(|o| o.version()), "tract": tract})
    }

    /// Whether any candidate runs `bf16` (or f32) products.
    pub(crate) fn any(&self, bf16: bool) -> bool {
        self.sources(bf16).iter().any(|(_, r)| r.is_ok())
    }

    /// `onednn_*` and `tract_*` fields of one shape's row; `peak` is the matching tier's probe
    /// (GFLOP/s).
    pub(crate) fn row(&self, a: &crate::BenchArgs, ops: &Operands, peak: Option<f64>) -> anyhow::Result<Map<String, Value>> {
        let mut out = Map::new();
        for (name, src) in self.sources(ops.bf16) {
            let fields = match src {
                Ok(src) => measure(a, src, ops, peak).map_err(|e| e.context(format!("{name} at {:?}", ops.s)))?,
                Err(_) => json!({"gflops": null}),
            };
            for (key, v) in fields.as_object().into_iter().flatten() {
                out.insert(format!("{name}_{key}"), v.clone());
            }
        }
        Ok(out)
    }
}

#[cfg(feature = "tract")]
fn tract(threads: usize) -> Result<Box<dyn Source>, String> {
    Ok(Box::new(super::tract::Tract::new(threads)))
}

#[cfg(not(feature = "tract"))]
fn tract(_threads: usize) -> Result<Box<dyn Source>, String> {
    Err("built without it (cargo run --release -p vla-bench --features tract -- gemm)".into())
}

#[cfg(feature = "tract")]
fn tract_version() -> &'static str {
    super::tract::VERSION
}

#[cfg(not(feature = "tract"))]
fn tract_version() -> &'static str {
    ""
}

/// Max |got - want| / max |want|.
pub(crate) fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    if got.len() != want.len() {
        return f64::INFINITY;
    }
    let scale = want.iter().fold(0f64, |s, v| s.max(v.abs() as f64));
    let err = got.iter().zip(want).fold(0f64, |e, (g, w)| e.max((*g as f64 - *w as f64).abs()));
    err / scale.max(f64::MIN_POSITIVE)
}

/// Checks one source at one shape, then times it: seconds, GFLOP/s, fraction of `peak`, the
/// relative error and the kernel it ran.
fn measure(a: &crate::BenchArgs, src: &dyn Source, ops: &Operands, peak: Option<f64>) -> anyhow::Result<Value> {
    let ((m, k, n), x) = (ops.s, ops.x);
    let mut p = src.prepare(ops.w, ops.s, ops.bf16)?;
    let err = rel_err(&p.forward(x, m)?, ops.want);
    anyhow::ensure!(err < MAX_REL_ERR, "relative error {err:.3e} against candle's product (limit {MAX_REL_ERR:e})");
    let mut times = Vec::new();
    for i in 0..a.warmup + a.iters {
        let t = Instant::now();
        std::hint::black_box(p.forward(x, m)?);
        if i >= a.warmup {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let secs = crate::median(times);
    let g = super::gflops(m, k, n, secs);
    let of_peak = peak.filter(|p| *p > 0.0).map(|p| (g / p * 1000.0).round() / 1000.0);
    Ok(json!({"s": secs, "gflops": g, "of_peak": of_peak, "rel_err": format!("{err:.1e}"), "kernel": p.kernel()}))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `x [m, k] · w [n, k]ᵀ` in f64, a plain triple loop.
    fn reference(x: &[f32], w: &[f32], (m, k, n): Shape) -> Vec<f32> {
        let mut y = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                y[i * n + j] = (0..k).map(|l| x[i * k + l] as f64 * w[j * k + l] as f64).sum::<f64>() as f32;
            }
        }
        y
    }

    /// Values exact in bf16 (so the bf16 paths see the same operands), of mixed sign.
    fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len).map(|i| ((i * 37 + seed * 11) % 29) as f32 / 8.0 - 1.75).collect()
    }

    fn check(name: &str, src: &dyn Source) -> anyhow::Result<()> {
        let s = (7, 37, 19);
        let (x, w) = (values(7 * 37, 1), values(19 * 37, 2));
        let want = reference(&x, &w, s);
        for bf16 in [false, true] {
            if let Some(why) = src.unsupported(bf16) {
                vla_testkit::skip(&format!("{name} GEMM parity (bf16 {bf16})"), &why, vla_testkit::Missing::Environment);
                continue;
            }
            let mut p = src.prepare(&w, s, bf16)?;
            for _ in 0..2 {
                let err = rel_err(&p.forward(&x, 7)?, &want);
                assert!(err < 1e-6, "{name} (bf16 {bf16}, kernel {:?}): relative error {err:e}", p.kernel());
            }
        }
        Ok(())
    }

    #[test]
    fn candidates_match_an_f64_triple_loop_on_an_odd_shape() -> anyhow::Result<()> {
        let c = Candidates { onednn: super::super::onednn::OneDnn::from_env(None), tract: tract(2) };
        match &c.onednn {
            Ok(o) => check("onednn", o)?,
            Err(why) => vla_testkit::skip("oneDNN GEMM parity", why, vla_testkit::Missing::Environment),
        }
        match &c.tract {
            Ok(t) => check("tract", t.as_ref())?,
            Err(why) => vla_testkit::skip("tract-linalg GEMM parity", why, vla_testkit::Missing::Environment),
        }
        Ok(())
    }
}
