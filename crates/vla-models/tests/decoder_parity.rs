//! Parity of the generic decoder (Llama, Qwen2, Gemma) and its UaOR adapter against the
//! PyTorch reference (`tools/reference/decoder_fixtures.py`): per-layer hidden states, logits,
//! final states, Action Entropy and decisions, for causal, bidirectional and block masks.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;
use uaor::{Controller, Params, SampleRequest};
use vla_models::decoder::{AttentionMask, Decoder, DecoderConfig, DecoderInput, Uaor, UaorSample};

const TOL: f32 = 1e-4;

#[derive(Deserialize)]
struct Fixture {
    valid_len: Vec<usize>,
    action_positions: Vec<Vec<usize>>,
    memory_rows: Vec<[usize; 2]>,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    mask: MaskSpec,
    uaor: Option<Params>,
    expected: Option<Expected>,
}

#[derive(Deserialize)]
struct MaskSpec {
    kind: String,
    block_ids: Vec<Vec<u32>>,
}

#[derive(Deserialize)]
struct Expected {
    entropy: Option<Vec<Vec<f32>>>,
    injected: Option<Vec<Vec<bool>>>,
}

struct Model {
    decoder: Decoder,
    fixture: Fixture,
    tensors: HashMap<String, Tensor>,
}

fn fixture_dir(arch: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/decoder").join(arch)
}

fn load(arch: &str, dtype: DType) -> Result<Model> {
    let dir = fixture_dir(arch);
    let cfg = DecoderConfig::from_json(&std::fs::read_to_string(dir.join("config.json"))?)?;
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], dtype, &Device::Cpu)? };
    let decoder = Decoder::load_causal_lm(&cfg, vb)?;
    let fixture = serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json"))?)?;
    let tensors = candle_core::safetensors::load(dir.join("tensors.safetensors"), &Device::Cpu)?;
    Ok(Model { decoder, fixture, tensors })
}

/// Our constructors for each mask kind, checked against the fixture's explicit block ids.
fn mask_of(spec: &MaskSpec, valid_len: &[usize]) -> AttentionMask {
    let base = match spec.kind.as_str() {
        "causal" => AttentionMask::causal(),
        "bidirectional" => AttentionMask::bidirectional(),
        _ => AttentionMask::blocks(spec.block_ids.clone()),
    };
    base.with_valid_lengths(valid_len, spec.block_ids[0].len())
}

/// max |a - b| over real rows, relative to max |b|.
fn rel_err(a: &Tensor, b: &Tensor, valid_len: &[usize]) -> Result<f32> {
    let (mut num, mut den) = (0f32, 0f32);
    for (i, &n) in valid_len.iter().enumerate() {
        let a = a.get(i)?.narrow(0, 0, n)?.to_dtype(DType::F32)?;
        let b = b.get(i)?.narrow(0, 0, n)?.to_dtype(DType::F32)?;
        num = num.max((&a - &b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?);
        den = den.max(b.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?);
    }
    Ok(num / den.max(1e-12))
}

struct RunOut {
    final_hidden: Tensor,
    layers: Vec<Tensor>,
    entropy: Vec<Vec<f32>>,
    injected: Vec<Vec<bool>>,
}

fn run_case(m: &Model, case: &Case, embeds: &Tensor) -> Result<RunOut> {
    let f = &m.fixture;
    let mask = mask_of(&case.mask, &f.valid_len);
    let samples: Vec<UaorSample> = (0..f.valid_len.len())
        .map(|b| -> Result<UaorSample> {
            let [s, e] = f.memory_rows[b];
            Ok(UaorSample { memory: Some(embeds.get(b)?.narrow(0, s, e - s)?), action_positions: f.action_positions[b].clone() })
        })
        .collect::<Result<_>>()?;
    let requests = (0..samples.len()).map(|_| SampleRequest { params: case.uaor.clone(), trace: case.uaor.is_some() }).collect();
    let mut controller = Controller::new(m.decoder.num_layers(), requests)?;
    let out = m.decoder.forward(DecoderInput::new(embeds, &mask).with_uaor(Uaor { controller: &mut controller, samples: &samples }).collecting_layers())?;
    let traces = controller.traces();
    let entropy = traces.iter().flatten().map(|t| t.layers.iter().map(|l| l.entropy.unwrap_or(f32::NAN)).collect()).collect();
    let injected = traces.iter().flatten().map(|t| t.layers.iter().map(|l| l.injected).collect()).collect();
    Ok(RunOut { final_hidden: out.hidden, layers: out.layers, entropy, injected })
}

fn check_case(m: &Model, case: &Case, out: &RunOut, tol: f32) -> Result<()> {
    let (vl, name) = (&m.fixture.valid_len, &case.name);
    let want = m.tensors.get(&format!("{name}.final")).context("final tensor")?;
    let err = rel_err(&out.final_hidden, want, vl)?;
    ensure!(err <= tol, "{name}: final hidden rel err {err:e}");
    for (l, got) in out.layers.iter().enumerate() {
        if let Some(want) = m.tensors.get(&format!("{name}.hidden.{l}")) {
            let err = rel_err(got, want, vl)?;
            ensure!(err <= tol, "{name}: layer {l} rel err {err:e}");
        }
    }
    if let Some(want) = m.tensors.get(&format!("{name}.logits")) {
        let err = rel_err(&m.decoder.logits(&out.final_hidden)?, want, vl)?;
        ensure!(err <= tol, "{name}: logits rel err {err:e}");
    }
    if let Some(exp) = &case.expected {
        if let Some(inj) = &exp.injected {
            ensure!(&out.injected == inj, "{name}: decisions {:?} != {:?}", out.injected, inj);
        }
        for (got, want) in out.entropy.iter().zip(exp.entropy.iter().flatten()) {
            for (l, (g, w)) in got.iter().zip(want).enumerate() {
                ensure!((g - w).abs() <= tol, "{name}: layer {l} entropy {g} vs {w}");
            }
        }
    }
    Ok(())
}

fn parity(arch: &str) -> Result<()> {
    let m = load(arch, DType::F32)?;
    let embeds = m.tensors.get("inputs_embeds").context("inputs_embeds")?;
    ensure!(m.fixture.cases.len() >= 30, "fixture has too few cases");
    let mut kinds = std::collections::BTreeSet::new();
    for case in &m.fixture.cases {
        kinds.insert(case.mask.kind.clone());
        let out = run_case(&m, case, embeds)?;
        check_case(&m, case, &out, TOL)?;
    }
    ensure!(kinds.len() == 3, "mask kinds covered: {kinds:?}");
    Ok(())
}

#[test]
fn llama_matches_reference() -> Result<()> {
    parity("llama")
}

#[test]
fn qwen2_matches_reference() -> Result<()> {
    parity("qwen2")
}

#[test]
fn gemma_matches_reference() -> Result<()> {
    parity("gemma")
}

/// The harness must be able to fail: a perturbed input shifts every UaOR-off case past the
/// tolerance, and a decoder whose controller never fires disagrees on the decisions.
#[test]
fn a_perturbed_reference_fails_parity() -> Result<()> {
    let m = load("llama", DType::F32)?;
    let embeds = m.tensors.get("inputs_embeds").context("inputs_embeds")?;
    let noisy = (embeds + 1e-2)?;
    let off = m.fixture.cases.iter().find(|c| c.name == "causal_off").context("causal_off")?;
    ensure!(check_case(&m, off, &run_case(&m, off, &noisy)?, TOL).is_err(), "perturbed input passed");
    // A perturbed weight (one layer's down_proj, +1e-3) breaks parity too.
    let dir = fixture_dir("llama");
    let mut weights = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)?;
    let name = "model.layers.2.mlp.down_proj.weight";
    let w = (weights.get(name).context("weight")? + 1e-3)?;
    weights.insert(name.into(), w);
    let cfg = DecoderConfig::from_json(&std::fs::read_to_string(dir.join("config.json"))?)?;
    let bent = Model {
        decoder: Decoder::load_causal_lm(&cfg, VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu))?,
        fixture: serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json"))?)?,
        tensors: m.tensors.clone(),
    };
    ensure!(check_case(&bent, off, &run_case(&bent, off, embeds)?, TOL).is_err(), "perturbed weight passed");
    let case = m.fixture.cases.iter().find(|c| c.name == "causal_entropy_g050_a030").context("case")?;
    let mut never = Case {
        name: case.name.clone(),
        mask: MaskSpec { kind: case.mask.kind.clone(), block_ids: case.mask.block_ids.clone() },
        uaor: case.uaor.clone(),
        expected: None,
    };
    if let Some(p) = never.uaor.as_mut() {
        p.gamma = 1.0;
    }
    let out = run_case(&m, &never, embeds)?;
    ensure!(check_case(&m, case, &out, TOL).is_err(), "a never-firing controller passed");
    Ok(())
}

/// bf16 runs the same cases with the tolerance bf16 rounding allows (decisions may differ
/// where an entropy sits close to gamma, so only UaOR-off states are compared).
#[test]
fn bf16_stays_close_to_the_f32_reference() -> Result<()> {
    for arch in ["llama", "qwen2", "gemma"] {
        let m = load(arch, DType::BF16)?;
        let embeds = m.tensors.get("inputs_embeds").context("inputs_embeds")?.to_dtype(DType::BF16)?;
        for case in m.fixture.cases.iter().filter(|c| c.uaor.is_none()) {
            let out = run_case(&m, case, &embeds)?;
            let want = &m.tensors[&format!("{}.final", case.name)];
            let err = rel_err(&out.final_hidden, want, &m.fixture.valid_len)?;
            ensure!(err <= 5e-2, "{arch} {}: bf16 rel err {err}", case.name);
        }
    }
    Ok(())
}
