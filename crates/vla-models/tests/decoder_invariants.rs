//! Decoder properties that need no reference: KV-cache decoding equals the full forward,
//! a never-firing UaOR is bit-identical to UaOR off, a request's answer does not depend on
//! its batch-mates or padding, and the mask kinds let information flow where they should.

use std::path::PathBuf;

use anyhow::{ensure, Result};
use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarBuilder;
use uaor::{Controller, Params, SampleRequest};
use vla_models::decoder::{AttentionMask, Decoder, DecoderConfig, DecoderInput, KvCache, Uaor, UaorSample};

fn decoder(arch: &str) -> Result<Decoder> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/decoder").join(arch);
    let cfg = DecoderConfig::from_json(&std::fs::read_to_string(dir.join("config.json"))?)?;
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], DType::F32, &Device::Cpu)? };
    Ok(Decoder::load_causal_lm(&cfg, vb)?)
}

fn embeds(d: &Decoder, batch: usize, seq: usize, seed: u64) -> Result<Tensor> {
    let n = batch * seq * d.config().hidden_size;
    let mut state = seed;
    let v: Vec<f32> = (0..n)
        .map(|_| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0
        })
        .collect();
    Ok(Tensor::from_vec(v, (batch, seq, d.config().hidden_size), &Device::Cpu)?)
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

fn plain(d: &Decoder, x: &Tensor, mask: &AttentionMask) -> Result<Tensor> {
    Ok(d.forward(DecoderInput::new(x, mask))?.hidden)
}

#[test]
fn kv_cache_decoding_equals_the_full_causal_forward() -> Result<()> {
    for arch in ["llama", "qwen2", "gemma"] {
        let d = decoder(arch)?;
        let x = embeds(&d, 1, 10, 1)?;
        let full = plain(&d, &x, &AttentionMask::causal())?;
        let mut cache = KvCache::new(d.num_layers());
        let mask = AttentionMask::causal();
        let mut steps = vec![d.forward(DecoderInput::new(&x.narrow(1, 0, 7)?, &mask).with_cache(&mut cache))?.hidden];
        for t in 7..10 {
            let xt = x.narrow(1, t, 1)?;
            steps.push(d.forward(DecoderInput::new(&xt, &mask).with_cache(&mut cache))?.hidden);
        }
        ensure!(cache.seq_len() == 10);
        let err = max_diff(&Tensor::cat(&steps, 1)?, &full)?;
        ensure!(err < 1e-5, "{arch}: cached decoding differs by {err}");
    }
    Ok(())
}

fn with_uaor(d: &Decoder, x: &Tensor, mask: &AttentionMask, params: Params, positions: Vec<usize>) -> Result<(Tensor, Vec<bool>)> {
    let batch = x.dim(0)?;
    let samples: Vec<UaorSample> =
        (0..batch).map(|b| Ok(UaorSample { memory: Some(x.get(b)?.narrow(0, 1, 5)?), action_positions: positions.clone() })).collect::<Result<_>>()?;
    let reqs = (0..batch).map(|_| SampleRequest { params: Some(params.clone()), trace: true }).collect();
    let mut c = Controller::new(d.num_layers(), reqs)?;
    let out = d.forward(DecoderInput::new(x, mask).with_uaor(Uaor { controller: &mut c, samples: &samples }))?;
    let injected = c.traces()[0].as_ref().map(|t| t.layers.iter().map(|l| l.injected).collect()).unwrap_or_default();
    Ok((out.hidden, injected))
}

#[test]
fn a_threshold_that_never_fires_is_bit_identical_to_uaor_off() -> Result<()> {
    let d = decoder("llama")?;
    let x = embeds(&d, 2, 12, 2)?;
    let mask = AttentionMask::bidirectional();
    let off = plain(&d, &x, &mask)?;
    let never = Params { gamma: 1.0, ..Params::default() };
    let (on, injected) = with_uaor(&d, &x, &mask, never, vec![8, 9, 10])?;
    ensure!(injected.iter().all(|i| !i));
    ensure!(max_diff(&on, &off)? == 0.0, "gamma 1.0 changed the output");
    let (fired, injected) = with_uaor(&d, &x, &mask, Params { gamma: 0.0, alpha: 0.3, ..Params::default() }, vec![8, 9, 10])?;
    ensure!(injected.iter().any(|i| *i) && max_diff(&fired, &off)? > 1e-3, "gamma 0 must inject");
    Ok(())
}

#[test]
fn an_answer_does_not_depend_on_batch_mates_or_padding() -> Result<()> {
    let d = decoder("qwen2")?;
    let alone = embeds(&d, 1, 9, 3)?;
    let other = embeds(&d, 1, 12, 4)?;
    let padded = Tensor::cat(&[&alone, &Tensor::zeros((1, 3, d.config().hidden_size), DType::F32, &Device::Cpu)?], 1)?;
    let batch = Tensor::cat(&[&other, &padded], 0)?;
    let params = Params { gamma: 0.5, alpha: 0.3, ..Params::default() };
    let (solo, solo_inj) = with_uaor(&d, &alone, &AttentionMask::causal(), params.clone(), vec![6, 7, 8])?;
    let mask = AttentionMask::causal().with_valid_lengths(&[12, 9], 12);
    let samples = vec![
        UaorSample { memory: Some(other.get(0)?.narrow(0, 1, 5)?), action_positions: vec![6, 7, 8] },
        UaorSample { memory: Some(alone.get(0)?.narrow(0, 1, 5)?), action_positions: vec![6, 7, 8] },
    ];
    let reqs = vec![SampleRequest { params: Some(Params { gamma: 0.0, ..params.clone() }), trace: true }, SampleRequest { params: Some(params), trace: true }];
    let mut c = Controller::new(d.num_layers(), reqs)?;
    let out = d.forward(DecoderInput::new(&batch, &mask).with_uaor(Uaor { controller: &mut c, samples: &samples }))?;
    let in_batch = out.hidden.get(1)?.narrow(0, 0, 9)?.unsqueeze(0)?;
    let inj: Vec<bool> = c.traces()[1].as_ref().map(|t| t.layers.iter().map(|l| l.injected).collect()).unwrap_or_default();
    ensure!(inj == solo_inj, "decisions changed in a batch: {inj:?} vs {solo_inj:?}");
    ensure!(solo_inj.iter().any(|i| *i), "the test needs an injection to be meaningful");
    let err = max_diff(&in_batch, &solo)?;
    ensure!(err < 1e-5, "batched answer differs by {err}");
    Ok(())
}

#[test]
fn masks_let_information_flow_only_where_they_should() -> Result<()> {
    let d = decoder("gemma")?;
    let x = embeds(&d, 1, 8, 5)?;
    let last = Tensor::cat(&[&x.narrow(1, 0, 7)?, &(x.narrow(1, 7, 1)? + 1.0)?], 1)?;
    let first_row_change = |mask: &AttentionMask| -> Result<f32> {
        let a = plain(&d, &x, mask)?.narrow(1, 0, 1)?;
        let b = plain(&d, &last, mask)?.narrow(1, 0, 1)?;
        max_diff(&a, &b)
    };
    ensure!(first_row_change(&AttentionMask::causal())? == 0.0);
    ensure!(first_row_change(&AttentionMask::bidirectional())? > 1e-4);
    // Prefix-LM: the prefix [0..4) never sees the suffix; the suffix sees the prefix.
    let prefix = AttentionMask::blocks(vec![vec![0, 0, 0, 0, 1, 2, 2, 2]]);
    ensure!(first_row_change(&prefix)? == 0.0);
    let pad = AttentionMask::bidirectional().with_valid_lengths(&[7], 8);
    ensure!(first_row_change(&pad)? == 0.0, "a padded key leaked into a real row");
    let h = plain(&d, &x, &AttentionMask::bidirectional())?;
    ensure!(h.max_keepdim(D::Minus1)?.flatten_all()?.to_vec1::<f32>()?.iter().all(|v| v.is_finite()));
    Ok(())
}
