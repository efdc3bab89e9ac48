//! π0 on a tiny checkpoint in openpi's PyTorch-converter layout against the PyTorch reference
//! (`tools/reference/pi0_fixtures.py`, whose cached denoising step was checked against a joint
//! training-style forward of both towers at generation): prompt ids, the prefix pass's hidden
//! states, per-layer Action Entropy on the last real prefix token, decisions, and actions for
//! fixed and seeded noise, 10 and 5 steps, a masked camera, resize-with-pad; a batch equal to
//! the solo answers; the LeRobot layout; load and request errors; and a perturbed reference
//! that must fail the comparison.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use common::{fixed_noise, fixture, load_png, noise_and_seed, rel_err, NoiseSpec};
use serde::Deserialize;
use vla_models::policies::pi0::{Pi0, Pi0Options};
use vla_models::policies::{Observation, Policy, PolicyTrace, PredictOptions};

const TOL: f64 = 1e-4;

#[derive(Deserialize)]
struct Expected {
    horizon: usize,
    action_dim: usize,
    observations: Vec<Obs>,
}

#[derive(Deserialize)]
struct Obs {
    images: Vec<String>,
    instruction: String,
    state: Vec<f32>,
    prompt_ids: Vec<u32>,
    n_text: usize,
    action_position: usize,
    valid: Vec<bool>,
    cases: Vec<Case>,
}

#[derive(Deserialize, Clone)]
struct Case {
    name: String,
    uaor: Option<uaor::Params>,
    noise: NoiseSpec,
    steps: usize,
    actions: Vec<Vec<f64>>,
    entropy: Option<Vec<f32>>,
    injected: Option<Vec<bool>>,
}

const FAMILY: &str = "pi0";

fn root() -> PathBuf {
    fixture(FAMILY)
}

fn expected() -> Result<Expected> {
    common::expected(FAMILY)
}

fn tensors() -> Result<HashMap<String, Tensor>> {
    common::tensors(FAMILY)
}

fn load(dir: &Path) -> Result<Pi0> {
    Ok(Pi0::load(dir, Pi0Options { dtype: DType::F32, ..Pi0Options::default() })?)
}

fn observation(o: &Obs) -> Result<Observation> {
    let images = o.images.iter().map(|f| load_png(&root().join(f))).collect::<Result<_>>()?;
    Ok(Observation { images, proprio: Some(o.state.clone()), instruction: o.instruction.clone() })
}

fn request(obs: usize, case: &Case) -> Result<PredictOptions> {
    let (noise, seed) = noise_and_seed(&case.noise, || fixed_noise(FAMILY, obs, [50, 32]))?;
    Ok(PredictOptions { uaor: case.uaor.clone(), trace: case.uaor.is_some(), noise, seed, steps: Some(case.steps), ..PredictOptions::default() })
}

#[derive(Default, Debug)]
struct Errors {
    actions: f64,
    entropy: f64,
}

/// Checks each prediction of `batch` against its case; the worst errors.
fn check(policy: &Pi0, batch: &[(Observation, PredictOptions)], cases: &[&Case]) -> Result<Errors> {
    let preds = policy.predict(batch)?;
    let mut e = Errors::default();
    for (pred, case) in preds.iter().zip(cases) {
        ensure!(pred.actions.len() == case.actions.len() && pred.actions.iter().all(|r| r.len() == 7), "{}: shape", case.name);
        let err = rel_err(&pred.actions, &case.actions);
        ensure!(err <= TOL, "{}: action rel err {err:e}", case.name);
        e.actions = e.actions.max(err);
        let trace = match &pred.trace {
            Some(PolicyTrace::Single(t)) => Some(t),
            _ => None,
        };
        ensure!(trace.is_some() == case.uaor.is_some(), "{}: trace presence", case.name);
        if let (Some(t), Some(ent), Some(inj)) = (trace, &case.entropy, &case.injected) {
            let got: Vec<bool> = t.layers.iter().map(|l| l.injected).collect();
            ensure!(&got == inj, "{}: decisions {got:?} != {inj:?}", case.name);
            for (l, want) in t.layers.iter().zip(ent) {
                let Some(g) = l.entropy else { continue };
                let d = (g - want).abs() as f64;
                ensure!(d <= TOL, "{}: layer {} entropy {g} vs {want}", case.name, l.layer);
                e.entropy = e.entropy.max(d);
            }
            ensure!(t.layers.iter().take(inj.len() - 1).all(|l| l.entropy.is_some()), "{}: deciding layers lack entropies", case.name);
        }
    }
    Ok(e)
}

#[test]
fn info_reports_three_cameras_and_the_robot_dims() -> Result<()> {
    let policy = load(&root().join("tiny"))?;
    let info = policy.info();
    ensure!(info.family == "pi0" && info.cameras == ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]);
    ensure!(info.proprio_dim == Some(8) && info.action_dim == 7 && info.horizon == 50 && info.image_size == 224);
    ensure!(info.num_layers == 4 && info.action_low.len() == 7 && info.action_low.iter().zip(&info.action_high).all(|(l, h)| l < h));
    let s = info.sampling.as_ref().context("sampling info")?;
    ensure!(s.noise_shape == [50, 32] && s.default_steps == 10 && s.default_guidance.is_none());
    Ok(())
}

#[test]
fn prompt_ids_and_prefix_hidden_states_match_the_reference() -> Result<()> {
    let policy = load(&root().join("tiny"))?;
    let t = tensors()?;
    let exp = expected()?;
    let mut worst = 0f64;
    for (i, o) in exp.observations.iter().enumerate() {
        let (ids, n) = policy.prompt_ids(&o.instruction)?;
        ensure!(ids == o.prompt_ids && n == o.n_text, "obs{i}: prompt ids {ids:?} ({n}) vs {:?} ({})", o.prompt_ids, o.n_text);
        ensure!(o.action_position == 3 * 256 + o.n_text - 1);
        let batch = [(observation(o)?, PredictOptions::default())];
        let pre = policy.prefix(&batch)?;
        ensure!(pre.valid[0] == o.valid, "obs{i}: valid mask");
        let want = t.get(&format!("obs{i}.hidden")).context("hidden")?;
        let got = pre.hidden.get(0)?;
        // Only real rows carry meaning (padding queries differ by construction).
        let rows: Vec<u32> = o.valid.iter().enumerate().filter(|(_, v)| **v).map(|(j, _)| j as u32).collect();
        let idx = Tensor::new(rows.as_slice(), &Device::Cpu)?;
        let (g, w) = (got.index_select(&idx, 0)?, want.index_select(&idx, 0)?);
        let scale = w.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        let err = (g - w)?.abs()?.max_all()?.to_scalar::<f32>()? as f64 / scale;
        ensure!(err <= TOL, "obs{i}: prefix hidden rel err {err:e}");
        worst = worst.max(err);
    }
    eprintln!("prefix hidden: worst rel err {worst:e}");
    Ok(())
}

#[test]
fn every_case_matches_the_reference_solo() -> Result<()> {
    let policy = load(&root().join("tiny"))?;
    let exp = expected()?;
    ensure!(exp.horizon == 50 && exp.action_dim == 32);
    let t = tensors()?;
    for (i, o) in exp.observations.iter().enumerate() {
        for case in &o.cases {
            let batch = [(observation(o)?, request(i, case)?)];
            let e = check(&policy, &batch, &[case])?;
            eprintln!("obs{i} {}: actions rel {:e}, entropy abs {:e}", case.name, e.actions, e.entropy);
        }
        // The normalized chunk before un-normalization, UaOR off.
        let off = &o.cases[0];
        let out = policy.forward(&[(observation(o)?, request(i, off)?)])?;
        let want = t.get(&format!("obs{i}.normalized")).context("normalized")?;
        let scale = want.abs()?.max_all()?.to_scalar::<f32>()?;
        let err = (out.normalized.get(0)? - want)?.abs()?.max_all()?.to_scalar::<f32>()? / scale;
        ensure!((err as f64) <= TOL, "obs{i}: normalized rel err {err:e}");
    }
    Ok(())
}

#[test]
fn uaor_that_never_fires_is_bit_identical_to_off_and_partial_triggering_happens() -> Result<()> {
    let policy = load(&root().join("tiny"))?;
    let exp = expected()?;
    for (i, o) in exp.observations.iter().enumerate() {
        let case = |n: &str| o.cases.iter().find(|c| c.name == n).context("case");
        let run = |c: &Case| -> Result<Vec<Vec<f64>>> { Ok(policy.predict(&[(observation(o)?, request(i, c)?)])?.remove(0).actions) };
        let off = run(case("off")?)?;
        ensure!(run(case("never_fires")?)? == off && run(case("none")?)? == off, "obs{i}: idle UaOR changed the actions");
        let partial = case("entropy_partial")?;
        let inj = partial.injected.as_ref().context("injected")?;
        ensure!(inj.iter().any(|&x| x) && !inj[1..].iter().all(|&x| x), "obs{i}: not a partial trigger: {inj:?}");
        ensure!(rel_err(&run(partial)?, &off) > 1e-3, "obs{i}: the injection did not move the actions");
    }
    Ok(())
}

#[test]
fn a_batch_answers_as_the_solo_runs_bit_for_bit() -> Result<()> {
    let policy = load(&root().join("tiny"))?;
    let exp = expected()?;
    let (a, b) = (&exp.observations[0], &exp.observations[1]);
    ensure!(a.n_text != b.n_text && a.images.len() != b.images.len(), "the batch needs two prompt lengths and camera sets");
    // Different UaOR settings and step counts in one batch.
    let pairs = [(&a.cases[2], &b.cases[0]), (&a.cases[0], &b.cases[2]), (&a.cases[6], &b.cases[2]), (&a.cases[5], &b.cases[3])];
    for (ca, cb) in pairs {
        let batch = [(observation(a)?, request(0, ca)?), (observation(b)?, request(1, cb)?)];
        check(&policy, &batch, &[ca, cb])?;
        let together = policy.predict(&batch)?;
        let solo_a = policy.predict(&batch[..1])?.remove(0);
        let solo_b = policy.predict(&batch[1..])?.remove(0);
        // A system BLAS picks kernels by row count, so with one the batch equals the solo runs
        // only to rounding (the engine then runs requests alone); `check` above still holds.
        if !vla_models::nn::blas::active() {
            ensure!(together[0] == solo_a && together[1] == solo_b, "{} + {}: the batch changed an answer", ca.name, cb.name);
        }
    }
    Ok(())
}

/// Copies the fixture checkpoint into a fresh temp dir, with `edit` applied to its tensors.
fn scratch(tag: &str, edit: impl FnOnce(&mut HashMap<String, Tensor>) -> Result<()>) -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("vla-pi0-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("assets/libero"))?;
    let src = root().join("tiny");
    for f in ["config.json", "tokenizer.json", "assets/libero/norm_stats.json"] {
        std::fs::copy(src.join(f), dir.join(f))?;
    }
    let mut t = candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu)?;
    edit(&mut t)?;
    candle_core::safetensors::save(&t, dir.join("model.safetensors"))?;
    Ok(dir)
}

#[test]
fn a_perturbed_reference_fails() -> Result<()> {
    let exp = expected()?;
    let o = &exp.observations[0];
    let case = &o.cases[2];
    let batch = [(observation(o)?, request(0, case)?)];
    let policy = load(&root().join("tiny"))?;
    check(&policy, &batch, &[case])?;
    // Expected actions moved by 2e-4 of their scale: the comparison must notice.
    let mut moved = case.clone();
    let scale = moved.actions.iter().flatten().fold(0f64, |m, v| m.max(v.abs()));
    moved.actions[17][3] += 2e-4 * scale;
    ensure!(check(&policy, &batch, &[&moved]).is_err(), "a moved action passed");
    // One VLM weight scaled by 1.001 changes the cache the expert reads.
    let dir = scratch("perturbed", |t| {
        let k = "paligemma_with_expert.paligemma.model.language_model.layers.1.mlp.down_proj.weight";
        let w = t.get(k).context(k)?;
        t.insert(k.into(), (w.to_dtype(DType::F32)? * 1.001)?);
        Ok(())
    })?;
    ensure!(check(&load(&dir)?, &batch, &[case]).is_err(), "a perturbed weight passed");
    Ok(())
}

#[test]
fn the_lerobot_layout_and_an_embed_tokens_copy_load_the_same_model() -> Result<()> {
    let dir = scratch("lerobot", |t| {
        let head = t.remove("paligemma_with_expert.paligemma.lm_head.weight").context("lm_head")?;
        t.insert("paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight".into(), head);
        *t = std::mem::take(t).into_iter().map(|(k, v)| (format!("model.{k}"), v)).collect();
        Ok(())
    })?;
    let exp = expected()?;
    let o = &exp.observations[1];
    let case = &o.cases[2];
    check(&load(&dir)?, &[(observation(o)?, request(1, case)?)], &[case])?;
    Ok(())
}

#[test]
fn load_errors_name_the_tensor() -> Result<()> {
    let missing = scratch("missing", |t| {
        t.remove("action_time_mlp_in.weight");
        Ok(())
    })?;
    let err = load(&missing).err().context("loaded without action_time_mlp_in")?.to_string();
    ensure!(err.contains("action_time_mlp_in.weight") && err.contains("[32, 64]"), "{err}");
    let shaped = scratch("shaped", |t| {
        t.insert("state_proj.weight".into(), Tensor::zeros((32, 16), DType::F32, &Device::Cpu)?);
        Ok(())
    })?;
    let err = load(&shaped).err().context("loaded a mis-shaped state_proj")?.to_string();
    ensure!(err.contains("state_proj.weight") && err.contains("[32, 32]") && err.contains("[32, 16]"), "{err}");
    let no_tied = scratch("untied", |t| {
        t.remove("paligemma_with_expert.paligemma.lm_head.weight");
        Ok(())
    })?;
    let err = load(&no_tied).err().context("loaded without the tied matrix")?.to_string();
    ensure!(err.contains("embed_tokens.weight") && err.contains("lm_head.weight"), "{err}");
    Ok(())
}

#[test]
fn bad_requests_are_refused_naming_the_field() -> Result<()> {
    let policy = load(&root().join("tiny"))?;
    let exp = expected()?;
    let o = &exp.observations[1];
    let base = observation(o)?;
    let mut four = base.clone();
    four.images.push(base.images[0].clone());
    let mut no_state = base.clone();
    no_state.proprio = None;
    let mut short_state = base.clone();
    short_state.proprio = Some(vec![0.0; 7]);
    let bad_noise = PredictOptions { noise: Some(vec![0.0; 50 * 7]), ..PredictOptions::default() };
    let zero_steps = PredictOptions { steps: Some(0), ..PredictOptions::default() };
    for (obs, opts, field) in [
        (four, PredictOptions::default(), "images"),
        (no_state, PredictOptions::default(), "proprio"),
        (short_state, PredictOptions::default(), "proprio"),
        (base.clone(), bad_noise, "noise"),
        (base.clone(), zero_steps, "steps"),
    ] {
        let err = policy.predict(&[(obs, opts)]).err().context(field)?.to_string();
        ensure!(err.contains(&format!("`{field}`")), "{field}: {err}");
    }
    Ok(())
}
