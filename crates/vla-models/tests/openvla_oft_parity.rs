//! OpenVLA-OFT on a tiny checkpoint in the exact official layout (sharded safetensors,
//! `.pt` heads with `module.` keys, statistics, tokenizer) against the PyTorch reference
//! (`tools/reference/openvla_oft_fixtures.py`): prompt ids, position sets, actions,
//! per-layer Action Entropy and decisions; and the load-time errors a user can hit.

mod common;

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::DType;
use common::{fixture, load_png, rel_err};
use serde::Deserialize;
use vla_models::policies::openvla_oft::{EntropyPositions, OftOptions, OpenVlaOft};
use vla_models::policies::{Observation, Policy, PolicyTrace, PredictOptions};

const TOL: f64 = 1e-4;

#[derive(Deserialize)]
struct Expected {
    observations: Vec<Obs>,
}

#[derive(Deserialize)]
struct Obs {
    images: Vec<String>,
    proprio: Vec<f32>,
    instruction: String,
    prompt_ids: Vec<u32>,
    #[serde(rename = "L")]
    len: usize,
    head_positions: [usize; 2],
    entropy_positions: [usize; 2],
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    uaor: Option<uaor::Params>,
    actions: Vec<Vec<f64>>,
    entropy: Option<Vec<f32>>,
    injected: Option<Vec<bool>>,
}

fn root() -> PathBuf {
    fixture("openvla-oft")
}

fn expected() -> Result<Expected> {
    common::expected("openvla-oft")
}

fn options(positions: EntropyPositions) -> OftOptions {
    OftOptions { dtype: DType::F32, entropy_positions: positions, ..OftOptions::default() }
}

fn observation(o: &Obs) -> Result<Observation> {
    let images = o.images.iter().map(|f| load_png(&root().join(f))).collect::<Result<_>>()?;
    Ok(Observation { images, proprio: Some(o.proprio.clone()), instruction: o.instruction.clone() })
}

/// Fixture images are already preprocessed: parity runs without the centre crop.
fn request(case: &Case) -> PredictOptions {
    PredictOptions { uaor: case.uaor.clone(), trace: case.uaor.is_some(), center_crop: Some(false), ..PredictOptions::default() }
}

fn check(policy: &OpenVlaOft, batch: &[(Observation, PredictOptions)], cases: &[&Case]) -> Result<()> {
    let preds = policy.predict(batch)?;
    for (pred, case) in preds.iter().zip(cases) {
        let err = rel_err(&pred.actions, &case.actions);
        ensure!(err <= TOL, "{}: action rel err {err:e}", case.name);
        let trace = match &pred.trace {
            Some(PolicyTrace::Single(t)) => Some(t),
            _ => None,
        };
        ensure!(trace.is_some() == case.uaor.is_some(), "{}: trace presence", case.name);
        if let (Some(t), Some(ent), Some(inj)) = (trace, &case.entropy, &case.injected) {
            let got: Vec<bool> = t.layers.iter().map(|l| l.injected).collect();
            ensure!(&got == inj, "{}: decisions {got:?} != {inj:?}", case.name);
            for (l, want) in t.layers.iter().zip(ent) {
                let g = l.entropy.context("entropy missing")?;
                ensure!((g - want).abs() <= TOL as f32, "{}: layer {} entropy {g} vs {want}", case.name, l.layer);
            }
        }
    }
    Ok(())
}

#[test]
fn prompt_and_position_sets_match_the_reference() -> Result<()> {
    let policy = OpenVlaOft::load(&root().join("tiny"), options(EntropyPositions::Placeholders))?;
    for o in expected()?.observations {
        ensure!(policy.prompt_ids(&o.instruction)? == o.prompt_ids, "prompt ids differ");
        // L = 570 + P for two images; entropy rows are the 56 placeholders [L-57, L-1),
        // the head reads [L-58, L-2): they differ by one (spec §15).
        ensure!(o.len == 570 + o.prompt_ids.len());
        let pos = policy.entropy_positions(o.len);
        ensure!(pos.first() == Some(&o.entropy_positions[0]) && pos.last() == Some(&(o.entropy_positions[1] - 1)));
        ensure!(o.entropy_positions[0] == o.len - 57 && o.head_positions == [o.len - 58, o.len - 2]);
    }
    let readout = OpenVlaOft::load(&root().join("tiny"), options(EntropyPositions::Readout))?;
    ensure!(readout.entropy_positions(605) == (547..603).collect::<Vec<_>>());
    Ok(())
}

#[test]
fn actions_entropies_and_decisions_match_the_reference() -> Result<()> {
    let policy = OpenVlaOft::load(&root().join("tiny"), options(EntropyPositions::Placeholders))?;
    let exp = expected()?;
    let mut partial = false;
    for o in &exp.observations {
        for case in &o.cases {
            check(&policy, &[(observation(o)?, request(case))], &[case])?;
            partial |= case.injected.as_ref().is_some_and(|i| i.iter().any(|x| *x) && !i[1..].iter().all(|x| *x));
        }
    }
    ensure!(partial, "no case where only some layers trigger");
    Ok(())
}

#[test]
fn a_padded_batch_of_different_prompts_gives_each_its_own_answer() -> Result<()> {
    let policy = OpenVlaOft::load(&root().join("tiny"), options(EntropyPositions::Placeholders))?;
    let exp = expected()?;
    let (a, b) = (&exp.observations[0], &exp.observations[1]);
    ensure!(a.len != b.len, "the batch needs two lengths");
    let (ca, cb) = (&a.cases[1], &b.cases[2]);
    check(&policy, &[(observation(a)?, request(ca)), (observation(b)?, request(cb))], &[ca, cb])
}

#[test]
fn a_perturbed_reference_fails() -> Result<()> {
    let exp = expected()?;
    let o = &exp.observations[0];
    let case = o.cases.iter().find(|c| c.name == "entropy_g050_a005").context("case")?;
    // The head's read-out rows instead of the author's placeholders: entropies move.
    let readout = OpenVlaOft::load(&root().join("tiny"), options(EntropyPositions::Readout))?;
    ensure!(check(&readout, &[(observation(o)?, request(case))], &[case]).is_err());
    // Perturbed proprio (a 1e-3 effect on actions per the generator) must still be caught.
    let policy = OpenVlaOft::load(&root().join("tiny"), options(EntropyPositions::Placeholders))?;
    let mut obs = observation(o)?;
    obs.images[1].data[0] ^= 0xff;
    obs.images[1].data[5000] ^= 0xff;
    ensure!(check(&policy, &[(obs, request(case))], &[case]).is_err(), "two flipped pixels passed");
    Ok(())
}

#[test]
fn the_libero_gripper_transform_is_opt_in() -> Result<()> {
    use vla_models::policies::openvla_oft::libero_gripper;
    assert_eq!((libero_gripper(0.9), libero_gripper(0.1), libero_gripper(0.5)), (-1.0, 1.0, 0.0));
    let exp = expected()?;
    let o = &exp.observations[0];
    let off = &o.cases[0];
    let opts = OftOptions { libero_gripper: true, ..options(EntropyPositions::Placeholders) };
    let policy = OpenVlaOft::load(&root().join("tiny"), opts)?;
    let pred = policy.predict(&[(observation(o)?, request(off))])?;
    // Only the gripper changes; the rest is the reference's to the parity tolerance.
    for (got, want) in pred[0].actions.iter().zip(&off.actions) {
        ensure!(got[6] == libero_gripper(want[6]), "gripper {} vs {} (raw)", got[6], libero_gripper(want[6]));
    }
    let arm = |a: &[Vec<f64>]| a.iter().map(|r| r[..6].to_vec()).collect::<Vec<_>>();
    let err = rel_err(&arm(&pred[0].actions), &arm(&off.actions));
    ensure!(err <= TOL, "arm dims rel err {err:e}");
    Ok(())
}

/// A scratch copy of the fixture checkpoint to break in one way.
fn scratch(name: &str) -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("vla-oft-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    for e in std::fs::read_dir(root().join("tiny"))? {
        let e = e?;
        std::fs::copy(e.path(), dir.join(e.file_name()))?;
    }
    Ok(dir)
}

fn load_err(dir: &Path, opts: OftOptions) -> String {
    match OpenVlaOft::load(dir, opts) {
        Ok(_) => "loaded".into(),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_checkpoints_and_bad_requests_give_clear_errors() -> Result<()> {
    let opts = || options(EntropyPositions::Placeholders);
    let d = scratch("trunc")?;
    let shard = d.join("model-00002-of-00002.safetensors");
    let bytes = std::fs::read(&shard)?;
    std::fs::write(&shard, &bytes[..bytes.len() / 2])?;
    let e = load_err(&d, opts());
    ensure!(e.contains("model-00002-of-00002.safetensors") && e.contains("truncated"), "{e}");

    let d = scratch("nohead")?;
    std::fs::remove_file(d.join("action_head--150000_checkpoint.pt"))?;
    let e = load_err(&d, opts());
    ensure!(e.contains("action_head"), "{e}");

    let d = scratch("key")?;
    let e = load_err(&d, OftOptions { unnorm_key: Some("bridge_orig".into()), ..opts() });
    ensure!(e.contains("bridge_orig") && e.contains("libero_spatial_no_noops"), "{e}");

    // Two datasets and no key: ambiguous, the error lists both.
    let stats = d.join("dataset_statistics.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats)?)?;
    let entry = v["libero_spatial_no_noops"].clone();
    v["libero_goal_no_noops"] = entry;
    std::fs::write(&stats, serde_json::to_string(&v)?)?;
    let e = load_err(&d, opts());
    ensure!(e.contains("libero_goal_no_noops") && e.contains("libero_spatial_no_noops"), "{e}");

    // A mis-shaped tensor: the error names it with the expected and found shapes.
    let d = scratch("shape")?;
    let shard = d.join("model-00002-of-00002.safetensors");
    let mut tensors = candle_core::safetensors::load(&shard, &candle_core::Device::Cpu)?;
    let name = "language_model.model.layers.1.mlp.up_proj.weight";
    let t = tensors.get(name).context("fixture tensor")?.narrow(0, 0, 100)?;
    tensors.insert(name.into(), t);
    candle_core::safetensors::save(&tensors, &shard)?;
    let e = load_err(&d, opts());
    ensure!(e.contains(name) && e.contains("[128, 64]") && e.contains("[100, 64]"), "{e}");

    let policy = OpenVlaOft::load(&root().join("tiny"), opts())?;
    let o = &expected()?.observations[0];
    let mut one = observation(o)?;
    one.images.truncate(1);
    let e = policy.predict(&[(one, PredictOptions::default())]).err().context("one image accepted")?;
    ensure!(e.to_string().contains("`images`") && e.to_string().contains("expected 2"), "{e}");
    let mut short = observation(o)?;
    short.proprio = Some(vec![0.0; 7]);
    let e = policy.predict(&[(short, PredictOptions::default())]).err().context("7 proprio accepted")?;
    ensure!(e.to_string().contains("`proprio`"), "{e}");
    let mut nan = observation(o)?;
    nan.proprio = Some(vec![f32::NAN; 8]);
    ensure!(policy.predict(&[(nan, PredictOptions::default())]).is_err(), "NaN proprio accepted");
    Ok(())
}
