//! What the parity tests share: fixture paths, the reference's JSON and tensors, PNG input,
//! the sampling heads' noise spec and fixed noise, and the relative error they report.

#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use serde::de::DeserializeOwned;
use serde::Deserialize;
use vla_models::image::RgbImage;

/// `tests/fixtures/<family>`.
pub fn fixture(family: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures").join(family)
}

/// `expected.json` of a family's fixture.
pub fn expected<T: DeserializeOwned>(family: &str) -> Result<T> {
    let path = fixture(family).join("expected.json");
    Ok(serde_json::from_str(&std::fs::read_to_string(&path).with_context(|| path.display().to_string())?)?)
}

/// `expected.safetensors` of a family's fixture.
pub fn tensors(family: &str) -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(fixture(family).join("expected.safetensors"), &Device::Cpu)?)
}

pub fn load_png(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).with_context(|| path.display().to_string())?.to_rgb8();
    Ok(RgbImage::new(img.width() as usize, img.height() as usize, img.into_raw())?)
}

/// A sampling case's initial noise: `"fixed"` (the stored array) or `{"seed": N}`.
#[derive(Deserialize, Clone, Debug)]
#[serde(untagged)]
pub enum NoiseSpec {
    Seed { seed: u64 },
    Fixed(#[allow(dead_code)] String),
}

/// Observation `obs`'s stored noise, checked equal to its `.npy` copy (what `predict --noise`
/// reads) of shape `shape`.
pub fn fixed_noise(family: &str, obs: usize, shape: [usize; 2]) -> Result<Vec<f32>> {
    let t = tensors(family)?.remove(&format!("obs{obs}.noise")).context("noise")?;
    let npy = Tensor::read_npy(fixture(family).join(format!("obs{obs}_noise.npy")))?;
    ensure!(npy.dims() == shape && npy.dtype() == DType::F32, "npy noise {:?} {:?}", npy.dims(), npy.dtype());
    ensure!((&npy - &t)?.abs()?.sum_all()?.to_scalar::<f32>()? == 0.0, "npy noise differs");
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// The request's `(noise, seed)` for a noise spec.
pub fn noise_and_seed(spec: &NoiseSpec, fixed: impl FnOnce() -> Result<Vec<f32>>) -> Result<(Option<Vec<f32>>, Option<u64>)> {
    Ok(match spec {
        NoiseSpec::Fixed(_) => (Some(fixed()?), None),
        NoiseSpec::Seed { seed } => (None, Some(*seed)),
    })
}

/// max |a − b| / max |b| over two `[T][A]` chunks.
pub fn rel_err(got: &[Vec<f64>], want: &[Vec<f64>]) -> f64 {
    let scale = want.iter().flatten().fold(1e-12f64, |m, v| m.max(v.abs()));
    got.iter().flatten().zip(want.iter().flatten()).fold(0f64, |m, (a, b)| m.max((a - b).abs())) / scale
}
