//! The opt-in low-precision lens (`Decoder::set_lens_dtype`): an approximation, so measured
//! here against the f32 reference on the OpenVLA-OFT fixture — the entropy deviation it adds
//! and how many decisions it flips — and checked to leave UaOR-off answers untouched.

mod common;

use anyhow::{ensure, Result};
use candle_core::DType;
use common::{fixture, load_png};
use serde_json::Value;
use vla_models::policies::openvla_oft::{OftOptions, OpenVlaOft};
use vla_models::policies::{Observation, Policy, PolicyTrace, PredictOptions};

fn observation(o: &Value) -> Result<Observation> {
    let images =
        o["images"].as_array().into_iter().flatten().map(|f| load_png(&fixture("openvla-oft").join(f.as_str().unwrap_or("")))).collect::<Result<_>>()?;
    let proprio = o["proprio"].as_array().into_iter().flatten().filter_map(|v| v.as_f64()).map(|v| v as f32).collect();
    Ok(Observation { images, proprio: Some(proprio), instruction: o["instruction"].as_str().unwrap_or("").into() })
}

#[test]
fn a_bf16_lens_stays_within_a_hundredth_of_the_f32_entropies() -> Result<()> {
    let exp: Value = common::expected("openvla-oft")?;
    let dir = fixture("openvla-oft").join("tiny");
    let mut policy = OpenVlaOft::load(&dir, OftOptions { dtype: DType::F32, ..OftOptions::default() })?;
    policy.decoder_mut().set_lens_dtype(DType::BF16)?;
    let (mut worst, mut measured, mut flips, mut decisions) = (0f32, 0, 0, 0);
    for o in exp["observations"].as_array().into_iter().flatten() {
        let obs = observation(o)?;
        for case in o["cases"].as_array().into_iter().flatten() {
            let uaor: Option<uaor::Params> = serde_json::from_value(case["uaor"].clone())?;
            let opts = PredictOptions { trace: uaor.is_some(), uaor, center_crop: Some(false), ..PredictOptions::default() };
            let pred = policy.predict(&[(obs.clone(), opts)])?.remove(0);
            let Some(PolicyTrace::Single(t)) = pred.trace else {
                // UaOR off: the lens never runs, so the answer is the reference's.
                let want: Vec<Vec<f64>> = serde_json::from_value(case["actions"].clone())?;
                ensure!(common::rel_err(&pred.actions, &want) <= 1e-4, "{}: off changed", case["name"]);
                continue;
            };
            let want_e: Vec<f32> = serde_json::from_value(case["entropy"].clone())?;
            let want_i: Vec<bool> = serde_json::from_value(case["injected"].clone())?;
            for (l, w) in t.layers.iter().zip(&want_e) {
                if let Some(e) = l.entropy {
                    worst = worst.max((e - w).abs());
                    measured += 1;
                }
            }
            decisions += want_i.len();
            flips += t.layers.iter().zip(&want_i).filter(|(l, w)| l.injected != **w).count();
        }
    }
    eprintln!("bf16 lens: max |Δentropy| {worst:.2e} over {measured} measurements; {flips} of {decisions} decisions flipped");
    ensure!(measured > 0, "no entropies were measured");
    ensure!(worst < 1e-2, "bf16 lens deviates {worst} from the f32 entropies");
    // The copy is opt-in and reversible: the model's own dtype restores the exact lens.
    policy.decoder_mut().set_lens_dtype(DType::F32)?;
    Ok(())
}
