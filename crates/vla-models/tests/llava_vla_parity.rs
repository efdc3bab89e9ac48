//! LLaVA-VLA on a tiny checkpoint in the official HF layout against the PyTorch reference
//! (`tools/reference/llava_vla_fixtures.py`): PIL-exact resampling, prompt and proprio ids,
//! visual tokens, greedy token ids, actions, and per-step Action Entropy and decisions with
//! UaOR off and on; plus the config refusals a user can hit.

mod common;

use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device};
use common::{fixture, load_png};
use serde::Deserialize;
use vla_models::image::{pil_resize, PilFilter};
use vla_models::policies::llava_vla::{composite, BinTokenizer, LlavaOptions, LlavaVla};
use vla_models::policies::{Observation, Policy, PolicyTrace, PredictOptions};

const TOL: f32 = 1e-4;

#[derive(Deserialize)]
struct Expected {
    vocab: usize,
    observations: Vec<Obs>,
}

#[derive(Deserialize)]
struct Obs {
    #[serde(rename = "static")]
    static_img: String,
    gripper: String,
    robot_obs: Vec<f32>,
    instruction: String,
    prompt_ids: Vec<i64>,
    proprio_ids: Vec<u32>,
    seq_len: usize,
    cases: Vec<Case>,
}

#[derive(Clone, Deserialize)]
struct Case {
    name: String,
    uaor: Option<uaor::Params>,
    tokens: Vec<u32>,
    actions: Vec<Vec<f64>>,
    steps: Option<Vec<Step>>,
    #[serde(default)]
    include_newline: Option<bool>,
}

#[derive(Clone, Deserialize)]
struct Step {
    entropy: Vec<f32>,
    injected: Vec<bool>,
}

fn root() -> PathBuf {
    fixture("llava-vla")
}

fn expected() -> Result<Expected> {
    common::expected("llava-vla")
}

fn options(newline_in_memory: bool) -> LlavaOptions {
    LlavaOptions { dtype: DType::F32, newline_in_memory, ..LlavaOptions::default() }
}

fn load(newline_in_memory: bool) -> Result<LlavaVla> {
    Ok(LlavaVla::load(&root().join("tiny"), options(newline_in_memory))?)
}

fn observation(o: &Obs) -> Result<Observation> {
    let images = vec![load_png(&root().join(&o.static_img))?, load_png(&root().join(&o.gripper))?];
    Ok(Observation { images, proprio: Some(o.robot_obs.clone()), instruction: o.instruction.clone() })
}

fn request(case: &Case) -> PredictOptions {
    PredictOptions { uaor: case.uaor.clone(), trace: case.uaor.is_some(), ..PredictOptions::default() }
}

/// Tokens and actions exactly; per step and layer entropy within `TOL`, decisions equal.
fn check(policy: &LlavaVla, obs: Observation, case: &Case) -> Result<()> {
    let mut worst = 0f32;
    let generated = policy.generate(&obs, &request(case))?;
    ensure!(generated.tokens == case.tokens, "{}: tokens {:?} != {:?}", case.name, generated.tokens, case.tokens);
    let pred = policy.predict(&[(obs, request(case))])?.pop().context("no prediction")?;
    let want: Vec<f64> = case.actions.iter().flatten().copied().collect();
    let got: Vec<f64> = pred.actions.iter().flatten().copied().collect();
    // serde_json parses floats to within an ulp, so bin centres compare at 1e-12.
    ensure!(got.len() == want.len() && got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-12), "{}: actions differ", case.name);
    let steps = match (&pred.trace, &case.steps) {
        (Some(PolicyTrace::Steps { steps }), Some(want)) => steps.iter().zip(want),
        (None, None) => return Ok(()),
        _ => anyhow::bail!("{}: trace shape differs from the reference", case.name),
    };
    for (s, (got, want)) in steps.enumerate() {
        let inj: Vec<bool> = got.layers.iter().map(|l| l.injected).collect();
        ensure!(inj == want.injected, "{}: step {s} decisions {inj:?} != {:?}", case.name, want.injected);
        for (l, w) in got.layers.iter().zip(&want.entropy) {
            let g = l.entropy.context("entropy missing")?;
            ensure!((g - w).abs() <= TOL, "{}: step {s} layer {} entropy {g} vs {w}", case.name, l.layer);
            worst = worst.max((g - w).abs());
        }
    }
    eprintln!("{}: 35 tokens identical, max entropy err {worst:e}", case.name);
    Ok(())
}

#[test]
fn resampling_is_bit_exact_with_pil() -> Result<()> {
    let o = &expected()?.observations[0];
    let obs = observation(o)?;
    let canvas = composite(&obs.images[0], &obs.images[1]);
    ensure!(canvas == load_png(&root().join("obs0_canvas.png"))?, "Lanczos composite differs from PIL");
    let pixels = pil_resize(&canvas, 384, 384, PilFilter::Bicubic);
    ensure!(pixels == load_png(&root().join("obs0_pixels.png"))?, "bicubic 384 differs from PIL");
    Ok(())
}

#[test]
fn prompt_proprio_and_visual_tokens_match_the_reference() -> Result<()> {
    let policy = load(true)?;
    let exp = expected()?;
    for o in &exp.observations {
        let proprio = policy.proprio_ids(&o.robot_obs)?;
        ensure!(proprio == o.proprio_ids, "proprio ids {proprio:?} != {:?}", o.proprio_ids);
        let (head, tail) = policy.prompt_ids(&o.instruction, &proprio)?;
        let mut ids: Vec<i64> = head.iter().map(|&i| i as i64).collect();
        ids.push(-200);
        ids.extend(tail.iter().map(|&i| i as i64));
        ensure!(ids == o.prompt_ids, "prompt ids differ");
        // 730 visual tokens (spatial_unpad appends image_newline) replace the placeholder.
        ensure!(o.seq_len == ids.len() - 1 + 730);
    }
    let visual = policy.visual_tokens(&observation(&exp.observations[0])?)?;
    let want = candle_core::safetensors::load(root().join("expected.safetensors"), &Device::Cpu)?;
    let want = want.get("visual").context("visual")?;
    let err = (visual - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
    ensure!(err < 1e-4, "visual tokens max abs err {err}");
    Ok(())
}

#[test]
fn tokens_actions_entropies_and_decisions_match_the_reference() -> Result<()> {
    let (with_nl, without_nl) = (load(true)?, load(false)?);
    let exp = expected()?;
    let mut partial = false;
    for o in &exp.observations {
        for case in &o.cases {
            let policy = if case.include_newline == Some(false) { &without_nl } else { &with_nl };
            check(policy, observation(o)?, case)?;
            let inj = case.steps.iter().flatten().flat_map(|s| s.injected.iter());
            partial |= case.name == "entropy_partial" && inj.clone().any(|x| *x) && !inj.clone().all(|x| *x);
        }
    }
    ensure!(partial, "no case where only some layers trigger");
    Ok(())
}

/// The opt-in bf16 lens copy of a tied head (read again from `embed_tokens`, since the f32
/// matrix may sit in panels): the first step's entropies, before any decision can change the
/// tokens, stay within a hundredth of the f32 reference's.
#[test]
fn a_bf16_lens_copy_of_the_tied_head_stays_close() -> Result<()> {
    let mut policy = load(true)?;
    policy.decoder_mut().set_lens_dtype(DType::BF16)?;
    let exp = expected()?;
    let (mut worst, mut measured) = (0f32, 0);
    for o in &exp.observations {
        for case in o.cases.iter().filter(|c| c.include_newline != Some(false)) {
            let (Some(want), Some(_)) = (&case.steps, &case.uaor) else { continue };
            let pred = policy.predict(&[(observation(o)?, request(case))])?.pop().context("no prediction")?;
            let Some(PolicyTrace::Steps { steps }) = pred.trace else { anyhow::bail!("{}: no step trace", case.name) };
            for (l, w) in steps[0].layers.iter().zip(&want[0].entropy) {
                worst = worst.max((l.entropy.context("entropy missing")? - w).abs());
                measured += 1;
            }
        }
    }
    eprintln!("bf16 lens of the tied head: max |Δentropy| {worst:.2e} over {measured} layers");
    ensure!(measured > 0 && worst < 1e-2, "bf16 lens: {worst} over {measured}");
    Ok(())
}

#[test]
fn a_perturbed_reference_fails() -> Result<()> {
    let policy = load(true)?;
    let exp = expected()?;
    let o = &exp.observations[0];
    let case = o.cases.iter().find(|c| c.name == "entropy_partial").context("case")?;
    check(&policy, observation(o)?, case)?;
    let mut shifted = case.clone();
    if let Some(steps) = shifted.steps.as_mut() {
        steps[7].entropy[1] += 2.0 * TOL;
    }
    ensure!(check(&policy, observation(o)?, &shifted).is_err(), "a 2e-4 entropy shift passed");
    // Memory without image_newline changes the retrieval: the default case must fail.
    ensure!(check(&load(false)?, observation(o)?, case).is_err(), "memory without newline passed");
    let mut obs = observation(o)?;
    for i in (0..obs.images[1].data.len()).step_by(97) {
        obs.images[1].data[i] ^= 0x40;
    }
    ensure!(check(&policy, obs, case).is_err(), "perturbed gripper image passed");
    Ok(())
}

#[test]
fn bin_tokenizer_follows_the_documented_mapping() -> Result<()> {
    let v = expected()?.vocab;
    let bins = BinTokenizer::new(v)?;
    let v32 = v as u32;
    ensure!(bins.encode(1.0) == v32 - 256 && bins.encode(7.0) == v32 - 256);
    ensure!(bins.encode(-1.0) == v32 - 1 && bins.encode(-3.0) == v32 - 1);
    let c0 = -1.0 + 1.0 / 255.0;
    ensure!((bins.decode(v32 - 1) - c0).abs() < 1e-12);
    // Ids above the bins (e.g. special tokens) clip to c_0, ids below to c_254.
    ensure!(bins.decode(v32 + 3) == bins.decode(v32 - 1));
    ensure!((bins.decode(0) - (1.0 - 1.0 / 255.0)).abs() < 1e-12);
    // A bin centre encodes back to its own id.
    for id in [v32 - 1, v32 - 100, v32 - 255] {
        ensure!(bins.encode(bins.decode(id)) == id, "round trip of {id}");
    }
    Ok(())
}

fn scratch(name: &str) -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("vla-llava-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    for e in std::fs::read_dir(root().join("tiny"))? {
        let e = e?;
        std::fs::copy(e.path(), dir.join(e.file_name()))?;
    }
    Ok(dir)
}

fn with_config(name: &str, key: &str, value: serde_json::Value) -> Result<String> {
    let d = scratch(name)?;
    let path = d.join("config.json");
    let mut cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    cfg[key] = value;
    std::fs::write(&path, serde_json::to_string(&cfg)?)?;
    Ok(match LlavaVla::load(&d, options(true)) {
        Ok(_) => "loaded".into(),
        Err(e) => e.to_string(),
    })
}

#[test]
fn unsupported_configs_and_bad_requests_give_clear_errors() -> Result<()> {
    let e = with_config("anyres", "image_aspect_ratio", "anyres_max_9".into())?;
    ensure!(e.contains("anyres_max_9"), "{e}");
    let e = with_config("merge", "mm_patch_merge_type", "maxpool2x2".into())?;
    ensure!(e.contains("maxpool2x2"), "{e}");
    let e = with_config("proj", "mm_projector_type", "linear".into())?;
    ensure!(e.contains("mlp2x_gelu"), "{e}");
    // Only robot_obs[0] counts: a second list item must not replace it.
    let d = scratch("twoitems")?;
    let stats = d.join("statistics.yaml");
    let text = std::fs::read_to_string(&stats)?.replacen("rgb_static:", "  - mean: [9, 9]\n    std: [9]\nrgb_static:", 1);
    std::fs::write(&stats, text)?;
    let two = LlavaVla::load(&d, options(true))?;
    let o = &expected()?.observations[0];
    ensure!(two.proprio_ids(&o.robot_obs)? == o.proprio_ids, "second robot_obs item used");
    let d = scratch("nostats")?;
    std::fs::remove_file(d.join("statistics.yaml"))?;
    let e = LlavaVla::load(&d, options(true)).err().context("loaded without statistics")?.to_string();
    ensure!(e.contains("statistics.yaml"), "{e}");

    let policy = load(true)?;
    let o = &expected()?.observations[0];
    let mut one = observation(o)?;
    one.images.truncate(1);
    let e = policy.predict(&[(one, PredictOptions::default())]).err().context("one image accepted")?;
    ensure!(e.to_string().contains("`images`"), "{e}");
    let mut short = observation(o)?;
    short.proprio = Some(vec![0.0; 7]);
    let e = policy.predict(&[(short, PredictOptions::default())]).err().context("7 values accepted")?;
    ensure!(e.to_string().contains("`proprio`"), "{e}");
    Ok(())
}

#[test]
fn synth_tiny_checkpoint_loads_and_decodes() -> Result<()> {
    let dir = std::env::temp_dir().join(format!("vla-llava-synth-{}", std::process::id()));
    vla_models::synth::llava_vla::synth(&dir, vla_models::synth::Size::Tiny, 7, DType::F32)?;
    let policy = LlavaVla::load(&dir, options(true))?;
    let info = policy.info();
    ensure!(info.cameras == ["static", "gripper"] && info.horizon == 5 && info.action_dim == 7 && info.proprio_dim == Some(15));
    let o = &expected()?.observations[0];
    let case = Case {
        name: "synth".into(),
        uaor: Some(uaor::Params { gamma: 0.85, alpha: 0.06, ..Default::default() }),
        tokens: vec![],
        actions: vec![],
        steps: None,
        include_newline: None,
    };
    let pred = policy.predict(&[(observation(o)?, request(&case))])?.pop().context("no prediction")?;
    ensure!(pred.actions.len() == 5 && pred.actions.iter().all(|a| a.len() == 7 && (a[6] == 1.0 || a[6] == -1.0)));
    let Some(PolicyTrace::Steps { steps }) = pred.trace else { anyhow::bail!("no per-step trace") };
    ensure!(steps.len() == 35 && steps.iter().all(|t| t.layers.len() == info.num_layers));
    // The proprio prompt ids land in the last 256 base ids of the byte-level tokenizer.
    ensure!(policy.proprio_ids(&o.robot_obs)?.iter().all(|&id| id < 256));
    Ok(())
}
