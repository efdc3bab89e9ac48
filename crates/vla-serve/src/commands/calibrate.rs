//! `vla-serve calibrate`: measure every layer's Action Entropy on recorded observations
//! (trigger `none`, so nothing is injected), propose the γ that makes a target share of the
//! (observation, layer) decisions fire, and write it into a copy of the config.
//!
//! Observations come in the folder format of [`crate::commands::record`] (`predict --record` writes it).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use serde::Serialize;
use uaor::{Params, Trigger};
use vla_models::policies::{Observation, Policy, PolicyTrace, PredictOptions};

use crate::config::{Config, ModelConfig};

#[derive(Args)]
pub struct CalibrateArgs {
    /// Serving config (TOML) holding the model.
    #[arg(long)]
    config: PathBuf,
    /// The `[[models]]` entry to calibrate.
    #[arg(long)]
    model: String,
    /// Recorded observations (see `vla-serve predict --record`).
    #[arg(long)]
    observations: PathBuf,
    /// Share of (observation, layer) decisions that should trigger (paper: ~30 % of layers).
    #[arg(long, default_value_t = 0.30)]
    target_rate: f64,
    /// Where the calibrated config copy goes (default: `<config>.calibrated.toml`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the report as one JSON object instead of tables.
    #[arg(long)]
    json: bool,
    /// Also rerun with injection on at the proposed γ (the config's α) and report the share
    /// of decisions that fired then (injection shifts the later layers' entropies).
    #[arg(long)]
    verify: bool,
}

/// Per-layer Action Entropy at the deciding layers, one column per layer.
pub struct Samples {
    /// Deciding layers, in order (the model's window, last layer excluded).
    pub layers: Vec<usize>,
    /// `values[i]`: every measured entropy of `layers[i]`.
    pub values: Vec<Vec<f32>>,
}

#[derive(Debug, Serialize)]
pub struct LayerStats {
    pub layer: usize,
    pub n: usize,
    pub mean: f32,
    /// min, p10, p25, p50, p75, p90, max.
    pub quantiles: [f32; 7],
    pub rate: f64,
}

#[derive(Debug, Serialize)]
pub struct WindowStats {
    pub name: &'static str,
    pub window: [usize; 2],
    pub n: usize,
    pub mean: f32,
    pub median: f32,
    /// Rate at the proposed γ.
    pub rate: f64,
    /// The γ that alone would hit the target inside this window.
    pub gamma_for_target: f32,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub model: String,
    pub observations: usize,
    pub num_layers: usize,
    pub decisions: usize,
    pub target_rate: f64,
    pub gamma: f32,
    pub rate: f64,
    /// Counts over 20 equal bins of [0, 1].
    pub histogram: Vec<usize>,
    pub layers: Vec<LayerStats>,
    pub windows: Vec<WindowStats>,
    /// `--verify`: the rate with injection on at `gamma`.
    pub live_rate: Option<f64>,
}

const HIST_BINS: usize = 20;

pub fn run(a: CalibrateArgs) -> anyhow::Result<()> {
    anyhow::ensure!((0.0..=1.0).contains(&a.target_rate), "--target-rate {} is not in [0, 1]", a.target_rate);
    let model = configured_model(&a.config, &a.model)?;
    let observations = crate::commands::record::read_all(&a.observations)?;
    let policy = crate::loader::load(&model, &|_| {}).with_context(|| format!("model `{}`", model.name))?;
    let base = base_params(&model)?;
    let series = measure(policy.as_ref(), &observations, &Params { trigger: Trigger::None, ..base.clone() })?;
    let num_layers = policy.info().num_layers;
    let samples = Samples::collect(&series, base.window_for(num_layers), num_layers);
    let mut report = report(&a.model, observations.len(), num_layers, &samples, a.target_rate)?;
    if a.verify {
        let live = measure(policy.as_ref(), &observations, &Params { gamma: report.gamma, trigger: Trigger::Entropy, ..base.clone() })?;
        report.live_rate = Some(fired_rate(&live, &samples.layers));
    }
    let out = a.out.clone().unwrap_or_else(|| default_out(&a.config));
    write_config(&a.config, &out, &a.model, report.gamma)?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", render(&report));
        println!("wrote {} with models[name = {:?}].uaor.gamma = {}", out.display(), a.model, report.gamma);
    }
    Ok(())
}

/// The `[[models]]` entry named `name` of the config at `path`.
pub(crate) fn configured_model(path: &Path, name: &str) -> anyhow::Result<ModelConfig> {
    let cfg = Config::load(path)?;
    let names: Vec<String> = cfg.models.iter().map(|m| m.name.clone()).collect();
    cfg.models.into_iter().find(|m| m.name == name).with_context(|| format!("{}: no model `{name}` (models: {})", path.display(), names.join(", ")))
}

/// The model's configured UaOR parameters (window, top-K), or the spec defaults when off.
pub(crate) fn base_params(model: &ModelConfig) -> anyhow::Result<Params> {
    match model.default_uaor()? {
        Some(p) => Ok(p),
        None => {
            tracing::warn!(model = %model.name, "UaOR is off in this config; measuring with the spec defaults");
            Ok(Params::default())
        }
    }
}

/// Runs each observation alone with `params` and a trace; one entropy series per forward
/// (per decoding step for autoregressive models).
pub(crate) fn measure(policy: &dyn Policy, observations: &[Observation], params: &Params) -> anyhow::Result<Vec<uaor::Trace>> {
    let mut series = Vec::new();
    for (i, obs) in observations.iter().enumerate() {
        let opts = PredictOptions { uaor: Some(params.clone()), trace: true, ..Default::default() };
        let pred = policy.predict(&[(obs.clone(), opts)]).with_context(|| format!("observation {i}"))?;
        match pred.into_iter().next().and_then(|p| p.trace) {
            Some(PolicyTrace::Single(t)) => series.push(t),
            Some(PolicyTrace::Steps { steps }) => series.extend(steps),
            None => anyhow::bail!("observation {i}: the policy returned no trace"),
        }
    }
    Ok(series)
}

impl Samples {
    /// The entropies of the layers that may decide: inside `window`, with a next layer.
    pub fn collect(series: &[uaor::Trace], window: (usize, usize), num_layers: usize) -> Self {
        let last = window.1.min(num_layers.saturating_sub(2));
        let layers: Vec<usize> = (window.0..=last).collect();
        let values = layers.iter().map(|&l| series.iter().filter_map(|t| t.layers.iter().find(|x| x.layer == l)?.entropy).collect()).collect();
        Self { layers, values }
    }

    fn all(&self) -> Vec<f32> {
        self.values.iter().flatten().copied().collect()
    }
}

/// Share of (forward, deciding layer) pairs whose decision injected into the next layer.
pub fn fired_rate(series: &[uaor::Trace], deciding: &[usize]) -> f64 {
    let fired = series.iter().flat_map(|t| &t.layers).filter(|l| l.injected && l.layer > 0 && deciding.contains(&(l.layer - 1))).count();
    fired as f64 / (series.len() * deciding.len()).max(1) as f64
}

/// Share of `values` strictly above `gamma` (the trigger's test).
pub fn rate_at(values: &[f32], gamma: f32) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.iter().filter(|u| **u > gamma).count() as f64 / values.len() as f64
}

/// The γ whose rate is closest to `target`: between the k-th and (k+1)-th largest values,
/// with as few decimals as that gap allows.
pub fn propose(values: &[f32], target: f64) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|u| u.is_finite()).collect();
    v.sort_by(|a, b| b.total_cmp(a));
    let Some(&top) = v.first() else { return Params::default().gamma };
    let k = ((target * v.len() as f64).round() as usize).min(v.len());
    let (hi, lo) = match k {
        0 => return top.clamp(0.0, 1.0),
        k if k == v.len() => (v[k - 1], 0.0),
        k => (v[k - 1], v[k]),
    };
    if hi <= lo {
        // Ties at the cut: no γ separates them; take the tie's value (the tied ones stay off).
        return hi.clamp(0.0, 1.0);
    }
    short_between(lo, hi).clamp(0.0, 1.0)
}

/// The shortest decimal in `[lo, hi)` (`u > γ` is strict, so γ may equal `lo`).
fn short_between(lo: f32, hi: f32) -> f32 {
    // Work from `lo`'s shortest decimal so 0.7f32 is taken as 0.7, not 0.69999998.
    let lo_dec: f64 = lo.to_string().parse().unwrap_or(lo as f64);
    for digits in 0..=9 {
        let scale = 10f64.powi(digits);
        let g = ((lo_dec * scale - 1e-9).ceil() / scale) as f32;
        if g >= lo && g < hi {
            return g;
        }
    }
    lo
}

fn quantile(sorted: &[f32], q: f64) -> f32 {
    if sorted.is_empty() {
        return f32::NAN;
    }
    let i = (q * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn sorted(values: &[f32]) -> Vec<f32> {
    let mut v = values.to_vec();
    v.sort_by(f32::total_cmp);
    v
}

fn mean(values: &[f32]) -> f32 {
    values.iter().sum::<f32>() / values.len().max(1) as f32
}

fn layer_stats(layer: usize, values: &[f32], gamma: f32) -> LayerStats {
    let s = sorted(values);
    let quantiles = [0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0].map(|q| quantile(&s, q));
    LayerStats { layer, n: values.len(), mean: mean(values), quantiles, rate: rate_at(values, gamma) }
}

/// Early, middle and late thirds of the deciding layers.
fn windows(samples: &Samples, gamma: f32, target: f64) -> Vec<WindowStats> {
    let n = samples.layers.len();
    let cuts = [("early", 0, n / 3), ("middle", n / 3, 2 * n / 3), ("late", 2 * n / 3, n)];
    cuts.into_iter()
        .filter(|(_, a, b)| b > a)
        .map(|(name, a, b)| {
            let values: Vec<f32> = samples.values[a..b].iter().flatten().copied().collect();
            WindowStats {
                name,
                window: [samples.layers[a], samples.layers[b - 1]],
                n: values.len(),
                mean: mean(&values),
                median: quantile(&sorted(&values), 0.5),
                rate: rate_at(&values, gamma),
                gamma_for_target: propose(&values, target),
            }
        })
        .collect()
}

fn histogram(values: &[f32]) -> Vec<usize> {
    let mut h = vec![0; HIST_BINS];
    for u in values {
        let bin = ((u.clamp(0.0, 1.0) * HIST_BINS as f32) as usize).min(HIST_BINS - 1);
        h[bin] += 1;
    }
    h
}

pub fn report(model: &str, observations: usize, num_layers: usize, samples: &Samples, target: f64) -> anyhow::Result<Report> {
    let all = samples.all();
    anyhow::ensure!(!all.is_empty(), "no entropies measured at the deciding layers {:?}", samples.layers);
    let gamma = propose(&all, target);
    Ok(Report {
        model: model.to_string(),
        observations,
        num_layers,
        decisions: all.len(),
        target_rate: target,
        gamma,
        rate: rate_at(&all, gamma),
        histogram: histogram(&all),
        layers: samples.layers.iter().zip(&samples.values).map(|(l, v)| layer_stats(*l, v, gamma)).collect(),
        windows: windows(samples, gamma, target),
        live_rate: None,
    })
}

/// The human-readable report: per-layer quantiles, windows, histogram, the proposal.
pub fn render(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "model `{}`: {} observation(s), {} layers, {} decisions (trigger none)\n", r.model, r.observations, r.num_layers, r.decisions);
    let _ = writeln!(s, "layer      n   mean    min    p10    p25    p50    p75    p90    max  rate@γ");
    for l in &r.layers {
        let q: Vec<String> = l.quantiles.iter().map(|v| format!("{v:6.4}")).collect();
        let _ = writeln!(s, "{:>5} {:>6} {:6.4} {} {:6.1}%", l.layer, l.n, l.mean, q.join(" "), l.rate * 100.0);
    }
    let _ = writeln!(s, "\nwindow   layers        n   mean    p50  rate@γ  γ for target");
    for w in &r.windows {
        let _ = writeln!(
            s,
            "{:<8} {:>3}..={:<3} {:>6} {:6.4} {:6.4} {:6.1}%  {}",
            w.name,
            w.window[0],
            w.window[1],
            w.n,
            w.mean,
            w.median,
            w.rate * 100.0,
            w.gamma_for_target
        );
    }
    let _ = writeln!(s, "\nentropy histogram (all decisions):");
    let peak = r.histogram.iter().copied().max().unwrap_or(1).max(1);
    for (i, c) in r.histogram.iter().enumerate() {
        let lo = i as f32 / HIST_BINS as f32;
        let bar = "#".repeat((c * 40).div_ceil(peak));
        let _ = writeln!(s, "  [{lo:.2}, {:.2}) {c:>6} {bar}", lo + 1.0 / HIST_BINS as f32);
    }
    let _ = writeln!(s, "\nproposed gamma = {} -> rate {:.1}% (target {:.1}%)", r.gamma, r.rate * 100.0, r.target_rate * 100.0);
    if let Some(live) = r.live_rate {
        let _ = writeln!(s, "with injection on at that gamma: {:.1}% of decisions fired", live * 100.0);
    }
    s
}

fn default_out(config: &Path) -> PathBuf {
    let stem = config.file_stem().and_then(|s| s.to_str()).unwrap_or("config");
    config.with_file_name(format!("{stem}.calibrated.toml"))
}

/// Copies `src` to `dst` with the model's `uaor.gamma` set; comments and layout kept.
pub fn write_config(src: &Path, dst: &Path, model: &str, gamma: f32) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(src).with_context(|| format!("reading {}", src.display()))?;
    let edited = with_gamma(&text, model, gamma).with_context(|| src.display().to_string())?;
    // The copy must still be a valid config.
    Config::parse(&edited).map_err(|e| anyhow::anyhow!("the calibrated config does not parse: {e}"))?;
    std::fs::write(dst, edited).with_context(|| format!("writing {}", dst.display()))
}

/// `text` with `gamma` set in the `[models.uaor]` table of the model named `model`.
pub fn with_gamma(text: &str, model: &str, gamma: f32) -> anyhow::Result<String> {
    let mut doc: toml_edit::DocumentMut = text.parse().context("parsing TOML")?;
    let models = doc.get_mut("models").and_then(|m| m.as_array_of_tables_mut()).context("no [[models]] tables")?;
    let entry =
        models.iter_mut().find(|t| t.get("name").and_then(|n| n.as_str()) == Some(model)).with_context(|| format!("no [[models]] entry named `{model}`"))?;
    if entry.get("uaor").is_none() {
        let mut t = toml_edit::Table::new();
        t.set_implicit(false);
        entry.insert("uaor", toml_edit::Item::Table(t));
    }
    let uaor = entry.get_mut("uaor").and_then(|u| u.as_table_like_mut()).context("`uaor` is not a table")?;
    if uaor.get("enabled").and_then(|e| e.as_bool()) == Some(false) {
        tracing::warn!(model, "uaor.enabled = false in the config: the calibrated gamma takes effect only once it is enabled");
    }
    // The f32's shortest decimal, so the server reads back the very same threshold.
    let value: f64 = gamma.to_string().parse().context("formatting gamma")?;
    uaor.insert("gamma", toml_edit::value(value));
    Ok(doc.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proposal_hits_the_target_share() {
        let values: Vec<f32> = (1..=100).map(|i| i as f32 / 100.0).collect();
        for target in [0.0, 0.1, 0.3, 0.55, 1.0] {
            let g = propose(&values, target);
            assert!((rate_at(&values, g) - target).abs() < 1e-9, "target {target}: γ {g} gives {}", rate_at(&values, g));
        }
        // The proposal is a short decimal inside the gap.
        assert_eq!(propose(&values, 0.3), 0.7);
    }

    #[test]
    fn gamma_is_written_and_the_rest_kept() -> anyhow::Result<()> {
        let text = "# top comment\n[[models]]\nname = \"a\"\ncheckpoint = \"x\"\n\n[[models]]\nname = \"b\" # keep me\ncheckpoint = \"y\"\n[models.uaor]\nalpha = 0.06\ngamma = 0.8\n";
        let out = with_gamma(text, "b", 0.8125)?;
        assert!(out.contains("# top comment") && out.contains("# keep me") && out.contains("alpha = 0.06"), "{out}");
        let cfg = Config::parse(&out).map_err(anyhow::Error::msg)?;
        assert_eq!(cfg.models[1].uaor.gamma, Some(0.8125));
        assert_eq!(cfg.models[0].uaor.gamma, None);
        let out = with_gamma(text, "a", 0.25)?;
        let cfg = Config::parse(&out).map_err(anyhow::Error::msg)?;
        assert_eq!((cfg.models[0].uaor.gamma, cfg.models[1].uaor.gamma), (Some(0.25), Some(0.8)));
        assert!(with_gamma(text, "c", 0.5).is_err());
        Ok(())
    }
}
