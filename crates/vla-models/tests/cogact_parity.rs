//! CogACT on a tiny checkpoint in the official layout (`checkpoints/*.pt` with nested
//! component dicts, `config.json`, statistics) against the PyTorch reference
//! (`tools/reference/cogact_fixtures.py`, whose DiT and samplers were cross-checked against
//! upstream's `action_model` at generation): prompt ids, cognition feature, per-layer Action
//! Entropy on the cognition token, decisions, raw DDIM/DDPM samples and actions for fixed and
//! seeded noise; Pillow's resize, the schedule, the ensemble; the converted safetensors form;
//! load and request errors.

mod common;

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use common::{fixed_noise, fixture, load_png, noise_and_seed, NoiseSpec};
use serde::Deserialize;
use vla_models::checkpoint::convert_checkpoint;
use vla_models::ensemble::AdaptiveEnsembler;
use vla_models::heads::dit::{cosine_betas, ddim_timesteps, section_timesteps};
use vla_models::heads::{SamplerKind, SamplingConfig};
use vla_models::image::resize_bicubic_pil;
use vla_models::policies::cogact::{CogAct, CogactOptions, TORCH_LAYOUT};
use vla_models::policies::{Observation, Policy, PolicyTrace, PredictOptions};

const TOL: f64 = 1e-4;

#[derive(Deserialize)]
struct Expected {
    horizon: usize,
    schedule: Schedule,
    observations: Vec<Obs>,
    ensemble: Ensemble,
}

#[derive(Deserialize)]
struct Schedule {
    alphas_cumprod: Vec<f64>,
    ddim10: Vec<usize>,
    ddim5: Vec<usize>,
    ddim7: Vec<usize>,
    ddpm100: Vec<usize>,
    ddpm7: Vec<usize>,
}

#[derive(Deserialize)]
struct Ensemble {
    obs: usize,
    chunks: Vec<String>,
    horizon: usize,
    alpha: f64,
    outputs: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct Obs {
    image: String,
    instruction: String,
    prompt_ids: Vec<u32>,
    #[serde(rename = "L")]
    len: usize,
    cognition_position: usize,
    cases: Vec<Case>,
}

#[derive(Deserialize, Clone)]
struct Case {
    name: String,
    uaor: Option<uaor::Params>,
    sampler: SamplerKind,
    steps: usize,
    guidance: f32,
    noise: NoiseSpec,
    raw: Vec<Vec<f64>>,
    actions: Vec<Vec<f64>>,
    entropy: Option<Vec<f32>>,
    injected: Option<Vec<bool>>,
}

const FAMILY: &str = "cogact";

fn root() -> PathBuf {
    fixture(FAMILY)
}

fn expected() -> Result<Expected> {
    common::expected(FAMILY)
}

fn tensors() -> Result<std::collections::HashMap<String, Tensor>> {
    common::tensors(FAMILY)
}

fn options(sampler: SamplerKind) -> CogactOptions {
    CogactOptions { dtype: DType::F32, sampling: SamplingConfig { sampler, ..SamplingConfig::default() }, ..CogactOptions::default() }
}

fn load(dir: &Path, sampler: SamplerKind) -> Result<CogAct> {
    Ok(CogAct::load(dir, options(sampler))?)
}

fn observation(o: &Obs) -> Result<Observation> {
    Ok(Observation { images: vec![load_png(&root().join(&o.image))?], proprio: None, instruction: o.instruction.clone() })
}

fn request(obs: usize, case: &Case) -> Result<PredictOptions> {
    let (noise, seed) = noise_and_seed(&case.noise, || fixed_noise(FAMILY, obs, [16, 7]))?;
    Ok(PredictOptions {
        uaor: case.uaor.clone(),
        trace: case.uaor.is_some(),
        noise,
        seed,
        steps: Some(case.steps),
        guidance: Some(case.guidance),
        ..PredictOptions::default()
    })
}

fn max_abs(got: &[Vec<f64>], want: &[Vec<f64>]) -> f64 {
    got.iter().flatten().zip(want.iter().flatten()).fold(0f64, |m, (a, b)| m.max((a - b).abs()))
}

fn rows(t: &Tensor) -> Result<Vec<Vec<f64>>> {
    Ok(t.to_vec2::<f32>()?.into_iter().map(|r| r.into_iter().map(f64::from).collect()).collect())
}

/// Worst errors of one checked case, for the report.
#[derive(Default, Debug)]
struct Errors {
    raw: f64,
    actions: f64,
    entropy: f64,
}

/// Runs `batch` and checks each prediction against its case; returns the worst errors.
fn check(policy: &CogAct, batch: &[(Observation, PredictOptions)], cases: &[&Case]) -> Result<Errors> {
    let out = policy.forward(batch)?;
    let preds = policy.predict(batch)?;
    let mut e = Errors::default();
    for (b, (pred, case)) in preds.iter().zip(cases).enumerate() {
        // Absolute for O(1) values, relative beyond: the 100-step DDPM chain of this random
        // DiT (no trained denoiser) reaches |x| ~ 6e2 and turns 1e-6 input changes into 2e-3.
        let scale = case.raw.iter().flatten().fold(1f64, |m, v| m.max(v.abs()));
        let raw = max_abs(&rows(&out.samples.get(b)?)?, &case.raw) / scale;
        let act = max_abs(&pred.actions, &case.actions);
        ensure!(raw <= TOL, "{}: raw sample err {raw:e} (scale {scale})", case.name);
        ensure!(act <= TOL, "{}: action err {act:e}", case.name);
        ensure!(pred.actions.len() == case.actions.len(), "{}: horizon", case.name);
        e.raw = e.raw.max(raw);
        e.actions = e.actions.max(act);
        let trace = match &pred.trace {
            Some(PolicyTrace::Single(t)) => Some(t),
            _ => None,
        };
        ensure!(trace.is_some() == case.uaor.is_some(), "{}: trace presence", case.name);
        if let (Some(t), Some(ent), Some(inj)) = (trace, &case.entropy, &case.injected) {
            let got: Vec<bool> = t.layers.iter().map(|l| l.injected).collect();
            ensure!(&got == inj, "{}: decisions {got:?} != {inj:?}", case.name);
            ensure!(t.layers.len() + 1 >= ent.len(), "{}: {} trace layers", case.name, t.layers.len());
            for (l, want) in t.layers.iter().zip(ent) {
                let g = l.entropy.context("entropy missing")?;
                let d = (g - want).abs() as f64;
                ensure!(d <= TOL, "{}: layer {} entropy {g} vs {want}", case.name, l.layer);
                e.entropy = e.entropy.max(d);
            }
        }
    }
    Ok(e)
}

#[test]
fn prompt_ids_and_cognition_match_the_reference() -> Result<()> {
    let policy = load(&root().join("tiny"), SamplerKind::Ddim)?;
    let t = tensors()?;
    let mut worst = 0f32;
    for (i, o) in expected()?.observations.iter().enumerate() {
        ensure!(policy.prompt_ids(&o.instruction)? == o.prompt_ids, "obs{i}: prompt ids differ");
        // BOS, 256 patches, the rest of the prompt ending ▁ </s>; the cognition token is last.
        ensure!(o.len == 256 + o.prompt_ids.len() && o.cognition_position == o.len - 1);
        let batch = [(observation(o)?, PredictOptions::default())];
        let (cog, _) = policy.cognition(&batch)?;
        let want = t.get(&format!("obs{i}.cognition")).context("cognition")?;
        let err = (cog.get(0)? - want)?.abs()?.max(0)?.to_scalar::<f32>()?;
        ensure!(err <= TOL as f32, "obs{i}: cognition err {err:e}");
        worst = worst.max(err);
    }
    eprintln!("cognition max abs err {worst:e}");
    Ok(())
}

#[test]
fn entropies_decisions_samples_and_actions_match_the_reference() -> Result<()> {
    let ddim = load(&root().join("tiny"), SamplerKind::Ddim)?;
    let ddpm = load(&root().join("tiny"), SamplerKind::Ddpm)?;
    let exp = expected()?;
    let mut worst = [Errors::default(), Errors::default()];
    let mut partial = false;
    for (i, o) in exp.observations.iter().enumerate() {
        for case in &o.cases {
            let is_ddpm = case.sampler == SamplerKind::Ddpm;
            let e = check(if is_ddpm { &ddpm } else { &ddim }, &[(observation(o)?, request(i, case)?)], &[case])?;
            let w = &mut worst[usize::from(is_ddpm)];
            *w = Errors { raw: w.raw.max(e.raw), actions: w.actions.max(e.actions), entropy: w.entropy.max(e.entropy) };
            partial |= case.injected.as_ref().is_some_and(|v| v.iter().any(|x| *x) && !v[1..].iter().all(|x| *x));
        }
    }
    ensure!(partial, "no case where only some layers trigger");
    eprintln!("worst errors, DDIM cases: {:?}; DDPM-100 (raw relative): {:?}", worst[0], worst[1]);
    Ok(())
}

#[test]
fn a_batch_of_two_prompts_with_different_options_gives_each_its_own_answer() -> Result<()> {
    let policy = load(&root().join("tiny"), SamplerKind::Ddim)?;
    let exp = expected()?;
    let (a, b) = (&exp.observations[0], &exp.observations[1]);
    ensure!(a.len != b.len, "the batch needs two lengths");
    let ca = a.cases.iter().find(|c| c.name == "entropy_g060_a005").context("case")?;
    let cb = b.cases.iter().find(|c| c.name == "ddim5_cfg3").context("case")?;
    let cc = b.cases.iter().find(|c| c.name == "seed").context("case")?;
    let batch = [(observation(a)?, request(0, ca)?), (observation(b)?, request(1, cb)?), (observation(b)?, request(1, cc)?)];
    check(&policy, &batch, &[ca, cb, cc]).map(|_| ())
}

#[test]
fn a_perturbed_reference_or_input_fails() -> Result<()> {
    let policy = load(&root().join("tiny"), SamplerKind::Ddim)?;
    let exp = expected()?;
    let o = &exp.observations[1];
    let case = o.cases.iter().find(|c| c.name == "entropy_g080_a030").context("case")?;
    let run = |c: &Case, obs: Observation, opts: PredictOptions| check(&policy, &[(obs, opts)], &[c]);
    run(case, observation(o)?, request(1, case)?)?;
    let mut c = case.clone();
    c.entropy.as_mut().context("entropy")?[1] += 2e-4;
    ensure!(run(&c, observation(o)?, request(1, case)?).is_err(), "an entropy 2e-4 off passed");
    let mut c = case.clone();
    c.injected.as_mut().context("injected")?[3] ^= true;
    ensure!(run(&c, observation(o)?, request(1, case)?).is_err(), "a flipped decision passed");
    let mut c = case.clone();
    let scale = c.raw.iter().flatten().fold(1f64, |m, v| m.max(v.abs()));
    c.raw[5][2] += 2.0 * TOL * scale;
    ensure!(run(&c, observation(o)?, request(1, case)?).is_err(), "a raw sample twice the tolerance off passed");
    let mut obs = observation(o)?;
    obs.images[0].data[0] ^= 0xff;
    obs.images[0].data[40_000] ^= 0xff;
    ensure!(run(case, obs, request(1, case)?).is_err(), "two flipped pixels passed");
    let mut opts = request(1, case)?;
    opts.noise.as_mut().context("noise")?[10] += 1e-3;
    ensure!(run(case, observation(o)?, opts).is_err(), "perturbed noise passed");
    let opts = PredictOptions { guidance: Some(1.51), ..request(1, case)? };
    ensure!(run(case, observation(o)?, opts).is_err(), "guidance 1.51 passed");
    Ok(())
}

#[test]
fn resize_schedule_and_ensemble_match_the_reference() -> Result<()> {
    let exp = expected()?;
    let src = load_png(&root().join("obs1.png"))?;
    ensure!((src.width, src.height) == (320, 256));
    ensure!(resize_bicubic_pil(&src, 224, 224) == load_png(&root().join("obs1_resized.png"))?, "resize differs from Pillow");
    let s = &exp.schedule;
    let ac: Vec<f64> = cosine_betas(100)
        .iter()
        .scan(1.0, |p, b| {
            *p *= 1.0 - b;
            Some(*p)
        })
        .collect();
    ensure!(ac.iter().zip(&s.alphas_cumprod).all(|(a, b)| (a - b).abs() < 1e-15), "alphas_cumprod");
    ensure!(ddim_timesteps(100, 10)? == s.ddim10 && ddim_timesteps(100, 5)? == s.ddim5 && ddim_timesteps(100, 7)? == s.ddim7);
    ensure!(section_timesteps(100, 100)? == s.ddpm100 && section_timesteps(100, 7)? == s.ddpm7);
    let e = &exp.ensemble;
    let cases = &exp.observations[e.obs].cases;
    let mut ens = AdaptiveEnsembler::new(e.horizon, e.alpha)?;
    for (name, want) in e.chunks.iter().zip(&e.outputs) {
        let chunk = cases.iter().find(|c| &c.name == name).context("chunk")?.actions.clone();
        let got = ens.push(chunk)?;
        ensure!(got.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "ensemble {got:?} vs {want:?}");
    }
    ensure!(exp.horizon == 16);
    Ok(())
}

/// A scratch copy of the fixture checkpoint (config, statistics, tokenizer; `.pt` optional).
fn scratch(name: &str, with_pt: bool) -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("vla-cogact-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("checkpoints"))?;
    let src = root().join("tiny");
    for f in ["config.json", "dataset_statistics.json", "tokenizer.json"] {
        std::fs::copy(src.join(f), dir.join(f))?;
    }
    if with_pt {
        std::fs::copy(src.join("checkpoints/CogACT-tiny.pt"), dir.join("checkpoints/CogACT-tiny.pt"))?;
    }
    Ok(dir)
}

#[test]
fn the_converted_safetensors_form_predicts_identically() -> Result<()> {
    let dir = std::env::temp_dir().join(format!("vla-cogact-converted-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let shards = convert_checkpoint(&root().join("tiny"), &dir, &TORCH_LAYOUT, 1 << 20)?;
    ensure!(!dir.join("checkpoints").exists() && dir.join("config.json").is_file());
    ensure!(shards.len() >= 2, "expected several 1 MiB shards, got {}", shards.len());
    let from_pt = load(&root().join("tiny"), SamplerKind::Ddim)?;
    let converted = load(&dir, SamplerKind::Ddim)?;
    let exp = expected()?;
    let o = &exp.observations[0];
    let case = o.cases.iter().find(|c| c.name == "all_a030").context("case")?;
    let batch = [(observation(o)?, request(0, case)?)];
    let (a, b) = (from_pt.predict(&batch)?, converted.predict(&batch)?);
    ensure!(a == b, "converted checkpoint predicts differently");
    check(&converted, &batch, &[case]).map(|_| ())
}

#[test]
fn seeds_reproduce_and_unseeded_requests_differ() -> Result<()> {
    let policy = load(&root().join("tiny"), SamplerKind::Ddim)?;
    let o = &expected()?.observations[0];
    let seeded = PredictOptions { seed: Some(123), ..PredictOptions::default() };
    let a = policy.predict(&[(observation(o)?, seeded.clone())])?;
    let b = policy.predict(&[(observation(o)?, seeded)])?;
    ensure!(a == b, "same seed, different chunks");
    let c = policy.forward(&[(observation(o)?, PredictOptions::default())])?.samples;
    let d = policy.forward(&[(observation(o)?, PredictOptions::default())])?.samples;
    ensure!((c - d)?.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "unseeded requests repeat");
    Ok(())
}

fn load_err(dir: &Path, opts: CogactOptions) -> String {
    match CogAct::load(dir, opts) {
        Ok(_) => "loaded".into(),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_checkpoints_and_bad_requests_give_clear_errors() -> Result<()> {
    let opts = || options(SamplerKind::Ddim);
    let d = scratch("nopt", false)?;
    let e = load_err(&d, opts());
    ensure!(e.contains("checkpoints") && e.contains(".pt"), "{e}");
    let d = scratch("twopt", true)?;
    std::fs::copy(d.join("checkpoints/CogACT-tiny.pt"), d.join("checkpoints/other.pt"))?;
    let e = load_err(&d, opts());
    ensure!(e.contains("several") && e.contains("other.pt"), "{e}");
    let d = scratch("trunc", true)?;
    let pt = d.join("checkpoints/CogACT-tiny.pt");
    let bytes = std::fs::read(&pt)?;
    std::fs::write(&pt, &bytes[..bytes.len() / 2])?;
    let e = load_err(&d, opts());
    ensure!(e.contains("CogACT-tiny.pt"), "{e}");
    // An official-style config (no size fields): the DiT size comes from the caller or the
    // tensors; a wrong name is caught by the width of the first tensor it reads.
    let d = scratch("official", true)?;
    let cfg_path = d.join("config.json");
    let mut cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cfg_path)?)?;
    let obj = cfg.as_object_mut().context("config")?;
    obj.remove("action_model_args");
    obj.remove("action_model_type");
    std::fs::write(&cfg_path, serde_json::to_string(&cfg)?)?;
    let e = load_err(&d, opts());
    ensure!(e.contains("DiT-S/B/L") && e.contains("action_model_type"), "{e}");
    let e = load_err(&d, CogactOptions { action_model_type: Some("DiT-B".into()), ..opts() });
    ensure!(e.contains("action_model.net.x_embedder.linear.weight") && e.contains("768"), "{e}");
    let e = load_err(&root().join("tiny"), CogactOptions { unnorm_key: Some("bridge_orig".into()), ..opts() });
    ensure!(e.contains("bridge_orig") && e.contains("fractal20220817_data"), "{e}");
    // A converted form missing one tensor names it.
    let d = scratch("missing", false)?;
    convert_checkpoint(&root().join("tiny"), &d, &TORCH_LAYOUT, usize::MAX)?;
    let shard = d.join("model-00001-of-00001.safetensors");
    let mut all = candle_core::safetensors::load(&shard, &Device::Cpu)?;
    all.remove("action_model.net.z_embedder.uncondition");
    candle_core::safetensors::save(&all, &shard)?;
    std::fs::remove_file(d.join("model.safetensors.index.json"))?;
    std::fs::rename(&shard, d.join("model.safetensors"))?;
    let e = load_err(&d, opts());
    ensure!(e.contains("action_model.net.z_embedder.uncondition"), "{e}");

    let policy = load(&root().join("tiny"), SamplerKind::Ddim)?;
    let o = &expected()?.observations[0];
    let bad = |obs: Observation, opts: PredictOptions| policy.predict(&[(obs, opts)]).err().map(|e| e.to_string()).unwrap_or_default();
    let mut two = observation(o)?;
    two.images.push(two.images[0].clone());
    ensure!(bad(two, PredictOptions::default()).contains("`images`"));
    let mut prop = observation(o)?;
    prop.proprio = Some(vec![0.0; 7]);
    ensure!(bad(prop, PredictOptions::default()).contains("`proprio`"));
    let e = bad(observation(o)?, PredictOptions { noise: Some(vec![0.0; 111]), ..PredictOptions::default() });
    ensure!(e.contains("`noise`") && e.contains("112"), "{e}");
    let e = bad(observation(o)?, PredictOptions { noise: Some(vec![f32::NAN; 112]), ..PredictOptions::default() });
    ensure!(e.contains("`noise`"), "{e}");
    let e = bad(observation(o)?, PredictOptions { steps: Some(60), ..PredictOptions::default() });
    ensure!(e.contains("`steps`"), "{e}");
    let e = bad(observation(o)?, PredictOptions { guidance: Some(f32::INFINITY), ..PredictOptions::default() });
    ensure!(e.contains("`guidance`"), "{e}");
    Ok(())
}

#[test]
fn synth_tiny_writes_a_checkpoint_the_loader_reads() -> Result<()> {
    let dir = std::env::temp_dir().join(format!("vla-cogact-synth-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    vla_models::synth::cogact::synth(&dir, vla_models::synth::Size::Tiny, 3, DType::F32)?;
    ensure!(dir.join("model.safetensors.index.json").is_file() && !dir.join("checkpoints").exists());
    let policy = CogAct::load(&dir, options(SamplerKind::Ddim))?;
    let info = policy.info();
    ensure!(info.family == "cogact" && info.horizon == 16 && info.action_dim == 7 && info.proprio_dim.is_none());
    let obs = observation(&expected()?.observations[1])?;
    let pred = policy.predict(&[(obs, PredictOptions { seed: Some(1), ..PredictOptions::default() })])?;
    ensure!(pred[0].actions.len() == 16 && pred[0].actions.iter().all(|a| a.len() == 7 && (a[6] == 0.0 || a[6] == 1.0)));
    Ok(())
}
